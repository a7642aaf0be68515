"""SMILE: Self-Motivated Imitation LEarning, in one file.

"Good Better Best: Self-Motivated Imitation Learning for noisy Demonstrations"
(ICLR 2024 submission, arXiv 2310.15815). SMILE learns a policy from demonstrations of mixed
expertise. A diffusion model over *policies* (Sec. 3.1) learns the noise that turns a good policy
into a worse one; a one-step generator pi_phi is trained from it (Sec. 3.2); and every 2500
iterations the diffusion model tells, per demonstration, how many diffusion steps it lies above
the current policy, and the demonstrations that are not better than the policy are dropped
(Sec. 3.3). No labels of expertise are used.

    python smile.py --env HalfCheetah-v4 --dataset d.npz   # SMILE, paper defaults (Alg. 1)
    python smile.py --env HalfCheetah-v4 --no-filter       # ablation: SMILE w/o filtering
    python smile.py --env Hopper-v4 --naive-spl --seed 1   # ablation: naive self-paced learning

This file alone needs torch, numpy, gymnasium[mujoco] and tqdm, and an .npz data set (the format of
collect_demos.py). Inside the repository it also reads Minari and HDF5 data sets, makes the default
data set with the shipped expert, and writes TensorBoard events (plumbing/, collect_demos.py).

Top to bottom, as the paper: Args (App. "Hyperparameters"); diffusion_schedule, q_sample (Eq. 6-7);
Denoiser, denoiser_loss (Eq. 8); Policy, policy_loss (Eq. 9-10); ema_step (Alg. 1); conditioned_q,
predicted_steps (Eq. 13, Sec. 3.3); self_motivated_filter (Alg. 2); naive_spl_filter, reverse_sample
(the appendix's ablations); TrainState and train (Alg. 1; evaluation and saving are hooks: the method
does no I/O). Then what the paper leaves out: the data set, the evaluation, the run folder, and main,
which runs one command line top to bottom.
"""

from __future__ import annotations

import argparse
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
import signal
import subprocess
import sys
import time
import warnings
import zipfile
import zlib
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
from tqdm import tqdm

HERE = Path(__file__).resolve().parent  # the repository (or the folder this file was copied to): data/, runs/
ENVS = ("HalfCheetah-v4", "Hopper-v4", "Walker2d-v4", "Ant-v4", "Humanoid-v4", "Reacher-v4")  # the paper's tasks
EVAL_SEED = 100_000  # evaluation episode k starts from env seed 100_000 + k; demonstrations use 10_000+ (collect_demos.py)


# === The command line: one flag per dataclass field =================================================
def arg(default, help, valid=None, choices=None, flag=None, aliases=()):
    """A dataclass field that is also a flag (--name, or --flag); `valid` is its range, a key of RANGES."""
    return field(default=default, metadata={"help": help, "valid": valid, "choices": choices, "flag": flag,
                                            "aliases": aliases})


RANGES = {">0": lambda v: v > 0 and math.isfinite(v), ">=0": lambda v: 0 <= v < math.inf,
          ">=1": lambda v: v >= 1, "[0,1)": lambda v: 0 <= v < 1, "[0,1]": lambda v: 0 <= v <= 1,
          "seed": lambda v: 0 <= v < 2**32}


def check_ranges(obj):
    """ValueError (a usage error) for the first field outside its declared range."""
    for f in fields(obj):
        v, valid = getattr(obj, f.name), f.metadata.get("valid")
        if valid and v is not None and not RANGES[valid](v):
            raise ValueError(f"--{flag_of(f)} must be {'in [0, 2^32)' if valid == 'seed' else valid} (got {v})")


def flag_of(f) -> str:
    return f.metadata.get("flag") or f.name.replace("_", "-")


def parse_args(argv=None, cls=None, description=None):
    """argparse built from the dataclass `cls` (default Args): one flag per field, booleans as --flag/--no-flag.
    A ValueError from cls.__post_init__ (a value out of range) is a usage error: exit 2."""
    cls = cls or Args
    parser = argparse.ArgumentParser(description=description or __doc__.split("\n\n")[1],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in fields(cls):
        names = [f"--{flag_of(f)}", *(f"--{a}" for a in f.metadata.get("aliases", ()))]
        kw = {"help": f.metadata["help"].replace("%", "%%"), "default": f.default, "dest": f.name}
        if f.type == "bool":
            parser.add_argument(*names, action=argparse.BooleanOptionalAction, **kw)
        elif f.type == "tuple":
            parser.add_argument(*names, type=float, nargs="+", **kw)
        else:
            typ = {"int": int, "float": float, "str": str}[f.type.split(" ")[0]]
            parser.add_argument(*names, type=typ, choices=f.metadata.get("choices"), **kw)
    try:
        return cls(**vars(parser.parse_args(argv)))
    except ValueError as e:
        parser.error(str(e))


def fail(message: str, code: int = 1):
    """One line on stderr and exit `code` (1: bad input, 2: usage), no traceback; a progress bar is cleared first."""
    with tqdm.external_write_mode(file=sys.stderr):
        print(f"error: {message}", file=sys.stderr)
    raise SystemExit(code)


# === Hyperparameters (the paper's defaults; every field cites its source) ===========================
@dataclass
class Args:
    env: str | None = arg(None, "gymnasium MuJoCo task id, -v4 (the paper's) or -v5 (default: the one the data set "
                          "records, else HalfCheetah-v4)")
    dataset: str | None = arg(None, "demonstrations: an .npz (default data/<env>/noise.npz, made if missing), "
                              "minari:<dataset_id> (local Minari store) or a D4RL-layout .hdf5")
    seed: int = arg(0, "seed of the initial weights and of the batches, t and eps (torch), and of naive reverse's "
                    "a_T (seed + 100000); the evaluation's start states are the same for every seed", "seed")
    out: str | None = arg(None, "run folder (default runs/<env>/<variant>/seed<k>)")
    force: bool = arg(False, "overwrite a finished run, or an unfinished one of another configuration, in --out")
    device: str = arg("auto", "'auto' (cuda if available, else cpu), 'cpu' or 'cuda'")
    threads: int = arg(1, "torch CPU threads (two 1-thread runs beat one 2-thread run)", ">=1")
    allow_env_mismatch: bool = arg(False, "train on a data set that records another env id than --env")
    strict: bool = arg(False, "refuse a data set with observation rows far out of scale (else a warning)")
    tensorboard: str | None = arg(None, "also write progress.csv's scalars (return, losses, trajectories left) as "
                                  "TensorBoard events to this folder")
    # variants (the paper's ablations)
    filtering: bool = arg(True, "self-motivated filtering; --no-filter is the ablation SMILE w/o filtering (Sec. 4.1)",
                          flag="filter")
    naive_reverse: bool = arg(False, "act by T-step denoising with eps_theta instead of pi_phi (App., Fig. 4)")
    naive_spl: bool = arg(False, "naive self-paced learning: drop samples with loss below --spl-threshold (Tab. 2)")
    spl_threshold: float = arg(0.01, "naive SPL: per-dimension MSE ||pi(s)-a||^2/|A| under which a sample is dropped (ours)", ">=0")
    spl_rule: str = arg("fixed", "naive SPL's threshold: 'fixed' (--spl-threshold) or 'median': the median per-sample "
                        "loss over D at the first pass, then fixed (ours; the paper gives no value)", choices=("fixed", "median"))
    # policy-wise diffusion (Sec. 3.1, Appendix "Hyperparameters")
    T: int = arg(10, "T, number of diffusion steps (App.: 10)", ">=1")
    beta_start: float = arg(0.05, "beta_1 (App.: linear from 0.05)", ">0")
    beta_end: float = arg(0.6, "beta_T (App.: to 0.6)", ">0")
    authors_betas: bool = arg(False, "use the authors' arange(0.05, 0.6, 0.055), which stops at beta_T = 0.545")
    denoiser_loss: str = arg("l1", "'l1' (App.: 'l1-norm performs better') or 'l2' (Eq. 8)", choices=("l1", "l2"))
    hidden: int = arg(128, "hidden width of eps_theta and pi_phi (authors' code)", ">=1")
    activation: str = arg("gelu", "eps_theta's activation between blocks: 'gelu' (the authors' paper-era code) or 'tanh' "
                          "(ours, for the shortfall ablation)", choices=("gelu", "tanh"))
    # one-step generator (Sec. 3.2)
    posterior_weight: bool = arg(False, "Eq. 10 as written: distance of the posterior means, i.e. weight (beta_t^2/sigma_t^2)^2")
    policy_target: str = arg("one-shot", "what pi_phi regresses onto: 'one-shot' (Eq. 10: eps_theta's estimate of a_0) or "
                             "'action' (the demonstrated a_0 of the kept data, as BC does; ours, for the SMILE-vs-BC "
                             "ablation)", choices=("one-shot", "action"))
    normalize_obs: bool = arg(True, "standardise observations with the data set's mean and std inside both networks, "
                              "as the BC baseline does (ours: the paper does not say; the authors' code feeds raw "
                              "observations, --no-normalize-obs)")
    # optimisation (App. "Hyperparameters", Alg. 1)
    batch_size: int = arg(128, "state-action pairs per iteration (App.: 128)", ">=1")
    lr: float = arg(1e-3, "Adam learning rate of eps_theta and pi_phi (App.: 1e-3)", ">0")
    denoiser_passes: int = arg(10, "loss passes of eps_theta per iteration, accumulated then one step (App., Alg. 1)", ">=1")
    ema_decay: float = arg(0.995, "EMA decay of both networks (App.; authors' 0.995)", "[0,1)")
    ema_every: int = arg(10, "iterations between EMA updates (Alg. 1, update_ema_every; authors' 10)", ">=1")
    ema_start: int = arg(1000, "before this iteration the EMA copy is reset to the live weights (authors)", ">=0")
    num_samples: float = arg(2e7, "budget in samples = iterations x batch_size (Alg. 1: 2e7)", ">0")
    iterations: int | None = arg(None, "iterations (overrides --num-samples)", ">=1")
    # self-motivated filtering (Sec. 3.3, Alg. 2)
    filter_every: int = arg(2500, "iterations between filter passes (Sec. 4.3: 2500)", ">=1")
    filter_threshold: int = arg(1, "drop a trajectory when its predicted step t(tau) <= this (App.: 1)", ">=0")
    t0_candidate: bool = arg(True, "let t(tau) be 0: add the candidate t'=0, sigma_0 = 0 (Sec. 3.3)", aliases=("zero-sigma",))
    min_trajectories: int = arg(10, "stop filtering when fewer would remain (Sec. 4.3: 10)", ">=1")
    freeze_denoiser: bool = arg(True, "stop training eps_theta once filtering stops (authors' paper-era code)")
    # evaluation
    eval_every: int = arg(2500, "iterations between evaluations, each followed by a save of the training state (authors: 2500)", ">=1")
    eval_episodes: int = arg(10, "deterministic episodes per evaluation, run in parallel", ">=1")
    max_episode_steps: int = arg(1000, "episode length limit of evaluation (capped by the task's own limit)", ">=1")

    def __post_init__(self):
        check_ranges(self)
        if sum([not self.filtering, self.naive_reverse, self.naive_spl]) > 1:
            raise ValueError("choose at most one of --no-filter, --naive-reverse, --naive-spl")
        if not (self.beta_start <= self.beta_end and self.filter_threshold <= self.T):
            raise ValueError(f"need --beta-start <= --beta-end and --filter-threshold <= T (= {self.T})")
        check_env_id(self.env)
        check_device(self.device)
        self.variant = ("smile_no_filter" if not self.filtering else "naive_reverse" if self.naive_reverse
                        else "naive_spl" if self.naive_spl else "smile")
        self.iterations = self.iterations or int(math.ceil(self.num_samples / self.batch_size))  # Alg. 1: step*B < 2e7


RENAMED = {"filter": "filtering", "zero_sigma": "t0_candidate"}  # fields as older runs' config.json and model.pt name them


def check_env_id(env_id: str | None, what: str = "--env"):
    """A plain task id Name-vN (never 'module:Name', which would make gymnasium import the module); pre-v4 MuJoCo
    ids are refused before gymnasium's own (confusing) error about gymnasium-robotics."""
    if env_id is None:
        return
    if not re.fullmatch(r"[A-Za-z][\w.\-/]*-v\d+", env_id):
        raise ValueError(f"{what} {env_id!r} is not a task id of the form Name-vN (e.g. {ENVS[0]})")
    m = re.fullmatch(r"(.+)-v([0-3])", env_id)
    if m and m.group(1) in {e.split("-")[0] for e in ENVS}:
        raise ValueError(f"{what} {env_id}: this implementation uses the MuJoCo -v4 tasks (try {m.group(1)}-v4)")


def check_device(device: str):
    if device not in ("auto", "cpu") and not re.fullmatch(r"cuda(:\d+)?", device):
        raise ValueError(f"--device must be 'auto', 'cpu' or 'cuda', not {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: CUDA is not available on this machine (use --device cpu)")


# === Policy-wise diffusion (Sec. 3.1) ===============================================================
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


# === Models: denoiser eps_theta(s, a_t, t) (Eq. 8) and one-step generator pi_phi(a|s) (Sec. 3.2) ====
class Denoiser(nn.Module):
    """eps_theta(s, a_t, t): MLP on [s, a_t] with a sinusoidal embedding of t added before each
    block, LayerNorm in blocks 1-2, GELU (the authors' paper-era architecture).
    The time path depends on t alone, and t takes T+1 values: it is computed once per forward for
    the whole table of steps and indexed, instead of once per row."""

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
        self.act = nn.GELU() if activation == "gelu" else nn.Tanh()  # between the blocks

    def forward(self, obs, act_t, t):
        """(B, obs_dim), (B, act_dim), (B,) long -> predicted noise (B, act_dim)."""
        t_emb = self.time_mlp(self.t_sinusoid)  # (T+1, in_dim), indexed by t below
        h = torch.cat([standardise(self, obs), act_t], -1)  # (B, in_dim)
        for i, (proj, norm, linear) in enumerate(zip(self.time_proj, self.norms, self.linears)):
            h = linear(norm(h + proj(t_emb).index_select(0, t)))  # (B, dims[i+1]); index_select: [t], 3-9x faster
            if i < len(self.linears) - 1:
                h = self.act(h)
        return h


class Policy(nn.Module):
    """pi_phi(a|s): deterministic MLP obs -> 128 -> 128 -> act with Tanh, orthogonal init.
    NOTE: the authors' policy has a Gaussian head whose log-std never gets a gradient and whose mean
    is always used (in training, evaluation and filtering), so we keep the mean network only."""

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


# === Losses (Eq. 8, Eq. 10) =========================================================================
def draw_t_eps(B: int, act_dim: int, T: int, gen, device):
    """t ~ U{1..T}, eps ~ N(0, I) for B rows (t = 0 is never drawn: sigma_0 = 0 has no noise to learn)."""
    return (torch.randint(1, T + 1, (B,), generator=gen, device=device),  # t
            torch.randn(B, act_dim, generator=gen, device=device))  # eps


def denoiser_loss(denoiser, obs, act_0, t, eps, sigmas, norm="l1"):
    """Eq. 8: E ||eps - eps_theta(s, a_t, t)||, a_t = a_0 + sigma_t eps (Eq. 7). L1 by default (App.).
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
    NOTE: like the authors we drop that weight by default (an L_simple-style MSE onto hat a_0);
    --posterior-weight computes Eq. 10 as written. --policy-target action puts the demonstrated a_0
    in place of hat a_0 (ours: BC's target inside SMILE, for the SMILE-vs-BC ablation)."""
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
            p_ema.lerp_(p, 1 - decay)  # Alg. 1: theta_ema <- decay * theta_ema + (1 - decay) * theta


# === Self-motivated filtering (Sec. 3.3, Eq. 13, Alg. 2) ============================================
def conditioned_q(denoiser, obs, act, act_tilde, sigmas, chunk=8192):
    """Eq. 13: Q_{t'}(a | a~, s) = -|| a - (a~ - sigma_t' eps_theta(s, a~, t')) ||^2 for t' = 0..T.
    How well a~ denoised by t' steps lands on a. Returns (N, T+1); column 0 uses sigma_0 = 0."""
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


def self_motivated_filter(denoiser, policy, obs, act, traj_id, kept_traj, sigmas, threshold: int = 1,
                          min_trajectories: int = 10, t0_candidate: bool = True):
    """Alg. 2 with the EMA models: score every trajectory of the current data set D by t(tau), keep
    those with t(tau) > threshold (App.: drop when t(tau) <= 1). If fewer than min_trajectories (10)
    would remain, D stays as it is and `stop` is set: filtering ends for good (Sec. 4.3).
    Returns (t_tau, new D, stop)."""
    in_d = kept_traj[traj_id]  # (N,) bool: the samples of D
    act_pi = policy(obs[in_d])  # a^{pi_phi}(s), deterministic (Alg. 2; the EMA policy needs no gradient)
    Q = conditioned_q(denoiser, obs[in_d], act[in_d], act_pi, sigmas)  # Eq. 13: Q_t'(a | a^pi, s)
    t_tau = predicted_steps(Q, traj_id[in_d], len(kept_traj), t0_candidate)  # t(tau), (n_traj,)
    keep = kept_traj & (t_tau > threshold)  # Alg. 2: keep the better demonstrations
    stop = int(keep.sum()) < min_trajectories  # Sec. 4.3: the minimum ends filtering
    return t_tau, (kept_traj if stop else keep), stop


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


# === Training state (everything Alg. 1 changes) =====================================================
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


# === Alg. 1's steps =================================================================================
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
    authors' paper-era code), so the filter's and naive reverse's eps_theta stops changing with it."""
    if state.train_denoiser:
        ema_step(state.ema_denoiser, state.denoiser, state.iteration, start, decay)
    ema_step(state.ema_policy, state.policy, state.iteration, start, decay)


def self_motivated_step(state: TrainState, actor, obs_all, act_all, traj_id, args: Args):
    """One filter pass of SMILE (Alg. 2) on D, logged per trajectory of D. When it stops filtering (Sec. 4.3),
    eps_theta and its EMA copy freeze (the authors' paper-era code; --no-freeze-denoiser keeps them training)."""
    before = torch.nonzero(state.kept_traj).flatten().tolist()
    t_tau, kept, stop = self_motivated_filter(state.ema_denoiser, actor, obs_all, act_all, traj_id, state.kept_traj,
                                              state.sigmas, args.filter_threshold, args.min_trajectories, args.t0_candidate)
    state.filter_log += [[state.iteration, k, int(t_tau[k]), int(bool(kept[k])), int(not stop)] for k in before]
    state.kept_traj.copy_(kept)
    if stop:
        state.filter_active, state.train_denoiser = False, not args.freeze_denoiser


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


# === Alg. 1: the loop ===============================================================================
@dataclass
class Hooks:
    """What train() calls out to. Each may read the TrainState; none changes it.
        evaluate(state, actor) -> np.ndarray  returns of deterministic episodes of actor (the acting policy)
        save(state)     persist the whole state: after each evaluation and the filter pass of the same iteration
        tick()          one iteration is done (a progress bar)
        log(line)       a line for the user (divergence)
    The defaults do nothing (an evaluation returns NaN), for tests and notebooks."""
    evaluate: Callable = lambda state, actor: np.full(1, np.nan)
    save: Callable = lambda state: None
    tick: Callable = lambda: None
    log: Callable = lambda line: None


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
        batch = rows_of_d.index_select(0, torch.randint(len(rows_of_d), (args.batch_size,), generator=state.gen,
                                                       device=rows_of_d.device))
        obs, act_0 = obs_all.index_select(0, batch), act_all.index_select(0, batch)  # Alg. 1: (s, a) ~ D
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
        if state.filter_active and it % args.filter_every == 0 and it < args.iterations:  # Alg. 1: filter every 2500
            filter_step(state, actor, obs_all, act_all, traj_id, args)  # Alg. 2
            rows_of_d = samples_of_d(state, traj_id)
        if evaluated:
            hooks.save(state)
    return "finished"




# === The data set: the .npz of collect_demos.py, checked before anything is written =================
DATA_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts", "traj_lengths")
LABELS = ("traj_returns", "traj_noise", "traj_checkpoint")  # per trajectory, if a data set has them: SMILE reads none
MINARI = "minari:"
OUT_OF_SCALE, TAIL = 1e4, 0.001  # see out_of_scale_rows
FAR_OUTSIDE = 5.0  # warn when an action lies more than 5 half-widths of the box from its centre


def open_data(args, extra=()) -> tuple:
    """Step 1 of a run: read the data set and make its task, both checked; resolves --env, --dataset and --out."""
    if args.dataset is None:
        args.env = args.env or ENVS[0]
    env = make_env(args.env) if args.env else None  # a task that cannot be made: said before any data is made
    if args.dataset is None:
        args.dataset = str(default_dataset(args.env))
    if not (str(args.dataset).startswith(MINARI) or Path(args.dataset).suffix in (".hdf5", ".h5")
            or Path(args.dataset).exists()):
        fail(f"no data set at {args.dataset}. Make one with:\n    python collect_demos.py --env {args.env or 'ENV'}"
             f"   (or pass --dataset PATH)")
    data = read_demonstrations(args.dataset)
    data_env = recorded_env(data, args.dataset)
    args.env = args.env or data_env
    if args.env is None:
        fail(f"--dataset {args.dataset} records no env id: pass --env", 2)
    args.out = args.out or str(HERE / "runs" / args.env / args.variant / f"seed{args.seed}")
    env = env or make_env(args.env)
    return env, check_demonstrations(data, env, args.dataset, data_env, extra, args.allow_env_mismatch, args.strict)


def default_dataset(env_id: str) -> Path:
    """data/<env>/noise.npz, made with the shipped expert when it is missing (collect_demos.py, in the repository)
    before anything is seeded, so a first run gives the numbers of every later one."""
    path, script = HERE / "data" / env_id / "noise.npz", HERE / "collect_demos.py"
    if path.exists():
        return path
    if not (script.exists() and (HERE / "experts" / env_id).is_dir()):
        fail(f"no data set at {repo_path(path)}: pass --dataset PATH (an .npz); making the default one needs "
             f"collect_demos.py and experts/{env_id}/ of the repository (python collect_demos.py --env {env_id})", 2)
    print(f"{repo_path(path)} is missing: making it with the shipped expert (python collect_demos.py --env {env_id})")
    if subprocess.run([sys.executable, str(script), "--env", env_id]).returncode != 0 or not path.exists():
        fail(f"collect_demos.py could not make {repo_path(path)} (its error is above)")
    return path


def read_demonstrations(source) -> dict:
    """The arrays of a data set: an .npz here; minari:<id> and D4RL-layout .hdf5 files through the repository's
    plumbing/formats.py (imported only for them). Any problem: one line, exit 1."""
    if str(source).startswith(MINARI) or Path(source).suffix in (".hdf5", ".h5"):
        try:
            from plumbing import formats
        except ImportError:
            fail(f"--dataset {source}: Minari and HDF5 data sets need plumbing/formats.py of the repository "
                 f"(and minari, h5py); this file alone reads the .npz of collect_demos.py", 2)
        try:
            return formats.read(source, LABELS)
        except ValueError as e:
            fail(str(e))
    try:
        with open(source, "rb") as f:
            npz = np.load(f, allow_pickle=False)  # an .npz: its arrays are read one at a time
            if not isinstance(npz, np.lib.npyio.NpzFile):
                fail(f"cannot read {source}: it holds one array, not the named arrays of an .npz data set")
            return {k: npz[k] for k in npz.files}
    except (OSError, ValueError, EOFError, KeyError, MemoryError, zipfile.BadZipFile, zlib.error) as e:
        fail(f"cannot read {source}: not a complete .npz data set ({type(e).__name__}: {str(e)[:200].splitlines()[0]})")


def recorded_env(data: dict, source) -> str | None:
    """The task id a data set records (env_id), checked to be a plain id (one line, exit 1, if not), or None."""
    if "env_id" not in data:
        return None
    env_id = data["env_id"]
    if not (np.ndim(env_id) == 0 and np.asarray(env_id).dtype.kind == "U"):
        fail(f"{source}: env_id must be one string, not {np.asarray(env_id).dtype} of shape {np.shape(env_id)}")
    try:
        check_env_id(str(env_id), f"{source} records the env id")
    except ValueError as e:
        fail(str(e))
    return str(env_id)


def check_demonstrations(data, env, source, data_env=None, extra=(), allow_env_mismatch=False, strict=False) -> dict:
    """The arrays checked against env's spaces, floats as float32; `extra` names per-trajectory keys a caller needs
    (the baselines), None where absent. A problem is one line and exit 1; doubtful data is a warning."""
    if missing := [k for k in DATA_KEYS if k not in data]:
        fail(f"{source} lacks {missing}; expected the collect_demos.py format")
    env_id, (obs, act, lengths) = env.spec.id, (data[k] for k in ("observations", "actions", "traj_lengths"))
    obs_dim, act_dim, N = env.observation_space.shape[0], env.action_space.shape[0], len(obs)
    if obs.shape != (N, obs_dim) or act.shape != (N, act_dim):
        fail(f"{source} has observations {obs.shape} and actions {act.shape}, but {env_id} needs (N, {obs_dim}) "
             f"and (N, {act_dim})" + (f" (the file was made for {data_env})" if data_env else ""))
    for k in ("rewards", "terminals", "timeouts"):
        if data[k].shape != (N,):
            fail(f"{source}: {k} has shape {data[k].shape}, expected ({N},)")
    if lengths.ndim != 1 or len(lengths) == 0:
        fail(f"{source} holds no trajectory (traj_lengths has shape {lengths.shape})")
    if not np.issubdtype(lengths.dtype, np.number) or not np.all(np.isfinite(lengths)) or np.any(lengths != np.round(lengths)):
        fail(f"{source}: traj_lengths must be whole numbers")
    lengths = data["traj_lengths"] = lengths.astype(np.int64)
    if (lengths < 1).any() or lengths.sum() != N:
        fail(f"{source}: traj_lengths sum to {lengths.sum()} (min {lengths.min()}), not N = {N} transitions of >= 1 step")
    for k in ("observations", "actions", "rewards"):
        if not (np.issubdtype(data[k].dtype, np.integer) or np.issubdtype(data[k].dtype, np.floating)):
            fail(f"{source}: {k} is not real-valued ({data[k].dtype})")
        with np.errstate(over="ignore"):
            data[k] = data[k].astype(np.float32, copy=False)  # what the networks see: checked after the cast
        if bad := int(np.size(data[k]) - np.isfinite(data[k]).sum()):
            fail(f"{source}: {k} holds {bad} values that are not finite in float32 (NaN, inf, or beyond +-3.4e38)")
    if N < 2:
        fail(f"{source} holds {N} transition: the observations' standard deviation needs at least 2")
    for k in extra:
        if k in data and data[k].shape != (len(lengths),):
            fail(f"{source}: {k} has shape {data[k].shape}, expected one value per trajectory ({len(lengths)},)")
    expert = data.get("expert_return")
    if expert is not None and not (np.shape(expert) == () and np.asarray(expert).dtype.kind in "fiu"):
        fail(f"{source}: expert_return must be one number, not {np.asarray(expert).dtype} of shape {np.shape(expert)}")
    if data_env and data_env != env_id and not allow_env_mismatch:
        fail(f"{source} was made for {data_env}, not {env_id}: pass --env {data_env}, or --allow-env-mismatch to "
             f"train on it anyway")
    warn = lambda line: print(f"warning: {line}", file=sys.stderr)  # noqa: E731  (doubtful data: the run goes on)
    if outliers := out_of_scale_rows(data["observations"]):
        line = (f"{source}: {outliers[0]} of {N} rows hold observations far out of scale in column(s) {outliers[1]}: "
                f"they set the standard deviation that standardises every row, squashing all other rows toward 0")
        if strict:
            fail(line + " (--strict)")
        warn(f"{line}; check the data (--strict refuses it)")
    low, high = env.action_space.low, env.action_space.high
    if far := float(np.mean(np.abs(data["actions"] - (high + low) / 2) > FAR_OUTSIDE * (high - low) / 2)):
        warn(f"{100 * far:.2f}% of the action entries in {source} lie more than {FAR_OUTSIDE:g}x the box's "
             f"half-width outside {env_id}'s action box: check the data's action scale")
    if data_env and data_env != env_id:
        warn(f"{source} was made for {data_env}, training on {env_id} (--allow-env-mismatch)")
    return {**{k: data[k] for k in DATA_KEYS}, **{k: data.get(k) for k in extra}, "out_of_scale": outliers,
            "expert_return": float(expert) if expert is not None and np.isfinite(expert) else None}


def out_of_scale_rows(obs: np.ndarray):
    """(rows, columns) where a few rows dominate a column's spread, else None: a column whose std is more than
    OUT_OF_SCALE times its std without its TAIL (0.1%) most extreme rows, that one not 0 (a column constant but for
    a few contacts is data). The shipped experts' data sets reach 621 (Humanoid's contact forces); a glitch of 1e6
    in 5 of 4132 rows of a unit column gives 3.5e4. The rows counted lie over 100 robust deviations out."""
    N = len(obs)
    k = max(1, int(np.ceil(TAIL * N)))
    if N <= k + 1:
        return None
    with np.errstate(over="ignore", invalid="ignore"), warnings.catch_warnings():  # near float32's limit: inf
        warnings.simplefilter("ignore", RuntimeWarning)  # a constant column has no rows left for the robust std
        dev = np.abs(obs - np.median(obs, axis=0))  # (N, obs_dim)
        cutoff = np.partition(dev, N - k, axis=0)[N - k]  # per column: the k-th largest deviation
        robust = np.nanstd(np.where(dev < cutoff, obs, np.nan), axis=0)
        trips = (robust > 0) & (obs.std(axis=0) > OUT_OF_SCALE * robust)
    if not trips.any():
        return None
    return int((dev[:, trips] > 100 * robust[trips]).any(axis=1).sum()), np.flatnonzero(trips).tolist()


def divergence_advice(data: dict) -> str:
    """What to try after a non-finite loss: the data when it has rows far out of scale, else the step size."""
    if data.get("out_of_scale"):
        return "the data set has observation rows far out of scale (the warning at the start): check the data"
    return "the last finite weights are kept; try a lower --lr"


def as_tensors(data: dict, device):
    """(observations (N, obs_dim), actions (N, act_dim), traj_id (N,): which trajectory each row belongs to)."""
    lengths = torch.as_tensor(data["traj_lengths"], device=device)
    traj_id = torch.repeat_interleave(torch.arange(len(lengths), device=device), lengths)
    return torch.as_tensor(data["observations"], device=device), torch.as_tensor(data["actions"], device=device), traj_id


# === The task and its evaluation: deterministic episodes, the same start states at every evaluation ===
def make_env(env_id: str, **kwargs):
    """gym.make of a flat continuous (Box) task, or one line and exit 2. -v4 (the paper's tables) gets one note
    instead of gymnasium's deprecation warning, MuJoCo's XML warning ('settotalmass') one note instead of one per env."""
    warnings.filterwarnings("ignore", message=r".*The environment \S+-v4 is out of date", category=DeprecationWarning)
    import mujoco  # gymnasium[mujoco]

    mujoco.set_mju_user_warning(lambda message: note(f"MuJoCo: {message.split(':')[0]} (harmless here: it concerns how "
                                                     "the task's XML is written, the compiled model is the task's own)"))
    if env_id.endswith("-v4"):
        note(f"{env_id} is the task version of the paper's tables (gymnasium would suggest -v5)")
    try:
        env = gym.make(env_id, **kwargs)
    except (gym.error.Error, ImportError) as e:
        fail(f"unknown environment {env_id!r} ({str(e).splitlines()[0]}); try one of {', '.join(ENVS)}", 2)
    box = gym.spaces.Box
    if not (isinstance(env.observation_space, box) and isinstance(env.action_space, box)
            and len(env.observation_space.shape) == 1 and len(env.action_space.shape) == 1):
        fail(f"--env {env_id} has observations {env.observation_space} and actions {env.action_space}; these methods "
             f"need flat continuous (Box) spaces, as the MuJoCo tasks have: try one of {', '.join(ENVS)}", 2)
    return env


_told = set()


def note(line: str):
    """A note on stderr, once per process."""
    if line not in _told:
        _told.add(line)
        print(f"note: {line}", file=sys.stderr)


def episode_limit(env_id: str, max_steps: int) -> int:
    """The task's own time limit (Reacher: 50), capped at max_steps (1000)."""
    limit = gym.spec(env_id).max_episode_steps
    return min(limit, max_steps) if limit else max_steps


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


# === The run folder: one writer, whole files after any kill, exact resume ===========================
PROGRESS = ["iteration", "samples", "return_mean", "return_std", "n_trajectories", "n_transitions",
            "denoiser_loss", "policy_loss", "wall_s"]  # one row per evaluation, every method
FILTER_LOG = ["iteration", "traj_index", "predicted_t", "kept", "applied"]  # one row per trajectory per filter pass
TMP_PREFIX, CHECKSUMS, LOCK = ".tmp-", "checksums.json", ".lock"
IN_USE = "is in use by process"  # the refusal's words, which the launcher looks for


def progress_row(iteration, samples, returns, n_traj, n_trans, d_loss, p_loss, wall_s) -> list:
    return [iteration, samples, f"{returns.mean():.2f}", f"{returns.std():.2f}", n_traj, n_trans, f"{d_loss:.5f}",
            f"{p_loss:.5f}", f"{wall_s:.1f}"]


def repo_path(path) -> str:
    """A path as runs record it: relative to the repository where it lies inside it (also behind a link)."""
    for p in (Path(os.path.abspath(path)), Path(path).resolve()):
        if p.is_relative_to(HERE):
            return str(p.relative_to(HERE))
    return str(path)


def recorded_argv(argv) -> list:
    """A command line as runs record it: paths repo-relative, a package's module (baselines/__main__.py) as -m."""
    argv = list(argv)
    if argv and argv[0].endswith(".py"):
        script = Path(repo_path(argv[0]))
        if not script.is_absolute() and len(script.parts) > 1:
            argv = ["-m", ".".join(script.with_suffix("").parts).removesuffix(".__main__"), *argv[1:]]
    return [repo_path(a) if os.path.isabs(a) else a for a in argv]


def git_commit() -> str:
    """HEAD of the repository this file lies in, "-dirty" with uncommitted changes; "unknown" outside one."""
    try:
        git = lambda *a: subprocess.run(["git", *a], cwd=HERE, capture_output=True, text=True, timeout=5)  # noqa: E731
        head, dirty = git("rev-parse", "HEAD"), git("status", "--porcelain", "--untracked-files=no").stdout.strip()
        return head.stdout.strip() + ("-dirty" if dirty else "") if head.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def strict_json(obj) -> str:
    """JSON with null for NaN/inf (json.dumps would write the invalid token NaN)."""
    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        return {k: clean(v) for k, v in x.items()} if isinstance(x, dict) else (
            [clean(v) for v in x] if isinstance(x, (list, tuple)) else x)
    return json.dumps(clean(obj), indent=1, allow_nan=False) + "\n"


def read_json(path):
    """The parsed file, or None if it is missing, truncated or not JSON."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def file_sha256(path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def dataset_sha256(source) -> str:
    """SHA-256 of a data set: its file, or for minari:<id> its files in the store (plumbing/formats.py)."""
    if str(source).startswith(MINARI):
        from plumbing import formats  # read_demonstrations has imported it already

        return formats.source_sha256(source)
    return file_sha256(source)


def atomic_write(path, write):
    """write(tmp) then rename: after a kill at any moment `path` is the old file or the new one, whole. The temporary
    name carries the writer's PID, so the next writer removes one left by a SIGKILL."""
    path = Path(path)
    tmp = path.with_name(f"{TMP_PREFIX}{os.getpid()}-{path.name}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path, text: str):
    atomic_write(path, lambda p: p.write_text(text))


def unverified(path) -> str | None:
    """Why a run file's bytes cannot be trusted (no record in checksums.json, or another SHA-256), or None."""
    recorded = (read_json(Path(path).parent / CHECKSUMS) or {}).get(Path(path).name)
    if not isinstance(recorded, list):
        return f"cannot verify {Path(path).name}: no SHA-256 recorded for it in {CHECKSUMS} (missing or unreadable)"
    return None if file_sha256(path) in recorded else f"{Path(path).name} does not match its SHA-256 in {CHECKSUMS}"


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # alive, another user's
    return True


def take_lock(out) -> int:
    """One writer per run folder: an exclusive flock on out/.lock for the life of the descriptor; a second process
    gets exit 2 with the live PID. Retried for half a second, so that the launcher's look (a shared lock taken and
    given back at once) is no writer."""
    try:
        fd = os.open(Path(out) / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        fail(f"cannot use --out {repo_path(out)}: {e.strerror or e}", 2)
    for _ in range(10):
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            time.sleep(0.05)
    else:
        text = os.pread(fd, 32, 0).decode(errors="replace").strip()
        os.close(fd)
        fail(f"{repo_path(out)} {IN_USE} {text or '(starting)'}: another run writes there; wait for it to end, "
             f"or choose another --out", 2)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


class RunFolder:
    """One run's folder, with one writer (the lock, until close). A finished run is never overwritten without
    --force, nor an unfinished run of another configuration; an unfinished run of the same one is resumed."""

    FILES = ("config.json", "progress.csv", "filter.csv", "summary.json", "eval.npz", "model.pt", "state.pt",
             "model.zip", "vecnormalize.pkl", CHECKSUMS)
    IGNORED = {"out", "device", "threads", "force", "allow_env_mismatch", "strict", "tensorboard"}  # keys that do
    # not change what a run computes

    def __init__(self, out, config: dict, force: bool = False):
        self.out, self.resume = Path(out), False
        try:
            self.out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            fail(f"cannot use --out {repo_path(self.out)}: {e.strerror or e}", 2)
        self.lock = take_lock(self.out)  # before anything is read or written
        try:
            self.open(config, force)
        except BaseException:
            self.close()
            raise

    def open(self, config: dict, force: bool):
        for tmp in self.out.glob(f"{TMP_PREFIX}*"):  # left by a SIGKILL mid-write; a live writer's stay
            pid = tmp.name[len(TMP_PREFIX):].split("-", 1)[0]
            if not (pid.isdigit() and pid_alive(int(pid))):
                tmp.unlink(missing_ok=True)
        exists = any((self.out / f).exists() for f in self.FILES)
        if exists and force:
            for f in self.FILES:
                (self.out / f).unlink(missing_ok=True)
        elif exists:
            status = (read_json(self.out / "summary.json") or {}).get("status")
            if status is not None and status != "interrupted":
                fail(f"{self.out} holds a run that ended with status {status!r}; pass --force to overwrite it "
                     f"or choose another --out", 2)
            diff = self.differences(read_json(self.out / "config.json"), config)
            if diff:
                fail(f"{self.out} holds an unfinished run of another configuration (differs in: {', '.join(diff)}); "
                     f"pass --force to start it over or choose another --out", 2)
            self.resume = (self.out / "state.pt").exists()
        if not self.resume:
            write_text(self.out / "config.json", strict_json(config))

    def close(self):
        """Give up the folder's lock: another process may write there now."""
        if self.lock is not None:
            os.close(self.lock)  # closing the descriptor drops the flock
        self.lock = None

    @classmethod
    def differences(cls, old, new) -> list:
        if old is None:
            return ["config.json (missing or unreadable)"]
        old = {RENAMED.get(k, k): v for k, v in old.items()}
        # the data set is the same when its SHA-256 is: the path it was spelled with (../d.npz) does not count
        keys = (set(old) | set(new)) - cls.IGNORED - {"argv", "git_commit", "device_used", "versions", "dataset"}
        return sorted(k for k in keys if json.dumps(old.get(k)) != json.dumps(new.get(k)))

    def save_torch(self, name, obj):
        """torch.save, atomically, once its SHA-256 is in checksums.json beside the hash of the file on disk now: the
        record always holds the file on disk, whatever kill comes between the two renames."""
        buf = io.BytesIO()
        torch.save(obj, buf)
        data, path = buf.getvalue(), self.out / name
        sums = read_json(self.out / CHECKSUMS) or {}
        sums[name] = [hashlib.sha256(data).hexdigest(), *([file_sha256(path)] if path.exists() else [])]
        write_text(self.out / CHECKSUMS, strict_json(sums))
        atomic_write(path, lambda p: p.write_bytes(data))

    def load_state(self):
        """The saved training state (tensors, numbers, strings, lists and dicts only: no code runs), or None with a
        warning when state.pt is unreadable, unverifiable or damaged: the run then starts over."""
        path = self.out / "state.pt"
        try:
            problem = unverified(path)
            if problem is None:
                return torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - any unreadable state: start over
            problem = f"{path.name} is unreadable ({type(e).__name__}: {str(e)[:120].splitlines()[0]})"
        print(f"warning: {problem}; starting {repo_path(self.out)} over", file=sys.stderr)
        return None

    def save(self, progress, returns: dict, model=None, state=None, filter_log=None, key="iterations"):
        """One evaluation's files, each whole: progress.csv, filter.csv, eval.npz ({key: returns}), model.pt (the
        weights to use) and, last, state.pt (what a resume needs). A full disk: one line, exit 1; the last save
        stays whole, so the rerun resumes from there."""
        try:
            write_text(self.out / "progress.csv", csv_text(PROGRESS, progress))
            if filter_log is not None:
                write_text(self.out / "filter.csv", csv_text(FILTER_LOG, filter_log))
            keys = sorted(returns)
            atomic_write(self.out / "eval.npz", lambda p: np.savez(p, **{key: np.array(keys, dtype=np.int64),
                                                                        "returns": np.stack([returns[k] for k in keys])}))
            if model is not None:
                self.save_torch("model.pt", model)
            if state is not None:
                self.save_torch("state.pt", state)
        except OSError as e:
            if e.errno != 28:  # ENOSPC
                raise
            fail(f"disk full while saving in {repo_path(self.out)}; the last save is whole: free space and rerun the "
                 f"same command to resume", 1)

    def write_json(self, name, obj):
        write_text(self.out / name, strict_json(obj))


def csv_text(header, rows) -> str:
    buf = io.StringIO(newline="")
    csv.writer(buf).writerows([header, *rows])
    return buf.getvalue()


class Interrupted(BaseException):
    """SIGINT or SIGTERM, raised in the main thread (a BaseException: no library's `except Exception` takes it)."""

    def __init__(self, signum):
        super().__init__(signal.Signals(signum).name)
        self.signum, self.exit_code = signum, 128 + signum


class StopSignals:
    """SIGINT and SIGTERM stop a run cleanly (exit 130 / 143), never inside `held()` (a save): there they wait."""

    def __init__(self):
        self.pending, self.depth, self.old, self.stopping = None, 0, {}, False

    def _handler(self, signum, frame):
        if self.stopping:
            return  # a second signal while the first one's stop is under way
        if self.depth:
            self.pending = signum  # raised when the save in progress is complete
        else:
            self.stopping = True
            raise Interrupted(signum)

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            self.old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc):
        for s, h in self.old.items():
            signal.signal(s, h)

    @contextmanager
    def held(self):
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
            if not self.depth and self.pending is not None and not self.stopping:
                signum, self.pending, self.stopping = self.pending, None, True
                raise Interrupted(signum)


def seed_everything(seed: int):
    """random, numpy and torch's global generators (torch's draws the initial weights)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def pick_device(device: str):
    return torch.device(("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device)


def run_config(args, device, **extra) -> dict:
    """config.json: every argument (paths repo-relative), the data set's SHA-256, argv, commit, versions."""
    sha = dataset_sha256(args.dataset)
    versions = {"torch": torch.__version__, "gymnasium": gym.__version__, "numpy": np.__version__}
    return {**asdict(args), "dataset": repo_path(args.dataset), "out": repo_path(args.out), "dataset_sha256": sha,
            "variant": args.variant, "argv": recorded_argv(sys.argv), "git_commit": git_commit(),
            "device_used": str(device), "versions": versions, **extra}


def summary(args, status: str, evals: dict, iteration: int, samples: int, wall_s: float, train_s: float, **extra):
    """summary.json's numbers (null where there is none yet); evals: {iteration: episode returns}."""
    its = sorted(evals)
    means = [float(np.mean(evals[i])) for i in its]
    best = int(np.argmax(means)) if its else None
    return {"status": status, "variant": args.variant, "env": args.env, "seed": args.seed,
            "final_return_mean": means[-1] if its else None,
            "final_return_std": float(np.std(evals[its[-1]])) if its else None,
            "best_return_mean": means[best] if its else None, "best_iteration": its[best] if its else None,
            "iterations": iteration, "samples": samples, "wall_s": wall_s,
            "train_iterations_per_s": iteration / train_s if train_s > 0 else None, **extra}


def closing_line(summary: dict, n_traj: int, expert_return: float | None, out) -> str:
    """How the run ended: final and best return, the expert's, the normalised score (final - random) / (expert -
    random) where results/random_returns.json is there, what is left of D, and where."""
    if summary.get("final_return_mean") is None:
        return f"{summary['status']} before the first evaluation; wrote {repo_path(out)}"
    final, best = summary["final_return_mean"], summary["best_return_mean"]
    random = ((read_json(HERE / "results" / "random_returns.json") or {}).get(summary["env"]) or {}).get("mean")
    line = (f"{summary['status']} at iteration {summary['iterations']} ({summary['samples']:.2e} samples): final return "
            f"{final:.1f} +- {summary['final_return_std']:.1f}, best {best:.1f} (iteration {summary['best_iteration']})")
    if expert_return is not None:
        line += f"; expert {expert_return:.1f}"
        if random is not None and expert_return != random:
            line += f", normalised {(final - random) / (expert_return - random):.3f}"
    left = summary.get("n_trajectories_final")
    return line + (f"; {left} of {n_traj} trajectories left" if left is not None else "") + f"; wrote {repo_path(out)}"


def open_tensorboard(logdir, resume: bool):
    """--tensorboard DIR: the repository's plumbing/tensorboard.py, imported only for the flag."""
    try:
        from plumbing.tensorboard import TensorBoard
    except ImportError:
        fail("--tensorboard needs plumbing/tensorboard.py of the repository (and the tensorboard package)", 2)
    try:
        return TensorBoard(logdir, PROGRESS, resume)
    except ImportError:
        fail("--tensorboard needs the tensorboard package (pip install -r requirements.txt)", 2)
    except (OSError, ValueError) as e:
        fail(f"--tensorboard {logdir}: {e}", 2)


# === One run of the command line, top to bottom =====================================================
def main(args: Args) -> dict:
    """Train and evaluate one run; write config.json, progress.csv, filter.csv, eval.npz, model.pt, state.pt (all
    atomically, at every evaluation) and summary.json. Resumes an unfinished run in --out. Exit 1 on divergence,
    130 / 143 on SIGINT / SIGTERM (the summary then tells the last save)."""
    env, data = open_data(args)  # 1. the data set and its task, checked before anything is written
    torch.set_num_threads(args.threads)
    seed_everything(args.seed)  # 2. seed: the initial weights below come from it
    device = pick_device(args.device)
    obs_all, act_all, traj_id = as_tensors(data, device)  # (N, obs_dim), (N, act_dim), (N,)
    obs_stats = (obs_all.mean(0), obs_all.std(0) + 1e-3) if args.normalize_obs else None  # as the BC baseline
    state = TrainState(args, obs_all.shape[1], act_all.shape[1], len(data["traj_lengths"]), len(obs_all), device, obs_stats)
    config = run_config(args, device)
    if args.tensorboard and Path(args.tensorboard).exists() and not Path(args.tensorboard).is_dir():
        fail(f"--tensorboard {args.tensorboard} is a file: it needs a folder (made if missing)", 2)
    with StopSignals() as signals:
        with signals.held():
            folder = RunFolder(args.out, config, args.force)
        try:
            try:
                if folder.resume and (saved := folder.load_state()) is not None:  # 3. or resume it
                    try:
                        state.load_state_dict(saved)
                    except (ValueError, KeyError, RuntimeError) as e:
                        fail(f"{repo_path(folder.out)}/state.pt: {str(e).splitlines()[0]}; pass --force to start over")
                    print(f"resuming {repo_path(folder.out)} from iteration {state.iteration}", file=sys.stderr)
                board = open_tensorboard(args.tensorboard, folder.resume) if args.tensorboard else None
                status = train_with_hooks(args, state, (obs_all, act_all, traj_id), data, folder, signals, board, device)
                code = int(status == "diverged")
            except Interrupted as stop:
                status, code = "interrupted", stop.exit_code
            if status == "interrupted":
                saved = folder.load_state() if (folder.out / "state.pt").exists() else None  # what is on disk
                print(f"\ninterrupted ({signal.Signals(code - 128).name}) at iteration {saved['iteration'] if saved else 0}"
                      f" (the last save): rerun the same command to resume; progress so far is in {folder.out}",
                      file=sys.stderr)
            else:
                saved = state.state_dict()
            with signals.held():  # 4. the summary
                result = {**summary_of(args, saved, status), "git_commit": config["git_commit"]}
                folder.write_json("summary.json", result)
        finally:
            folder.close()
    if status != "interrupted":
        print(closing_line(result, len(data["traj_lengths"]), data["expert_return"], folder.out))
    if code:
        raise SystemExit(code)
    return result


def train_with_hooks(args, state, tensors, data, folder, signals, board, device) -> str:
    """train() with a progress bar, evaluation episodes and saves as its hooks; its status."""
    eval_envs, bar = [], None

    def evaluate_and_print(state, policy):
        returns = evaluate(policy, eval_envs, device)
        n_traj, it = int(state.kept_traj.sum()), state.iteration
        bar.set_postfix(ret=f"{returns.mean():.0f}", trajs=n_traj, refresh=False)
        bar.write(f"iter {it:7d}  samples {it * args.batch_size:.2e}  return {returns.mean():8.1f} +- "
                  f"{returns.std():6.1f}  trajectories {n_traj}")
        return returns

    def save(state, with_state=True):
        model = {"denoiser": state.ema_denoiser.state_dict(), "policy": state.ema_policy.state_dict(),
                 "obs_dim": tensors[0].shape[1], "act_dim": tensors[1].shape[1], "args": asdict(args)}
        with signals.held():  # a signal now waits until every file is whole
            folder.save(state.progress, state.evals, model, state.state_dict() if with_state else None, state.filter_log)
            if board is not None:
                board.write(state.progress)

    advice = divergence_advice(data)  # the loop's one line is divergence: say what to try
    hooks = Hooks(evaluate=evaluate_and_print, save=save, tick=lambda: bar.update(1),
                  log=lambda line: bar.write(f"{line}; {advice}", file=sys.stderr))
    try:
        with signals.held():  # a signal waits: raised in MuJoCo's compiler callback it would abort the process
            bar = tqdm(total=args.iterations, initial=state.iteration, desc=f"{args.variant} {args.env}", unit="it",
                       mininterval=2, smoothing=0.02)
            eval_envs += make_eval_envs(args.env, args.eval_episodes, args.max_episode_steps)
        status = train(args, state, *tensors, hooks)
        if status == "diverged":
            save(state, with_state=False)  # the last finite weights and the log so far
        return status
    finally:
        if bar is not None:
            bar.close()
        for env in eval_envs:
            env.close()
        if board is not None:
            board.close()


def summary_of(args: Args, saved: dict | None, status: str) -> dict:
    """summary.json from a TrainState.state_dict() (None: nothing was saved yet)."""
    saved = saved or {"evals": {}, "iteration": 0, "wall_s": 0.0, "train_s": 0.0, "kept_traj": None}
    kept = None if saved["kept_traj"] is None else torch.nonzero(saved["kept_traj"]).flatten().tolist()
    evals = {it: np.asarray(r) for it, r in saved["evals"].items()}
    return summary(args, status, evals, saved["iteration"], saved["iteration"] * args.batch_size,
                   saved["wall_s"], saved["train_s"], n_trajectories_final=None if kept is None else len(kept),
                   kept_trajectories=kept, **({"spl_threshold": saved.get("spl_threshold")} if args.naive_spl else {}))


if __name__ == "__main__":
    main(parse_args())
