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

Map of this file to the paper:
    Args ........................ Appendix "Hyperparameters"
    diffusion_schedule .......... Eq. 6-7  (beta_t, sigma_t = sqrt(sum_k<=t beta_k^2))
    Denoiser, denoiser_loss ..... Eq. 8    (eps_theta(s, a_t, t))
    Policy, policy_loss ......... Eq. 9-10 (one-step generator pi_phi)
    conditioned_q ............... Eq. 13, Prop. 3.3-3.4
    predicted_steps, filter_trajectories  Sec. 3.3 t(tau), Alg. 2
    reverse_sample .............. Appendix "Comparison to Naive Reverse Process"
    spl_step .................... Appendix "Comparison to Naive Self-Paced Learning"
    main ........................ Alg. 1 (train loop, evaluation, logging)
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

ROOT = Path(__file__).resolve().parent
EVAL_SEED = 100_000  # evaluation episodes start here; demonstrations use 10_000+ (collect_demos.py)


# ---------------------------------------------------------------------------------------------
# Hyperparameters (the paper's defaults; every field cites its source)
# ---------------------------------------------------------------------------------------------
def arg(default, help):
    return field(default=default, metadata={"help": help})


@dataclass
class Args:
    env: str = arg("HalfCheetah-v4", "gymnasium MuJoCo task id")
    dataset: str | None = arg(None, "demonstrations .npz (default data/<env>/noise.npz, made if missing)")
    seed: int = arg(0, "random seed (torch, numpy, data sampling, eval start noise)")
    out: str | None = arg(None, "run folder (default runs/<env>/<variant>/seed<k>)")
    device: str = arg("auto", "'auto' (cuda if available, else cpu), 'cpu' or 'cuda'")
    threads: int = arg(1, "torch CPU threads (two 1-thread runs beat one 2-thread run)")
    # variants (the paper's ablations)
    filter: bool = arg(True, "self-motivated filtering; --no-filter is the ablation SMILE w/o filtering (Sec. 4.1)")
    naive_reverse: bool = arg(False, "act by T-step denoising with eps_theta instead of pi_phi (App., Fig. 4)")
    naive_spl: bool = arg(False, "naive self-paced learning: drop samples with loss below --spl-threshold (Tab. 2)")
    spl_threshold: float = arg(0.01, "naive SPL: per-dimension MSE ||pi(s)-a||^2/|A| under which a sample is dropped (ours)")
    # policy-wise diffusion (Sec. 3.1, Appendix "Hyperparameters")
    T: int = arg(10, "T, number of diffusion steps (App.: 10)")
    beta_start: float = arg(0.05, "beta_1 (App.: linear from 0.05)")
    beta_end: float = arg(0.6, "beta_T (App.: to 0.6)")
    authors_betas: bool = arg(False, "use the authors' arange(0.05, 0.6, 0.055): beta_T = 0.545 (note Sec. 2)")
    denoiser_loss: str = arg("l1", "'l1' (App.: 'l1-norm performs better') or 'l2' (Eq. 8)")
    hidden: int = arg(128, "hidden width of eps_theta and pi_phi (authors' code)")
    # one-step generator (Sec. 3.2)
    posterior_weight: bool = arg(False, "weight Eq. 10 by (beta_t^2/sigma_t^2)^2, the literal posterior-mean MSE")
    # optimisation (App. "Hyperparameters", Alg. 1)
    batch_size: int = arg(128, "state-action pairs per iteration (App.: 128)")
    lr: float = arg(1e-3, "Adam learning rate of eps_theta and pi_phi (App.: 1e-3)")
    denoiser_passes: int = arg(10, "loss passes of eps_theta per iteration, accumulated then one step (App., Alg. 1)")
    fused_passes: bool = arg(True, "fused passes (one batch of passes*batch rows, time path per step, fused Adam);"
                             " --no-fused-passes is the straightforward reference loop (same gradient)")
    ema_decay: float = arg(0.995, "EMA decay of both networks (App.; authors' 0.995)")
    ema_every: int = arg(10, "iterations between EMA updates (Alg. 1, update_ema_every; authors' 10)")
    ema_start: int = arg(1000, "before this iteration the EMA copy is reset to the live weights (authors)")
    num_samples: float = arg(2e7, "budget in samples = iterations x batch_size (Alg. 1: 2e7)")
    iterations: int | None = arg(None, "iterations (overrides --num-samples)")
    # self-motivated filtering (Sec. 3.3, Alg. 2)
    filter_every: int = arg(2500, "iterations between filter passes (Sec. 4.3: 2500)")
    filter_threshold: int = arg(1, "drop a trajectory when its predicted step t(tau) <= this (App.: 1)")
    zero_sigma: bool = arg(True, "add the candidate t'=0 with sigma_0 = 0 (Sec. 3.3)")
    min_trajectories: int = arg(10, "stop filtering when fewer would remain (Sec. 4.3: 10)")
    freeze_denoiser: bool = arg(True, "stop training eps_theta once filtering stops (authors' paper-era code)")
    # evaluation
    eval_every: int = arg(2500, "iterations between evaluations (authors: 2500)")
    eval_episodes: int = arg(10, "deterministic episodes per evaluation, run in parallel")
    max_episode_steps: int = arg(1000, "episode length limit of evaluation (capped by the task's own limit)")

    def __post_init__(self):
        if sum([not self.filter, self.naive_reverse, self.naive_spl]) > 1:
            raise ValueError("choose at most one of --no-filter, --naive-reverse, --naive-spl")
        self.variant = ("smile_no_filter" if not self.filter else "naive_reverse" if self.naive_reverse
                        else "naive_spl" if self.naive_spl else "smile")
        if self.iterations is None:
            self.iterations = int(math.ceil(self.num_samples / self.batch_size))  # Alg. 1: step*B < 2e7
        for name in ("T", "batch_size", "denoiser_passes", "ema_every", "filter_every", "eval_every",
                     "eval_episodes", "iterations", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be positive")
        if self.denoiser_loss not in ("l1", "l2"):
            raise ValueError("--denoiser-loss must be 'l1' or 'l2'")
        if self.dataset is None:
            self.dataset = str(ROOT / "data" / self.env / "noise.npz")
        if self.out is None:
            self.out = str(ROOT / "runs" / self.env / self.variant / f"seed{self.seed}")


def parse_args(argv=None, cls=Args, description=__doc__.split("\n\n")[1]):
    """argparse built from the dataclass `cls`: one flag per field, booleans as --flag/--no-flag."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in fields(cls):
        flag, kw = "--" + f.name.replace("_", "-"), {"help": f.metadata["help"], "default": f.default}
        if f.type == "bool":
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
        else:
            typ = {"int": int, "float": float, "str": str}[f.type.split(" ")[0]]
            parser.add_argument(flag, type=typ, **kw)
    try:
        return cls(**vars(parser.parse_args(argv)))
    except ValueError as e:
        parser.error(str(e))


# ---------------------------------------------------------------------------------------------
# Utilities and data
# ---------------------------------------------------------------------------------------------
def seed_everything(seed: int):
    import random

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def make_env(env_id: str, **kwargs):
    import gymnasium as gym

    try:
        return gym.make(env_id, **kwargs)
    except gym.error.Error as e:
        raise SystemExit(f"error: unknown environment {env_id!r} ({e})") from None


DATA_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts", "traj_lengths")


def load_dataset(args: Args, env, extra=()) -> dict:
    """Read the .npz (format in collect_demos.py) and check it against the env's spaces.
    SMILE reads only states, actions and trajectory boundaries: never traj_returns or traj_noise.
    `extra` names further keys a caller needs (the baselines), loaded if present (None if not)."""
    path = Path(args.dataset)
    default = Path(ROOT / "data" / args.env / "noise.npz")
    if not path.exists() and path == default and (ROOT / "experts" / args.env / "expert.pt").exists():
        print(f"{path} is missing: making it with the shipped expert (collect_demos.py --env {args.env})")
        import collect_demos

        collect_demos.collect(collect_demos.parse_args(["--env", args.env]))
    if not path.exists():
        raise SystemExit(f"error: no data set at {path}. Make one with:\n"
                         f"    python collect_demos.py --env {args.env}   (or pass --dataset PATH)")
    with np.load(path, allow_pickle=False) as f:
        missing = [k for k in DATA_KEYS if k not in f]
        if missing:
            raise SystemExit(f"error: {path} lacks {missing}; expected the collect_demos.py format")
        data = {k: f[k] for k in DATA_KEYS}
        data.update({k: f[k] if k in f else None for k in extra})
        data_env = str(f["env_id"]) if "env_id" in f else None
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    N = len(data["observations"])
    if data["observations"].shape != (N, obs_dim) or data["actions"].shape != (N, act_dim):
        raise SystemExit(f"error: {path} has observations {data['observations'].shape} and actions "
                         f"{data['actions'].shape}, but {args.env} needs (N, {obs_dim}) and (N, {act_dim})"
                         + (f" (the file was made for {data_env})" if data_env else ""))
    if data["traj_lengths"].sum() != N or (data["traj_lengths"] < 1).any():
        raise SystemExit(f"error: {path}: traj_lengths sum to {data['traj_lengths'].sum()}, not N = {N}")
    if data_env and data_env != args.env:
        print(f"warning: {path} was made for {data_env}, training on {args.env}")
    return data


# ---------------------------------------------------------------------------------------------
# Policy-wise diffusion (Sec. 3.1)
# ---------------------------------------------------------------------------------------------
def diffusion_schedule(args: Args):
    """beta_1..beta_T linear (App.), sigma_t = sqrt(sum_{k<=t} beta_k^2) (Eq. 7), index 0 is sigma_0 = 0."""
    if args.authors_betas:  # NOTE: the authors' arange excludes the end point: beta_T = 0.545, not 0.6
        step = (args.beta_end - args.beta_start) / args.T
        betas = torch.arange(args.beta_start, args.beta_end, step, dtype=torch.float64)[: args.T]
    else:
        betas = torch.linspace(args.beta_start, args.beta_end, args.T, dtype=torch.float64)
    betas = torch.cat([torch.zeros(1, dtype=torch.float64), betas])  # (T+1,), beta_0 unused
    sigmas = torch.sqrt(torch.cumsum(betas**2, 0))  # (T+1,), Eq. 7; sigma_0 = 0
    return betas.float(), sigmas.float()


def q_sample(act_0, sigma_t, eps):
    """a_t = a_0 + sigma_t * eps,  eps ~ N(0, I): the closed form of Eq. 6 (Eq. 7)."""
    return act_0 + sigma_t * eps


# ---------------------------------------------------------------------------------------------
# Models: denoiser eps_theta(s, a_t, t) (Eq. 8) and one-step generator pi_phi(a|s) (Sec. 3.2)
# ---------------------------------------------------------------------------------------------
class Denoiser(nn.Module):
    """eps_theta(s, a_t, t): MLP on [s, a_t] with a sinusoidal embedding of t added before each
    block, LayerNorm in blocks 1-2, GELU (the authors' paper-era architecture).
    The time path depends on t alone, and t takes T+1 values: it is computed once per forward for
    the whole table of steps and indexed, instead of once per row."""

    def __init__(self, obs_dim: int, act_dim: int, T: int, hidden: int = 128):
        super().__init__()
        in_dim, half = obs_dim + act_dim, (obs_dim + act_dim) // 2
        freqs = torch.exp(-torch.arange(half) * math.log(10000) / max(half - 1, 1))
        steps = torch.arange(T + 1, dtype=torch.float32)[:, None] * freqs[None]  # (T+1, half)
        self.register_buffer("t_sinusoid", torch.cat([steps.sin(), steps.cos()], -1))  # (T+1, 2*half)
        self.time_mlp = nn.Sequential(nn.Linear(2 * half, 4 * in_dim), nn.GELU(), nn.Linear(4 * in_dim, in_dim))
        dims = [in_dim, hidden, hidden, act_dim]
        self.time_proj = nn.ModuleList(nn.Sequential(nn.GELU(), nn.Linear(in_dim, d)) for d in dims[:-1])
        self.norms = nn.ModuleList([nn.Identity()] + [nn.LayerNorm(d) for d in dims[1:-1]])
        self.linears = nn.ModuleList(nn.Linear(d_in, d_out) for d_in, d_out in zip(dims[:-1], dims[1:]))
        self.act = nn.GELU()

    def forward(self, obs, act_t, t, t_table=True):
        """(B, obs_dim), (B, act_dim), (B,) long -> predicted noise (B, act_dim).
        t_table=False computes the time path per row (the straightforward way; same numbers)."""
        if t_table:
            t_emb, index = self.time_mlp(self.t_sinusoid), t  # (T+1, in_dim)
        else:
            t_emb, index = self.time_mlp(self.t_sinusoid[t]), slice(None)  # (B, in_dim)
        h = torch.cat([obs, act_t], -1)  # (B, in_dim)
        for i, (proj, norm, linear) in enumerate(zip(self.time_proj, self.norms, self.linears)):
            h = linear(norm(h + proj(t_emb)[index]))  # (B, dims[i+1])
            if i < len(self.linears) - 1:
                h = self.act(h)
        return h


class Policy(nn.Module):
    """pi_phi(a|s): deterministic MLP obs -> 128 -> 128 -> act with Tanh, orthogonal init.
    NOTE: the authors' policy has a Gaussian head whose log-std never gets a gradient and whose mean
    is always used (note Sec. 1), so we keep the mean network only."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 128):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                                 nn.Linear(hidden, act_dim))
        for layer, gain in zip(self.net[::2], (math.sqrt(2), math.sqrt(2), 1.0)):
            nn.init.orthogonal_(layer.weight, gain)
            nn.init.zeros_(layer.bias)

    def forward(self, obs):
        return self.net(obs)  # (B, act_dim)


# ---------------------------------------------------------------------------------------------
# Losses (Eq. 8, Eq. 10)
# ---------------------------------------------------------------------------------------------
def draw_t_eps(B: int, act_dim: int, T: int, gen, device):
    """t ~ U{1..T}, eps ~ N(0, I) for B rows."""
    t = torch.randint(1, T + 1, (B,), generator=gen, device=device)
    eps = torch.randn(B, act_dim, generator=gen, device=device)
    return t, eps


def denoiser_loss(denoiser, obs, act_0, t, eps, sigmas, kind="l1", t_table=True):
    """Eq. 8: E ||eps - eps_theta(s, a_t, t)||, a_t = a_0 + sigma_t eps (Eq. 7). L1 by default (App.).
    Rows may hold several passes over the same batch: the mean over passes*B rows equals the average
    of the per-pass means, so one fused pass has the gradient of the accumulated passes (Alg. 1)."""
    act_t = q_sample(act_0, sigmas[t, None], eps)  # (B, act_dim)
    err = eps - denoiser(obs, act_t, t, t_table)
    return err.abs().mean() if kind == "l1" else err.pow(2).sum(-1).mean()


def one_shot_estimate(denoiser, obs, act_t, t, sigmas):
    """hat a_0 = a_t - sigma_t eps_theta(s, a_t, t): the clean action eps_theta points to."""
    return act_t - sigmas[t, None] * denoiser(obs, act_t, t)


def posterior_mean(act_t, act_0, t, betas, sigmas):
    """mu_t(a_t, a_0) of q(a_{t-1} | a_t, a_0) for a_t = a_{t-1} + beta_t z: (sigma_{t-1}^2 a_t + beta_t^2 a_0) / sigma_t^2."""
    s2, s2_prev, b2 = sigmas[t, None] ** 2, sigmas[t - 1, None] ** 2, betas[t, None] ** 2
    return (s2_prev * act_t + b2 * act_0) / s2


def policy_loss(policy, denoiser, obs, act_0, t, eps, betas, sigmas, posterior_weight=False):
    """Eq. 10: || mu_t(a_t, a_0') - mu_t(a_t, a_t - sigma_t sg[eps_theta(s, a_t, t)]) ||^2, a_0' = pi_phi(s).
    mu_t is linear in a_0, so the difference is (beta_t^2/sigma_t^2) (a_0' - hat a_0).
    NOTE: like the authors we drop that weight by default (an L_simple-style MSE onto hat a_0);
    --posterior-weight keeps it."""
    act_t = q_sample(act_0, sigmas[t, None], eps)
    with torch.no_grad():  # stop-gradient on eps_theta (Sec. 3.2)
        act_0_hat = one_shot_estimate(denoiser, obs, act_t, t, sigmas)  # (B, act_dim)
    diff = policy(obs) - act_0_hat
    if posterior_weight:
        diff = diff * (betas[t, None] ** 2 / sigmas[t, None] ** 2)
    return diff.pow(2).sum(-1).mean()


# ---------------------------------------------------------------------------------------------
# Self-motivated filtering (Sec. 3.3, Eq. 13, Alg. 2)
# ---------------------------------------------------------------------------------------------
@torch.no_grad()
def conditioned_q(denoiser, obs, act, act_tilde, sigmas, chunk=8192):
    """Eq. 13: Q_{t'}(a | a~, s) = -|| a - (a~ - sigma_t' eps_theta(s, a~, t')) ||^2 for t' = 0..T.
    How well a~ denoised by t' steps lands on a. Returns (N, T+1); column 0 uses sigma_0 = 0."""
    N, T = len(obs), len(sigmas) - 1
    Q = torch.empty(N, T + 1, device=obs.device)
    for lo in range(0, N, chunk):
        o, a, a_tilde = obs[lo:lo + chunk], act[lo:lo + chunk], act_tilde[lo:lo + chunk]
        for t_prime in range(T + 1):
            if t_prime == 0:
                a_denoised = a_tilde  # sigma_0 = 0: zero steps of denoising
            else:
                t_vec = torch.full((len(o),), t_prime, device=obs.device, dtype=torch.long)
                a_denoised = one_shot_estimate(denoiser, o, a_tilde, t_vec, sigmas)
            Q[lo:lo + chunk, t_prime] = -(a - a_denoised).pow(2).sum(-1)
    return Q


def predicted_steps(Q, traj_id, n_traj, zero_sigma=True):
    """t(tau) = argmax_t' (1/|tau|) sum_i Q_t'(a_i | a^pi, s_i) (Sec. 3.3), one value per trajectory."""
    Q_sum = torch.zeros(n_traj, Q.shape[1], device=Q.device).index_add_(0, traj_id, Q)
    count = torch.bincount(traj_id, minlength=n_traj).clamp(min=1)[:, None]
    Q_traj = Q_sum / count  # (n_traj, T+1)
    if zero_sigma:
        return Q_traj.argmax(1)
    return Q_traj[:, 1:].argmax(1) + 1  # without the sigma_0 candidate (authors' default)


@torch.no_grad()
def filter_trajectories(denoiser, act_fn, obs, act, traj_id, kept_traj, sigmas, args: Args):
    """Alg. 2: score the current data set D with the (EMA) models and keep trajectories with
    t(tau) > threshold (App.: drop when t(tau) <= 1). Returns (t_tau, keep, applied); the new D is
    applied only if at least args.min_trajectories remain (Sec. 4.3), else filtering should stop."""
    idx = torch.nonzero(kept_traj[traj_id]).flatten()  # rows of D
    act_pi = act_fn(obs[idx])  # a^{pi_phi}, deterministic (B, act_dim)
    Q = conditioned_q(denoiser, obs[idx], act[idx], act_pi, sigmas)  # Eq. 13, Q_t'(a | a^pi, s)
    t_tau = predicted_steps(Q, traj_id[idx], len(kept_traj), args.zero_sigma)  # (n_traj,)
    keep = kept_traj & (t_tau > args.filter_threshold)
    return t_tau, keep, int(keep.sum()) >= args.min_trajectories


@torch.no_grad()
def reverse_sample(denoiser, obs, betas, sigmas, gen=None):
    """Naive reverse (App., Fig. 4): a_T ~ N(0, sigma_T^2 I), then a_{t-1} = mu_t(a_t, hat a_0) for t = T..1
    (Eq. 10's posterior mean with the one-shot estimate, no noise injected).
    NOTE: the authors' released version (a <- a - beta_t eps_theta from N(0, I)) does not run."""
    T = len(sigmas) - 1
    act = sigmas[T] * torch.randn(len(obs), denoiser.linears[-1].out_features, generator=gen, device=obs.device)
    for t in range(T, 0, -1):
        t_vec = torch.full((len(obs),), t, device=obs.device, dtype=torch.long)
        act_0_hat = one_shot_estimate(denoiser, obs, act, t_vec, sigmas)
        act = posterior_mean(act, act_0_hat, t_vec, betas, sigmas)
    return act


# ---------------------------------------------------------------------------------------------
# Evaluation: 10 deterministic episodes in parallel with SB3's evaluate_policy
# ---------------------------------------------------------------------------------------------
class Actor:
    """SB3 PolicyPredictor around the EMA policy (or the naive reverse sampler), batched over envs."""

    def __init__(self, act_fn, action_space, device):
        self.act_fn, self.low, self.high, self.device = act_fn, action_space.low, action_space.high, device

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        with torch.no_grad():
            obs = torch.as_tensor(np.asarray(observation), dtype=torch.float32, device=self.device)
            act = self.act_fn(obs.reshape(-1, obs.shape[-1])).cpu().numpy()
        # NOTE: clipping to the box equals what MuJoCo's ctrlrange does to the unclipped action.
        return np.clip(act, self.low, self.high).reshape(*np.shape(observation)[:-1], -1), None


def load_run(run_dir) -> tuple:
    """(args, eps_theta, pi_phi) from a run's model.pt (the EMA weights); unknown old flags are ignored."""
    weights = torch.load(Path(run_dir) / "model.pt")
    known = {f.name for f in fields(Args)}
    args = Args(**{k: v for k, v in weights["args"].items() if k in known})
    denoiser = Denoiser(weights["obs_dim"], weights["act_dim"], args.T, args.hidden)
    policy = Policy(weights["obs_dim"], weights["act_dim"], args.hidden)
    denoiser.load_state_dict(weights["denoiser"])
    policy.load_state_dict(weights["policy"])
    return args, denoiser, policy


def episode_limit(env_id: str, max_steps: int) -> int:
    """The task's own time limit (Reacher: 50), capped at max_steps (1000)."""
    import gymnasium as gym

    limit = gym.spec(env_id).max_episode_steps
    return min(limit, max_steps) if limit else max_steps


def make_eval_env(args: Args):
    from stable_baselines3.common.env_util import make_vec_env

    steps = episode_limit(args.env, args.max_episode_steps)
    return make_vec_env(args.env, n_envs=args.eval_episodes, env_kwargs={"max_episode_steps": steps})


def evaluate(actor: Actor, vec_env, seed: int) -> np.ndarray:
    """Returns of one deterministic episode per env; every evaluation sees the same start states."""
    from stable_baselines3.common.evaluation import evaluate_policy

    vec_env.seed(seed)
    returns, _ = evaluate_policy(actor, vec_env, n_eval_episodes=vec_env.num_envs, deterministic=True,
                                 return_episode_rewards=True)
    return np.asarray(returns)


# ---------------------------------------------------------------------------------------------
# Training (Alg. 1)
# ---------------------------------------------------------------------------------------------
class EMA:
    """EMA of a network's parameters (torch's AveragedModel); reset to the live weights before ema_start."""

    def __init__(self, model, decay):
        from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

        self.model, self.averaged = model, AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay))

    def step(self, iteration, ema_start):
        if iteration < ema_start:
            self.averaged.module.load_state_dict(self.model.state_dict())
        else:
            self.averaged.update_parameters(self.model)

    def __call__(self, *a):
        return self.averaged.module(*a)


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def main(args: Args) -> dict:
    """Train and evaluate one run; write config.json, progress.csv, filter.csv, summary.json, model.pt."""
    from tqdm import tqdm

    torch.set_num_threads(args.threads)
    seed_everything(args.seed)
    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device)
    env = make_env(args.env)
    data = load_dataset(args, env)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import gymnasium, stable_baselines3

    config = {**asdict(args), "variant": args.variant, "argv": sys.argv, "git_commit": git_commit(),
              "device_used": str(device), "versions": {"torch": torch.__version__, "gymnasium": gymnasium.__version__,
                                                       "stable_baselines3": stable_baselines3.__version__}}
    (out / "config.json").write_text(json.dumps(config, indent=1))

    obs_all = torch.as_tensor(data["observations"], device=device)  # (N, obs_dim)
    act_all = torch.as_tensor(data["actions"], device=device)  # (N, act_dim)
    lengths = torch.as_tensor(data["traj_lengths"], device=device)
    n_traj, (N, act_dim), obs_dim = len(lengths), act_all.shape, obs_all.shape[1]
    traj_id = torch.repeat_interleave(torch.arange(n_traj, device=device), lengths)  # (N,)
    kept_traj = torch.ones(n_traj, dtype=torch.bool, device=device)  # the current data set D
    kept_rows = torch.ones(N, dtype=torch.bool, device=device)  # naive SPL drops single samples
    rows = torch.arange(N, device=device)

    betas, sigmas = (x.to(device) for x in diffusion_schedule(args))
    denoiser = Denoiser(obs_dim, act_dim, args.T, args.hidden).to(device)
    policy = Policy(obs_dim, act_dim, args.hidden).to(device)
    fused_adam = args.fused_passes and device.type in ("cpu", "cuda")
    opt_denoiser = torch.optim.Adam(denoiser.parameters(), lr=args.lr, fused=fused_adam)
    opt_policy = torch.optim.Adam(policy.parameters(), lr=args.lr, fused=fused_adam)
    ema_denoiser, ema_policy = EMA(denoiser, args.ema_decay), EMA(policy, args.ema_decay)
    gen = torch.Generator(device=device).manual_seed(args.seed)
    gen_eval = torch.Generator(device=device)

    if args.naive_reverse:
        act_fn = lambda obs: reverse_sample(ema_denoiser.averaged.module, obs, betas, sigmas, gen_eval)  # noqa: E731
    else:
        act_fn = ema_policy.averaged.module
    actor, eval_env = Actor(act_fn, env.action_space, device), make_eval_env(args)

    progress_f = open(out / "progress.csv", "w", newline="")
    progress = csv.writer(progress_f)
    progress.writerow(["iteration", "samples", "return_mean", "return_std", "n_trajectories", "n_transitions",
                       "denoiser_loss", "policy_loss", "wall_s"])
    filter_f = open(out / "filter.csv", "w", newline="")
    filter_log = csv.writer(filter_f)
    filter_log.writerow(["iteration", "traj_index", "predicted_t", "kept", "applied"])
    eval_returns, filtering, train_denoiser = {}, args.filter, True
    t_start, train_s, losses, loss_mean = time.time(), 0.0, [], (float("nan"), float("nan"))

    def save_weights():
        torch.save({"denoiser": ema_denoiser.averaged.module.state_dict(), "policy": ema_policy.averaged.module.state_dict(),
                    "obs_dim": obs_dim, "act_dim": act_dim, "args": asdict(args)}, out / "model.pt.tmp")
        os.replace(out / "model.pt.tmp", out / "model.pt")

    def log_eval(iteration):
        nonlocal loss_mean
        gen_eval.manual_seed(args.seed + EVAL_SEED)
        returns = evaluate(actor, eval_env, EVAL_SEED)
        eval_returns[iteration] = returns
        if losses:
            loss_mean = tuple(np.mean(losses, 0)); losses.clear()
        progress.writerow([iteration, iteration * args.batch_size, f"{returns.mean():.2f}", f"{returns.std():.2f}",
                           int(kept_traj.sum()), int((kept_rows & kept_traj[traj_id]).sum()),
                           f"{loss_mean[0]:.5f}", f"{loss_mean[1]:.5f}", f"{time.time() - t_start:.1f}"])
        progress_f.flush()
        save_weights()
        return returns

    def filter_step(iteration):
        nonlocal filtering, train_denoiser
        t_tau, keep, applied = filter_trajectories(ema_denoiser.averaged.module, act_fn, obs_all, act_all, traj_id,
                                                   kept_traj, sigmas, args)
        for k in torch.nonzero(kept_traj).flatten().tolist():
            filter_log.writerow([iteration, k, int(t_tau[k]), int(bool(keep[k]) or not applied), int(applied)])
        filter_f.flush()
        if applied:
            kept_traj.copy_(keep)
        else:  # Sec. 4.3: meeting the minimum deactivates the filter
            filtering = False
            train_denoiser = not args.freeze_denoiser  # NOTE: authors' v1 freezes eps_theta here

    def spl_step(iteration):
        """Naive SPL (App.): drop the samples the policy already fits, ||pi(s)-a||^2/|A| < spl_threshold."""
        nonlocal filtering
        with torch.no_grad():
            loss = (ema_policy(obs_all) - act_all).pow(2).mean(-1)  # (N,)
        kept_rows.logical_and_(loss >= args.spl_threshold)
        alive = torch.bincount(traj_id[kept_rows], minlength=n_traj) > 0
        for k in torch.nonzero(kept_traj).flatten().tolist():
            filter_log.writerow([iteration, k, "", int(bool(alive[k])), 1])
        filter_f.flush()
        kept_traj.copy_(alive)
        if not kept_rows.any():
            filtering = False  # the data set is empty: naive SPL stops training

    iteration, status, idx = 0, "running", None
    bar = tqdm(total=args.iterations, desc=f"{args.variant} {args.env}", unit="it", mininterval=2, smoothing=0.02)
    try:
        log_eval(0)
        while iteration < args.iterations:  # Alg. 1: while step * batch_size < 2e7
            t_iter = time.perf_counter()
            if idx is None:  # rows of the current data set D, recomputed after each filter pass
                idx = rows[kept_rows & kept_traj[traj_id]]
            if len(idx) == 0:
                status = "stopped: empty data set (naive SPL)"
                if iteration not in eval_returns:
                    log_eval(iteration)
                break
            batch = idx[torch.randint(len(idx), (args.batch_size,), generator=gen, device=device)]
            obs, act_0 = obs_all[batch], act_all[batch]  # Alg. 1: (s, a) ~ D, (B, obs_dim), (B, act_dim)
            # Alg. 1: optimise eps_theta with `denoiser_passes` accumulated loss passes, then one step
            if train_denoiser:
                opt_denoiser.zero_grad(set_to_none=True)
                P = args.denoiser_passes
                t, eps = draw_t_eps(P * args.batch_size, act_dim, args.T, gen, device)
                if args.fused_passes:
                    d_loss = denoiser_loss(denoiser, obs.repeat(P, 1), act_0.repeat(P, 1), t, eps, sigmas,
                                           args.denoiser_loss)
                    d_loss.backward()
                else:  # the straightforward loop (reference for the benchmark)
                    d_loss = 0.0
                    for t_p, eps_p in zip(t.chunk(P), eps.chunk(P)):
                        loss_p = denoiser_loss(denoiser, obs, act_0, t_p, eps_p, sigmas, args.denoiser_loss,
                                               t_table=False) / P
                        loss_p.backward()
                        d_loss = d_loss + loss_p.detach()
                opt_denoiser.step()
            else:  # eps_theta frozen after filtering stops
                d_loss = torch.tensor(float("nan"))
            # Alg. 1: optimise pi_phi with Eq. 10 (one pass)
            opt_policy.zero_grad(set_to_none=True)
            t, eps = draw_t_eps(args.batch_size, act_dim, args.T, gen, device)
            p_loss = policy_loss(policy, denoiser, obs, act_0, t, eps, betas, sigmas, args.posterior_weight)
            p_loss.backward()
            opt_policy.step()
            # Alg. 1: EMA every `ema_every` iterations
            if iteration % args.ema_every == 0:
                if train_denoiser:
                    ema_denoiser.step(iteration, args.ema_start)
                ema_policy.step(iteration, args.ema_start)
            iteration += 1
            if iteration % 100 == 0:
                losses.append((float(d_loss.detach()), float(p_loss.detach())))
                if not math.isfinite(losses[-1][1]) or (train_denoiser and not math.isfinite(losses[-1][0])):
                    raise FloatingPointError(f"NaN/inf loss at iteration {iteration} (denoiser {losses[-1][0]}, "
                                             f"policy {losses[-1][1]}); try a lower --lr or check the data set")
            train_s += time.perf_counter() - t_iter
            # Alg. 1: evaluate, then filter, every 2500 iterations
            if iteration % args.eval_every == 0 or iteration == args.iterations:
                returns = log_eval(iteration)
                bar.set_postfix(ret=f"{returns.mean():.0f}", trajs=int(kept_traj.sum()), refresh=False)
                bar.write(f"iter {iteration:7d}  samples {iteration * args.batch_size:.2e}  return "
                          f"{returns.mean():8.1f} +- {returns.std():6.1f}  trajectories {int(kept_traj.sum())}")
            if filtering and iteration % args.filter_every == 0 and iteration < args.iterations:
                if args.naive_spl:
                    spl_step(iteration)
                else:
                    filter_step(iteration)
                idx = None
            bar.update(1)
        status = "finished" if status == "running" else status
    except KeyboardInterrupt:
        status = "interrupted"
        print(f"\ninterrupted at iteration {iteration}: progress so far is in {out}; weights saved", file=sys.stderr)
    finally:
        bar.close()
        save_weights()
        progress_f.close()
        filter_f.close()
        eval_env.close()

    its = sorted(eval_returns)
    means = [float(eval_returns[i].mean()) for i in its]
    summary = {"status": status, "variant": args.variant, "env": args.env, "seed": args.seed,
               "final_return_mean": means[-1], "final_return_std": float(eval_returns[its[-1]].std()),
               "best_return_mean": max(means), "best_iteration": its[int(np.argmax(means))],
               "iterations": iteration, "samples": iteration * args.batch_size, "wall_s": time.time() - t_start,
               "train_iterations_per_s": iteration / max(train_s, 1e-9), "n_trajectories_final": int(kept_traj.sum()),
               "kept_trajectories": torch.nonzero(kept_traj).flatten().tolist(), "git_commit": config["git_commit"]}
    np.savez(out / "eval.npz", iterations=np.array(its), returns=np.stack([eval_returns[i] for i in its]))
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    if status == "interrupted":
        raise SystemExit(130)
    return summary


if __name__ == "__main__":
    main(parse_args())
