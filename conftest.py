"""Fixtures and helpers shared by the tests: a tiny HalfCheetah data set, the CLI runner, the run tests' helpers."""

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

# gymnasium adds a "once" filter for its DeprecationWarnings when first imported. Imported here, before any test,
# that filter sits behind the ones pytest.ini sets for each test (which ignore them), so no test prints -v4's.
import gymnasium  # noqa: F401
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent

TINY = ["--iterations", "40", "--eval-every", "20", "--filter-every", "20", "--eval-episodes", "2",
        "--max-episode-steps", "15", "--ema-start", "5", "--min-trajectories", "2", "--batch-size", "32"]


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """4 HalfCheetah-v4 trajectories of 25 random-policy steps, in the collect_demos.py format."""
    import gymnasium as gym

    env = gym.make("HalfCheetah-v4", max_episode_steps=25)
    rng = np.random.default_rng(0)
    obs, act, rew, lengths = [], [], [], []
    for k in range(4):
        o, _ = env.reset(seed=k)
        for _ in range(25):
            a = rng.uniform(-1, 1, 6).astype(np.float32) * (k + 1) / 4
            obs.append(o), act.append(a)
            o, r, *_ = env.step(a)
            rew.append(r)
        lengths.append(25)
    path = tmp_path_factory.mktemp("data") / "tiny.npz"
    N = len(obs)
    np.savez(path, observations=np.array(obs, np.float32), actions=np.array(act, np.float32),
             rewards=np.array(rew, np.float32), terminals=np.zeros(N, bool), timeouts=np.eye(1, N, N - 1, dtype=bool)[0],
             traj_lengths=np.array(lengths), traj_returns=np.zeros(4), traj_noise=np.full(4, np.nan),
             env_id=np.array("HalfCheetah-v4"))
    return path


def command(script: str) -> list:
    """The argv that starts a command line: smile.py and collect_demos.py as files, "baselines" as a module."""
    return [sys.executable, "-m", "baselines"] if script == "baselines" else [sys.executable, str(ROOT / script)]


def run_cli(*argv, timeout=300, script="smile.py", env=None):
    return subprocess.run([*command(script), *argv], capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env)


def read_progress(out):
    with open(Path(out) / "progress.csv") as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


# Helpers of the run tests (tests/test_runs.py, tests/test_run_folders.py)
RESUMABLE = ["--iterations", "600", "--eval-every", "50", "--filter-every", "50", "--eval-episodes", "2",
             "--max-episode-steps", "15", "--ema-start", "5", "--min-trajectories", "2", "--batch-size", "32"]


def start(script, *argv):
    return subprocess.Popen([*command(script), *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)


def wait_for(cond, timeout=120):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    raise TimeoutError


def n_rows(out):
    try:
        return len((Path(out) / "progress.csv").read_text().splitlines()) - 1
    except OSError:
        return 0


def strict_load(path):
    """json.loads that refuses NaN / Infinity tokens (invalid JSON)."""
    def refuse(token):
        raise ValueError(f"invalid JSON token {token}")
    return json.loads(Path(path).read_text(), parse_constant=refuse)


def outcome(out):
    """What a run computed: progress without wall time, the filter log, the summary's numbers."""
    s = strict_load(Path(out) / "summary.json")
    filt = (Path(out) / "filter.csv").read_text() if (Path(out) / "filter.csv").exists() else None
    keys = ("status", "final_return_mean", "final_return_std", "best_return_mean", "best_iteration", "iterations",
            "n_trajectories_final", "kept_trajectories")
    return read_progress(out), filt, {k: s.get(k) for k in keys}


def files_of(out):
    """Every file a run computed, as numbers: outcome() plus eval.npz's returns and model.pt's weights (the data-loss
    check: a resumed run equals an uninterrupted one file by file)."""
    import torch

    with np.load(Path(out) / "eval.npz") as z:
        evals = {k: z[k].tolist() for k in z.files}
    model = torch.load(Path(out) / "model.pt", weights_only=True)
    weights = {k: {n: t.tolist() for n, t in v.items()} for k, v in model.items() if k in ("denoiser", "policy")}
    return outcome(out), evals, weights


def no_temporary_files(out):
    return not [p for p in Path(out).iterdir() if p.name.startswith(".tmp-")]
