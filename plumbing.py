"""Plumbing shared by smile.py and baselines.py; none of the method lives here.

    parse_args ........ the command line, one flag per field of a dataclass; bad values exit 2
    make_env .......... gymnasium tasks, with a clear line for unknown or pre-v4 ids
    load_dataset ...... the collect_demos.py .npz, checked at load before anything is written
    Actor, evaluate ... deterministic evaluation episodes with SB3's evaluate_policy
    RunFolder ......... a run's folder: refuse to overwrite (--force), resume, atomic files
    run_config, summary, progress_row  what config.json, summary.json and progress.csv hold
    launch ............ the frame of one smile.py run: seeds, env, data, folder, signals, summary
    StopSignals ....... SIGINT / SIGTERM become an exception, held back while a save is in progress
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import math
import os
import re
import signal
import subprocess
import sys
import zipfile
import zlib
from contextlib import contextmanager
from dataclasses import asdict, field, fields
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent
EVAL_SEED = 100_000  # evaluation episodes start here; demonstrations use 10_000+ (collect_demos.py)
ENVS = ("HalfCheetah-v4", "Hopper-v4", "Walker2d-v4", "Ant-v4", "Humanoid-v4", "Reacher-v4")


def fail(message: str, code: int = 1):
    """One clear line on stderr and exit `code` (2: usage error), no traceback."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(code)


# ---------------------------------------------------------------------------------------------
# Command line: one flag per dataclass field
# ---------------------------------------------------------------------------------------------
RANGES = {">0": lambda v: v > 0 and math.isfinite(v), ">=0": lambda v: 0 <= v < math.inf,
          ">=1": lambda v: v >= 1, "[0,1)": lambda v: 0 <= v < 1, "[0,1]": lambda v: 0 <= v <= 1}


def arg(default, help, valid=None, choices=None):
    """A dataclass field that is also a flag; `valid` is its range (a key of RANGES), checked by check_ranges."""
    return field(default=default, metadata={"help": help, "valid": valid, "choices": choices})


def check_ranges(obj):
    """ValueError (a usage error) for the first field outside its declared range."""
    for f in fields(obj):
        v, valid = getattr(obj, f.name), f.metadata.get("valid")
        if valid and v is not None and not RANGES[valid](v):
            raise ValueError(f"--{f.name.replace('_', '-')} must be {valid.replace(',', ', ')} (got {v})")


def parse_args(argv, cls, description):
    """argparse built from the dataclass `cls`: one flag per field, booleans as --flag/--no-flag.
    A ValueError from cls.__post_init__ (a value out of range) is a usage error: exit 2."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in fields(cls):
        flag, kw = "--" + f.name.replace("_", "-"), {"help": f.metadata["help"], "default": f.default}
        if f.type == "bool":
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
        else:
            typ = {"int": int, "float": float, "str": str}[f.type.split(" ")[0]]
            parser.add_argument(flag, type=typ, choices=f.metadata.get("choices"), **kw)
    try:
        return cls(**vars(parser.parse_args(argv)))
    except ValueError as e:
        parser.error(str(e))


def seed_everything(seed: int):
    import random

    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def check_env_id(env_id: str):
    """Reject pre-v4 MuJoCo ids before gymnasium's own (confusing) error about gymnasium-robotics."""
    m = re.fullmatch(r"(.+)-v([0-3])", env_id)
    if m and m.group(1) in {e.split("-")[0] for e in ENVS}:
        raise ValueError(f"--env {env_id}: this implementation uses the MuJoCo -v4 tasks (try {m.group(1)}-v4)")


def check_device(device: str):
    if device not in ("auto", "cpu") and not re.fullmatch(r"cuda(:\d+)?", device):
        raise ValueError(f"--device must be 'auto', 'cpu' or 'cuda', not {device!r}")
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ValueError(f"--device {device}: CUDA is not available on this machine (use --device cpu)")


def make_env(env_id: str, **kwargs):
    import gymnasium as gym

    try:
        return gym.make(env_id, **kwargs)
    except (gym.error.Error, ImportError, ModuleNotFoundError) as e:
        fail(f"unknown environment {env_id!r} ({str(e).splitlines()[0]}); try one of {', '.join(ENVS)}", 2)


def episode_limit(env_id: str, max_steps: int) -> int:
    """The task's own time limit (Reacher: 50), capped at max_steps (1000)."""
    import gymnasium as gym

    limit = gym.spec(env_id).max_episode_steps
    return min(limit, max_steps) if limit else max_steps


# ---------------------------------------------------------------------------------------------
# Data: the collect_demos.py format, checked at load
# ---------------------------------------------------------------------------------------------
DATA_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts", "traj_lengths")
FAR_OUTSIDE = 5.0  # warn when an action lies more than 5 half-widths of the box from its centre


def load_dataset(path, env, extra=()) -> dict:
    """Read and check a data set (format in collect_demos.py) against env's spaces; floats become float32.
    `extra` names per-trajectory keys a caller needs (the baselines), None where absent.
    Every problem is one line and exit 1, before the run writes anything."""
    path = Path(path)
    env_id = env.spec.id
    if not path.exists() and path == ROOT / "data" / env_id / "noise.npz" and (ROOT / "experts" / env_id / "expert.pt").exists():
        print(f"{path} is missing: making it with the shipped expert (collect_demos.py --env {env_id})")
        import collect_demos

        collect_demos.collect(collect_demos.parse_args(["--env", env_id]))
    if not path.exists():
        fail(f"no data set at {path}. Make one with:\n    python collect_demos.py --env {env_id}   (or pass --dataset PATH)")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        fail(f"cannot read {path}: not a complete .npz data set ({type(e).__name__}: {str(e).splitlines()[0]})")
    missing = [k for k in DATA_KEYS if k not in data]
    if missing:
        fail(f"{path} lacks {missing}; expected the collect_demos.py format")
    data_env = str(data["env_id"]) if "env_id" in data else None
    obs, act, lengths = data["observations"], data["actions"], data["traj_lengths"]
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    N = len(obs)
    if obs.shape != (N, obs_dim) or act.shape != (N, act_dim):
        fail(f"{path} has observations {obs.shape} and actions {act.shape}, but {env_id} needs (N, {obs_dim}) "
             f"and (N, {act_dim})" + (f" (the file was made for {data_env})" if data_env else ""))
    for k in ("rewards", "terminals", "timeouts"):
        if data[k].shape != (N,):
            fail(f"{path}: {k} has shape {data[k].shape}, expected ({N},)")
    if lengths.ndim != 1 or len(lengths) == 0:
        fail(f"{path} holds no trajectory (traj_lengths has shape {lengths.shape})")
    if not np.issubdtype(lengths.dtype, np.number) or not np.all(np.isfinite(lengths)) or np.any(lengths != np.round(lengths)):
        fail(f"{path}: traj_lengths must be whole numbers")
    lengths = data["traj_lengths"] = lengths.astype(np.int64)
    if (lengths < 1).any() or lengths.sum() != N:
        fail(f"{path}: traj_lengths sum to {lengths.sum()} (min {lengths.min()}), not N = {N} transitions of >= 1 step")
    for k in ("observations", "actions", "rewards"):
        if not np.issubdtype(data[k].dtype, np.number):
            fail(f"{path}: {k} is not numeric ({data[k].dtype})")
        bad = int(np.size(data[k]) - np.isfinite(data[k]).sum())
        if bad:
            fail(f"{path}: {k} holds {bad} non-finite values (NaN or inf)")
        data[k] = data[k].astype(np.float32, copy=False)
    low, high = env.action_space.low, env.action_space.high
    centre, half = (high + low) / 2, (high - low) / 2
    far = float(np.mean(np.abs(data["actions"] - centre) > FAR_OUTSIDE * half))
    if far > 0:
        print(f"warning: {100 * far:.2f}% of the action entries in {path} lie more than {FAR_OUTSIDE:g}x the box's "
              f"half-width outside {env_id}'s action box: check the data's action scale", file=sys.stderr)
    for k in extra:
        if k in data and data[k].shape != (len(lengths),):
            fail(f"{path}: {k} has shape {data[k].shape}, expected one value per trajectory ({len(lengths)},)")
    if data_env and data_env != env_id:
        print(f"warning: {path} was made for {data_env}, training on {env_id}", file=sys.stderr)
    return {**{k: data[k] for k in DATA_KEYS}, **{k: data.get(k) for k in extra}}


def as_tensors(data: dict, device):
    """(observations (N, obs_dim), actions (N, act_dim), traj_id (N,): which trajectory each row belongs to)."""
    import torch

    lengths = torch.as_tensor(data["traj_lengths"], device=device)
    traj_id = torch.repeat_interleave(torch.arange(len(lengths), device=device), lengths)
    return torch.as_tensor(data["observations"], device=device), torch.as_tensor(data["actions"], device=device), traj_id


def progress_row(iteration, samples, returns, n_traj, n_trans, d_loss, p_loss, wall_s) -> list:
    """One row of progress.csv (columns PROGRESS)."""
    return [iteration, samples, f"{returns.mean():.2f}", f"{returns.std():.2f}", n_traj, n_trans, f"{d_loss:.5f}",
            f"{p_loss:.5f}", f"{wall_s:.1f}"]


def file_sha256(path) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def recorded_argv(argv) -> list:
    """A command line as runs record it: absolute paths made repo-relative."""
    return [repo_path(a) if os.path.isabs(a) else a for a in argv]


def repo_path(path) -> str:
    """A path as it is recorded: relative to the repository where it lies inside it."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(ROOT))
    except ValueError:
        return str(path)


# ---------------------------------------------------------------------------------------------
# Evaluation: deterministic episodes in parallel with SB3's evaluate_policy
# ---------------------------------------------------------------------------------------------
class Actor:
    """SB3 PolicyPredictor around a torch function obs -> action, batched over envs."""

    def __init__(self, act_fn, action_space, device):
        self.act_fn, self.low, self.high, self.device = act_fn, action_space.low, action_space.high, device

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        import torch

        with torch.no_grad():
            obs = torch.as_tensor(np.asarray(observation), dtype=torch.float32, device=self.device)
            act = self.act_fn(obs.reshape(-1, obs.shape[-1])).cpu().numpy()
        # NOTE: clipping to the box equals what MuJoCo's ctrlrange does to the unclipped action.
        return np.clip(act, self.low, self.high).reshape(*np.shape(observation)[:-1], -1), None


def make_eval_env(env_id: str, episodes: int, max_episode_steps: int):
    from stable_baselines3.common.env_util import make_vec_env

    steps = episode_limit(env_id, max_episode_steps)
    return make_vec_env(env_id, n_envs=episodes, env_kwargs={"max_episode_steps": steps})


def evaluate(actor: Actor, vec_env, seed: int = EVAL_SEED) -> np.ndarray:
    """Returns of one deterministic episode per env; every evaluation sees the same start states."""
    from stable_baselines3.common.evaluation import evaluate_policy

    vec_env.seed(seed)
    returns, _ = evaluate_policy(actor, vec_env, n_eval_episodes=vec_env.num_envs, deterministic=True,
                                 return_episode_rewards=True)
    return np.asarray(returns)


# ---------------------------------------------------------------------------------------------
# Run folders: provenance, refusal to overwrite, resume, atomic files
# ---------------------------------------------------------------------------------------------
def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def strict_json(obj) -> str:
    """JSON with null for NaN/inf (json.dumps would write the invalid token NaN)."""
    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x
    return json.dumps(clean(obj), indent=1, allow_nan=False) + "\n"


def csv_text(header, rows) -> str:
    buf = io.StringIO(newline="")
    writer = csv.writer(buf)
    writer.writerow(header)
    writer.writerows(rows)
    return buf.getvalue()


def read_json(path):
    """The parsed file, or None if it is missing, truncated or not JSON."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


TMP_PREFIX = ".tmp-"
PROGRESS = ["iteration", "samples", "return_mean", "return_std", "n_trajectories", "n_transitions",
            "denoiser_loss", "policy_loss", "wall_s"]  # one row per evaluation, every method
FILTER_LOG = ["iteration", "traj_index", "predicted_t", "kept", "applied"]  # one row per trajectory per filter pass


def atomic_write(path: Path, write):
    """write(tmp) then rename: after a kill at any moment `path` is the old file or the new one, whole.
    The temporary file is removed if writing fails; one left by SIGKILL is removed by RunFolder."""
    path = Path(path)
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path, text: str):
    atomic_write(path, lambda p: p.write_text(text))


class RunFolder:
    """One run's folder. A finished run (or one that stopped for good) is never overwritten without
    --force, nor is an unfinished run of another configuration; an unfinished run of the same
    configuration with a saved training state is resumed."""

    FILES = ("config.json", "progress.csv", "filter.csv", "summary.json", "eval.npz", "model.pt", "state.pt",
             "model.zip", "vecnormalize.pkl")
    IGNORED = {"out", "device", "threads", "force"}  # keys that do not change what a run computes

    def __init__(self, out, config: dict, force: bool = False):
        self.out = Path(out)
        self.resume = False
        for stale in self.out.glob(f"{TMP_PREFIX}*"):  # left by a SIGKILL mid-write
            stale.unlink()
        old_summary, old_config = read_json(self.out / "summary.json"), read_json(self.out / "config.json")
        exists = any((self.out / f).exists() for f in self.FILES)
        if exists and force:
            for f in self.FILES:
                (self.out / f).unlink(missing_ok=True)
        elif exists:
            status = (old_summary or {}).get("status")
            if status is not None and status != "interrupted":
                fail(f"{self.out} holds a run that ended with status {status!r}; pass --force to overwrite it "
                     f"or choose another --out", 2)
            diff = self.differences(old_config, config)
            if diff:
                fail(f"{self.out} holds an unfinished run of another configuration (differs in: {', '.join(diff)}); "
                     f"pass --force to start it over or choose another --out", 2)
            self.resume = (self.out / "state.pt").exists()
        self.out.mkdir(parents=True, exist_ok=True)
        if not self.resume:
            write_text(self.out / "config.json", strict_json(config))

    @classmethod
    def differences(cls, old, new) -> list:
        if old is None:
            return ["config.json (missing or unreadable)"]
        keys = (set(old) | set(new)) - cls.IGNORED - {"argv", "git_commit", "device_used", "versions"}
        return sorted(k for k in keys if json.dumps(old.get(k)) != json.dumps(new.get(k)))

    def save_torch(self, name, obj):
        import torch

        atomic_write(self.out / name, lambda p: torch.save(obj, p))

    def load_state(self):
        import torch

        try:
            return torch.load(self.out / "state.pt", map_location="cpu", weights_only=False)
        except Exception as e:  # noqa: BLE001 - any unreadable state: start over
            print(f"warning: {self.out / 'state.pt'} is unreadable ({type(e).__name__}); starting over", file=sys.stderr)
            return None

    def save(self, progress, returns: dict, model=None, state=None, filter_log=None, key="iterations"):
        """One evaluation's files, each whole: progress.csv, filter.csv, eval.npz (returns: {key: episode
        returns}), model.pt (the weights to use) and, last, state.pt (what a resume needs)."""
        self.write_csv("progress.csv", PROGRESS, progress)
        if filter_log is not None:
            self.write_csv("filter.csv", FILTER_LOG, filter_log)
        keys = sorted(returns)
        self.write_npz("eval.npz", **{key: np.array(keys, dtype=np.int64), "returns": np.stack([returns[k] for k in keys])})
        if model is not None:
            self.save_torch("model.pt", model)
        if state is not None:
            self.save_torch("state.pt", state)

    def write_csv(self, name, header, rows):
        write_text(self.out / name, csv_text(header, rows))

    def write_npz(self, name, **arrays):
        atomic_write(self.out / name, lambda p: np.savez(p, **arrays))  # p ends in .npz: kept as is

    def write_json(self, name, obj):
        write_text(self.out / name, strict_json(obj))


def run_config(args, variant: str, device, **extra) -> dict:
    """config.json: every argument (paths repo-relative), the data set's hash, argv, commit, versions."""
    import gymnasium
    import stable_baselines3
    import torch

    return {**asdict(args), "dataset": repo_path(args.dataset), "out": repo_path(args.out),
            "dataset_sha256": file_sha256(args.dataset), "variant": variant,
            "argv": recorded_argv(sys.argv), "git_commit": git_commit(),
            "device_used": str(device), "versions": {"torch": torch.__version__, "gymnasium": gymnasium.__version__,
                                                     "stable_baselines3": stable_baselines3.__version__}, **extra}


def summary(args, variant: str, status: str, evals: dict, iteration: int, samples: int, wall_s: float, train_s: float,
            **extra) -> dict:
    """summary.json's numbers (null where there is none yet); evals: {iteration: episode returns}."""
    its = sorted(evals)
    means = [float(evals[i].mean()) for i in its]
    best = int(np.argmax(means)) if its else None
    return {"status": status, "variant": variant, "env": args.env, "seed": args.seed,
            "final_return_mean": means[-1] if its else None, "final_return_std": float(evals[its[-1]].std()) if its else None,
            "best_return_mean": means[best] if its else None, "best_iteration": its[best] if its else None,
            "iterations": iteration, "samples": samples, "wall_s": wall_s,
            "train_iterations_per_s": iteration / train_s if train_s > 0 else None, **extra}


def launch(args, variant: str, run, summarize) -> dict:
    """The frame of one run: threads, seeds, device, env and data (checked before anything is written),
    the run folder, signals and summary.json. run(args, folder, signals, env, data, device) trains and
    returns (status, saved state); summarize(saved or None, status) gives the summary. Exit 130/143 on
    SIGINT/SIGTERM (the summary then tells the last save), 1 on divergence."""
    import torch

    torch.set_num_threads(args.threads)
    seed_everything(args.seed)
    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device)
    env = make_env(args.env)
    data = load_dataset(args.dataset, env)
    config = run_config(args, variant, device)
    with StopSignals() as signals:
        with signals.held():
            folder = RunFolder(args.out, config, args.force)
        try:
            status, saved = run(args, folder, signals, env, data, device)
            code = 1 if status == "diverged" else 0
        except Interrupted as stop:
            status, code = "interrupted", stop.exit_code
            saved = folder.load_state() if (folder.out / "state.pt").exists() else None  # what is on disk
            print(f"\ninterrupted ({stop}) at iteration {saved['iteration'] if saved else 0} (the last save): "
                  f"rerun the same command to resume; progress so far is in {folder.out}", file=sys.stderr)
        with signals.held():
            summary = {**summarize(saved, status), "git_commit": config["git_commit"]}
            folder.write_json("summary.json", summary)
    if code:
        raise SystemExit(code)
    return summary


# ---------------------------------------------------------------------------------------------
# Signals: SIGINT and SIGTERM stop a run cleanly (exit 130 / 143), never in the middle of a save
# ---------------------------------------------------------------------------------------------
class Interrupted(BaseException):
    """Raised in the main thread by SIGINT or SIGTERM (a BaseException, like KeyboardInterrupt, so that
    no library's `except Exception` swallows it)."""

    def __init__(self, signum):
        super().__init__(signal.Signals(signum).name)
        self.signum, self.exit_code = signum, 128 + signum


class StopSignals:
    def __init__(self):
        self.pending, self.depth, self.old = None, 0, {}

    def _handler(self, signum, frame):
        if self.depth:
            self.pending = signum  # raised when the save in progress is complete
        else:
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
        """No Interrupted inside this block; a signal that arrives is raised at its end."""
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
            if not self.depth and self.pending is not None:
                signum, self.pending = self.pending, None
                raise Interrupted(signum)
