"""SMILE: Self-Motivated Imitation LEarning, in one file.

"Good Better Best: Self-Motivated Imitation Learning for noisy Demonstrations"
(ICLR 2024 submission, arXiv 2310.15815). SMILE learns a policy from demonstrations of mixed
expertise. A diffusion model over *policies* (Sec. 3.1) learns the noise that turns a good policy
into a worse one; a one-step generator pi_phi is trained from it (Sec. 3.2); and every 2500
iterations the diffusion model tells, per demonstration, how many diffusion steps it lies above
the current policy, and the demonstrations that are not better than the policy are dropped
(Sec. 3.3). No labels of expertise are used.

    python smile.py --dataset d.npz                  # SMILE, the paper's defaults (Alg. 1)
    python smile.py --dataset d.npz --no-filter      # ablation: SMILE w/o filtering
    python smile.py --dataset d.npz --naive-spl      # ablation: naive self-paced learning (Tab. 2)

Needs torch, numpy, gymnasium[mujoco] and tqdm, and an .npz of demonstrations (collect_demos.py's format).
Top to bottom: the hyperparameters (Args); the schedule and q_sample (Eq. 6-7); the networks eps_theta and
pi_phi (Sec. 3.2); their losses (Eq. 8, Eq. 10) and the EMA; the conditioned Q-function, t(tau) and the
filter (Eq. 13, Alg. 2); the appendix's ablations; TrainState, Alg. 1's steps and train. Then what the paper
leaves out: the command line, the data set, the evaluation, the run folder, the signals, what a run records,
and main, a run top to bottom.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import fcntl
import hashlib
import io
import json
import math
import os
import random
import re
import shutil
import signal
import stat
import subprocess
import sys
import time
import warnings
import zipfile
import zlib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
from tqdm import tqdm

ENVS = ("HalfCheetah-v4", "Hopper-v4", "Walker2d-v4", "Ant-v4", "Humanoid-v4", "Reacher-v4")  # the paper's tasks
EVAL_SEED = 100_000  # evaluation episode k starts from env seed 100_000 + k (collect_demos.py's demonstrations: 10_000+)


# --- Hyperparameters: the paper's defaults, each citing its source --------------------------------
def arg(default, help, valid=None, choices=None, group="paper", flag=None):
    """A field of Args that is also a flag --name (or --flag): `valid` names its range (RANGES), `group` its --help
    section."""
    return field(default=default, metadata={"help": help, "valid": valid, "choices": choices, "group": group,
                                            "flag": flag or None})


@dataclass
class Args:
    # policy-wise diffusion (Sec. 3.1, App. "Hyperparameters")
    T: int = arg(10, "T, number of diffusion steps (App.: 10)", ">=1")
    beta_start: float = arg(0.05, "beta_1 (App.: linear from 0.05)", ">0")
    beta_end: float = arg(0.6, "beta_T (App.: to 0.6)", ">0")
    denoiser_loss: str = arg("l1", "Eq. 8's norm: 'l1', the mean |.| (App.: 'l1-norm performs better'), or 'l2'",
                             choices=("l1", "l2"))
    hidden: int = arg(128, "hidden width of eps_theta and pi_phi (the authors' code: 128)", ">=1")
    # optimisation (App. "Hyperparameters", Alg. 1)
    batch_size: int = arg(128, "state-action pairs per iteration (App.: 128)", ">=1")
    lr: float = arg(1e-3, "Adam learning rate of eps_theta and pi_phi (App.: 0.001)", ">0")
    denoiser_passes: int = arg(10, "passes of Eq. 8 accumulated into one step (Alg. 1; App.: 10 more steps)", ">=1")
    ema_decay: float = arg(0.995, "EMA decay of both networks (the authors' 0.995; the paper gives none)", "[0,1)")
    ema_every: int = arg(10, "iterations between EMA updates (Alg. 1's update_ema_every; the authors' 10)", ">=1")
    ema_start: int = arg(1000, "before this iteration the EMA copies follow the live weights (the authors' 1000)", ">=0")
    num_samples: float = arg(2e7, "samples = iterations x batch size (Alg. 1: 2e+07; 20 to 85 min of one core)", ">0")
    iterations: int | None = arg(None, "iterations, in place of --num-samples", ">=1")
    # self-motivated filtering (Sec. 3.3, Alg. 2)
    filter_every: int = arg(2500, "iterations between filter passes, the first at 2500 (Sec. 4.3: 2500)", ">=1")
    filter_threshold: int = arg(1, "drop a trajectory when its predicted step t(tau) <= this (App.: 1)", ">=0")
    t0_candidate: bool = arg(True, "let t(tau) be 0: the candidate t' = 0, sigma_0 = 0 (Sec. 3.3)")
    min_trajectories: int = arg(10, "stop filtering when fewer would remain (Sec. 4.3: 10)", ">=1")
    filter_confidence: float | None = arg(None, "ours: drop only where t(tau) <= threshold stands this many standard "
                                          "errors clear of a tie (results/mixtures: 2)", ">=0", group="ablations")
    freeze_denoiser: bool = arg(True, "stop training eps_theta once filtering stops (the authors' code)")
    # evaluation
    eval_every: int = arg(2500, "iterations between evaluations, each followed by a save (the authors' 2500)", ">=1")
    eval_episodes: int = arg(10, "deterministic episodes per evaluation, run side by side", ">=1")
    max_episode_steps: int = arg(1000, "episode length limit of an evaluation (capped by the task's own)", ">=1")
    # the paper's ablations, and choices the paper leaves open
    filtering: bool = arg(True, "self-motivated filtering (--no-filter: the ablation SMILE w/o filtering, Sec. 4.1)",
                          group="ablations", flag="filter")
    naive_reverse: bool = arg(False, "act by T steps of denoising with eps_theta instead of pi_phi (App., Fig. 4)",
                              group="ablations")
    naive_spl: bool = arg(False, "naive self-paced learning: drop the samples with a loss below a threshold (Tab. 2)",
                          group="ablations")
    spl_threshold: float = arg(0.01, "naive SPL's threshold on ||pi(s) - a||^2 / |A| (ours: the paper gives none)", ">=0",
                               group="ablations")
    spl_rule: str = arg("fixed", "'fixed' (--spl-threshold) or 'median', the median loss at the first pass (ours)",
                        choices=("fixed", "median"), group="ablations")
    authors_betas: bool = arg(False, "the authors' arange(0.05, 0.6, 0.055), whose beta_T is 0.545",
                              group="ablations")
    activation: str = arg("gelu", "eps_theta's activation: 'gelu' (the authors' code) or 'tanh' (ours)",
                          choices=("gelu", "tanh"), group="ablations")
    posterior_weight: bool = arg(False, "Eq. 10 as printed, with its weight (beta_t^2 / sigma_t^2)^2", group="ablations")
    policy_target: str = arg("one-shot", "pi_phi's target: eps_theta's estimate of a_0 (Eq. 10) or the 'action' (ours)",
                             choices=("one-shot", "action"), group="ablations")
    normalize_obs: bool = arg(True, "standardise s in both networks (ours; the authors feed raw s: --no-normalize-obs)",
                              group="ablations")
    # data and run
    dataset: str | None = arg(None, "the demonstrations: an .npz in collect_demos.py's format (unset: "
                              "data/<env>/noise.npz)", group="run")
    env: str | None = arg(None, "a MuJoCo task id, -v4 as in the paper or -v5 (unset: the data set's)", group="run")
    seed: int = arg(0, "seed of the weights, batches, t, eps and naive reverse's a_T (not of the evaluation)", "seed",
                    group="run")
    out: str | None = arg(None, "run folder (unset: runs/<env>/<method>/seed<k>[_<iterations>it])", group="run")
    force: bool = arg(False, "start --out over, also a finished run or one of another configuration", group="run")
    allow_env_mismatch: bool = arg(False, "train on a data set that records another task than --env", group="run")
    device: str = arg("auto", "'auto' (cuda if there is one), 'cpu' or 'cuda'", group="run")
    threads: int = arg(1, "torch CPU threads (two 1-thread runs beat one 2-thread run)", ">=1", group="run")
    tensorboard: str | None = arg(None, "also write progress.csv's scalars as TensorBoard events here", group="run")

    def __post_init__(self):
        check_args(self)  # ranges and combinations (the command line, below)
        self.variant = ("smile_no_filter" if not self.filtering else "naive_reverse" if self.naive_reverse
                        else "naive_spl" if self.naive_spl else "smile")
        self.iterations = self.iterations or int(math.ceil(self.num_samples / self.batch_size))  # Alg. 1: step*B < 2e7


# --- Policy-wise diffusion (Sec. 3.1) --------------------------------------------------------------
def diffusion_schedule(T: int, beta_start: float, beta_end: float, authors_betas: bool = False):
    """beta_1..beta_T linear (App.), sigma_t = sqrt(sum_{k<=t} beta_k^2) (Eq. 7), index 0 is sigma_0 = 0."""
    if authors_betas:  # NOTE: the authors' arange excludes the end point: beta_T = 0.545, not 0.6
        betas = torch.arange(beta_start, beta_end, (beta_end - beta_start) / T, dtype=torch.float64)[:T]
    else:
        betas = torch.linspace(beta_start, beta_end, T, dtype=torch.float64)
    betas = torch.cat([torch.zeros(1, dtype=torch.float64), betas])  # (T+1,), beta_0 unused
    sigmas = torch.sqrt(torch.cumsum(betas**2, 0))  # Eq. 7: sigma_t^2 = sum_{k<=t} beta_k^2; sigma_0 = 0
    return betas.float(), sigmas.float()


def q_sample(act_0, sigma_t, eps):
    """a_t = a_0 + sigma_t * eps,  eps ~ N(0, I): the closed form (Eq. 7) of the chain a_t = a_{t-1} + beta_t z (Eq. 6)."""
    return act_0 + sigma_t * eps  # Eq. 7


# --- Models: the denoiser eps_theta(s, a_t, t) (Eq. 8) and the one-step generator pi_phi(a|s) (Sec. 3.2)
class Denoiser(nn.Module):
    """eps_theta(s, a_t, t): three linear layers on [s, a_t], a sinusoidal embedding of t projected and added
    before each, LayerNorm before the second and third, --activation (GELU) between them (the authors'
    architecture). The time path depends on t alone, and t takes T+1 values: it is computed once per forward
    for the whole table of steps and indexed, instead of once per row."""

    def __init__(self, obs_dim: int, act_dim: int, T: int, hidden: int = 128, obs_stats=None, activation: str = "gelu"):
        super().__init__()
        add_obs_stats(self, obs_stats)
        self.act_dim, in_dim, half = act_dim, obs_dim + act_dim, (obs_dim + act_dim) // 2
        freqs = torch.exp(-torch.arange(half) * math.log(10000) / max(half - 1, 1))
        steps = torch.arange(T + 1, dtype=torch.float32)[:, None] * freqs[None]  # (T+1, half)
        self.register_buffer("t_sinusoid", torch.cat([steps.sin(), steps.cos()], -1))  # (T+1, 2*half)
        self.time_mlp = nn.Sequential(nn.Linear(2 * half, 4 * in_dim), nn.GELU(), nn.Linear(4 * in_dim, in_dim))
        dims = [in_dim, hidden, hidden, act_dim]
        self.time_proj = nn.ModuleList(nn.Sequential(nn.GELU(), nn.Linear(in_dim, d)) for d in dims[:-1])
        self.norms = nn.ModuleList([nn.Identity()] + [nn.LayerNorm(d) for d in dims[1:-1]])
        self.linears = nn.ModuleList(nn.Linear(d_in, d_out) for d_in, d_out in zip(dims[:-1], dims[1:]))
        self.act = nn.GELU() if activation == "gelu" else nn.Tanh()  # between the layers

    def forward(self, obs, act_t, t):
        """(B, obs_dim), (B, act_dim), (B,) long -> predicted noise (B, act_dim)."""
        t_emb = self.time_mlp(self.t_sinusoid)  # (T+1, in_dim), indexed by t below
        h = torch.cat([standardise(self, obs), act_t], -1)  # (B, in_dim)
        for i, (proj, norm, linear) in enumerate(zip(self.time_proj, self.norms, self.linears)):
            h = linear(norm(h + proj(t_emb).index_select(0, t)))  # (B, dims[i+1])
            if i < len(self.linears) - 1:
                h = self.act(h)
        return h


class Policy(nn.Module):
    """pi_phi(a|s): a deterministic MLP s -> hidden -> hidden -> a, Tanh between the layers, a linear output,
    orthogonal init. NOTE: the authors' policy has a Gaussian head whose log-std never gets a gradient and
    whose mean is always used (in training, evaluation and filtering), so we keep the mean network only."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 128, obs_stats=None):
        super().__init__()
        add_obs_stats(self, obs_stats)
        self.net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                                 nn.Linear(hidden, act_dim))
        for layer, gain in zip(self.net[::2], (math.sqrt(2), math.sqrt(2), 1.0)):
            nn.init.orthogonal_(layer.weight, gain)
            nn.init.zeros_(layer.bias)

    def forward(self, obs):
        return self.net(standardise(self, obs))  # (B, act_dim)


def add_obs_stats(net: nn.Module, obs_stats):
    """--normalize-obs (the default): keep the data set's (mean, std) of s as buffers, saved with the weights. None: raw s."""
    if obs_stats is not None:
        net.register_buffer("obs_mean", obs_stats[0].clone())
        net.register_buffer("obs_std", obs_stats[1].clone())


def standardise(net: nn.Module, obs):
    """(s - mean) / std under --normalize-obs, else s unchanged (--no-normalize-obs: the paper's raw observations)."""
    return (obs - net.obs_mean) / net.obs_std if hasattr(net, "obs_mean") else obs


# --- Losses (Eq. 8, Eq. 10) ------------------------------------------------------------------------
def draw_t_eps(B: int, act_dim: int, T: int, gen, device):
    """t ~ U{1..T}, eps ~ N(0, I) for B rows (t = 0 is never drawn: sigma_0 = 0 has no noise to learn)."""
    return (torch.randint(1, T + 1, (B,), generator=gen, device=device),  # t
            torch.randn(B, act_dim, generator=gen, device=device))  # eps


def denoiser_loss(denoiser, obs, act_0, t, eps, sigmas, norm="l1"):
    """Eq. 8: E ||eps - eps_theta(s, a_t, t)||, a_t = a_0 + sigma_t eps (Eq. 7). 'l1' (App.): the mean of |.| over the
    rows and the action dimensions; 'l2': the squared norm (a sum over dimensions), averaged over the rows.
    Rows may hold several passes over the same batch: the mean over passes*B rows equals the average
    of the per-pass means, so one fused pass has the gradient of the accumulated passes (Alg. 1)."""
    act_t = q_sample(act_0, sigmas[t, None], eps)  # Eq. 7, (B, act_dim)
    err = eps - denoiser(obs, act_t, t)  # Eq. 8
    return err.abs().mean() if norm == "l1" else err.pow(2).sum(-1).mean()


def one_shot_estimate(denoiser, obs, act_t, t, sigmas):
    """hat a_0 = a_t - sigma_t eps_theta(s, a_t, t): the clean action eps_theta points to (Eq. 10, Eq. 13)."""
    return act_t - sigmas[t, None] * denoiser(obs, act_t, t)


def posterior_mean(act_t, act_0, t, betas, sigmas):
    """mu_t(a_t, a_0) of q(a_{t-1} | a_t, a_0) for a_t = a_{t-1} + beta_t z: (sigma_{t-1}^2 a_t + beta_t^2 a_0) / sigma_t^2."""
    s2, s2_prev, b2 = sigmas[t, None] ** 2, sigmas[t - 1, None] ** 2, betas[t, None] ** 2
    return (s2_prev * act_t + b2 * act_0) / s2  # Eq. 10's mu_t


def policy_loss(policy, denoiser, obs, act_0, t, eps, betas, sigmas, posterior_weight=False, target="one-shot"):
    """Eq. 10: || mu_t(a_t, pi_phi(s)) - mu_t(a_t, a_t - sigma_t sg[eps_theta(s, a_t, t)]) ||^2.
    mu_t is linear in a_0, so this is (beta_t^2/sigma_t^2)^2 || pi_phi(s) - hat a_0 ||^2.
    NOTE: like the authors we drop that weight by default (an L_simple-style squared error onto hat a_0,
    summed over the action dimensions); --posterior-weight computes Eq. 10 as printed. --policy-target action
    puts the demonstrated a_0 in place of hat a_0 (ours: BC's target inside SMILE)."""
    act_t = q_sample(act_0, sigmas[t, None], eps)  # Eq. 7
    with torch.no_grad():  # stop-gradient on eps_theta (Sec. 3.2)
        act_0_hat = one_shot_estimate(denoiser, obs, act_t, t, sigmas) if target == "one-shot" else act_0  # (B, act_dim)
    act_0_pi = policy(obs)  # the one-step generator's a_0
    diff = (posterior_mean(act_t, act_0_pi, t, betas, sigmas) - posterior_mean(act_t, act_0_hat, t, betas, sigmas)  # Eq. 10
            if posterior_weight else act_0_pi - act_0_hat)  # Eq. 10 without its weight (authors)
    return diff.pow(2).sum(-1).mean()


def ema_step(ema: nn.Module, model: nn.Module, iteration: int, start: int, decay: float):
    """Alg. 1's EMA copy: before ema_start it is reset to the live weights; after, theta_ema <- decay * theta_ema
    + (1 - decay) * theta (the authors' EMA.update_model_average)."""
    with torch.no_grad():
        if iteration < start:
            ema.load_state_dict(model.state_dict())  # warm-up: follow the live weights
            return
        for p_ema, p in zip(ema.parameters(), model.parameters()):
            p_ema.lerp_(p, 1 - decay)  # theta_ema <- decay * theta_ema + (1 - decay) * theta


# --- Self-motivated filtering (Sec. 3.3, Eq. 13, Alg. 2) --------------------------------------------
def conditioned_q(denoiser, obs, act, act_tilde, sigmas, chunk=8192):
    """Q_{t'}(a | a~, s) = -|| a - (a~ - sigma_t' eps_theta(s, a~, t')) ||^2 for t' = 0..T: how well a~ denoised
    by t' steps lands on a. NOTE: Eq. 13 without its factor 1/(2 sigma_t'^2), as the text after it rewrites it (the
    factor would dominate, and is undefined at sigma_0 = 0). Returns (N, T+1); column 0 uses sigma_0 = 0."""
    with torch.no_grad():
        N, T = len(obs), len(sigmas) - 1
        Q = torch.empty(N, T + 1, device=obs.device)
        for lo in range(0, N, chunk):  # pragma: no mutate  (chunking: a mutant is the same Q, only slower)
            o, a, a_tilde = obs[lo:lo + chunk], act[lo:lo + chunk], act_tilde[lo:lo + chunk]
            for t_prime in range(T + 1):
                if t_prime == 0:
                    a_denoised = a_tilde  # sigma_0 = 0: zero steps of denoising
                else:
                    t_vec = torch.full((len(o),), t_prime, device=obs.device, dtype=torch.long)
                    a_denoised = one_shot_estimate(denoiser, o, a_tilde, t_vec, sigmas)
                Q[lo:lo + chunk, t_prime] = -(a - a_denoised).pow(2).sum(-1)  # Eq. 13
        return Q


def predicted_steps(Q, traj_id, n_traj, t0_candidate=True):
    """t(tau) = argmax_t' (1/|tau|) sum_i Q_t'(a_i | a^pi, s_i) (Sec. 3.3), one value per trajectory."""
    Q_sum = torch.zeros(n_traj, Q.shape[1], device=Q.device).index_add_(0, traj_id, Q)
    count = torch.bincount(traj_id, minlength=n_traj).clamp(min=1)[:, None]
    Q_traj = Q_sum / count  # (n_traj, T+1)
    if t0_candidate:
        return Q_traj.argmax(1)  # t(tau)
    return Q_traj[:, 1:].argmax(1) + 1  # t(tau) without the sigma_0 candidate (authors' default)


def decision_z(Q, traj_id, n_traj, threshold: int = 1, t0_candidate=True, block: int = 25):
    """How clearly each trajectory's mean Q curve decides t(tau) <= threshold: the mean over its samples of
    Q_low - Q_high (its curve's best t' <= threshold, best t' > threshold) over its standard error, by batch means of
    `block` consecutive samples (each sample alone when it has fewer than two blocks). (n_traj,); NaN for none.
    Not in the paper: the mixture study's guard and the filter's diagnostic (rows of a trajectory are consecutive)."""
    if threshold + 1 >= Q.shape[1]:  # every t' lies at or below the threshold: each decision is certain
        return torch.full((n_traj,), float("inf"), dtype=torch.float64, device=Q.device)
    Q_traj = torch.zeros(n_traj, Q.shape[1], device=Q.device).index_add_(0, traj_id, Q)
    if not t0_candidate:
        Q_traj[:, 0] = -float("inf")
    low, high = Q_traj[:, : threshold + 1].argmax(1), Q_traj[:, threshold + 1:].argmax(1) + threshold + 1
    diff = (Q.gather(1, low[traj_id, None]) - Q.gather(1, high[traj_id, None])).squeeze(1).double()  # (N,)
    _, counts = torch.unique_consecutive(traj_id, return_counts=True)
    pos = torch.arange(len(diff), device=Q.device) - torch.repeat_interleave(counts.cumsum(0) - counts, counts)
    size = torch.where(counts >= 2 * block, block, 1).repeat_interleave(counts)  # samples per batch
    full = pos < (counts.repeat_interleave(counts) // size) * size  # the last, partial batch is left out
    key = (traj_id * len(diff) + pos // size)[full]
    _, batch, batch_n = torch.unique_consecutive(key, return_inverse=True, return_counts=True)
    batch_mean = torch.zeros(len(batch_n), dtype=torch.float64, device=Q.device).index_add_(0, batch, diff[full]) / batch_n
    batch_traj = torch.zeros(len(batch_n), dtype=torch.long, device=Q.device).index_put_((batch,), traj_id[full])
    n_b = torch.bincount(batch_traj, minlength=n_traj).double()
    centre = torch.zeros(n_traj, dtype=torch.float64, device=Q.device).index_add_(0, batch_traj, batch_mean) / n_b
    var = torch.zeros(n_traj, dtype=torch.float64, device=Q.device).index_add_(0, batch_traj,
                                                                               (batch_mean - centre[batch_traj]) ** 2)
    se = (var / (n_b - 1) / n_b).sqrt()
    mean = torch.zeros(n_traj, dtype=torch.float64, device=Q.device).index_add_(0, traj_id, diff) / torch.bincount(
        traj_id, minlength=n_traj)
    return mean / se


def self_motivated_filter(denoiser, policy, obs, act, traj_id, kept_traj, sigmas, threshold: int = 1,
                          min_trajectories: int = 10, t0_candidate: bool = True, confidence: float | None = None):
    """Alg. 2 with the EMA models: score every trajectory of the current data set D by t(tau), keep those with
    t(tau) > threshold (Alg. 2 keeps t(tau) > 0; the App.'s threshold 1 is the default). If fewer than
    min_trajectories (10) would remain, D stays as it is and `stop` is set: filtering ends for good (Sec. 4.3).
    NOTE: --filter-confidence (ours, off by default) drops only where decision_z says the data decide.
    Returns (t_tau, new D, stop, z)."""
    in_d = kept_traj[traj_id]  # (N,) bool: the samples of D
    act_pi = policy(obs[in_d])  # a^{pi_phi}(s), deterministic (Alg. 2; the EMA policy needs no gradient)
    Q = conditioned_q(denoiser, obs[in_d], act[in_d], act_pi, sigmas)  # Eq. 13: Q_t'(a | a^pi, s)
    t_tau = predicted_steps(Q, traj_id[in_d], len(kept_traj), t0_candidate)  # t(tau), (n_traj,)
    z = decision_z(Q, traj_id[in_d], len(kept_traj), threshold, t0_candidate)  # not in the paper: how clear each call is
    drop = (t_tau <= threshold) if confidence is None else (t_tau <= threshold) & (z >= confidence)
    keep = kept_traj & ~drop  # Alg. 2: keep the better demonstrations
    stop = int(keep.sum()) < min_trajectories  # Sec. 4.3: the minimum ends filtering
    return t_tau, (kept_traj if stop else keep), stop, z


# --- The appendix's ablations: naive self-paced learning (Tab. 2) and naive reverse (Fig. 4) ----------
def spl_loss(policy, obs, act):
    """Naive SPL's per-sample loss ||pi(s)-a||^2/|A| (N,); the EMA policy needs no gradient."""
    return (policy(obs) - act).pow(2).mean(-1)


def naive_spl_filter(policy, obs, act, kept_rows, threshold):
    """Naive SPL (App.): drop the samples the policy already fits, ||pi(s)-a||^2/|A| < threshold."""
    return kept_rows & (spl_loss(policy, obs, act) >= threshold)


def reverse_sample(denoiser, obs, betas, sigmas, gen=None):
    """Naive reverse (App., Fig. 4): a_T ~ N(0, sigma_T^2 I), then a_{t-1} = mu_t(a_t, hat a_0) for t = T..1
    (Eq. 10's posterior mean with the one-shot estimate, no noise injected).
    NOTE: the authors' released version (a <- a - beta_t eps_theta from N(0, I)) does not run."""
    with torch.no_grad():
        T = len(sigmas) - 1
        act = sigmas[T] * torch.randn(len(obs), denoiser.act_dim, generator=gen, device=obs.device)  # a_T
        for t in range(T, 0, -1):
            t_vec = torch.full((len(obs),), t, device=obs.device, dtype=torch.long)
            act_0_hat = one_shot_estimate(denoiser, obs, act, t_vec, sigmas)
            act = posterior_mean(act, act_0_hat, t_vec, betas, sigmas)
        return act


# --- Training state: everything Alg. 1 changes ----------------------------------------------------
class TrainState:
    """Everything Alg. 1 changes: networks, EMA copies, optimisers, random generators, the iteration,
    the current data set D (trajectories, and samples for naive SPL), the filter and freeze flags,
    and the logs. state_dict() / load_state_dict() save and resume a run exactly."""

    def __init__(self, args: Args, obs_dim: int, act_dim: int, n_traj: int, n_rows: int, device, obs_stats=None):
        self.betas, self.sigmas = (x.to(device) for x in diffusion_schedule(args.T, args.beta_start, args.beta_end,
                                                                             args.authors_betas))  # Eq. 6-7
        self.denoiser = Denoiser(obs_dim, act_dim, args.T, args.hidden, obs_stats, args.activation).to(device)  # eps_theta
        self.policy = Policy(obs_dim, act_dim, args.hidden, obs_stats).to(device)  # pi_phi
        self.opt_denoiser = torch.optim.Adam(self.denoiser.parameters(), lr=args.lr, fused=device.type in ("cpu", "cuda"))
        self.opt_policy = torch.optim.Adam(self.policy.parameters(), lr=args.lr, fused=device.type in ("cpu", "cuda"))
        self.ema_denoiser, self.ema_policy = (copy.deepcopy(m).requires_grad_(False) for m in (self.denoiser, self.policy))
        self.gen = torch.Generator(device=device).manual_seed(args.seed)  # data sampling, t, eps
        self.gen_reverse = torch.Generator(device=device)  # naive reverse's a_T, reseeded at each evaluation
        self.iteration, self.filter_active, self.train_denoiser = 0, args.filtering, True
        self.spl_threshold = args.spl_threshold if args.spl_rule == "fixed" else None  # 'median': set at the first pass
        self.kept_traj = torch.ones(n_traj, dtype=torch.bool, device=device)  # D: trajectories
        self.kept_rows = torch.ones(n_rows, dtype=torch.bool, device=device)  # D: samples (naive SPL)
        self.progress, self.filter_log, self.evals = [], [], {}  # rows of progress.csv / filter.csv; returns
        self.losses, self.loss_mean, self.train_s, self.wall_s = [], (float("nan"), float("nan")), 0.0, 0.0

    def state_dict(self) -> dict:
        """Every attribute: networks, EMA copies and optimisers by their state_dict, generators by their state, the
        evaluations' returns as tensors; only tensors, numbers, strings, lists and dicts (torch.load(weights_only))."""
        pack = lambda v: v.get_state() if isinstance(v, torch.Generator) else (  # noqa: E731
            v.state_dict() if hasattr(v, "state_dict") else v.cpu() if isinstance(v, torch.Tensor) else v)
        return {**{k: pack(v) for k, v in vars(self).items()},
                "evals": {it: torch.from_numpy(r) for it, r in self.evals.items()}}

    def load_state_dict(self, saved: dict):
        """The inverse of state_dict; a dict with other keys than it writes is refused (ValueError)."""
        if set(saved) != set(vars(self)):
            raise ValueError(f"not a training state of this version (keys differ: {sorted(set(saved) ^ set(vars(self)))})")
        saved = {**saved, "evals": {int(it): np.asarray(r) for it, r in saved["evals"].items()}}
        for k, v in saved.items():
            current = getattr(self, k)
            if isinstance(current, torch.Generator):
                current.set_state(v)
            elif hasattr(current, "load_state_dict"):
                current.load_state_dict(v)
            elif isinstance(current, torch.Tensor):
                current.copy_(v)
            else:
                setattr(self, k, v)


def samples_of_d(state: TrainState, traj_id):
    """Row indices of the current data set D: the samples of the kept trajectories (and kept samples, naive SPL)."""
    return torch.nonzero(state.kept_rows & state.kept_traj[traj_id]).flatten()


def acting_policy(state: TrainState, naive_reverse: bool = False):
    """The policy that acts and that the filter compares the demonstrations with: the EMA pi_phi, or for
    naive reverse T steps of denoising with the EMA eps_theta."""
    if naive_reverse:
        return lambda obs: reverse_sample(state.ema_denoiser, obs, state.betas, state.sigmas, state.gen_reverse)
    return state.ema_policy


# --- Alg. 1's steps --------------------------------------------------------------------------------
def sample_batch(state: TrainState, rows_of_d, obs_all, act_all, batch_size: int):
    """Alg. 1: a batch of (s, a) drawn uniformly, with replacement, from the samples of D."""
    batch = rows_of_d.index_select(0, torch.randint(len(rows_of_d), (batch_size,), generator=state.gen,
                                                   device=rows_of_d.device))
    return obs_all.index_select(0, batch), act_all.index_select(0, batch)  # (B, obs_dim), (B, act_dim)


def step_if_finite(opt, loss):
    """Backward and one Adam step, unless the loss is NaN/inf (the run then stops as diverged)."""
    if torch.isfinite(loss):
        loss.backward()
        opt.step()
    return loss.detach()


def update_denoiser(state: TrainState, obs, act_0, passes: int = 10, norm: str = "l1"):
    """Alg. 1: `passes` passes of Eq. 8 on the batch, accumulated, then one Adam step. The passes are fused into
    one forward over passes x batch rows (same gradient: see denoiser_loss). Returns the loss; a non-finite loss
    is returned without a step."""
    state.opt_denoiser.zero_grad(set_to_none=True)
    t, eps = draw_t_eps(passes * len(obs), act_0.shape[1], len(state.sigmas) - 1, state.gen, act_0.device)
    loss = denoiser_loss(state.denoiser, obs.repeat(passes, 1), act_0.repeat(passes, 1), t, eps, state.sigmas, norm)
    return step_if_finite(state.opt_denoiser, loss)


def update_policy(state: TrainState, obs, act_0, posterior_weight: bool = False, target: str = "one-shot"):
    """Alg. 1: one pass of Eq. 10 and an Adam step on pi_phi (non-finite: no step)."""
    state.opt_policy.zero_grad(set_to_none=True)
    t, eps = draw_t_eps(len(obs), act_0.shape[1], len(state.sigmas) - 1, state.gen, act_0.device)
    loss = policy_loss(state.policy, state.denoiser, obs, act_0, t, eps, state.betas, state.sigmas, posterior_weight, target)
    return step_if_finite(state.opt_policy, loss)


def update_emas(state: TrainState, start: int, decay: float):
    """Alg. 1's step_ema on both EMA copies. NOTE: once eps_theta is frozen its EMA copy stays as it is (the
    authors' code), so the filter's and naive reverse's eps_theta stops changing with it."""
    if state.train_denoiser:
        ema_step(state.ema_denoiser, state.denoiser, state.iteration, start, decay)
    ema_step(state.ema_policy, state.policy, state.iteration, start, decay)


def self_motivated_step(state: TrainState, actor, obs_all, act_all, traj_id, args: Args) -> str | None:
    """One filter pass of SMILE (Alg. 2) on D, logged per trajectory of D. When it stops filtering (Sec. 4.3),
    eps_theta and its EMA copy freeze (the authors' code; --no-freeze-denoiser keeps them training). Returns a
    note when most of D's decisions lie within their own noise (|z| < 2): the filter then decides on little."""
    before = torch.nonzero(state.kept_traj).flatten().tolist()
    t_tau, kept, stop, z = self_motivated_filter(state.ema_denoiser, actor, obs_all, act_all, traj_id, state.kept_traj,
                                                 state.sigmas, args.filter_threshold, args.min_trajectories,
                                                 args.t0_candidate, args.filter_confidence)
    state.filter_log += [[state.iteration, k, int(t_tau[k]), int(bool(kept[k])), int(not stop)] for k in before]
    state.kept_traj.copy_(kept)
    if stop:
        state.filter_active, state.train_denoiser = False, not args.freeze_denoiser
    unclear = int((~(z[before].abs() >= 2)).sum())  # NaN (too short to tell) counts as unclear
    if 2 * unclear > len(before):
        return (f"filter pass at iteration {state.iteration}: for {unclear} of the {len(before)} trajectories in D the "
                f"decision t(tau) <= {args.filter_threshold} lies within 2 standard errors of its own noise, so the "
                f"filter decides on little here" + (" (--filter-confidence 2 drops only what the data decide)"
                                                     if args.filter_confidence is None else ""))
    return None


def naive_spl_step(state: TrainState, actor, obs_all, act_all, traj_id, args: Args):
    """One pass of naive SPL (App.): drop the samples the policy already fits; a trajectory stays in D while one
    of its samples does, and an empty D ends the run. --spl-rule median fixes the threshold at the first pass."""
    before = torch.nonzero(state.kept_traj).flatten().tolist()
    if state.spl_threshold is None:  # --spl-rule median: the median loss over D (still whole) at the first pass
        state.spl_threshold = float(spl_loss(actor, obs_all, act_all).median())
    state.kept_rows = naive_spl_filter(actor, obs_all, act_all, state.kept_rows, state.spl_threshold)
    alive = torch.bincount(traj_id[state.kept_rows], minlength=len(state.kept_traj)) > 0
    state.filter_log += [[state.iteration, k, "", int(bool(alive[k])), 1] for k in before]
    state.kept_traj.copy_(alive)
    state.filter_active = bool(state.kept_rows.any())
    return None


# --- Alg. 1: the loop ------------------------------------------------------------------------------
@dataclass
class Hooks:
    """What train() calls out to. Each may read the TrainState; none changes it.
        evaluate(state, actor) -> np.ndarray  returns of deterministic episodes of actor (the acting policy)
        save(state)     persist the whole state: after each evaluation and the filter pass of the same iteration
        tick()          one iteration is done (a progress bar)
        log(line)       a line for the user (divergence)
        note(line)      after each filter pass: its diagnostic (its decisions lie within their noise), or None
    The defaults do nothing (an evaluation returns NaN), for tests and notebooks."""
    evaluate: Callable = lambda state, actor: np.full(1, np.nan)
    save: Callable = lambda state: None
    tick: Callable = lambda: None
    log: Callable = lambda line: None
    note: Callable = lambda line: None


def record_evaluation(state: TrainState, hooks: Hooks, actor, args: Args, traj_id, clock: float):
    """Not in Alg. 1: one point of the learning curve, the acting policy's return, kept in the state's logs."""
    state.gen_reverse.manual_seed(args.seed + EVAL_SEED)  # naive reverse: the same a_T at every evaluation
    returns = hooks.evaluate(state, actor)
    it, state.wall_s = state.iteration, time.time() - clock
    state.evals[it] = returns
    if state.losses:
        state.loss_mean, state.losses = tuple(map(float, np.mean(state.losses, 0))), []
    state.progress.append(progress_row(it, it * args.batch_size, returns, int(state.kept_traj.sum()),
                                       len(samples_of_d(state, traj_id)), *state.loss_mean, state.wall_s))


def train(args: Args, state: TrainState, obs_all, act_all, traj_id, hooks: Hooks = Hooks()) -> str:
    """Alg. 1 from state.iteration on, over the demonstrations obs_all, act_all (N rows, traj_id: each row's
    trajectory). Returns the status the run ends with: finished, diverged, or stopped (naive SPL emptied D)."""
    actor = acting_policy(state, args.naive_reverse)
    filter_step = naive_spl_step if args.naive_spl else self_motivated_step  # chosen once: Alg. 2, or the ablation
    clock = time.time() - state.wall_s  # wall time counts every segment of a resumed run
    if not state.evals:  # not in Alg. 1: the untrained policy's return, the curve's first point
        record_evaluation(state, hooks, actor, args, traj_id, clock)
        hooks.save(state)
    rows_of_d = samples_of_d(state, traj_id)
    while state.iteration < args.iterations:  # Alg. 1: while step * batch_size < 2e7
        if len(rows_of_d) == 0:  # only naive SPL empties D
            if state.iteration not in state.evals:
                record_evaluation(state, hooks, actor, args, traj_id, clock)
                hooks.save(state)
            return "stopped: naive SPL dropped every sample"
        t_iter = time.perf_counter()
        obs, act_0 = sample_batch(state, rows_of_d, obs_all, act_all, args.batch_size)  # Alg. 1: (s, a) ~ D
        d_loss = (update_denoiser(state, obs, act_0, args.denoiser_passes, args.denoiser_loss)  # Alg. 1: Eq. 8
                  if state.train_denoiser else torch.tensor(float("nan")))
        p_loss = update_policy(state, obs, act_0, args.posterior_weight, args.policy_target)  # Alg. 1: Eq. 10
        if not torch.isfinite(p_loss) or (state.train_denoiser and not torch.isfinite(d_loss)):
            hooks.log(f"diverged at iteration {state.iteration}: losses {float(d_loss)}, {float(p_loss)} (eps_theta, pi_phi)")
            return "diverged"
        if state.iteration % args.ema_every == 0:  # Alg. 1: step the EMA every 10 iterations
            update_emas(state, args.ema_start, args.ema_decay)
        state.iteration = it = state.iteration + 1
        if it % 100 == 0:
            state.losses.append((float(d_loss), float(p_loss)))
        state.train_s += time.perf_counter() - t_iter
        hooks.tick()
        evaluated = it % args.eval_every == 0 or it == args.iterations
        if evaluated:
            record_evaluation(state, hooks, actor, args, traj_id, clock)
        # Alg. 1 filters every 2500 iterations; as in the authors' code, not at step 0 and not after the last step
        if state.filter_active and it % args.filter_every == 0 and it < args.iterations:
            hooks.note(filter_step(state, actor, obs_all, act_all, traj_id, args))  # Alg. 2 (and a note, or None)
            rows_of_d = samples_of_d(state, traj_id)
        if evaluated:
            hooks.save(state)
    return "finished"


# ============ Above: the method (Alg. 1-2). Below: the frame a run of `python smile.py` needs, and no more ============
# --- The command line: one flag per field of Args, in groups ---------------------------------------------------
GROUPS = {"paper": "the paper's hyperparameters", "ablations": "the paper's ablations and our options",
          "run": "data and run"}
RANGES = {">0": lambda v: v > 0 and math.isfinite(v), ">=0": lambda v: 0 <= v < math.inf, ">=1": lambda v: v >= 1,
          "[0,1)": lambda v: 0 <= v < 1, "[0,1]": lambda v: 0 <= v <= 1, "seed": lambda v: 0 <= v < 2**32}
EXAMPLES = """examples:
  python smile.py --env HalfCheetah-v4                    # the paper's defaults on data/HalfCheetah-v4/noise.npz
  python smile.py --env HalfCheetah-v4 --iterations 5000  # a first look: two evaluations, one filter pass
  python smile.py --dataset d.npz --no-filter --seed 1    # the ablation SMILE w/o filtering, on your data set"""


def check_ranges(obj):
    """ValueError (a usage error) for the first field outside its declared range."""
    for f in fields(obj):
        v, valid = getattr(obj, f.name), f.metadata.get("valid")
        if valid and v is not None and not RANGES[valid](v):
            raise ValueError(f"--{f.name.replace('_', '-')} must be {'in [0, 2^32)' if valid == 'seed' else valid} "
                             f"(got {v})")


def check_args(args: Args):
    """Ranges, one variant at a time, the schedule's order, a plain task id and a device that exists."""
    check_ranges(args)
    if sum([not args.filtering, args.naive_reverse, args.naive_spl]) > 1:
        raise ValueError("choose at most one of --no-filter, --naive-reverse, --naive-spl")
    if not (args.beta_start <= args.beta_end and args.filter_threshold <= args.T):
        raise ValueError(f"need --beta-start <= --beta-end and --filter-threshold <= T (= {args.T})")
    check_env_id(args.env)
    check_device(args.device)


def check_env_id(env_id: str | None, what: str = "--env"):
    """A plain task id Name-vN (never 'module:Name', which makes gymnasium import the module); a pre-v4 MuJoCo id is
    refused before gymnasium's (confusing) error about gymnasium-robotics."""
    if env_id is not None and not re.fullmatch(r"[A-Za-z][\w.\-/]*-v\d+", env_id):
        raise ValueError(f"{what} {env_id!r} is not a task id of the form Name-vN (e.g. {ENVS[0]})")
    if (m := re.fullmatch(r"(.+)-v([0-3])", env_id or "")) and m.group(1) in {e.split("-")[0] for e in ENVS}:
        raise ValueError(f"{what} {env_id}: this implementation uses the MuJoCo -v4 tasks (try {m.group(1)}-v4)")


def check_device(device: str):
    if device not in ("auto", "cpu") and not re.fullmatch(r"cuda(:\d+)?", device):
        raise ValueError(f"--device must be 'auto', 'cpu' or 'cuda', not {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: CUDA is not available on this machine (use --device cpu)")


def parse_args(argv=None, cls=None, description=None, groups=GROUPS, epilog=None):
    """argparse from the dataclass `cls` (default Args): one flag per field, in its group's section; a boolean on by
    default is --flag/--no-flag (metadata "flag" may name it). A value out of range is a usage error: exit 2."""
    cls = cls or Args
    parser = argparse.ArgumentParser(
        description=description or " ".join(__doc__.split("\n\n")[1].split(". ")[1].split()) + ".",
        epilog=epilog or (EXAMPLES if cls is Args else None), usage="%(prog)s [--dataset D.npz] [--env ENV] [options]"
        if cls is Args else None, formatter_class=lambda prog: argparse.RawDescriptionHelpFormatter(
            prog, max_help_position=34, width=shutil.get_terminal_size((120, 24)).columns))
    sections = {key: parser.add_argument_group(title) for key, title in groups.items()}
    for f in fields(cls):
        kind, choices, shown = f.type.split(" ")[0], f.metadata.get("choices"), f"{f.default:g}" if isinstance(
            f.default, float) else str(f.default)
        default = "" if f.default is None or f.default is False or f"{shown})" in f.metadata["help"] else \
            f" (default: {shown})"  # each default shown once: where the help cites it, not again
        kw = {"default": f.default, "dest": f.name, "help": f.metadata["help"].replace("%", "%%") + default}
        if kind == "bool":
            kw["action"] = argparse.BooleanOptionalAction if f.default else "store_true"
        else:
            kw.update(type={"int": int, "float": float, "str": str, "tuple": float}[kind], choices=choices, nargs="+"
                      if kind == "tuple" else None, metavar=None if choices else {"str": "S", "int": "N"}.get(kind, "X"))
        flag = f"--{(f.metadata.get('flag') or f.name).replace('_', '-')}"
        sections[f.metadata.get("group", "paper")].add_argument(flag, **kw)
    try:
        return cls(**vars(parser.parse_args(argv)))
    except ValueError as e:
        parser.error(str(e))


def fail(message: str, code: int = 1):
    """One line on stderr and exit `code` (1: bad input or a failed save, 2: usage), no traceback."""
    with tqdm.external_write_mode(file=sys.stderr):
        print(f"error: {message}", file=sys.stderr)
    raise SystemExit(code)


class GoesOnWhenClosed:
    """stdout or stderr of the command line, whose reader cannot stop or hang the run: when it has gone (`| head`)
    the stream is pointed at /dev/null; a pipe is written without blocking, so a full one (`| less`, not scrolled)
    drops the line instead of holding the run, and SIGTERM or Ctrl-C stop it at once."""

    def __init__(self, stream):
        self.stream = stream
        if stat.S_ISFIFO(os.fstat(stream.fileno()).st_mode):
            os.set_blocking(stream.fileno(), False)

    def write(self, text):
        return self.flush(text) or len(text)

    def flush(self, text=None):
        try:
            self.stream.flush() if text is None else self.stream.write(text)
        except BlockingIOError:  # a full pipe: what did not fit is dropped
            pass
        except BrokenPipeError:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, self.stream.fileno())
            os.close(null)
            if self.stream is sys.__stdout__:
                print("note: stdout is closed; the run goes on (its progress is in progress.csv)", file=sys.stderr)

    def __getattr__(self, name):  # fileno, isatty, encoding: the stream's own
        return getattr(self.stream, name)


# --- The data set: collect_demos.py's .npz, checked before anything is written ----------------------------------
DATA_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts", "traj_lengths")
IMPLAUSIBLE = 1e6  # an observation beyond this is a glitch or another unit: no MuJoCo task's state reaches it


def open_data(args, extra=()) -> tuple:
    """Step 1 of a run: the task and the data set, both checked; resolves --env, --dataset and --out. `extra`: the
    per-trajectory keys a caller reads besides (the baselines' labels)."""
    if args.dataset is None and args.env is None:
        fail("pass --dataset D.npz (made by: python collect_demos.py --env ENV), or --env ENV to read "
             "data/ENV/noise.npz", 2)
    env = make_env(args.env) if args.env else None  # a task that cannot be made: said before the data is read
    if args.dataset is None:
        args.dataset, maker = str(Path("data") / args.env / "noise.npz"), Path(__file__).resolve().parent / "collect_demos.py"
        if not Path(args.dataset).exists() and maker.is_file():  # in the repository: made first, as the README says
            print(f"no data set at {args.dataset}: making it with python collect_demos.py --env {args.env}", file=sys.stderr)
            if subprocess.run([sys.executable, str(maker), "--env", args.env, "--out", args.dataset]).returncode:
                fail(f"collect_demos.py could not make {args.dataset} (its error is above)")
    if not (str(args.dataset).startswith("minari:") or Path(args.dataset).suffix in (".hdf5", ".h5")
            or Path(args.dataset).is_file()):
        fail(f"no data set at {args.dataset}: make one with python collect_demos.py --env {args.env or 'ENV'}, or "
             f"pass --dataset PATH")
    data = read_demonstrations(args.dataset, extra)
    data_env = recorded_env(data, args.dataset)
    args.env = args.env or data_env
    if args.env is None:
        fail(f"--dataset {args.dataset} records no env id: pass --env", 2)
    check_task(data_env, args.env, args.dataset, args.allow_env_mismatch)
    default_budget = args.iterations == math.ceil(type(args).num_samples / args.batch_size)
    args.out = args.out or str(Path("runs") / args.env / args.variant /
                               f"seed{args.seed}{'' if default_budget else f'_{args.iterations}it'}")
    env = env or make_env(args.env)
    return env, {**dict.fromkeys(extra), **check_demonstrations(data, env, args.dataset, data_env)}


def read_demonstrations(source, extra=()) -> dict:
    """A data set's arrays (no pickles) and the SHA-256 of the very bytes they came from. In the repository
    plumbing/below/formats.py reads it (the .npz headers checked before any array is read; Minari ids, D4RL .hdf5);
    alone, np.load reads an .npz. Any problem: one line."""
    keys = (*DATA_KEYS, "env_id", "expert_return", *extra)
    other = str(source).startswith("minari:") or Path(source).suffix in (".hdf5", ".h5")  # not an .npz
    try:
        from plumbing.below import formats
    except ImportError:
        formats = None
        if other:
            fail(f"--dataset {source}: Minari and HDF5 data sets need plumbing/below/formats.py of the repository; "
                 f"this file alone reads .npz files", 2)
    try:
        if formats is not None:
            return formats.read(source, keys)
        raw = read_regular(source, follow=True)  # one read: the hash is of the bytes the arrays come from
        with np.load(io.BytesIO(raw), allow_pickle=False) as f:
            return {**{k: f[k] for k in f.files if k in keys}, "sha256": hashlib.sha256(raw).hexdigest()}
    except (ValueError, OSError, EOFError, KeyError, MemoryError, zipfile.BadZipFile, zlib.error) as e:
        fail(str(e) if other and isinstance(e, ValueError) else f"cannot read {source}: not a complete .npz data set "
             f"({type(e).__name__}: {str(e)[:200].splitlines()[0] if str(e) else ''})")  # Minari's and HDF5's own line


def recorded_env(data: dict, source) -> str | None:
    """The task id a data set records (env_id), checked to be a plain id (one line, exit 1, if not), or None."""
    if (env_id := data.get("env_id")) is not None and not (np.ndim(env_id) == 0 and np.asarray(env_id).dtype.kind == "U"):
        fail(f"{source}: env_id must be one string, not {np.asarray(env_id).dtype} of shape {np.shape(env_id)}")
    if env_id is None:
        return None
    try:
        check_env_id(str(env_id), f"{source} records the env id")
    except ValueError as e:
        fail(str(e))
    return str(env_id)


def check_task(data_env: str | None, env_id: str, source, allow_env_mismatch: bool = False):
    """A data set recorded for another task (another version of the same task is the same task) is refused, one line
    and exit 1, unless allow_env_mismatch."""
    if data_env and data_env.rsplit("-v", 1)[0] != env_id.rsplit("-v", 1)[0] and not allow_env_mismatch:
        fail(f"{source} was made for {data_env}, not {env_id}: pass --env {data_env}, or --allow-env-mismatch to "
             f"train on it anyway")


def check_demonstrations(data, env, source, data_env=None) -> dict:
    """The arrays checked against env's spaces: shapes, whole lengths that sum to the rows, finite float32 values of a
    plausible scale. Returns them with env_id and expert_return (None if absent); a problem is one line, exit 1."""
    if missing := [k for k in DATA_KEYS if k not in data]:
        fail(f"{source} lacks {missing}; expected the collect_demos.py format")
    obs, act, lengths, N = data["observations"], data["actions"], data["traj_lengths"], len(data["observations"])
    if obs.shape != (N, *env.observation_space.shape) or act.shape != (N, *env.action_space.shape):
        fail(f"{source} has observations {obs.shape} and actions {act.shape}, but {env.spec.id} needs (N, "
             f"{env.observation_space.shape[0]}) and (N, {env.action_space.shape[0]})" +
             (f" (the file was made for {data_env})" if data_env else ""))
    if bad := [k for k in ("rewards", "terminals", "timeouts") if data[k].shape != (N,)]:
        fail(f"{source}: {bad[0]} has shape {data[bad[0]].shape}, expected ({N},)")
    if lengths.ndim != 1 or len(lengths) == 0:
        fail(f"{source} holds no trajectory (traj_lengths has shape {lengths.shape})")
    if lengths.dtype.kind not in "biuf" or not np.all(np.isfinite(lengths)) or np.any(lengths != np.round(lengths)):
        fail(f"{source}: traj_lengths must be whole numbers")
    if min(whole := [int(n) for n in lengths.tolist()]) < 1 or sum(whole) != N:  # Python ints: a sum cannot overflow
        fail(f"{source}: traj_lengths sum to {sum(whole)} (min {min(whole)}), not N = {N} transitions of >= 1 step")
    if N < 2:
        fail(f"{source} holds {N} transition: the observations' standard deviation needs at least 2")
    data = {**data, "traj_lengths": np.array(whole, dtype=np.int64)}
    for k in ("observations", "actions", "rewards"):
        if data[k].dtype.kind not in "biuf":
            fail(f"{source}: {k} is not real-valued ({data[k].dtype})")
        with np.errstate(over="ignore"):
            data[k] = data[k].astype(np.float32, copy=False)  # what the networks see: checked after the cast
        if bad := int(np.size(data[k]) - np.isfinite(data[k]).sum()):
            fail(f"{source}: {k} holds {bad} values that are not finite in float32 (NaN, inf, or beyond +-3.4e38)")
    if rows := int((np.abs(data["observations"]) > IMPLAUSIBLE).any(1).sum()):
        fail(f"{source}: {rows} rows hold observations beyond +-{IMPLAUSIBLE:g}, no plausible scale for {env.spec.id}: "
             f"they would set the standardisation of every row; fix or drop them")
    if (expert := data.get("expert_return")) is not None and not (np.shape(expert) == () and np.asarray(expert).dtype.kind in "fiu"):
        fail(f"{source}: expert_return must be one number, not {np.asarray(expert).dtype} of shape {np.shape(expert)}")
    return {**data, "env_id": data_env, "expert_return": float(expert) if expert is not None and np.isfinite(expert) else None}


def as_tensors(data: dict, device):
    """(observations (N, obs_dim), actions (N, act_dim), traj_id (N,): which trajectory each row belongs to)."""
    lengths = torch.as_tensor(data["traj_lengths"], device=device)
    traj_id = torch.repeat_interleave(torch.arange(len(lengths), device=device), lengths)
    return torch.as_tensor(data["observations"], device=device), torch.as_tensor(data["actions"], device=device), traj_id


# --- The task and its evaluation: deterministic episodes, the same start states at every evaluation ------------
def make_env(env_id: str, **kwargs):
    """gym.make of a flat continuous (Box) task, or one line and exit 2; MuJoCo's warnings about a task's XML
    ('settotalmass') become one note instead of one per env."""
    warnings.filterwarnings("ignore", message=r".*The environment \S+-v4 is out of date", category=DeprecationWarning)
    import mujoco  # gymnasium[mujoco]

    mujoco.set_mju_user_warning(lambda message: note(f"MuJoCo: {message.split(':')[0]} (harmless here: it concerns how "
                                                     "the task's XML is written, the compiled model is the task's own)"))
    try:
        env = gym.make(env_id, **kwargs)
    except (gym.error.Error, ImportError) as e:
        fail(f"unknown environment {env_id!r} ({str(e).splitlines()[0]}); try one of {', '.join(ENVS)}", 2)
    if not all(isinstance(s, gym.spaces.Box) and len(s.shape) == 1 for s in (env.observation_space, env.action_space)):
        fail(f"--env {env_id} has observations {env.observation_space} and actions {env.action_space}; these methods "
             f"need flat continuous (Box) spaces, as the MuJoCo tasks have: try one of {', '.join(ENVS)}", 2)
    return env


def note(line: str, told=set()):
    """A note on stderr, once per process."""
    if line not in told:
        told.add(line)
        print(f"note: {line}", file=sys.stderr)


def episode_limit(env_id: str, max_steps: int) -> int:
    """The task's own time limit (Reacher: 50), capped at max_steps (1000)."""
    return min(gym.spec(env_id).max_episode_steps or max_steps, max_steps)


def make_eval_envs(env_id: str, episodes: int, max_episode_steps: int) -> list:
    return [make_env(env_id, max_episode_steps=episode_limit(env_id, max_episode_steps)) for _ in range(episodes)]


def evaluate(policy, envs: list, device, seed: int = EVAL_SEED) -> np.ndarray:
    """Returns of one deterministic episode per env, env k started from env seed `seed + k`, in the order the
    episodes end; the policy acts on the batch of all envs' observations (B, obs_dim) at once. The numbers of SB3's
    evaluate_policy on a Monitor-wrapped vector env (round(sum of rewards, 6), same order), without the dependency."""
    obs = np.stack([env.reset(seed=seed + k)[0] for k, env in enumerate(envs)])  # (B, obs_dim) float64
    low, high = envs[0].action_space.low, envs[0].action_space.high
    rewards, running, returns = [[] for _ in envs], np.ones(len(envs), dtype=bool), []
    while running.any():
        with torch.no_grad():
            act = policy(torch.as_tensor(obs, dtype=torch.float32, device=device)).cpu().numpy()  # (B, act_dim)
        act = np.clip(act, low, high)  # NOTE: what MuJoCo's ctrlrange does to the unclipped action
        for k in np.flatnonzero(running):
            obs[k], reward, terminated, truncated, _ = envs[k].step(act[k])
            rewards[k].append(float(reward))
            if terminated or truncated:
                running[k] = False
                returns.append(round(sum(rewards[k]), 6))
    return np.array(returns)


# --- The run folder: one writer, state.pt its one commit point, every other file rendered from it ---------------
PROGRESS = ["iteration", "samples", "return_mean", "return_std", "n_trajectories", "n_transitions",
            "denoiser_loss", "policy_loss", "wall_s"]  # one row per evaluation, every method
FILTER_LOG = ["iteration", "traj_index", "predicted_t", "kept", "applied"]  # one row per trajectory per filter pass


def progress_row(iteration, samples, returns, n_traj, n_trans, d_loss, p_loss, wall_s) -> list:
    return [iteration, samples, f"{returns.mean():.2f}", f"{returns.std():.2f}", n_traj, n_trans, f"{d_loss:.5f}",
            f"{p_loss:.5f}", f"{wall_s:.1f}"]


def csv_text(header, rows) -> str:
    buf = io.StringIO(newline="")
    csv.writer(buf).writerows([header, *rows])
    return buf.getvalue()


def strict_json(obj) -> str:
    """JSON with null for NaN/inf (json.dumps would write the invalid token NaN)."""
    clean = lambda x: None if isinstance(x, float) and not math.isfinite(x) else {k: clean(v) for k, v in x.items()} \
        if isinstance(x, dict) else [clean(v) for v in x] if isinstance(x, (list, tuple)) else x  # noqa: E731
    return json.dumps(clean(obj), indent=1, allow_nan=False) + "\n"


def torch_bytes(obj) -> bytes:
    torch.save(obj, buf := io.BytesIO())
    return buf.getvalue()


def npz_bytes(**arrays) -> bytes:
    np.savez(buf := io.BytesIO(), **arrays)
    return buf.getvalue()


def load_torch(raw: bytes, name: str):
    """A torch file's contents, trusted by what it carries: a zip whose every record matches its CRC-32, loaded with
    weights_only (tensors, numbers, strings, lists and dicts: no code runs). ValueError names what is wrong."""
    check_zip(raw, name)
    try:
        return torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001  (weights_only refuses a pickle of code with one of many errors)
        raise ValueError(f"{name} does not load as weights ({type(e).__name__}: {str(e)[:120].splitlines()[0]})") from None


def check_zip(raw: bytes, name: str):
    """ValueError unless raw is a whole zip (a torch file), every record matching its CRC-32."""
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as z:
            damaged = z.testzip()
    except Exception as e:  # noqa: BLE001  (a damaged directory fails in many ways: BadZipFile, UnicodeDecodeError...)
        raise ValueError(f"{name} is not a whole torch file ({type(e).__name__})") from None
    if damaged is not None:
        raise ValueError(f"{name} is damaged (its record {damaged} fails its CRC-32)")


def read_regular(path, dir_fd=None, follow=False) -> bytes:
    """A regular file's bytes (no link followed unless `follow`, no wait on a pipe or a device); ValueError else."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | (0 if follow else os.O_NOFOLLOW), dir_fd=dir_fd)
    except OSError as e:
        raise ValueError(f"{path} cannot be read ({e.strerror})") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise ValueError(f"{path} is not a regular file")
    with os.fdopen(fd, "rb") as f:
        return f.read()


class RunFolder:
    """One run's folder, opened once: every file is read and written through the folder's descriptor (a renamed or
    replaced path never sends a write elsewhere); one writer, by an exclusive flock on it; each file whole, by a
    temporary and os.replace. A finished run is never overwritten without --force, nor an unfinished run of another
    configuration, nor a run's files without the state.pt to resume them; an unfinished run of the same one resumes."""
    FILES = ("config.json", "progress.csv", "filter.csv", "eval.npz", "model.pt", "state.pt", "summary.json")
    IGNORED = {"out", "device", "threads", "force", "tensorboard"}  # config keys that do not change the computation

    def __init__(self, out, config: dict, force: bool = False, extra_files=()):
        self.out, self.resume, self.files, self.fd = Path(out), False, (*self.FILES, *extra_files), None
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            self.fd = os.open(self.out, os.O_RDONLY | os.O_DIRECTORY)
            for _ in range(10):  # retried for half a second: a look by another process (a shared lock) is brief
                with contextlib.suppress(BlockingIOError):
                    fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                time.sleep(0.05)
            else:
                self.close()  # another run's folder: left as it is
                fail(f"{self.out} is in use by another run: wait for it to end, or choose another --out", 2)
        except OSError as e:  # a read-only parent or a file in the way; or ENOLCK, a file system without locks
            locking = self.close()
            fail(f"cannot lock {self.out} ({e.strerror}): one writer cannot be ensured there; use a local --out"
                 if locking else f"cannot use --out {out}: {e.strerror or e}", 2)
        try:
            self.open(config, force)
        except BaseException:
            self.close()
            raise

    def open(self, config: dict, force: bool):
        names = [f for f in self.files if self.kind(f) is not None]
        for f in (*names, *(f".tmp-{n}" for n in self.files)) if force else ():
            self.remove(f)
        if names and not force:
            status = (summary := self.read_json("summary.json")) and isinstance(summary, dict) and summary.get("status")
            if isinstance(status, str) and status != "interrupted":
                fail(f"{self.out} holds a run that ended with status {status!r}; pass --force to start it over "
                     f"or choose another --out", 2)
            if diff := self.differences(self.read_json("config.json"), config):
                fail(f"{self.out} holds an unfinished run of another configuration (differs in: {', '.join(diff)}); "
                     f"pass --force to start it over or choose another --out", 2)
            self.resume = self.kind("state.pt") is not None
            if not self.resume and (saved := sorted(set(names) - {"config.json", "summary.json"})):
                fail(f"{self.out} holds a run's files ({', '.join(saved)}) but no state.pt to resume from; pass --force "
                     f"to start it over or choose another --out", 2)
        if not self.resume:
            self.write("config.json", strict_json(config))

    def close(self) -> bool:
        """Give up the folder: closing its descriptor drops the lock. Whether it was open."""
        if opened := self.fd is not None:
            os.close(self.fd)
        self.fd = None
        return opened

    @classmethod
    def differences(cls, old, new) -> list:
        """Config keys that differ; the data set is the same when its SHA-256 is (not the path it was spelled with)."""
        if not isinstance(old, dict):
            return ["config.json (missing or unreadable)"]
        keys = (set(old) | set(new)) - cls.IGNORED - {"argv", "git_commit", "device_used", "versions", "dataset"}
        return sorted(k for k in keys if json.dumps(old.get(k)) != json.dumps(new.get(k)))

    def kind(self, name) -> str | None:
        """'file', 'other' (a link, a folder, a device...) or None (absent), never following a link."""
        try:
            return "file" if stat.S_ISREG(os.stat(name, dir_fd=self.fd, follow_symlinks=False).st_mode) else "other"
        except FileNotFoundError:
            return None

    def remove(self, name):
        try:
            os.unlink(name, dir_fd=self.fd)
        except (IsADirectoryError, PermissionError):  # a folder (Linux says EPERM)
            shutil.rmtree(name, dir_fd=self.fd)
        except FileNotFoundError:
            pass

    def read(self, name) -> bytes:
        return read_regular(name, self.fd)

    def read_json(self, name):
        """The parsed file, or None if it is missing, not a regular file, truncated or not JSON."""
        with contextlib.suppress(ValueError):
            return json.loads(self.read(name))

    def write(self, name, data: bytes | str):
        """data into `name`, whole: a temporary in the folder, then os.replace; an OSError (a full disk) leaves the
        files as the last whole save left them."""
        tmp = f".tmp-{name}"
        try:
            self.remove(tmp)  # one writer: a temporary here is a leftover of a killed one, or something planted
            with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644, dir_fd=self.fd),
                           "wb") as f:
                f.write(data.encode() if isinstance(data, str) else data)
            if self.kind(name) == "other":
                self.remove(name)  # a folder or a link where the run keeps its file: the run's file replaces it
            os.replace(tmp, name, src_dir_fd=self.fd, dst_dir_fd=self.fd)
        except BaseException as e:
            with contextlib.suppress(OSError):
                os.unlink(tmp, dir_fd=self.fd)
            if isinstance(e, OSError):  # which file the OS refused, for main's one line
                e.filename = str(self.out / name)
            raise

    def load_state(self):
        """The saved training state, or None with one line when state.pt is unusable: the run then starts over."""
        try:
            return load_torch(self.read("state.pt"), "state.pt")
        except ValueError as e:
            print(f"warning: {e}; starting {self.out} over", file=sys.stderr)

    def save(self, files: dict, state=None):
        """One save: each of `files` ({name: bytes or text}) whole, then state.pt (a dict), the commit point."""
        for name, data in {**files, **({"state.pt": torch_bytes(state)} if state is not None else {})}.items():
            self.write(name, data)


def rendered_files(saved: dict, args: Args, obs_dim: int, act_dim: int) -> dict:
    """progress.csv, filter.csv, eval.npz and model.pt (the EMA weights to use), rendered from a TrainState's
    state_dict: what a save writes before state.pt, and what a resume and an interruption write again."""
    its = sorted(saved["evals"])
    return {"progress.csv": csv_text(PROGRESS, saved["progress"]), "filter.csv": csv_text(FILTER_LOG, saved["filter_log"]),
            "eval.npz": npz_bytes(iterations=np.array(its, dtype=np.int64),
                                  returns=np.stack([np.asarray(saved["evals"][i]) for i in its])),
            "model.pt": torch_bytes({"denoiser": saved["ema_denoiser"], "policy": saved["ema_policy"],
                                     "obs_dim": obs_dim, "act_dim": act_dim, "args": asdict(args)})}


# --- Signals: each ends a run as an interruption, at its last save; what a run records of itself ----------------
SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT, signal.SIGUSR1)  # Ctrl-C, kill, a closed
# terminal or ssh session, Ctrl-\, a scheduler's warning


class Interrupted(BaseException):
    """One of SIGNALS, raised in the main thread (a BaseException: no library's `except Exception` takes it)."""

    def __init__(self, signum):
        super().__init__(signal.Signals(signum).name)
        self.signum, self.exit_code = signum, 128 + signum


def stop_on_signals() -> dict:
    """From now on SIGNALS raise Interrupted, once (the stop that follows is not interrupted again). Returns the
    handlers it replaced, which main puts back at its end (a notebook keeps its Ctrl-C)."""
    def interrupt(signum, frame):
        ignore_signals()
        raise Interrupted(signum)
    return {s: signal.signal(s, interrupt) for s in SIGNALS}


def ignore_signals():
    for s in SIGNALS:
        signal.signal(s, signal.SIG_IGN)


@contextlib.contextmanager
def signals_held():
    """One of SIGNALS inside the block is raised at its end, by the handler it found (blocking the signals in the main
    thread would not do: another thread may take one, and its handler then runs in the main thread anyway)."""
    held = []
    found = {s: signal.signal(s, lambda signum, frame: held.append(signum)) for s in SIGNALS}
    try:
        yield
    finally:
        for s, handler in found.items():
            signal.signal(s, handler)
        if held and callable(found[held[0]]):
            found[held[0]](held[0], None)


def seed_everything(seed: int):
    """random, numpy and torch's global generators (torch's draws the initial weights)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def pick_device(device: str):
    return torch.device(("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device)


def run_config(args, device, dataset_sha256: str, **extra) -> dict:
    """config.json: every argument, the SHA-256 of the data set's bytes that were read, the command line; in the
    repository also the code's commit and the versions (plumbing/below/provenance.py)."""
    try:
        from plumbing.below.provenance import record
    except ImportError:
        record = dict
    return {**asdict(args), "dataset_sha256": dataset_sha256, "variant": args.variant, "argv": sys.argv, **record(),
            "device_used": str(device), **extra}


def summary_of(args: Args, saved: dict | None, status: str, **extra) -> dict:
    """summary.json from a TrainState.state_dict() (None: nothing was saved yet), or any method's evals and counts."""
    saved = saved or {"evals": {}, "iteration": 0, "wall_s": 0.0, "train_s": 0.0, "kept_traj": None}
    evals, kept = {it: np.asarray(r) for it, r in saved["evals"].items()}, saved.get("kept_traj")
    its = sorted(evals)
    means = [float(np.mean(evals[i])) for i in its]
    best, kept = int(np.argmax(means)) if its else None, None if kept is None else torch.nonzero(kept).flatten().tolist()
    return {"status": status, "variant": args.variant, "env": args.env, "seed": args.seed,
            "final_return_mean": means[-1] if its else None,
            "final_return_std": float(np.std(evals[its[-1]])) if its else None,
            "best_return_mean": means[best] if its else None, "best_iteration": its[best] if its else None,
            "iterations": saved["iteration"], "samples": saved.get("samples", saved["iteration"] * args.batch_size),
            "wall_s": saved["wall_s"], "train_iterations_per_s": saved["iteration"] / saved["train_s"]
            if saved["train_s"] > 0 else None, "n_trajectories_final": None if kept is None else len(kept),
            "kept_trajectories": kept, **extra}


def closing_line(result: dict, n_traj: int, expert_return: float | None, out) -> str:
    """How the run ended: final and best return, the expert's (if the data set records it), what is left of D, where."""
    if result.get("final_return_mean") is None:
        return f"{result['status']} before the first evaluation; wrote {out}"
    left = result.get("n_trajectories_final")
    return (f"{result['status']} at iteration {result['iterations']} ({result['samples']:.2e} samples): final return "
            f"{result['final_return_mean']:.1f} +- {result['final_return_std']:.1f}, best {result['best_return_mean']:.1f}"
            f" (iteration {result['best_iteration']})" + (f"; expert {expert_return:.1f}" if expert_return is not None
            else "") + (f"; {left} of {n_traj} trajectories left" if left is not None else "") + f"; wrote {out}")


# --- One run of the command line, top to bottom ---------------------------------------------------------------
def main(args: Args, restore_signals: bool = True) -> dict:
    """Train and evaluate one run in --out: config.json, then at every evaluation progress.csv, filter.csv, eval.npz,
    model.pt and, last, state.pt; at the end summary.json. An unfinished run there is resumed from its state.pt.
    Exit 1 on divergence or a failure, 128 + the signal's number on one of SIGNALS (the files are then those of the
    last save). The caller's signal handlers are put back at the end, but for the command line's."""
    env, data = open_data(args)  # 1. the data set and its task, checked before anything is written
    torch.set_num_threads(args.threads)
    seed_everything(args.seed)  # 2. seed: the initial weights below come from it
    device = pick_device(args.device)
    obs_all, act_all, traj_id = as_tensors(data, device)  # (N, obs_dim), (N, act_dim), (N,)
    obs_stats = (obs_all.mean(0), obs_all.std(0) + 1e-3) if args.normalize_obs else None  # as the BC baseline
    state = TrainState(args, obs_all.shape[1], act_all.shape[1], len(data["traj_lengths"]), len(obs_all), device, obs_stats)
    dims = (obs_all.shape[1], act_all.shape[1])
    eval_envs = make_eval_envs(args.env, args.eval_episodes, args.max_episode_steps)  # 3. the evaluation's episodes
    if args.tensorboard:  # an extra of the repository, imported only for its flag
        if Path(args.tensorboard).exists() and not Path(args.tensorboard).is_dir():
            fail(f"--tensorboard {args.tensorboard} is a file: it needs a folder (made if missing)", 2)
        try:
            from plumbing.below.tensorboard import TensorBoard
        except ImportError:
            fail("--tensorboard needs plumbing/below/tensorboard.py of the repository and the tensorboard package", 2)
    config = run_config(args, device, data["sha256"])
    folder, status, code, bar, board, noted = None, "interrupted", 0, None, None, []
    handlers = stop_on_signals()  # from here on (MuJoCo has compiled its models) a signal ends the run at once
    try:
        folder = RunFolder(args.out, config, args.force)  # 4. the run folder: its lock, a resume or a start
        if folder.resume and (saved := folder.load_state()) is not None:
            try:
                state.load_state_dict(saved)
            except (ValueError, KeyError, RuntimeError, TypeError) as e:
                fail(f"{folder.out}/state.pt: {str(e).splitlines()[0]}; pass --force to start over")
            print(f"resuming {folder.out} from iteration {state.iteration}", file=sys.stderr)
            began = {k: (folder.read_json("config.json") or {}).get(k) for k in ("threads", "device_used")}
            if began != {"threads": args.threads, "device_used": str(device)}:  # other arithmetic: other low digits
                print(f"note: the run began with {began}, now threads {args.threads} on {device}: the rest of it will "
                      f"not be bit-exact with an uninterrupted run", file=sys.stderr)
            folder.save(rendered_files(saved, args, *dims))  # the other files, as the state has them
        board = TensorBoard(args.tensorboard, PROGRESS, folder.resume) if args.tensorboard else None

        def evaluate_and_print(state, policy):
            returns = evaluate(policy, eval_envs, device)
            bar.write(f"iter {state.iteration:7d}  samples {state.iteration * args.batch_size:.2e}  return "
                      f"{returns.mean():8.1f} +- {returns.std():6.1f}  trajectories {int(state.kept_traj.sum())}",
                      file=sys.stdout)
            return returns

        def save(state):
            folder.save(rendered_files(saved := state.state_dict(), args, *dims), saved)
            if board is not None:
                board.write(state.progress)

        with signals_held():  # a signal inside tqdm's constructor would leave half a bar (and a traceback at exit)
            bar = tqdm(total=args.iterations, initial=state.iteration, desc=f"{args.variant} {args.env}", unit="it",
                       mininterval=2, smoothing=0.02)
        advice = "the last finite weights are kept; check the data's scale or try a lower --lr"
        hooks = Hooks(evaluate=evaluate_and_print, save=save, tick=lambda: bar.update(1),
                      log=lambda line: bar.write(f"{line}; {advice}", file=sys.stderr),
                      note=lambda line: line and not noted and noted.append(bar.write(f"note: {line}", file=sys.stderr)))
        status = train(args, state, obs_all, act_all, traj_id, hooks)  # 5. Alg. 1 (the filter's note: once)
        ignore_signals()  # the run is over: what is left is its summary
        if status == "diverged":
            save(state)  # the last finite weights and the log so far
        code, saved = int(status == "diverged"), state.state_dict()
    except Interrupted as stop:
        code, saved = stop.exit_code, None if folder is None or folder.kind("state.pt") is None else folder.load_state()
        if saved is not None:
            folder.save(rendered_files(saved, args, *dims))  # every file as the last save has it
        if bar is not None:
            bar.close()
        print(f"\ninterrupted ({stop}) at iteration {saved['iteration'] if saved else 0} (the last save): rerun the "
              f"same command to resume{f'; progress so far is in {folder.out}' if folder else ''}", file=sys.stderr)
    except BaseException as e:  # a one-line error (SystemExit), the OS's refusal or a bug: the last save stands
        if folder is not None:
            folder.close()
        for s, handler in handlers.items() if restore_signals else ():
            signal.signal(s, handler)
        if isinstance(e, OSError):  # a full disk, a read-only or vanished folder: one line, the last save whole
            fail(f"{e.strerror or e} ({e.filename or args.out}); the last save is whole: fix that and rerun the same "
                 f"command to resume")
        raise
    finally:
        for closing in (bar, board, *eval_envs):
            if closing is not None:
                closing.close()
    try:
        if folder is None:
            raise SystemExit(code)
        spl = {"spl_threshold": (saved or {}).get("spl_threshold")} if args.naive_spl else {}
        result = {**summary_of(args, saved, status, **spl), "git_commit": config.get("git_commit")}
        folder.write("summary.json", strict_json(result))  # 6. the summary, rendered from the state
        folder.close()
    finally:
        for s, handler in handlers.items() if restore_signals else ():  # the caller's handlers again
            signal.signal(s, handler)
    if status != "interrupted":
        print(closing_line(result, len(data["traj_lengths"]), data["expert_return"], folder.out), flush=True)
    if code:
        raise SystemExit(code)
    return result


if __name__ == "__main__":
    sys.stdout, sys.stderr = GoesOnWhenClosed(sys.stdout), GoesOnWhenClosed(sys.stderr)
    main(parse_args(), restore_signals=False)
