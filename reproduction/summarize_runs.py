"""One finished run reduced to the small JSON that is committed under results/<profile>/runs/ (the launcher
calls `summarize` as each run lands): its summary, config (command, seed, git commit, data set SHA-256),
the learning curve, and, where the data set has noise labels, the noise levels of the trajectories kept
after each filter pass."""

import csv
import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from plumbing.demos import read_demonstrations
from plumbing.rundir import recorded_argv

ROOT = Path(__file__).resolve().parent.parent  # the repository


def summarize(run: Path) -> dict:
    summary = json.loads((run / "summary.json").read_text())
    config = json.loads((run / "config.json").read_text())
    with open(run / "progress.csv") as f:
        curve = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    out = {"run": str(run.relative_to(ROOT)) if run.is_relative_to(ROOT) else str(run),
           "command": " ".join(["python"] + recorded_argv(config["argv"])),
           "seed": config["seed"],
           "git_commit": config["git_commit"], "dataset": config["dataset"],
           "dataset_sha256": config.get("dataset_sha256"), "summary": summary, "progress": curve}
    source = config["dataset"]  # recorded relative to the repository, or minari:<id>
    data = read_demonstrations(source if str(source).startswith("minari:") else ROOT / source)
    out["expert_return"] = float(data["expert_return"]) if "expert_return" in data else None
    out["traj_returns"] = data["traj_returns"].tolist()  # the data set's labels (Fig. 3, Tab. 1)
    out["traj_noise"] = [None if not np.isfinite(x) else float(x) for x in data["traj_noise"]]  # NaN: unlabelled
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
