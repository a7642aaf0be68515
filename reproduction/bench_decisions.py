"""Wall time of 1000 decisions: SMILE's one-step generator pi_phi vs naive reverse (App., Fig. 4).

    python -m reproduction.bench_decisions --run runs/HalfCheetah-v4/smile/seed0

Loads the run's EMA weights, plays 1000 steps of its task with each actor (one observation per
decision, as an agent acts), times only the decisions, and writes
results/bench_decisions_<env>.json with the command, seed and git commit."""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

import smile
from plumbing.below import provenance
from plumbing import record
from reproduction import replay
from plumbing.record import ROOT

p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
p.add_argument("--run", default=str(ROOT / "runs" / "HalfCheetah-v4" / "smile" / "seed0"))
p.add_argument("--decisions", type=int, default=1000)
p.add_argument("--out", default=None, help="result .json (default results/bench_decisions_<env>.json)")
p.add_argument("--repeats", type=int, default=3, help="alternating repeats; the fastest of each is kept")
a = p.parse_args()

torch.set_num_threads(1)
args, denoiser, policy = replay.load_run(a.run)
betas, sigmas = smile.diffusion_schedule(args.T, args.beta_start, args.beta_end, args.authors_betas)
gen = torch.Generator().manual_seed(0)
actors = {"one-step pi_phi": policy,
          "naive reverse (T denoiser passes)": lambda obs: smile.reverse_sample(denoiser, obs, betas, sigmas, gen)}

env, times, commit = smile.make_env(args.env), {k: [] for k in actors}, provenance.git_commit()
for _ in range(a.repeats):
    for name, act_fn in actors.items():
        obs, _ = env.reset(seed=smile.EVAL_SEED)
        spent = 0.0
        with torch.no_grad():
            for _ in range(a.decisions):
                t0 = time.perf_counter()
                act = act_fn(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
                spent += time.perf_counter() - t0
                obs, _, terminated, truncated, _ = env.step(np.clip(act, -1, 1))
                if terminated or truncated:
                    obs, _ = env.reset()
        times[name].append(spent)
best = {k: min(v) for k, v in times.items()}
names = list(actors)
result = {"env": args.env, "decisions": a.decisions, "seconds": best, "all_runs": times,
          "ratio": best[names[1]] / best[names[0]], "run": record.repo_path(a.run),
          "command": " ".join(["python"] + record.recorded_argv(sys.argv)),
          "seed": 0, "git_commit": commit, "T": args.T}
out = Path(a.out) if a.out else ROOT / "results" / f"bench_decisions_{args.env}.json"
out.parent.mkdir(parents=True, exist_ok=True)
out.write_text(json.dumps(result, indent=1) + "\n")
for k, v in best.items():
    print(f"{k}: {v * 1000:.1f} ms per {a.decisions} decisions")
print(f"ratio {result['ratio']:.1f}x (the paper reports about 10x)")
