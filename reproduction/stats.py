"""Statistics behind the reproduction's verdicts: normalised scores, rliable intervals, claims.

Every "A beats B" and "reaches the expert" verdict in results/<profile>/claims.md comes from here:

    score of a run     mean evaluation return over the second half of the run (the evaluations at or after
                       half its samples): one evaluation of 10 episodes moves too much to decide on
                       (Hopper BC once ended at 997 with a best of 3095)
    normalised score   (score - random) / (expert - random): 0 = uniform random policy, 1 = the data set's expert
    intervals          rliable: IQM and mean over runs (and tasks) with stratified-bootstrap 95% intervals;
                       probability of improvement P(A > B) with its interval
    verdicts           "reaches the expert": holds if the interval of the mean normalised score lies above
                       1 - TOLERANCE, does not hold if it lies below, else inconclusive; "A beats B": holds if
                       the interval of P(A > B) lies above 0.5, does not hold if below, else inconclusive.
                       Fewer than MIN_SEEDS seeds: inconclusive whatever the numbers.

    python -m reproduction.stats                     # the random policies' returns, results/random_returns.json (cached)
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent  # the repository
RANDOM_RETURNS = ROOT / "results" / "random_returns.json"
TOLERANCE = 0.05  # "reaches the expert": within 5% of the expert's normalised score
MIN_SEEDS = 3  # fewer seeds decide nothing
REPS = 2000  # bootstrap resamples
CONFIDENCE = 0.95
warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)  # arch 7, via rliable


# === Scores =========================================================================================
def run_score(agg: dict) -> float:
    """Mean evaluation return over the second half of a run (evaluations at or after half its final samples)."""
    progress = agg["progress"]
    half = progress[-1]["samples"] / 2
    return float(np.mean([p["return_mean"] for p in progress if p["samples"] >= half]))


def random_return(env: str, episodes: int = 10, seed: int = 0) -> float:
    """Mean return of the uniform random policy over `episodes` episodes (computed once, cached with provenance
    in results/random_returns.json)."""
    cache = json.loads(RANDOM_RETURNS.read_text()) if RANDOM_RETURNS.exists() else {}
    if env not in cache:
        import gymnasium as gym
        import torch

        from plumbing import evaluation, rundir

        space, gen = gym.make(env).action_space, torch.Generator().manual_seed(seed)
        low, high = torch.as_tensor(space.low), torch.as_tensor(space.high)
        uniform = lambda obs: low + (high - low) * torch.rand(len(obs), len(low), generator=gen)  # noqa: E731
        venv = evaluation.make_eval_env(env, episodes, 1000)
        returns = evaluation.evaluate(evaluation.Actor(uniform, space, "cpu"), venv)  # the evaluation's start states
        venv.close()
        cache[env] = {"mean": float(np.mean(returns)), "std": float(np.std(returns)), "episodes": episodes,
                      "seed": seed, "command": f"python -m reproduction.stats --env {env}", "git_commit": rundir.git_commit()}
        RANDOM_RETURNS.parent.mkdir(parents=True, exist_ok=True)
        rundir.write_text(RANDOM_RETURNS, json.dumps(cache, indent=1, sort_keys=True) + "\n")
    return cache[env]["mean"]


def normalised(score, env: str, expert: float):
    r = random_return(env)
    return (np.asarray(score, float) - r) / (expert - r)


# === Intervals (rliable) ============================================================================
def bootstrap(scores: dict, fn):
    """rliable's stratified bootstrap, the same on every call: its StratifiedBootstrap draws the run indices from
    numpy's global RNG (np.random.choice), not from the random_state it is given, so that RNG is seeded here and
    restored after."""
    from rliable import library as rly

    saved = np.random.get_state()
    np.random.seed(0)
    try:
        return rly.get_interval_estimates(scores, fn, reps=REPS, confidence_interval_size=CONFIDENCE,
                                          random_state=np.random.RandomState(0))
    finally:
        np.random.set_state(saved)


def aggregate_intervals(scores: dict) -> dict:
    """{method: (n_runs, n_tasks) normalised scores} -> {method: {"iqm": (point, lo, hi), "mean": (...), "n": n_runs}},
    stratified bootstrap over runs within each task."""
    from rliable import metrics

    fn = lambda x: np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])  # noqa: E731
    point, ci = bootstrap(scores, fn)
    return {m: {"iqm": (point[m][0], *ci[m][:, 0]), "mean": (point[m][1], *ci[m][:, 1]), "n": scores[m].shape[0]}
            for m in scores}


def improvement(x: np.ndarray, y: np.ndarray) -> tuple:
    """P(X > Y) with its interval, X and Y (n_runs, n_tasks) (Agarwal et al. 2021, rliable)."""
    from rliable import metrics

    point, ci = bootstrap({"xy": (x, y)}, metrics.probability_of_improvement)
    lo, hi = np.ravel(ci["xy"])
    return float(point["xy"]), float(lo), float(hi)


# === Verdicts ========================================================================================
def verdict(lo: float, hi: float, threshold: float, n_seeds: int) -> str:
    """holds if the interval lies above the threshold, does not hold if below, inconclusive otherwise."""
    if n_seeds < MIN_SEEDS:
        return f"inconclusive ({n_seeds} seed{'s' if n_seeds != 1 else ''} < {MIN_SEEDS})"
    return "holds" if lo > threshold else "does not hold" if hi < threshold else "inconclusive"


def reaches_expert(runs: list, env: str) -> dict:
    """Claim "SMILE reaches the expert" on one task from its runs' aggregates."""
    expert, scores = runs[0]["expert_return"], [run_score(r) for r in runs]
    mean, lo, hi = aggregate_intervals({"m": normalised(scores, env, expert)[:, None]})["m"]["mean"]
    return {"n": len(runs), "normalised_mean": mean, "ci": (lo, hi), "raw_mean": float(np.mean(scores)),
            "expert": expert, "verdict": verdict(lo, hi, 1 - TOLERANCE, len(runs))}


def beats(runs_a: list, runs_b: list, env: str) -> dict:
    """Claim "A beats B" on one task: P(A > B) over the runs' second-half scores."""
    expert = runs_a[0]["expert_return"]
    xa = normalised([run_score(r) for r in runs_a], env, expert)[:, None]
    xb = normalised([run_score(r) for r in runs_b], env, expert)[:, None]
    p, lo, hi = improvement(xa, xb)
    n = min(len(runs_a), len(runs_b))
    return {"n": (len(runs_a), len(runs_b)), "p": p, "ci": (lo, hi), "mean_a": float(xa.mean()),
            "mean_b": float(xb.mean()), "verdict": verdict(lo, hi, 0.5, n)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", nargs="+", default=["Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "Ant-v4", "Humanoid-v4",
                                                 "Reacher-v4"])
    a = ap.parse_args(argv)
    for env in a.env:
        print(f"{env}: random policy {random_return(env):.1f}")


if __name__ == "__main__":
    main()
