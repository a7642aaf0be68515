"""Where a SMILE run's time goes, by phase: Alg. 1's updates, the EMA, the filter passes, evaluations and saves.

    python -m reproduction.profile_smile --env HalfCheetah-v4 --iterations 5000

Runs smile.main with the paper's defaults (evaluation, save and filter pass every 2500 iterations) for
--iterations iterations and times each phase by wrapping the functions train() calls. The per-call times are
scaled to a full 2e7-sample run: 156,250 iterations, 63 evaluations and saves, and at most 62 filter passes (a
filter pass scores the whole data set D here, the most it ever does: D only shrinks). Writes
results/profile/<env>.json with the command, seed, commit and the data set's SHA-256."""

import argparse
import json
import sys
import tempfile
import time
from collections import defaultdict

import smile
from plumbing import record
from plumbing.record import ROOT
from plumbing.below import provenance
from plumbing.below.provenance import file_sha256

FULL_ITERATIONS, EVERY = 156_250, 2500


def profile(env: str, iterations: int, seed: int = 0) -> dict:
    spent, calls = defaultdict(float), defaultdict(int)

    def timed(owner, name, phase):
        real = getattr(owner, name)

        def wrapper(*a, **kw):
            t0 = time.perf_counter()
            try:
                return real(*a, **kw)
            finally:
                spent[phase] += time.perf_counter() - t0
                calls[phase] += 1
        setattr(owner, name, wrapper)
        return real

    phases = [(smile, "update_denoiser", "denoiser update (Eq. 8, 10 passes)"),
              (smile, "update_policy", "policy update (Eq. 10)"), (smile, "update_emas", "EMA"),
              (smile, "self_motivated_step", "filter pass (Eq. 13, Alg. 2)"),
              (smile, "record_evaluation", "evaluation (10 episodes)"), (smile.RunFolder, "save", "save")]
    originals = [(owner, name, timed(owner, name, phase)) for owner, name, phase in phases]
    try:
        with tempfile.TemporaryDirectory() as out:
            args = smile.parse_args(["--env", env, "--iterations", str(iterations), "--seed", str(seed), "--out", out])
            t0 = time.perf_counter()
            summary = smile.main(args)
            wall = time.perf_counter() - t0
    finally:
        for owner, name, real in originals:
            setattr(owner, name, real)
    per_call = {p: spent[p] / calls[p] for p in spent}
    full_calls = {"denoiser update (Eq. 8, 10 passes)": FULL_ITERATIONS, "policy update (Eq. 10)": FULL_ITERATIONS,
                  "EMA": FULL_ITERATIONS // 10, "filter pass (Eq. 13, Alg. 2)": FULL_ITERATIONS // EVERY - 1,
                  "evaluation (10 episodes)": FULL_ITERATIONS // EVERY + 1, "save": FULL_ITERATIONS // EVERY + 1}
    loop_other = summary["iterations"] / summary["train_iterations_per_s"] - sum(
        spent[p] for p in ("denoiser update (Eq. 8, 10 passes)", "policy update (Eq. 10)", "EMA"))
    full = {p: per_call.get(p, float("nan")) * n for p, n in full_calls.items()}
    full["rest of the loop (batch draw, bookkeeping)"] = loop_other / summary["iterations"] * FULL_ITERATIONS
    total = sum(full.values())
    return {"env": env, "iterations": iterations, "seed": seed, "wall_s": wall, "calls": dict(calls),
            "seconds": dict(spent), "per_call_s": per_call, "full_run_s": full, "full_run_total_s": total,
            "full_run_share": {p: s / total for p, s in full.items()},
            "command": " ".join(["python", *record.recorded_argv(sys.argv)]), "git_commit": provenance.git_commit(),
            "dataset": record.repo_path(args.dataset), "dataset_sha256": file_sha256(args.dataset)}


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="HalfCheetah-v4")
    p.add_argument("--iterations", type=int, default=5000, help="at least 2500, so that a filter pass is timed")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    result = profile(a.env, a.iterations, a.seed)
    out = ROOT / "results" / "profile" / f"{a.env}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    for phase, share in sorted(result["full_run_share"].items(), key=lambda kv: -kv[1]):
        print(f"{phase:45s} {result['full_run_s'][phase] / 60:7.1f} min  {100 * share:5.1f}%")
    print(f"{a.env}: a full 2e7-sample run by these per-call times: {result['full_run_total_s'] / 60:.1f} min; wrote "
          f"{out.relative_to(ROOT)}")
