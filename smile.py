"""SMILE: Self-Motivated Imitation LEarning, in one file.

"Good Better Best: Self-Motivated Imitation Learning for noisy Demonstrations"
(ICLR 2024 submission, arXiv 2310.15815). SMILE learns a policy from demonstrations of mixed
expertise. A diffusion model over *policies* (Sec. 3.1) learns the noise that turns a good policy
into a worse one; a one-step generator pi_phi is trained from it (Sec. 3.2); and every 2500
iterations the diffusion model tells, per demonstration, how many diffusion steps it lies above
the current policy, and the demonstrations that are not better than the policy are dropped
(Sec. 3.3). No labels of expertise are used.

    python smile.py --env HalfCheetah-v4                   # SMILE, paper defaults (Alg. 1)
    python smile.py --env HalfCheetah-v4 --no-filter       # ablation: SMILE w/o filtering
    python smile.py --env Hopper-v4 --naive-spl --seed 1   # ablation: naive self-paced learning

Map of this file to the paper (the method, top to bottom; it does no I/O):
    Args ........................ Appendix "Hyperparameters"
    diffusion_schedule, q_sample  Eq. 6-7  (beta_t, sigma_t = sqrt(sum_k<=t beta_k^2), a_t = a_0 + sigma_t eps)
    Denoiser, denoiser_loss ..... Eq. 8    (eps_theta(s, a_t, t))
    draw_t_eps .................. Alg. 1   (t ~ U{1..T}, eps ~ N(0, I))
    Policy, one_shot_estimate,
    posterior_mean, policy_loss . Eq. 9-10 (one-step generator pi_phi)
    ema_step .................... Alg. 1   (EMA copies, used for evaluation and filtering)
    conditioned_q ............... Eq. 13, Prop. 3.3-3.4
    predicted_steps ............. Sec. 3.3 t(tau)
    self_motivated_filter ....... Alg. 2   (keep t(tau) > 1; below the minimum of 10: stop)
    naive_spl_filter ............ Appendix "Comparison to Naive Self-Paced Learning"
    reverse_sample .............. Appendix "Comparison to Naive Reverse Process"
    TrainState .................. everything Alg. 1 updates (runs resume from it exactly)
    update_denoiser, update_policy  Alg. 1 (10 passes of Eq. 8 and one Adam step; one pass of Eq. 10)
    self_motivated_step, naive_spl_step  one filter pass on D (Alg. 2, or the naive SPL ablation)
    Hooks, train ................ Alg. 1   (the loop; evaluation and saving are hooks)
Below the method: main, run, load_run: the command line, the run folder and evaluation (plumbing/).
"""

from __future__ import annotations

import copy
import math
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn as nn

from plumbing import ROOT, demos, evaluation, flags, rundir
from plumbing.flags import arg


# === Hyperparameters (the paper's defaults; every field cites its source) ===========================
@dataclass
class Args:
    env: str | None = arg(None, "gymnasium MuJoCo task id, -v4 (the paper's) or -v5 (default: the one the data set "
                          "records, else HalfCheetah-v4)")
    dataset: str | None = arg(None, "demonstrations: an .npz (default data/<env>/noise.npz, made if missing), "
                              "minari:<dataset_id> (local Minari store) or a D4RL-layout .hdf5")
    seed: int = arg(0, "random seed (torch, numpy, data sampling, eval start noise)", ">=0")
    out: str | None = arg(None, "run folder (default runs/<env>/<variant>/seed<k>)")
    force: bool = arg(False, "overwrite a finished run, or an unfinished one of another configuration, in --out")
    device: str = arg("auto", "'auto' (cuda if available, else cpu), 'cpu' or 'cuda'")
    threads: int = arg(1, "torch CPU threads (two 1-thread runs beat one 2-thread run)", ">=1")
    allow_env_mismatch: bool = arg(False, "train on a data set that records another env id than --env")
    strict: bool = arg(False, "refuse a data set with observation rows far out of scale (else a warning)")
    tensorboard: str | None = arg(None, "also write progress.csv's scalars (return, losses, trajectories left) as "
                                  "TensorBoard events to this folder")
    # variants (the paper's ablations)
    filter: bool = arg(True, "self-motivated filtering; --no-filter is the ablation SMILE w/o filtering (Sec. 4.1)")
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
    zero_sigma: bool = arg(True, "add the candidate t'=0 with sigma_0 = 0 (Sec. 3.3)")
    min_trajectories: int = arg(10, "stop filtering when fewer would remain (Sec. 4.3: 10)", ">=1")
    freeze_denoiser: bool = arg(True, "stop training eps_theta once filtering stops (authors' paper-era code)")
    # evaluation
    eval_every: int = arg(2500, "iterations between evaluations, each followed by a save of the training state (authors: 2500)", ">=1")
    eval_episodes: int = arg(10, "deterministic episodes per evaluation, run in parallel", ">=1")
    max_episode_steps: int = arg(1000, "episode length limit of evaluation (capped by the task's own limit)", ">=1")

    def __post_init__(self):
        flags.check_ranges(self)
        if sum([not self.filter, self.naive_reverse, self.naive_spl]) > 1:
            raise ValueError("choose at most one of --no-filter, --naive-reverse, --naive-spl")
        if not (self.beta_start <= self.beta_end and self.filter_threshold <= self.T):
            raise ValueError(f"need --beta-start <= --beta-end and --filter-threshold <= T (= {self.T})")
        self.env = flags.env_or_datasets(self.env, self.dataset)
        flags.check_env_id(self.env)
        flags.check_device(self.device)
        self.variant = ("smile_no_filter" if not self.filter else "naive_reverse" if self.naive_reverse
                        else "naive_spl" if self.naive_spl else "smile")
        self.iterations = self.iterations or int(math.ceil(self.num_samples / self.batch_size))  # Alg. 1: step*B < 2e7
        self.dataset = self.dataset or str(ROOT / "data" / self.env / "noise.npz")
        self.out = self.out or str(ROOT / "runs" / self.env / self.variant / f"seed{self.seed}")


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


def denoiser_loss(denoiser, obs, act_0, t, eps, sigmas, kind="l1"):
    """Eq. 8: E ||eps - eps_theta(s, a_t, t)||, a_t = a_0 + sigma_t eps (Eq. 7). L1 by default (App.).
    Rows may hold several passes over the same batch: the mean over passes*B rows equals the average
    of the per-pass means, so one fused pass has the gradient of the accumulated passes (Alg. 1)."""
    act_t = q_sample(act_0, sigmas[t, None], eps)  # Eq. 7, (B, act_dim)
    err = eps - denoiser(obs, act_t, t)  # Eq. 8
    return err.abs().mean() if kind == "l1" else err.pow(2).sum(-1).mean()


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


def predicted_steps(Q, traj_id, n_traj, zero_sigma=True):
    """t(tau) = argmax_t' (1/|tau|) sum_i Q_t'(a_i | a^pi, s_i) (Sec. 3.3), one value per trajectory."""
    Q_sum = torch.zeros(n_traj, Q.shape[1], device=Q.device).index_add_(0, traj_id, Q)
    count = torch.bincount(traj_id, minlength=n_traj).clamp(min=1)[:, None]
    Q_traj = Q_sum / count  # (n_traj, T+1)
    if zero_sigma:
        return Q_traj.argmax(1)  # t(tau)
    return Q_traj[:, 1:].argmax(1) + 1  # t(tau) without the sigma_0 candidate (authors' default)


def self_motivated_filter(denoiser, policy, obs, act, traj_id, kept_traj, sigmas, threshold: int = 1,
                          min_trajectories: int = 10, zero_sigma: bool = True):
    """Alg. 2 with the EMA models: score every trajectory of the current data set D by t(tau), keep
    those with t(tau) > threshold (App.: drop when t(tau) <= 1). If fewer than min_trajectories (10)
    would remain, D stays as it is and `stop` is set: filtering ends for good (Sec. 4.3).
    Returns (t_tau, new D, stop)."""
    rows = kept_traj[traj_id]  # the samples of D
    act_pi = policy(obs[rows])  # a^{pi_phi}(s), deterministic (Alg. 2; the EMA policy needs no gradient)
    Q = conditioned_q(denoiser, obs[rows], act[rows], act_pi, sigmas)  # Eq. 13: Q_t'(a | a^pi, s)
    t_tau = predicted_steps(Q, traj_id[rows], len(kept_traj), zero_sigma)  # t(tau), (n_traj,)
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
        self.gen_eval = torch.Generator(device=device)  # naive reverse's a_T, reseeded at each evaluation
        self.iteration, self.filtering, self.train_denoiser = 0, args.filter, True
        self.spl_threshold = args.spl_threshold if args.spl_rule == "fixed" else None  # 'median': set at the first pass
        self.kept_traj = torch.ones(n_traj, dtype=torch.bool, device=device)  # D: trajectories
        self.kept_rows = torch.ones(n_rows, dtype=torch.bool, device=device)  # D: samples (naive SPL)
        self.progress, self.filter_log, self.evals = [], [], {}  # rows of progress.csv / filter.csv; returns
        self.losses, self.loss_mean, self.train_s, self.wall_s = [], (float("nan"), float("nan")), 0.0, 0.0

    def state_dict(self) -> dict:
        """Every attribute: networks, EMA copies and optimisers by their state_dict, generators by their state."""
        pack = lambda v: v.get_state() if isinstance(v, torch.Generator) else (  # noqa: E731
            v.state_dict() if hasattr(v, "state_dict") else v.cpu() if isinstance(v, torch.Tensor) else v)
        return {k: pack(v) for k, v in vars(self).items()}

    def load_state_dict(self, saved: dict):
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
        return lambda obs: reverse_sample(state.ema_denoiser, obs, state.betas, state.sigmas, state.gen_eval)
    return state.ema_policy


# === Alg. 1's steps =================================================================================
def step_if_finite(opt, loss):
    """Backward and one Adam step, unless the loss is NaN/inf (the run then stops as diverged)."""
    if torch.isfinite(loss):
        loss.backward()
        opt.step()
    return loss.detach()


def update_denoiser(state: TrainState, obs, act_0, passes: int = 10, kind: str = "l1"):
    """Alg. 1: `passes` passes of Eq. 8 on the batch, accumulated, then one Adam step. The passes are fused into
    one forward over passes x batch rows (same gradient: see denoiser_loss). Returns the loss; a non-finite loss
    is returned without a step."""
    state.opt_denoiser.zero_grad(set_to_none=True)
    t, eps = draw_t_eps(passes * len(obs), act_0.shape[1], len(state.sigmas) - 1, state.gen, act_0.device)
    loss = denoiser_loss(state.denoiser, obs.repeat(passes, 1), act_0.repeat(passes, 1), t, eps, state.sigmas, kind)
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


def self_motivated_step(state: TrainState, act_fn, obs_all, act_all, traj_id, args: Args):
    """One filter pass of SMILE (Alg. 2) on D, logged per trajectory of D. When it stops filtering (Sec. 4.3),
    eps_theta and its EMA copy freeze (the authors' paper-era code; --no-freeze-denoiser keeps them training)."""
    before = torch.nonzero(state.kept_traj).flatten().tolist()
    t_tau, kept, stop = self_motivated_filter(state.ema_denoiser, act_fn, obs_all, act_all, traj_id, state.kept_traj,
                                              state.sigmas, args.filter_threshold, args.min_trajectories, args.zero_sigma)
    state.filter_log += [[state.iteration, k, int(t_tau[k]), int(bool(kept[k])), int(not stop)] for k in before]
    state.kept_traj.copy_(kept)
    if stop:
        state.filtering, state.train_denoiser = False, not args.freeze_denoiser


def naive_spl_step(state: TrainState, act_fn, obs_all, act_all, traj_id, args: Args):
    """One pass of naive SPL (App.): drop the samples the policy already fits; a trajectory stays in D while one
    of its samples does, and an empty D ends the run. --spl-rule median fixes the threshold at the first pass."""
    before = torch.nonzero(state.kept_traj).flatten().tolist()
    if state.spl_threshold is None:  # --spl-rule median: the median loss over D (still whole) at the first pass
        state.spl_threshold = float(spl_loss(act_fn, obs_all, act_all).median())
    state.kept_rows = naive_spl_filter(act_fn, obs_all, act_all, state.kept_rows, state.spl_threshold)
    alive = torch.bincount(traj_id[state.kept_rows], minlength=len(state.kept_traj)) > 0
    state.filter_log += [[state.iteration, k, "", int(bool(alive[k])), 1] for k in before]
    state.kept_traj.copy_(alive)
    state.filtering = bool(state.kept_rows.any())


# === Alg. 1: the loop ===============================================================================
@dataclass
class Hooks:
    """What train() calls out to. Each may read the TrainState; none changes it.
        evaluate(state, act_fn) -> np.ndarray  returns of deterministic episodes of act_fn (the acting policy)
        save(state)     persist the whole state: after each evaluation and the filter pass of the same iteration
        step()          one iteration is done (a progress bar)
        log(line)       a line for the user (divergence)
    The defaults do nothing (an evaluation returns NaN), for tests and notebooks."""
    evaluate: Callable = lambda state, act_fn: np.full(1, np.nan)
    save: Callable = lambda state: None
    step: Callable = lambda: None
    log: Callable = lambda line: None


def record_evaluation(state: TrainState, hooks: Hooks, act_fn, args: Args, traj_id, clock: float):
    """Not in Alg. 1: one point of the learning curve, the acting policy's return, kept in the state's logs."""
    state.gen_eval.manual_seed(args.seed + evaluation.EVAL_SEED)  # naive reverse: the same a_T at every evaluation
    returns = hooks.evaluate(state, act_fn)
    it, state.wall_s = state.iteration, time.time() - clock
    state.evals[it] = returns
    if state.losses:
        state.loss_mean, state.losses = tuple(np.mean(state.losses, 0)), []
    state.progress.append(rundir.progress_row(it, it * args.batch_size, returns, int(state.kept_traj.sum()),
                                              len(samples_of_d(state, traj_id)), *state.loss_mean, state.wall_s))


def train(args: Args, state: TrainState, obs_all, act_all, traj_id, hooks: Hooks = Hooks()) -> str:
    """Alg. 1 from state.iteration on, over the demonstrations obs_all, act_all (N rows, traj_id: each row's
    trajectory). Returns the status the run ends with: finished, diverged, or stopped (naive SPL emptied D)."""
    act_fn = acting_policy(state, args.naive_reverse)
    filter_step = naive_spl_step if args.naive_spl else self_motivated_step  # chosen once: Alg. 2, or the ablation
    clock = time.time() - state.wall_s  # wall time counts every segment of a resumed run
    if not state.evals:  # not in Alg. 1: the untrained policy's return, the curve's first point
        record_evaluation(state, hooks, act_fn, args, traj_id, clock)
        hooks.save(state)
    rows = samples_of_d(state, traj_id)
    while state.iteration < args.iterations:  # Alg. 1: while step * batch_size < 2e7
        if len(rows) == 0:  # only naive SPL empties D
            if state.iteration not in state.evals:
                record_evaluation(state, hooks, act_fn, args, traj_id, clock)
                hooks.save(state)
            return "stopped: naive SPL dropped every sample"
        t_iter = time.perf_counter()
        batch = rows.index_select(0, torch.randint(len(rows), (args.batch_size,), generator=state.gen, device=rows.device))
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
        hooks.step()
        evaluated = it % args.eval_every == 0 or it == args.iterations
        if evaluated:
            record_evaluation(state, hooks, act_fn, args, traj_id, clock)
        if state.filtering and it % args.filter_every == 0 and it < args.iterations:  # Alg. 1: filter every 2500
            filter_step(state, act_fn, obs_all, act_all, traj_id, args)  # Alg. 2
            rows = samples_of_d(state, traj_id)
        if evaluated:
            hooks.save(state)
    return "finished"


# === Plumbing: one run from the command line (folders, data, evaluation and files live in plumbing/) ===
def main(args: Args) -> dict:
    """Train and evaluate one run; write config.json, progress.csv, filter.csv, eval.npz, model.pt, state.pt
    (all atomically, at every evaluation) and summary.json. Resumes an unfinished run in --out."""
    import collect_demos

    collect_demos.make_default_dataset(args.dataset, args.env)  # before anything is seeded: see its docstring
    return rundir.launch(args, args.variant, run, lambda saved, status: summary_of(args, saved, status))


def summary_of(args: Args, saved: dict | None, status: str) -> dict:
    """summary.json from a TrainState.state_dict() (None: nothing was saved yet)."""
    saved = saved or {"evals": {}, "iteration": 0, "wall_s": 0.0, "train_s": 0.0, "kept_traj": None}
    kept = None if saved["kept_traj"] is None else torch.nonzero(saved["kept_traj"]).flatten().tolist()
    return rundir.summary(args, args.variant, status, saved["evals"], saved["iteration"], saved["iteration"] * args.batch_size,
                          saved["wall_s"], saved["train_s"], n_trajectories_final=None if kept is None else len(kept),
                          kept_trajectories=kept, **({"spl_threshold": saved.get("spl_threshold")} if args.naive_spl else {}))


def run(args: Args, folder, signals, env, data, device) -> tuple:
    """Build (or resume) the TrainState and train it, with evaluation and saves as hooks; returns (status, state_dict)."""
    from tqdm import tqdm

    obs_all, act_all, traj_id = demos.as_tensors(data, device)  # (N, obs_dim), (N, act_dim), (N,)
    obs_stats = (obs_all.mean(0), obs_all.std(0) + 1e-3) if args.normalize_obs else None  # as the BC baseline
    state = TrainState(args, obs_all.shape[1], act_all.shape[1], len(data["traj_lengths"]), len(obs_all), device, obs_stats)
    if folder.resume and (saved := folder.load_state()) is not None:
        state.load_state_dict(saved)
        print(f"resuming {rundir.repo_path(folder.out)} from iteration {state.iteration}", file=sys.stderr)
    eval_env = evaluation.make_eval_env(args.env, args.eval_episodes, args.max_episode_steps)
    bar = tqdm(total=args.iterations, initial=state.iteration, desc=f"{args.variant} {args.env}", unit="it",
               mininterval=2, smoothing=0.02)

    def evaluate(state, act_fn):
        returns = evaluation.evaluate(evaluation.Actor(act_fn, env.action_space, device), eval_env)
        n_traj, it = int(state.kept_traj.sum()), state.iteration
        bar.set_postfix(ret=f"{returns.mean():.0f}", trajs=n_traj, refresh=False)
        bar.write(f"iter {it:7d}  samples {it * args.batch_size:.2e}  return {returns.mean():8.1f} +- "
                  f"{returns.std():6.1f}  trajectories {n_traj}")
        return returns

    def save(state, with_state=True):
        model = {"denoiser": state.ema_denoiser.state_dict(), "policy": state.ema_policy.state_dict(),
                 "obs_dim": obs_all.shape[1], "act_dim": act_all.shape[1], "args": asdict(args)}
        with signals.held():  # a signal now waits until every file is whole
            folder.save(state.progress, state.evals, model, state.state_dict() if with_state else None, state.filter_log)

    advice = demos.divergence_advice(data)  # the loop's one line is divergence: say what to try
    hooks = Hooks(evaluate=evaluate, save=save, step=lambda: bar.update(1),
                  log=lambda line: bar.write(f"{line}; {advice}", file=sys.stderr))
    try:
        status = train(args, state, obs_all, act_all, traj_id, hooks)
        if status == "diverged":
            save(state, with_state=False)  # the last finite weights and the log so far
    finally:
        bar.close()
        eval_env.close()
    return status, state.state_dict()


def load_run(run_dir, device="cpu", allow_unfinished: bool = False) -> tuple:
    """(args, eps_theta, pi_phi) from a run's model.pt (the EMA weights) on `device`, wherever they were saved;
    flags a newer version dropped are ignored. A run whose summary.json does not say it ended well (finished, or
    stopped by naive SPL) is refused with its status, unless allow_unfinished: its weights may be NaN (diverged)
    or those of an earlier evaluation."""
    summary = rundir.read_json(Path(run_dir) / "summary.json") or {}
    status = summary.get("status", "no summary.json")
    if not (allow_unfinished or status.startswith(("finished", "stopped"))):
        raise ValueError(f"{run_dir}: the run's status is {status!r}, not finished; load_run(..., allow_unfinished=True) "
                         f"loads its last saved weights anyway")
    if not rundir.matches_checksum(Path(run_dir) / "model.pt"):
        raise ValueError(f"{run_dir}/model.pt does not match its SHA-256 in {rundir.CHECKSUMS}: the file is damaged")
    w = torch.load(Path(run_dir) / "model.pt", map_location=device)
    args = Args(**{k: v for k, v in w["args"].items() if k in {f.name for f in fields(Args)} and k != "device"})
    args.normalize_obs = "obs_mean" in w["policy"]  # from the weights: runs saved before the flag existed are raw
    stats = (torch.zeros(w["obs_dim"]), torch.ones(w["obs_dim"])) if args.normalize_obs else None  # overwritten below
    denoiser = Denoiser(w["obs_dim"], w["act_dim"], args.T, args.hidden, stats, args.activation)
    policy = Policy(w["obs_dim"], w["act_dim"], args.hidden, stats)
    denoiser.load_state_dict(w["denoiser"]), policy.load_state_dict(w["policy"])
    return args, denoiser, policy


def parse_args(argv=None) -> Args:
    return flags.parse_args(argv, Args, __doc__.split("\n\n")[1])


if __name__ == "__main__":
    main(parse_args())
