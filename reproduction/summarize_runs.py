"""One finished run reduced to the small JSON that is committed under results/<profile>/runs/ (the launcher
calls `summarize` as each run lands): its summary, config (command, seed, git commit, data set SHA-256),
the learning curve, and, where the data set has noise labels, the noise levels of the trajectories kept
after each filter pass.

    python -m reproduction.summarize_runs --backfill-sha results/main3/runs   # aggregates made before the SHA was recorded
    python -m reproduction.summarize_runs --compare-draws results/main3/runs/main   # how far their data set is from today's

Aggregates made before runs recorded their data set's SHA-256 get it from the file that holds exactly the data set's
labels they recorded (traj_returns, traj_noise, traj_checkpoint: the returns of every trajectory, to the last digit)
and say so ("dataset_sha256_by"). collect_demos.py remakes a data set byte for byte on machines of one kind, not on
another kind of CPU (results/REPORT.md): there the labels differ and no SHA-256 is given."""

import argparse
import csv
import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from plumbing.below import provenance
from plumbing import record
from plumbing.record import read_demonstrations
from plumbing.record import recorded_argv, repo_path

from plumbing.record import ROOT  # noqa: E402  (the repository)


def summarize(run: Path) -> dict:
    summary = json.loads((run / "summary.json").read_text())
    config = json.loads((run / "config.json").read_text())
    with open(run / "progress.csv") as f:
        curve = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    out = {"run": str(run.relative_to(ROOT)) if run.is_relative_to(ROOT) else str(run),
           "command": " ".join(["python"] + recorded_argv(config["argv"])),
           "seed": config["seed"],
           "git_commit": config["git_commit"], "dataset": repo_path(config["dataset"]),
           "dataset_sha256": config.get("dataset_sha256"), "summary": summary, "progress": curve}
    source = config["dataset"]  # as the command gave it (the launcher: an absolute path), or minari:<id>
    data = read_demonstrations(source if str(source).startswith("minari:") else ROOT / source)
    out["expert_return"] = float(data["expert_return"]) if "expert_return" in data else None
    out.update(labels_of(data))  # the data set's labels (Fig. 3, Tab. 1)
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


from plumbing.record import LABELS  # noqa: E402


def labels_of(data: dict) -> dict:
    """The per-trajectory labels of a data set as an aggregate records them (see summarize)."""
    out = {"traj_returns": data["traj_returns"].tolist(),
           "traj_noise": [None if not np.isfinite(x) else float(x) for x in data["traj_noise"]]}  # None: unlabelled
    if "traj_checkpoint" in data:
        out["traj_checkpoint"] = data["traj_checkpoint"].tolist()
    return out


def same_labels(agg: dict, labels: dict) -> bool:
    """The aggregate was made on a data set with exactly these per-trajectory labels (labels_of)."""
    return all(agg.get(k) == labels.get(k) for k in LABELS if k in agg or k in labels)


def backfill_sha(folder: Path) -> dict:
    """Give every aggregate under `folder` without a dataset_sha256 the SHA-256 of its data set file as it is now,
    when that file's labels are the ones the aggregate recorded. Returns {"filled": n, "missing": {data set: n},
    "differ": {data set: n}}: a missing file is to be made first (the launcher's --list names its command), a file
    whose labels differ is another data set and is never given."""

    cache, out = {}, {"filled": 0, "missing": Counter(), "differ": Counter()}
    for f in sorted(Path(folder).rglob("*.json")):
        agg = json.loads(f.read_text())
        if agg.get("dataset_sha256") or "command" not in agg:
            continue
        words = agg["command"].split()
        if "--dataset" not in words:
            continue
        name = words[words.index("--dataset") + 1]
        path = ROOT / name
        if not path.exists():
            out["missing"][name] += 1
            continue
        if name not in cache:
            cache[name] = (labels_of(read_demonstrations(path)), provenance.file_sha256(path))
        labels, sha = cache[name]
        if not same_labels(agg, labels):
            out["differ"][name] += 1
            continue
        agg["dataset_sha256"] = sha
        agg["dataset_sha256_by"] = "labels: the file's per-trajectory returns and labels equal the ones recorded here"
        record.write_text(f, json.dumps(agg, separators=(",", ":")) + "\n")
        out["filled"] += 1
    return out


def compare_draws(folder: Path) -> str:
    """How far the data sets the aggregates under `folder` were trained on are from the files here: for each data
    set (its first aggregate; all of one profile's runs of a task share one), per noise level, the mean recorded
    return, the mean return here, and how many trajectories moved by more than 1% of the expert's return. A
    markdown table headed by the command, the commit and each file's SHA-256."""

    seen, rows, shas = set(), [], []
    for f in sorted(Path(folder).rglob("*.json")):
        agg = json.loads(f.read_text())
        words = agg.get("command", "").split()
        if "--dataset" not in words or "traj_returns" not in agg:
            continue
        name = words[words.index("--dataset") + 1]
        if name in seen or not (ROOT / name).exists():
            continue
        seen.add(name)
        here = labels_of(read_demonstrations(ROOT / name))
        old, new = np.array(agg["traj_returns"]), np.array(here["traj_returns"])
        if old.shape != new.shape or agg.get("traj_noise") != here["traj_noise"]:
            rows.append(f"| {name} | all | {len(old)} | - | - | - | another layout ({len(new)} trajectories here) |")
            continue
        scale = abs(agg.get("expert_return") or np.abs(old).max())
        noise = np.array([np.nan if x is None else x for x in here["traj_noise"]])
        for level in [None] + sorted(set(noise[np.isfinite(noise)].tolist())):
            pick = np.ones(len(old), bool) if level is None else noise == level
            moved = int((np.abs(old[pick] - new[pick]) > 0.01 * scale).sum())
            rows.append(f"| {name} | {'all' if level is None else f'{level:g}'} | {pick.sum()} | "
                        f"{old[pick].mean():.1f} | {new[pick].mean():.1f} | {new[pick].mean() - old[pick].mean():+.1f} | "
                        f"{moved} of {pick.sum()} |")
        shas.append(f"{name}: {provenance.file_sha256(ROOT / name)}")
    head = [f"Made by `python -m reproduction.summarize_runs --compare-draws {repo_path(folder)}` at commit "
            f"{provenance.git_commit()}. Data sets here (SHA-256): " + "; ".join(shas) + ".", "",
            "| data set | noise std | trajectories | mean return recorded | mean return here | here - recorded | "
            "moved by > 1% of the expert |", "|---|---|---|---|---|---|---|"]
    return "\n".join(head + rows) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    job = ap.add_mutually_exclusive_group(required=True)
    job.add_argument("--backfill-sha", type=Path, nargs="+", metavar="FOLDER",
                     help="aggregates under these folders (results/<profile>/runs) that record no dataset_sha256")
    job.add_argument("--compare-draws", type=Path, metavar="FOLDER",
                     help="print how far the data sets of these aggregates are from the files here, per noise level")
    a = ap.parse_args(argv)
    if a.compare_draws:
        print(compare_draws(a.compare_draws), end="")
    for folder in a.backfill_sha or []:
        r = backfill_sha(folder)
        print(f"{folder}: {r['filled']} given their data set's SHA-256"
              + "".join(f"; {n} on {d}, which is missing (make it first)" for d, n in r["missing"].items())
              + "".join(f"; {n} on {d}, whose labels differ (left as they are)" for d, n in r["differ"].items()))


if __name__ == "__main__":
    main()
