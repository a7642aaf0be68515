"""Baselines of the SMILE paper (Sec. 4.1, Fig. 2, Fig. 7) on the same data, logs and evaluation.

    python -m baselines --algo bc --env HalfCheetah-v4          # offline, Gaussian MLE (the paper's footnote)
    python -m baselines --algo coil --env HalfCheetah-v4        # offline, curriculum + return filter
    python -m baselines --algo ileed --env HalfCheetah-v4       # offline, policy + per-demonstrator expertise
    python -m baselines --algo gail --env HalfCheetah-v4        # online, discriminator + sb3-contrib TRPO
    python -m baselines --algo rilco --env HalfCheetah-v4       # online, co-trained classifiers + TRPO

Every method reads the data format of collect_demos.py, evaluates its deterministic policy on 10
episodes with smile.py's evaluator every `--eval-every-samples` samples, and writes config.json,
progress.csv and summary.json with smile.py's columns and keys. Offline samples are updates x batch
size (as SMILE's); online samples are environment steps.
NOTE: the offline methods train on the demonstrations' actions as stored, unclipped, like SMILE
(--clip-actions clips them to the action box); the online discriminators always see clipped actions,
as the policy's own actions are clipped by SB3. What each method follows, and where it departs from
its paper or official code: docs/baselines.md.
"""

from __future__ import annotations

import copy
import io
import math
import pickle
import signal
import sys
import time
from dataclasses import dataclass, field, fields, make_dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

import smile
from plumbing import record
from smile import arg

ALGOS = ("bc", "gail", "rilco", "ileed", "coil")


# ---------------------------------------------------------------------------------------------
# Hyperparameters
# ---------------------------------------------------------------------------------------------
@dataclass
class Hyperparameters:
    algo: str = arg("bc", f"one of {', '.join(ALGOS)}")
    strict: bool = arg(False, "refuse a data set with observation rows far out of scale (else a warning)", group="run")
    eval_every_samples: int = arg(320_000, "samples between evaluations (SMILE: 2500 iterations x 128)", ">=1")
    eval_episodes: int = arg(10, "deterministic evaluation episodes", ">=1")
    max_episode_steps: int = arg(1000, "evaluation episode limit", ">=1")
    # offline (bc, ileed, coil)
    num_samples: float = arg(2e7, "offline budget in samples = updates x batch size (SMILE's 2e7)", ">0")
    batch_size: int = arg(256, "offline minibatch (the BC and ILEED references: 256)", ">=1")
    lr: float = arg(1e-3, "Adam lr of the offline policies (BC, ILEED; COIL uses --coil-lr)", ">0")
    hidden: int = arg(128, "width of the 2-layer tanh policy MLP of BC and ILEED (SMILE's policy)", ">=1")
    clip_actions: bool = arg(False, "offline: clip the demonstrations' actions to the action box (default: train on "
                                    "the unclipped actions, the data SMILE trains on)")
    ema: bool = arg(True, "offline: evaluate the EMA of the policy's weights with SMILE's schedule (the one rule "
                          "for SMILE, BC, ILEED and COIL); --no-ema evaluates the raw weights")
    ema_decay: float = arg(0.995, "EMA decay (SMILE's)", "[0,1)")
    ema_every: int = arg(10, "updates between EMA steps (SMILE's)", ">=1")
    ema_start: int = arg(1000, "before this update the EMA copy follows the raw weights (SMILE's)", ">=0")
    # ILEED (docs/baselines.md: the precision-scaling adaptation to continuous actions)
    ileed_embed_dim: int = arg(8, "ILEED: dimension of f(s) and of each demonstrator embedding omega_i (official: 2, "
                                  "sized for MiniGrid; with 2 one of two seeds stalled at expertise 1 for all here)", ">=1")
    ileed_balance: bool = arg(True, "ILEED: weight the loss so every demonstrator counts equally (the official data "
                                    "has equal counts; ours not where noisy episodes end early)")
    ileed_omega_lr: float = arg(1e-2, "ILEED: Adam lr of the embeddings omega_i (official code: 1e-2)", ">0")
    # COIL (docs/baselines.md: the official medium-expert settings)
    coil_traj_per_stage: int = arg(2, "COIL: trajectories selected per stage", ">=1")
    coil_updates_per_stage: int = arg(200, "COIL: BC updates per stage", ">=1")
    coil_tau: float = arg(0.9, "COIL: running-mean factor of the return filter", "[0,1)")
    coil_pretrain: int = arg(20_000, "COIL: BC updates on the whole data set first", ">=0")
    coil_lr: float = arg(1e-4, "COIL: Adam lr (betas 0.25, 0.999)", ">0")
    coil_hidden: int = arg(256, "COIL: width of its 2-layer ReLU policy MLP (official: 256)", ">=1")
    # online (gail, rilco): sb3-contrib TRPO with rl-zoo's MuJoCo settings
    env_steps: int = arg(1_000_000, "online budget in environment steps (rl-zoo TRPO MuJoCo: 1e6)", ">=1")
    n_envs: int = arg(2, "TRPO parallel envs (rl-zoo: 2)", ">=1")
    n_steps: int = arg(1024, "TRPO steps per env per rollout (rl-zoo: 1024)", ">=1")
    disc_lr: float = arg(1e-3, "discriminator Adam lr (ikostrikov, RIL-Co)", ">0")
    disc_hidden: int = arg(100, "discriminator 2-layer tanh width (Ho, ikostrikov, RIL-Co)", ">=1")
    disc_batch: int = arg(128, "discriminator minibatch (RIL-Co: 128)", ">=1")
    grad_pen: float = arg(10.0, "gradient penalty weight (ikostrikov, RIL-Co)", ">=0")
    rilco_prior: float = arg(0.5, "RIL-Co: lambda, weight of the pseudo-negatives", "[0,1]")

    def __post_init__(self):
        if self.algo not in ALGOS:
            raise ValueError(f"unknown --algo {self.algo!r}; choose one of {', '.join(ALGOS)}")
        smile.check_ranges(self)
        smile.check_env_id(self.env)
        smile.check_device(self.device)
        self.variant = self.algo  # the run folder's runs/<env>/<algo>/seed<k>, the summary's "variant"
        self.iterations = int(math.ceil(self.num_samples / self.batch_size))


# the data and run flags are smile.py's own (--dataset, --env, --seed, --out, --force, --allow-env-mismatch, --device,
# --threads, --tensorboard)
Args = make_dataclass("Args", [(f.name, f.type, field(default=f.default, metadata=f.metadata))
                               for f in fields(smile.Args) if f.metadata["group"] == "run"], bases=(Hyperparameters,))


def parse_args(argv=None) -> Args:
    return smile.parse_args(argv, Args, __doc__.split("\n\n")[0],
                            groups={"paper": "the baselines' hyperparameters (docs/baselines.md)", "run": "data and run"})


# ---------------------------------------------------------------------------------------------
# Logging and evaluation shared by all methods (smile.py's files and columns)
# ---------------------------------------------------------------------------------------------
OPENED = []  # the run folders this process opened: main gives them up when the OS refuses a save


class RunLog:
    """smile.py's files, columns and summary for every method, in a smile.RunFolder; progress.csv,
    eval.npz and (offline methods) the training state are saved atomically at every evaluation."""

    def __init__(self, args: Args, env, act_fn, device, data, model_of=None):
        config = smile.run_config(args, device, data["sha256"], samples_are="environment steps" if args.algo in (
            "gail", "rilco") else "updates x batch size")
        self.args, self.commit, self.act_fn, self.device = args, config.get("git_commit"), act_fn, device
        self.model_of = model_of  # the weights for model.pt from a saved training state (offline methods)
        self.rows, self.evals, self.wall_before, self.t_start = [], {}, 0.0, time.time()
        self.eval_envs = smile.make_eval_envs(args.env, args.eval_episodes, args.max_episode_steps)
        self.n_traj, self.expert_return = len(data["traj_lengths"]), data["expert_return"]
        smile.stop_on_signals()  # from here on (the tasks' models are compiled) a signal stops the run at once
        self.folder = smile.RunFolder(args.out, config, args.force, extra_files=("model.zip", "vecnormalize.pkl"))
        OPENED.append(self.folder)
        self.board = None
        if args.tensorboard:
            from plumbing.below.tensorboard import TensorBoard

            self.board = TensorBoard(args.tensorboard, smile.PROGRESS, self.folder.resume)

    def resume_state(self):
        """The saved training state of an unfinished run of this configuration, or None; the other files are
        written again from it."""
        saved = self.folder.load_state() if self.folder.resume else None
        if saved is not None and not {"log_rows", "log_wall_s", "log_evals"} <= set(saved):
            smile.fail(f"{self.folder.out}/state.pt is not a training state of {self.args.algo} (it lacks "
                       f"{sorted({'log_rows', 'log_wall_s', 'log_evals'} - set(saved))}); pass --force to start over")
        if saved is not None:
            self.restore_log(saved)
            print(f"resuming {self.folder.out} at {saved['log_rows'][-1][1]} samples", file=sys.stderr)
        return saved

    def restore_log(self, saved):
        self.rows, self.wall_before = saved["log_rows"], saved["log_wall_s"]
        self.evals = {int(k): (it, np.asarray(r)) for k, (it, r) in saved["log_evals"].items()}
        self.folder.save(self.files(self.model_of(saved) if self.model_of else None))

    def wall_s(self):
        return self.wall_before + time.time() - self.t_start

    def eval(self, iteration, samples, n_traj, n_trans, loss=float("nan")):
        returns = smile.evaluate(self.act_fn, self.eval_envs, self.device)
        self.evals[samples] = (iteration, returns)
        self.rows.append(smile.progress_row(iteration, samples, returns, n_traj, n_trans, float("nan"), loss,
                                               self.wall_s()))
        print(f"{self.args.algo} samples {samples:.2e} return {returns.mean():8.1f} +- {returns.std():6.1f}"
              f"  trajectories {n_traj}", flush=True)  # stdout is smile.GoesOnWhenClosed's: `| head` stops no run
        return returns

    def files(self, model=None) -> dict:
        """progress.csv, eval.npz ({samples, returns}) and the policy (model: a dict for torch.save)."""
        keys = sorted(self.evals)
        files = {"progress.csv": smile.csv_text(smile.PROGRESS, self.rows),
                 "eval.npz": smile.npz_bytes(samples=np.array(keys, dtype=np.int64),
                                             returns=np.stack([self.evals[k][1] for k in keys]))}
        return {**files, **({"model.pt": smile.torch_bytes(model)} if model is not None else {})}

    def save(self, model=None, state=None):
        """progress.csv, eval.npz, the policy and, last, the training state with the log, each whole."""
        self.folder.save(self.files(model), None if state is None else {
            **state, "log_rows": self.rows, "log_wall_s": self.wall_s(),
            "log_evals": {k: (it, torch.from_numpy(r)) for k, (it, r) in self.evals.items()}})
        if self.board is not None:
            self.board.write(self.rows)

    def interrupted(self, stop, n_traj_final, train_s, iterations):
        """SIGINT or SIGTERM: every file as the last save has it, the summary "interrupted", exit 130 / 143."""
        saved = self.folder.load_state() if self.folder.kind("state.pt") else None
        if saved is not None:
            self.restore_log(saved)
        print(f"\ninterrupted ({stop}): rerun the same command to resume from the last save; progress so far is in "
              f"{self.folder.out}", file=sys.stderr)
        self.finish("interrupted", n_traj_final, train_s, iterations)
        raise SystemExit(stop.exit_code)

    def finish(self, status, n_traj_final, train_s, iterations, **extra) -> dict:
        for env in self.eval_envs:
            env.close()
        if self.board is not None:
            self.board.close()
        by_iteration = {it: r for it, r in self.evals.values()}
        summary = {**smile.summary_of(self.args, {"evals": by_iteration, "iteration": iterations, "samples": max(
                       self.evals, default=0), "wall_s": self.wall_s(), "train_s": train_s}, status),
                   "n_trajectories_final": n_traj_final, "git_commit": self.commit, **extra}
        smile.ignore_signals()  # the run is over: what is left is its summary
        self.folder.write("summary.json", smile.strict_json(summary))
        self.folder.close()
        OPENED.remove(self.folder)
        if status != "interrupted":
            print(smile.closing_line(summary, self.n_traj, self.expert_return, self.folder.out), flush=True)
        return summary


def demonstrator_ids(data) -> np.ndarray:
    """Which demonstrator made each trajectory: the grouping by noise level or checkpoint (a label
    index; ILEED never sees the noise value itself)."""
    for key in ("traj_checkpoint", "traj_noise"):  # numbers, one per trajectory (smile.check_demonstrations)
        labels = data.get(key)
        if labels is not None and np.isfinite(labels).all():
            return np.unique(labels, return_inverse=True)[1]
    smile.fail("ILEED needs the demonstrator of each trajectory: traj_noise or traj_checkpoint, finite for every "
               "trajectory; make the data set with collect_demos.py")


# ---------------------------------------------------------------------------------------------
# Offline policies: Gaussian MLP (BC, ILEED) and tanh-Gaussian (COIL)
# ---------------------------------------------------------------------------------------------
def relu_mlp(in_dim, out_dim, hidden):
    """COIL's (and the official ILEED featuriser's) Linear-ReLU-Linear-ReLU-Linear."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))


class GaussianPolicy(nn.Module):
    """N(mu(s), diag exp(log_std)^2), mu an MLP on normalised s (default SMILE's 2x128 tanh), log_std state-independent."""

    def __init__(self, obs_mean, obs_std, act_dim, hidden=128, log_std=0.0, learn_std=True, mu=None):
        super().__init__()
        self.register_buffer("obs_mean", obs_mean)
        self.register_buffer("obs_std", obs_std)
        self.mu = mu if mu is not None else smile.Policy(len(obs_mean), act_dim, hidden)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(log_std)), requires_grad=learn_std)

    def forward(self, obs):
        return self.mu((obs - self.obs_mean) / self.obs_std)

    def log_prob(self, obs, act, precision=None):
        """log N(a; mu(s), Sigma / precision) summed over action dimensions."""
        var = torch.exp(2 * self.log_std) if precision is None else torch.exp(2 * self.log_std) / precision
        return (-0.5 * (act - self(obs)) ** 2 / var - 0.5 * torch.log(2 * math.pi * var)).sum(-1)


def tanh_gaussian_log_prob(mu, act, std=1.0, eps=1e-6):
    """COIL's ReparamTanhMultivariateGaussian: a = tanh(u), u ~ N(mu, std^2); log p(a) with atanh."""
    act = act.clamp(-1 + eps, 1 - eps)
    u = torch.atanh(act)
    log_n = -0.5 * ((u - mu) / std) ** 2 - math.log(std) - 0.5 * math.log(2 * math.pi)
    return (log_n - torch.log(1 - act**2 + eps)).sum(-1)


def coil_scores(log_prob_per_step, traj_id, n_traj):
    """COIL's 'alpha2' score: the log-likelihood that 95.45% of a trajectory's steps exceed."""
    scores = torch.full((n_traj,), -float("inf"))
    for k in torch.unique(traj_id).tolist():
        lp = log_prob_per_step[traj_id == k]
        t_id = max(1, int(0.9545 * len(lp)))
        scores[k] = torch.kthvalue(lp, len(lp) - t_id + 1).values  # np.partition(lp, -t_id)[-t_id]
    return scores


def coil_select(scores, S, returns, args: Args):
    """One COIL stage: the args.coil_traj_per_stage pool trajectories with the highest score (nearest the
    policy) leave the pool and are imitated next; after every 4 stages (an epoch) the running mean of the
    stages' lowest returns moves by tau, and the pool keeps only trajectories at or above it. S holds
    pool, running_mean and stage_min_returns."""
    pool = S["pool"]
    chosen = torch.topk(scores.masked_fill(~pool.cpu(), -float("inf")), min(args.coil_traj_per_stage, int(pool.sum()))).indices
    pool[chosen.to(pool.device)] = False
    S["stage_min_returns"].append(float(returns[chosen].min()))
    if len(S["stage_min_returns"]) == 4:  # an epoch = 4 stages, then the return filter
        S["running_mean"] = args.coil_tau * S["running_mean"] + (1 - args.coil_tau) * min(S["stage_min_returns"])
        pool &= (returns >= S["running_mean"]).to(pool.device)
        S["stage_min_returns"] = []
    return chosen


def train_offline(args: Args, env, data, device) -> dict:
    obs_all, act_all, traj_id = smile.as_tensors(data, device)  # the data SMILE trains on: unclipped actions
    if args.clip_actions:
        low, high = (torch.as_tensor(x, device=device) for x in (env.action_space.low, env.action_space.high))
        act_all = torch.max(torch.min(act_all, high), low)
    n_traj, act_dim = len(data["traj_lengths"]), act_all.shape[1]
    obs_mean, obs_std = obs_all.mean(0), obs_all.std(0) + 1e-3  # demonstrations' statistics
    gen = torch.Generator(device=device).manual_seed(args.seed)
    mu = relu_mlp(obs_all.shape[1], act_dim, args.coil_hidden) if args.algo == "coil" else None  # COIL: official 2x256 ReLU
    policy = GaussianPolicy(obs_mean, obs_std, act_dim, args.hidden, learn_std=args.algo != "coil", mu=mu).to(device)
    ema_policy = copy.deepcopy(policy).requires_grad_(False)  # evaluated when --ema (SMILE's rule)
    # S: what a step changes besides the networks and optimiser (saved with them for a resume)
    S = {"iteration": 0, "train_s": 0.0, "losses": [], "pool": torch.ones(n_traj, dtype=torch.bool, device=device),
         "train_rows": torch.arange(len(obs_all), device=device)}  # pool: COIL's remaining trajectories
    modules = {"policy": policy, "ema_policy": ema_policy}

    if args.algo == "ileed":  # f(s), omega_i: expertise sigma_i(s) = sigmoid(<f(s), omega_i>)
        demo = torch.as_tensor(demonstrator_ids(data), device=device)[traj_id]  # (N,)
        n_demo = int(demo.max()) + 1
        featurizer = relu_mlp(obs_all.shape[1], args.ileed_embed_dim, args.hidden).to(device)  # official: 2 hidden layers
        # the official loss sums over equal counts per demonstrator; weight samples so each demonstrator counts equally
        counts = torch.bincount(demo, minlength=n_demo).float()
        demo_weight = len(demo) / (n_demo * counts[demo]) if args.ileed_balance else torch.ones(len(demo), device=device)
        omega = nn.Parameter(torch.randn(n_demo, args.ileed_embed_dim, generator=gen, device=device))
        opt = torch.optim.Adam([{"params": list(policy.parameters()) + list(featurizer.parameters()), "lr": args.lr},
                                {"params": [omega], "lr": args.ileed_omega_lr}])
        modules.update(featurizer=featurizer, omega=nn.ParameterList([omega]))

        def expertise(obs, ids):
            feat = featurizer((obs - obs_mean) / obs_std)
            return torch.sigmoid((feat * omega[ids]).sum(-1)).clamp(min=1e-3)  # floored at 1e-3 (docs/baselines.md)
    elif args.algo == "coil":
        returns = data.get("traj_returns")
        if returns is None or not np.isfinite(returns).all():
            smile.fail("COIL needs traj_returns (it is return-based), finite for every trajectory"
                       + (f": {int(np.sum(~np.isfinite(returns)))} of {len(returns)} are not" if returns is not None else
                          "; make the data set with collect_demos.py"))
        returns = torch.as_tensor(returns, dtype=torch.float32)
        S.update(running_mean=min(0.0, float(returns.min())), stage_min_returns=[])
        opt = torch.optim.Adam(policy.parameters(), lr=args.coil_lr, betas=(0.25, 0.999))
    else:
        opt = torch.optim.Adam(policy.parameters(), lr=args.lr)
    modules["opt"] = opt

    def loss_fn(idx):
        obs, act = obs_all[idx], act_all[idx]
        if args.algo == "ileed":  # adaptation (b): log N(a; mu(s), Sigma / sigma_i(s))
            return -(demo_weight[idx] * policy.log_prob(obs, act, expertise(obs, demo[idx])[:, None])).mean()
        if args.algo == "coil":
            return -tanh_gaussian_log_prob(policy(obs), act).mean()
        return -policy.log_prob(obs, act).mean()  # BC: maximum likelihood

    def act_fn(obs):  # the evaluated policy: the EMA weights (SMILE's rule) or, with --no-ema, the raw ones
        pi = ema_policy if args.ema else policy
        return torch.tanh(pi(obs)) if args.algo == "coil" else pi(obs)

    def coil_stage():
        with torch.no_grad():  # scores of the pool's trajectories under the current policy
            rows = torch.nonzero(S["pool"][traj_id]).flatten()
            scores = coil_scores(tanh_gaussian_log_prob(policy(obs_all[rows]), act_all[rows]).cpu(), traj_id[rows].cpu(), n_traj)
        chosen = coil_select(scores, S, returns, args).to(device)
        S["train_rows"] = torch.nonzero(torch.isin(traj_id, chosen)).flatten()

    log = RunLog(args, env, act_fn, device, data,
                 model_of=lambda saved: {k: saved["modules"][k] for k in ("policy", "ema_policy")})

    def save():
        log.save({"policy": policy.state_dict(), "ema_policy": ema_policy.state_dict()}, {"modules": {k: m.state_dict() for k, m in modules.items()},
                                                   "S": S, "gen": gen.get_state()})

    eval_every = max(1, args.eval_every_samples // args.batch_size)
    n_traj_now = lambda: int(S["pool"].sum())  # noqa: E731
    status, bar = "finished", None
    try:
        saved = log.resume_state()
        if saved is not None:
            for k, m in modules.items():
                m.load_state_dict(saved["modules"][k])
            S.update(saved["S"])
            gen.set_state(saved["gen"])
        if not log.evals:
            log.eval(0, 0, n_traj_now(), len(S["train_rows"]))
            save()
        bar = tqdm(total=args.iterations, initial=S["iteration"], desc=f"{args.algo} {args.env}", unit="it",
                   mininterval=2)
        while S["iteration"] < args.iterations:
            t0, it = time.perf_counter(), S["iteration"]
            if args.algo == "coil" and it >= args.coil_pretrain and (it - args.coil_pretrain) % args.coil_updates_per_stage == 0:
                if not S["pool"].any():
                    status = "finished: COIL's pool is empty"
                    break
                coil_stage()
            idx = S["train_rows"][torch.randint(len(S["train_rows"]), (args.batch_size,), generator=gen, device=device)]
            loss = loss_fn(idx)
            if not torch.isfinite(loss):
                print(f"\ndiverged at iteration {it}: loss {float(loss)}; {record.divergence_advice(data)}",
                      file=sys.stderr)
                status = "diverged"
                break
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if it % args.ema_every == 0:  # SMILE's EMA schedule
                smile.ema_step(ema_policy, policy, it, args.ema_start, args.ema_decay)
            S["iteration"] = it = it + 1
            if it % 100 == 0:
                S["losses"].append(float(loss.detach()))
            S["train_s"] += time.perf_counter() - t0
            bar.update(1)
            if it % eval_every == 0 or it == args.iterations:
                log.eval(it, it * args.batch_size, n_traj_now(), len(S["train_rows"]),
                         float(np.mean(S["losses"])) if S["losses"] else float("nan"))
                S["losses"] = []
                save()
    except smile.Interrupted as stop:
        if bar is not None:
            bar.close()
        log.interrupted(stop, n_traj_now(), S["train_s"], S["iteration"])
    bar.close()
    if S["iteration"] * args.batch_size not in log.evals and status != "diverged":
        log.eval(S["iteration"], S["iteration"] * args.batch_size, n_traj_now(), len(S["train_rows"]))
    save()
    extra = {}
    if args.algo == "ileed":
        with torch.no_grad():
            extra["ileed_mean_expertise"] = [float(expertise(obs_all[demo == i], demo[demo == i]).mean())
                                             for i in range(n_demo)]
    summary = log.finish(status, n_traj_now(), S["train_s"], S["iteration"], **extra)
    if status == "diverged":
        raise SystemExit(1)
    return summary


# ---------------------------------------------------------------------------------------------
# Online methods: GAIL and RIL-Co on sb3-contrib TRPO
# ---------------------------------------------------------------------------------------------
def mlp_discriminator(in_dim, hidden):
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, 1))


def ap_loss(z):
    """RIL-Co's AP loss (alpha = beta = 0.5): normalised logistic + sigmoid loss, symmetric, in (0, 1)."""
    logistic, logistic_neg = F.softplus(-z), F.softplus(z)
    return 0.5 * logistic / (logistic + logistic_neg) + 0.5 * torch.sigmoid(-z)


def gradient_penalty(net, z_real, z_fake):
    """(||grad D(z_hat)|| - 1)^2 on interpolates, in the discriminator's own (standardised) input space, as
    ikostrikov's GAIL and RIL-Co compute it."""
    n = min(len(z_real), len(z_fake))
    alpha = torch.rand(n, 1)
    z_hat = (alpha * z_real[:n] + (1 - alpha) * z_fake[:n]).requires_grad_(True)
    grad = torch.autograd.grad(net(z_hat).sum(), z_hat, create_graph=True)[0]
    return ((grad.norm(dim=1) - 1) ** 2).mean()


def pseudo_negatives(g_other, candidates, k):
    """RIL-Co's pseudo-labels: of the candidates, those the *other* classifier scores below 0, the
    k most negative (fewer if fewer qualify)."""
    with torch.no_grad():
        score = g_other(candidates).squeeze(-1)
    neg = torch.nonzero(score < 0).flatten()
    return candidates[neg[torch.argsort(score[neg])][:k]]


class Discriminators:
    """GAIL: one logistic classifier D, reward -log(1 - D) = softplus(logit). RIL-Co: two classifiers
    g1, g2 on a 50/50 split, co-trained with each other's pseudo-negatives, reward AP(-g1(s, a))."""

    def __init__(self, args: Args, demos, in_mean, in_std, gen):
        self.args, self.gen, self.mean, self.std = args, gen, in_mean, in_std
        n = 2 if args.algo == "rilco" else 1
        self.nets = [mlp_discriminator(demos.shape[1], args.disc_hidden) for _ in range(n)]
        self.opts = [torch.optim.Adam(d.parameters(), lr=args.disc_lr) for d in self.nets]
        perm = torch.randperm(len(demos), generator=gen)
        self.splits = [demos[perm]] if n == 1 else [demos[perm[: len(demos) // 2]], demos[perm[len(demos) // 2:]]]

    def logits(self, x, k=0):
        return self.nets[k]((x - self.mean) / self.std)

    @torch.no_grad()
    def reward(self, x):
        z = self.logits(x).squeeze(-1)
        return F.softplus(z) if self.args.algo == "gail" else ap_loss(-z)

    def sample(self, split, n):
        return split[torch.randint(len(split), (n,), generator=self.gen)]

    def loss(self, k, x_agent):
        """GAIL: BCE with expert label 1, agent label 0. RIL-Co's classifier k: AP loss on its half's demonstrations
        as positives, the agent's pairs and the other classifier's pseudo-negatives as negatives. Plus the GP."""
        B, lam = len(x_agent), self.args.rilco_prior
        g = lambda x: self.logits(x, k)  # noqa: E731
        if self.args.algo == "gail":
            x_exp = self.sample(self.splits[0], B)
            loss = (F.binary_cross_entropy_with_logits(g(x_exp), torch.ones(B, 1))
                    + F.binary_cross_entropy_with_logits(g(x_agent), torch.zeros(B, 1)))
        else:
            x_exp = self.sample(self.splits[k], B)  # true positives from this classifier's half
            cand = self.sample(self.splits[1 - k], 5 * B)  # scored by the other classifier
            x_pseudo = pseudo_negatives(lambda x: self.logits(x, 1 - k), cand, B)
            loss = ap_loss(g(x_exp)).mean()
            if len(x_pseudo) >= 2:
                loss = loss + (1 - lam) * ap_loss(-g(x_agent)).mean() + lam * ap_loss(-g(x_pseudo)).mean()
            else:
                loss = loss + ap_loss(-g(x_agent)).mean()
        z = lambda x: (x - self.mean) / self.std  # noqa: E731
        return loss + self.args.grad_pen * gradient_penalty(self.nets[k], z(x_exp), z(x_agent))

    def update(self, agent):
        """One epoch of minibatches over the agent's (s, a) of the last rollout. Every classifier's loss is
        computed before any of them steps (RIL-Co's code: g2's pseudo-labels come from the g1 of this batch)."""
        B = self.args.disc_batch
        for lo in range(0, len(agent) - B + 1, B):
            losses = [self.loss(k, agent[lo:lo + B]) for k in range(len(self.nets))]
            for opt in self.opts:
                opt.zero_grad()
            sum(losses).backward()
            for opt in self.opts:
                opt.step()


def reward_wrapper_class():
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class DiscriminatorReward(VecEnvWrapper):
        """Replaces the env reward by reward_fn(s, a) (s: the raw observation the action was taken in);
        the true reward goes to info['true_reward'] and Monitor below keeps the true episode return.
        The (s, a) pairs are kept for the discriminator's next update."""

        def __init__(self, venv, reward_fn):
            super().__init__(venv)
            self.reward_fn, self.pairs, self.last_obs, self.actions = reward_fn, [], None, None

        def reset(self):
            self.last_obs = self.venv.reset()
            return self.last_obs

        def step_async(self, actions):
            self.actions = actions  # SB3 has already clipped them to the box
            self.venv.step_async(actions)

        def step_wait(self):
            obs, true_rew, dones, infos = self.venv.step_wait()
            x = torch.as_tensor(np.concatenate([self.last_obs, self.actions], -1), dtype=torch.float32)
            self.pairs.append(x)
            rew = self.reward_fn(x).numpy().astype(np.float32)
            for info, r in zip(infos, true_rew):
                info["true_reward"] = float(r)
            self.last_obs = obs
            return obs, rew, dones, infos

    return DiscriminatorReward


def rms_state(rms) -> dict:
    """VecNormalize's running mean and variance as tensors (a save that loads with weights_only)."""
    as_tensor = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))  # noqa: E731
    return {"mean": as_tensor(rms.mean), "var": as_tensor(rms.var), "count": float(rms.count)}


def rms_of(saved: dict):
    from stable_baselines3.common.running_mean_std import RunningMeanStd

    rms = RunningMeanStd(shape=tuple(saved["mean"].shape))
    rms.mean, rms.var, rms.count = saved["mean"].numpy(), saved["var"].numpy(), saved["count"]
    return rms


def train_online(args: Args, env, data, device) -> dict:
    from sb3_contrib import TRPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.vec_env import VecNormalize

    low, high = env.action_space.low, env.action_space.high
    demo_pairs = torch.as_tensor(np.concatenate([data["observations"], np.clip(data["actions"], low, high)], -1),
                                 dtype=torch.float32)  # NOTE: clipped, or D could tell them apart by |a| > 1
    gen = torch.Generator().manual_seed(args.seed)
    discs = Discriminators(args, demo_pairs, demo_pairs.mean(0), demo_pairs.std(0) + 1e-3, gen)
    venv = make_vec_env(args.env, n_envs=args.n_envs, seed=args.seed)  # Monitor inside: true returns
    venv = reward_wrapper_class()(venv, discs.reward)
    venv = VecNormalize(venv, norm_obs=True, norm_reward=args.algo == "gail")  # RIL-Co's code: no reward scaling
    model = TRPO("MlpPolicy", venv, n_steps=args.n_steps, batch_size=128, gamma=0.99, gae_lambda=0.95,
                 cg_max_steps=25, cg_damping=0.1, n_critic_updates=20, learning_rate=1e-3, seed=args.seed,
                 device="cpu", target_kl=0.04 if args.env.startswith("HalfCheetah") else 0.01)
    model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's own would leave an empty tmp/SB3-<time> folder

    def act_fn(obs):
        obs_norm = venv.normalize_obs(obs.cpu().numpy())
        return torch.as_tensor(model.predict(obs_norm, deterministic=True)[0])

    log = RunLog(args, env, act_fn, device, data)
    # NOTE: SB3's make_vec_env, which made the evaluation envs before smile.evaluate did, drew one number from numpy's
    # global generator (VecEnv.seed(None)); TRPO's minibatches draw from that generator, so the draw stays: the
    # committed GAIL and RIL-Co runs keep their numbers.
    np.random.randint(0, np.iinfo(np.uint32).max, dtype=np.uint32)
    wrapper, S = venv.venv, {"rollouts": 0, "save_due": False}

    def state():  # what a resume needs, taken at a rollout boundary (the discriminators just updated)
        return {"trpo": model.get_parameters(), "num_timesteps": model.num_timesteps, "n_updates": model._n_updates,
                "obs_rms": rms_state(venv.obs_rms), "ret_rms": rms_state(venv.ret_rms), "venv_training": venv.training,
                "discs": [d.state_dict() for d in discs.nets], "disc_opts": [o.state_dict() for o in discs.opts],
                "gen": gen.get_state(), "S": dict(S)}

    def restore(saved):
        model.set_parameters(saved["trpo"])
        model.num_timesteps, model._n_updates = saved["num_timesteps"], saved["n_updates"]
        venv.obs_rms, venv.ret_rms = rms_of(saved["obs_rms"]), rms_of(saved["ret_rms"])
        venv.training = saved["venv_training"]
        for d, o, sd, so in zip(discs.nets, discs.opts, saved["discs"], saved["disc_opts"]):
            d.load_state_dict(sd)
            o.load_state_dict(so)
        gen.set_state(saved["gen"])
        S.update(saved["S"])

    class Loop(BaseCallback):
        def _on_training_start(self):
            self.bar = tqdm(total=args.env_steps, initial=self.model.num_timesteps, desc=f"{args.algo} {args.env}",
                            unit="step", mininterval=2)

        def _on_training_end(self):
            self.bar.close()

        def _on_step(self):
            self.bar.update(args.n_envs)
            n = self.model.num_timesteps
            if n // args.eval_every_samples > (n - args.n_envs) // args.eval_every_samples:
                log.eval(n // (args.n_envs * args.n_steps), n, len(data["traj_lengths"]), len(demo_pairs))
                log.save()
                S["save_due"] = True  # the training state follows at the end of this rollout
            return True

        def _on_rollout_end(self):
            discs.update(torch.cat(wrapper.pairs)[torch.randperm(sum(len(p) for p in wrapper.pairs), generator=gen)])
            wrapper.pairs.clear()
            S["rollouts"] += 1
            if args.algo == "rilco" and S["rollouts"] >= 10:  # RIL-Co's code freezes the observation filter
                venv.training = False
            if S["save_due"]:
                S["save_due"] = False
                log.save(state=state())

    t0, status = time.time(), "finished"
    try:
        saved = log.resume_state()  # an unfinished run resumes at the rollout that followed its last evaluation
        if saved is not None:
            restore(saved)
        else:
            log.eval(0, 0, len(data["traj_lengths"]), len(demo_pairs))
            log.save(state=state())
        model.learn(args.env_steps - model.num_timesteps, callback=Loop(), reset_num_timesteps=saved is None)
    except smile.Interrupted as stop:  # a rerun of the same command resumes from the last saved state
        log.interrupted(stop, len(data["traj_lengths"]), time.time() - t0,
                        model.num_timesteps // (args.n_envs * args.n_steps))
    if model.num_timesteps not in log.evals:
        log.eval(model.num_timesteps // (args.n_envs * args.n_steps), model.num_timesteps,
                 len(data["traj_lengths"]), len(demo_pairs))
    log.save()
    buf = io.BytesIO()
    model.save(buf)
    log.folder.save({"model.zip": buf.getvalue(), "vecnormalize.pkl": pickle.dumps(venv)})  # VecNormalize.save's pickle
    return log.finish(status, len(data["traj_lengths"]), time.time() - t0,
                      model.num_timesteps // (args.n_envs * args.n_steps))


def main(args: Args, restore_signals: bool = True) -> dict:
    """smile.py's run order: the data set and its task, the seed, then the method's own loop in a smile.RunFolder."""
    env, data = smile.open_data(args, extra=record.LABELS)
    data = record.doubtful_data(data, env, args.dataset, data["env_id"], args.allow_env_mismatch, args.strict)
    torch.set_num_threads(args.threads)
    smile.seed_everything(args.seed)
    device = torch.device("cpu") if args.algo in ("gail", "rilco") else smile.pick_device(args.device)
    handlers = {s: signal.getsignal(s) for s in smile.SIGNALS}  # put back at the end (RunLog sets them)
    try:
        return (train_online if args.algo in ("gail", "rilco") else train_offline)(args, env, data, device)
    except smile.Interrupted as stop:  # before the training loop began: the run folder, if any, is left as it was
        print(f"\ninterrupted ({stop}) before training began", file=sys.stderr)
        raise SystemExit(stop.exit_code)
    except OSError as e:  # a full disk, a read-only or vanished folder: one line, the last save whole (smile.py's)
        while OPENED:
            OPENED.pop().close()  # its lock given back: the same command may run again in this process
        smile.fail(f"{e.strerror or e} ({e.filename or args.out}); the last save is whole: fix that and rerun the same "
                   f"command to resume")
    finally:
        for s, handler in handlers.items() if restore_signals else ():  # the command line ends with the run
            signal.signal(s, handler)


if __name__ == "__main__":
    main(parse_args())
