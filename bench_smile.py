"""Benchmark: iterations/s of SMILE's fused denoiser passes vs the straightforward one-by-one loop.

    python bench_smile.py --env HalfCheetah-v4 --iterations 3000

Both run the same training (smile.main, --no-filter, no evaluation until the end) on the same data in
this one process, one after the other, alternating, so the two numbers share the machine's load.
Writes results/bench_fused_vs_loop.json with the command, seed and git commit."""

import argparse
import json
import sys
import tempfile
from pathlib import Path

import smile

p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
p.add_argument("--env", default="HalfCheetah-v4")
p.add_argument("--iterations", type=int, default=3000)
p.add_argument("--repeats", type=int, default=2, help="alternating runs of each")
p.add_argument("--threads", type=int, default=1)
p.add_argument("--out", default=str(smile.ROOT / "results" / "bench_fused_vs_loop.json"))
a = p.parse_args()

speeds, commit = {"fused": [], "loop": []}, smile.git_commit()
with tempfile.TemporaryDirectory() as tmp:
    for r in range(a.repeats):
        for name, flag in (("fused", "--fused-passes"), ("loop", "--no-fused-passes")):
            args = smile.parse_args(["--env", a.env, "--no-filter", flag, "--iterations", str(a.iterations),
                                     "--eval-every", str(10 * a.iterations), "--eval-episodes", "1",
                                     "--threads", str(a.threads), "--out", f"{tmp}/{name}{r}"])
            speeds[name].append(smile.main(args)["train_iterations_per_s"])
result = {name: max(v) for name, v in speeds.items()}
result.update(ratio=result["fused"] / result["loop"], all_runs=speeds, iterations=a.iterations,
              threads=a.threads, env=a.env, command=" ".join(["python"] + sys.argv), seed=0,
              git_commit=commit)
Path(a.out).parent.mkdir(parents=True, exist_ok=True)
Path(a.out).write_text(json.dumps(result, indent=1) + "\n")
print(f"fused {result['fused']:.1f} it/s, loop {result['loop']:.1f} it/s, ratio {result['ratio']:.2f}x")
