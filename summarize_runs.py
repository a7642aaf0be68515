"""Aggregate finished runs into small committed result files and a figure.

    python summarize_runs.py runs/HalfCheetah-v4/smile/seed0 runs/HalfCheetah-v4/smile_no_filter/seed0

For each run folder writes results/<env>_<variant>_seed<k>.json: its summary, config (command, seed,
git commit), the learning curve, and, where the data set has noise labels, the noise levels of the
trajectories kept after each filter pass. Then draws figures/learning_curves_<env>.png with every run
given for that env, the expert's return as a line."""

import csv
import json
import sys
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from plumbing import recorded_argv

ROOT = Path(__file__).resolve().parent


def summarize(run: Path) -> dict:
    summary = json.loads((run / "summary.json").read_text())
    config = json.loads((run / "config.json").read_text())
    with open(run / "progress.csv") as f:
        curve = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    out = {"run": str(run.relative_to(ROOT)) if run.is_relative_to(ROOT) else str(run),
           "command": " ".join(["python"] + recorded_argv(config["argv"])),
           "seed": config["seed"],
           "git_commit": config["git_commit"], "summary": summary, "progress": curve}
    data = np.load(ROOT / config["dataset"])  # recorded relative to the repository
    out["expert_return"] = float(data["expert_return"]) if "expert_return" in data else None
    out["traj_returns"] = data["traj_returns"].tolist()  # the data set's labels (Fig. 3, Tab. 1)
    out["traj_noise"] = [None if not np.isfinite(x) else float(x) for x in data["traj_noise"]]
    if "traj_checkpoint" in data:
        out["traj_checkpoint"] = data["traj_checkpoint"].tolist()
    if (run / "filter.csv").exists():  # every pass: predicted step t(tau) of each scored trajectory
        passes = defaultdict(dict)
        with open(run / "filter.csv") as f:
            for r in csv.DictReader(f):
                passes[int(r["iteration"])][int(r["traj_index"])] = (
                    None if r["predicted_t"] == "" else int(r["predicted_t"]), int(r["kept"]), int(r["applied"]))
        out["filter_passes"] = [
            {"iteration": it, "traj_index": list(p), "predicted_t": [v[0] for v in p.values()],
             "kept": [v[1] for v in p.values()], "applied": int(max(v[2] for v in p.values()))}
            for it, p in sorted(passes.items())]
    if "filter_passes" in out and "traj_noise" in data and np.isfinite(data["traj_noise"]).all():
        noise = data["traj_noise"]
        by_level = []
        for p in out["filter_passes"]:
            kept, predicted_t = Counter(), defaultdict(list)
            for k, t, keep in zip(p["traj_index"], p["predicted_t"], p["kept"]):
                level = f"{noise[k]:g}"
                kept[level] += keep
                if t is not None:
                    predicted_t[level].append(t)
            by_level.append({"iteration": p["iteration"], "kept": dict(kept),
                             "mean_predicted_t": {k: float(np.mean(v)) for k, v in predicted_t.items()}})
        out["filter_by_noise_level"] = by_level
        kept = summary.get("kept_trajectories")
        if kept is not None:
            out["kept_final_by_noise_level"] = dict(Counter(f"{noise[k]:g}" for k in kept))
    return out


def main(runs):
    results, by_env = ROOT / "results", defaultdict(list)
    results.mkdir(exist_ok=True)
    for run in map(Path, runs):
        r = summarize(run.resolve())
        s = r["summary"]
        name = f"{s['env']}_{s['variant']}_seed{s['seed']}.json"
        (results / name).write_text(json.dumps(r, indent=1) + "\n")
        by_env[s["env"]].append(r)
        print(f"{name}: final {s['final_return_mean']:.1f} +- {s['final_return_std']:.1f}, best "
              f"{s['best_return_mean']:.1f}, trajectories {s['n_trajectories_final']}, {s['wall_s'] / 60:.1f} min")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    (ROOT / "figures").mkdir(exist_ok=True)
    for env, rs in by_env.items():
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 3.8))
        for r in rs:
            x = [p["samples"] for p in r["progress"]]
            y, sd = np.array([p["return_mean"] for p in r["progress"]]), np.array([p["return_std"] for p in r["progress"]])
            line, = ax.plot(x, y, label=f"{r['summary']['variant']} (seed {r['seed']})")
            ax.fill_between(x, y - sd, y + sd, alpha=0.2, color=line.get_color())
            ax2.plot(x, [p["n_trajectories"] for p in r["progress"]], color=line.get_color())
        if rs[0]["expert_return"]:
            ax.axhline(rs[0]["expert_return"], color="k", ls="--", lw=1, label="expert")
        ax.set(xlabel="samples (offline: updates x batch; GAIL, RIL-Co: env steps)", ylabel="return (10 episodes)", title=env)
        ax2.set(xlabel="samples", ylabel="trajectories in the data set", title="self-motivated filtering")
        ax.legend(fontsize=8)
        commits = sorted({r["git_commit"][:10] for r in rs})
        fig.text(0.01, 0.005, f"summarize_runs.py; runs at commit {', '.join(commits)}; seeds "
                 f"{sorted({r['seed'] for r in rs})}", fontsize=6, color="gray")
        fig.tight_layout(rect=(0, 0.03, 1, 1))
        fig.savefig(ROOT / "figures" / f"learning_curves_{env}.png", dpi=110)
        print(f"wrote figures/learning_curves_{env}.png")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
