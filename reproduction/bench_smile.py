"""Benchmark: iterations/s of SMILE's fused denoiser passes vs the straightforward one-by-one loop.

    python -m reproduction.bench_smile --env HalfCheetah-v4 --iterations 3000

Both run the same training (smile.main, --no-filter, no evaluation until the end) on the same data in
this one process, one after the other, alternating, so the two numbers share the machine's load.
The reference loop is `reference_update_denoiser` in tests/reference_loop.py: the 10 passes of Alg. 1 one by one,
each with the time path computed per row, gradients accumulated, then one Adam step. It computes the same gradient
as smile.update_denoiser (test_smile.py checks it) and replaces it for the "loop" runs.
It also times the saves of the whole training state (every 2500 iterations) in a default-settings run.
Writes results/bench_fused_vs_loop.json with the command, seed and git commit."""

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path


import smile
from plumbing.below import provenance
from plumbing import record
from plumbing.record import ROOT
from tests.reference_loop import reference_update_denoiser


def run(argv, reference: bool) -> dict:
    fused = smile.update_denoiser
    smile.update_denoiser = reference_update_denoiser if reference else fused
    try:
        return smile.main(smile.parse_args(argv))
    finally:
        smile.update_denoiser = fused


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="HalfCheetah-v4")
    p.add_argument("--iterations", type=int, default=3000)
    p.add_argument("--repeats", type=int, default=2, help="alternating runs of each")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="auto", help="'auto' (cuda if available), 'cpu' or 'cuda'")
    p.add_argument("--save-iterations", type=int, default=10_000,
                   help="length of the default-settings run that times the saves of the training state")
    p.add_argument("--out", default=str(ROOT / "results" / "bench_fused_vs_loop.json"))
    a = p.parse_args()

    speeds, commit = {"fused": [], "loop": []}, provenance.git_commit()
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(a.repeats):
            for name in ("fused", "loop"):
                argv = ["--env", a.env, "--no-filter", "--iterations", str(a.iterations),
                        "--eval-every", str(10 * a.iterations), "--eval-episodes", "1",
                        "--threads", str(a.threads), "--device", a.device, "--out", f"{tmp}/{name}{r}"]
                speeds[name].append(run(argv, reference=name == "loop")["train_iterations_per_s"])
        # what saving the whole training state costs: a default run (evaluation and save every 2500 iterations)
        saves, real_save = [], smile.RunFolder.save

        def timed_save(self, *args, **kw):
            t0 = time.perf_counter()
            real_save(self, *args, **kw)
            saves.append(time.perf_counter() - t0)
        smile.RunFolder.save = timed_save
        t0 = time.perf_counter()
        run(["--env", a.env, "--iterations", str(a.save_iterations), "--device", a.device, "--out", f"{tmp}/saves"],
            reference=False)
        wall = time.perf_counter() - t0
        smile.RunFolder.save = real_save
        device = json.loads(Path(f"{tmp}/fused0/config.json").read_text())["device_used"]  # what the runs ran on
    result = {name: max(v) for name, v in speeds.items()}
    result["saving"] = {"iterations": a.save_iterations, "saves": len(saves), "save_s_total": sum(saves),
                        "save_s_mean": sum(saves) / len(saves), "run_wall_s": wall, "share_of_wall": sum(saves) / wall}
    result.update(ratio=result["fused"] / result["loop"], all_runs=speeds, iterations=a.iterations,
                  threads=a.threads, device=device, env=a.env, command=" ".join(["python"] + record.recorded_argv(sys.argv)), seed=0,
                  git_commit=commit)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"on {device}: fused {result['fused']:.1f} it/s, loop {result['loop']:.1f} it/s, ratio {result['ratio']:.2f}x; saving the "
          f"state: {result['saving']['save_s_mean'] * 1000:.0f} ms per evaluation, "
          f"{100 * result['saving']['share_of_wall']:.2f}% of the run's wall time")
