"""Why SMILE falls short of the expert on Ant, Humanoid and Reacher: what main3's committed runs already say.

    python -m reproduction.shortfall            # results/shortfall/diagnosis.{json,md}, figures/shortfall/*.png

From the aggregates of results/main3/runs/main/ (2e7 samples, 3 seeds; Hopper, Walker2d and HalfCheetah as the
tasks where SMILE reaches the expert), per task:
  still rising?    the slope of each seed's evaluations over the last quarter of the run (return per 1e6
                   samples), with its 95% t interval over seeds: above 0, the curve is still rising at 2e7
  falls?           the spread of the evaluation's 10 episodes over the second half, relative to the expert's
                   return: large where some episodes end early (a fall) and others run the whole time limit
  the filter       the share of each noise level's trajectories the filter keeps at every pass, and when the
                   expert's own trajectories (noise 0) are first dropped and when they are all gone
  stopping by the filter's own signal
                   for each rule of STOP_RULES (no returns, no labels: only what the filter logs), the first pass
                   where it fires, and whether stopping there beats running to the end: the normalised return of
                   the evaluation at that iteration against the final one, by the claims rule (Welch interval of
                   the difference, margin 0.02). A rule could serve a user only if it helps where SMILE overfits
                   (Reacher) and costs nothing elsewhere.
Nothing here is trained; the held-out loss and the ablation need new runs (docs/reproducing.md). `--runs` reads
another profile's main/ aggregates (main5's, to check the stop rules on seeds and data they were not chosen on).

    python -m reproduction.shortfall --arms     # results/shortfall/arms.{json,md}, figures/shortfall/arms.png

judges the ablation (profile `shortfall`: SMILE with one choice changed per arm, 3 seeds at 2e7 samples) from
results/shortfall/runs/main/ by the rule fixed before its runs (ARM_RULE below), as far as the landed runs decide
it: an arm is "waiting" until its runs can no longer change the outcome."""

import argparse
import json

import numpy as np
from pathlib import Path

import smile
from plumbing.below import provenance
from plumbing.record import ROOT
from reproduction import stats
from reproduction.experiments import (ARM_RULE, PAPER_STATES, PROFILES, SHORTFALL_ARMS, judge_arms,  # noqa: F401
                                      load_runs, stage_outcome)

TASKS = ["Ant-v4", "Humanoid-v4", "Reacher-v4", "Hopper-v4", "Walker2d-v4", "HalfCheetah-v4"]
METHODS = ["smile", "smile_no_filter", "bc", "ileed"]


def last_quarter_slope(agg: dict) -> float:
    """Least-squares slope of the evaluations in the last quarter of the run, in return per 1e6 samples."""
    end = agg["progress"][-1]["samples"]
    pts = [(p["samples"], p["return_mean"]) for p in agg["progress"] if p["samples"] >= 0.75 * end]
    x, y = np.array(pts, float).T
    return float(np.polyfit(x / 1e6, y, 1)[0])


def noise0_filter(agg: dict) -> dict:
    """When the filter first drops one of the 10 noise-0 trajectories, and when none is left (iteration, return)."""
    passes = agg.get("filter_by_noise_level") or []
    curve = {int(p["iteration"]): p["return_mean"] for p in agg["progress"]}
    n0 = [(p["iteration"], p["kept"].get("0", 0)) for p in passes]
    first = next((it for it, k in n0 if k < n0[0][1]), None) if n0 else None
    gone = next((it for it, k in n0 if k == 0), None)
    return {"first_dropped_at": first, "all_dropped_at": gone, "return_when_all_dropped": curve.get(gone),
            "kept_at_end": passes[-1]["kept"] if passes else None}


# Each rule sees one filter pass at a time (its predicted steps t(tau) and which trajectories it keeps) and the
# passes before it; it fires once. The plain readings of "the filter has settled": nothing dropped, nothing
# dropped for a while, the kept data one step above the policy, half of D gone. main3's curves had been seen
# when they were written down, so main3 is where they were found and main5's runs are their test.
STOP_RULES = {
    "a pass drops nothing": lambda passes: passes[-1]["kept"].count(0) == 0,
    "three passes in a row drop nothing": lambda passes: len(passes) >= 3 and all(p["kept"].count(0) == 0
                                                                                  for p in passes[-3:]),
    "the kept trajectories' median t(tau) is at most 2": lambda passes: any(passes[-1]["kept"]) and np.median(
        [t for t, k in zip(passes[-1]["predicted_t"], passes[-1]["kept"]) if k]) <= 2,
    "half the trajectories are gone": lambda passes: sum(passes[-1]["kept"]) <= len(passes[0]["kept"]) / 2,
}


def filter_stop(agg: dict, rule) -> dict:
    """The first filter pass at which `rule` fires, and the evaluation's return there and at the end of the run.
    A rule that never fires stops at the end."""
    curve = {int(p["iteration"]): p["return_mean"] for p in agg["progress"]}
    passes = agg.get("filter_passes") or []
    at = next((int(p["iteration"]) for i, p in enumerate(passes) if rule(passes[:i + 1])), None)
    end = int(agg["progress"][-1]["iteration"])
    return {"iteration": at, "return_at_stop": curve[end if at is None else at], "return_at_end": curve[end]}


def stop_verdicts(runs: list, env: str) -> dict:
    """Per rule: "stopping where it fires beats running to the end" over the seeds, by the claims rule."""
    expert = stats.reference_of(runs, env)
    out = {}
    for name, rule in STOP_RULES.items():
        s = [filter_stop(r, rule) for r in runs]
        stop = stats.normalised([x["return_at_stop"] for x in s], env, expert)
        end = stats.normalised([x["return_at_end"] for x in s], env, expert)
        d, lo, hi = stats.welch_interval(stop, end)
        out[name] = {"iterations": [x["iteration"] for x in s], "stop": stop.round(3).tolist(),
                     "end": end.round(3).tolist(), "d": d, "ci": (lo, hi),
                     "verdict": stats.difference_verdict(lo, hi, len(runs))}
    return out


# The ablation's rule, fixed before its runs (docs/reproducing.md). Per arm, "arm beats SMILE with the defaults"
# by the claims rule (stats.beats) on each task. Stage 1, the three tasks where SMILE falls short: the arm passes
# when it holds on at least two and does not hold on none. Stage 2, only for an arm that passes: the same arm on
# the three tasks where SMILE reaches the expert must be level or better on each ("level" or "holds"). An arm that
# passes both becomes a default, unless the paper states the value it changes: then it stays a flag and the
# finding is reported.
# The launcher adds the stage-2 runs to profile shortfall's plan once an arm has passed (experiments.plan).
def arms_markdown(judged: dict) -> str:
    envs = [e for e in ARM_RULE["stage 1"] + ARM_RULE["stage 2"] if any(e in j["tasks"] for j in judged.values())]
    if not envs:
        return "No run of an arm has landed yet (python -m reproduction.experiments --profile shortfall)."
    lines = ["| arm | flags | " + " | ".join(envs) + " | stage 1 | stage 2 | decision |",
             "|---|---|" + "---|" * len(envs) + "---|---|---|"]
    for arm, j in judged.items():
        cells = []
        for e in envs:
            t = j["tasks"].get(e)
            ci = f"[{t['ci'][0]:+.2f}, {t['ci'][1]:+.2f}]" if t and np.isfinite(t["ci"]).all() else "no interval"
            cells.append(f"{t['verdict']}: d = {t['d']:+.3f} {ci} ({t['mean_a']:.3f} vs {t['mean_b']:.3f}; "
                         f"{t['n'][0]} / {t['n'][1]} seeds)" if t else "no runs yet")
        lines.append(f"| {arm} | `{' '.join(SHORTFALL_ARMS.get(arm, []))}` | " + " | ".join(cells)
                     + f" | {j['stage 1']} | {j['stage 2']} | {j['decision']} |")
    return "\n".join(lines)


def arms_figure(root, judged: dict, path):
    """Each arm's mean evaluation return over its seeds against SMILE with the defaults, per task."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = [e for e in ARM_RULE["stage 1"] + ARM_RULE["stage 2"] if (root / e).is_dir()]
    fig, axes = plt.subplots(1, max(len(envs), 1), figsize=(4.4 * max(len(envs), 1), 3.4), squeeze=False)
    for ax, env in zip(axes[0], envs):
        for m in ["smile", *judged]:
            runs = load_runs(root, env, m)
            if not runs:
                continue
            n = min(len(r["progress"]) for r in runs)
            x = [p["samples"] for p in runs[0]["progress"][:n]]
            y = np.mean([[p["return_mean"] for p in r["progress"][:n]] for r in runs], axis=0)
            ax.plot(x, y, label=f"{m} ({len(runs)} seeds)", lw=2.5 if m == "smile" else 1, color="k" if m == "smile" else None)
        ax.set(title=env, xlabel="samples")
    axes[0][0].set_ylabel("evaluation return (mean over seeds)")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def diagnose(root=ROOT / "results" / "main3" / "runs" / "main") -> dict:
    out = {}
    for env in TASKS:
        task = {}
        for m in METHODS:
            runs = load_runs(root, env, m)
            if not runs:
                continue
            expert = stats.reference_of(runs, env)
            slopes = [last_quarter_slope(r) for r in runs]
            mean, lo, hi = stats.t_interval(slopes)
            spread = [np.mean([p["return_std"] for p in r["progress"] if p["samples"] >= r["progress"][-1]["samples"] / 2])
                      for r in runs]
            task[m] = {"seeds": len(runs), "expert": expert,
                       "score": float(np.mean([stats.run_score(r) for r in runs])),
                       "slope_last_quarter_per_1e6": {"mean": mean, "ci": (lo, hi), "per_seed": slopes},
                       "still_rising": "yes" if lo > 0 else "no (falling)" if hi < 0 else "flat or unclear",
                       "episode_std_over_expert": float(np.mean(spread) / abs(expert)),
                       **({"noise0_filter": [noise0_filter(r) for r in runs],
                           "filter_stops": stop_verdicts(runs, env)} if m == "smile" else {}),
                       "commits": sorted({r["git_commit"][:10] for r in runs})}
        out[env] = task
    return out


def figure(root, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4), sharey=True)
    for ax, env in zip(axes, ["Reacher-v4", "Humanoid-v4", "Ant-v4"]):
        if not (root / env / "smile_seed0.json").exists():  # another profile's runs, not landed yet
            ax.set_visible(False)
            continue
        r = json.loads((root / env / "smile_seed0.json").read_text())
        passes = r["filter_by_noise_level"]
        levels = sorted({k for p in passes for k in p["kept"]} | {"0"}, key=float)
        for lv in levels:
            ax.plot([p["iteration"] * 128 for p in passes], [p["kept"].get(lv, 0) / 10 for p in passes],
                    label=f"noise {lv}", lw=2.5 if lv == "0" else 1, color="k" if lv == "0" else None)
        ax.set(title=f"{env}, SMILE seed 0", xlabel="samples")
    axes[0].set_ylabel("share of each noise level kept")
    for ax in [ax for ax in axes if ax.get_visible()][-1:]:
        ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def markdown(d: dict) -> str:
    lines = ["| task | method | score (normalised) | slope, last quarter (return / 1e6 samples) [95%] | still rising? | "
             "episode std / expert | noise-0 trajectories: first dropped / all dropped (iteration) |",
             "|---|---|---|---|---|---|---|"]
    for env, task in d.items():
        for m, v in task.items():
            s = v["slope_last_quarter_per_1e6"]
            n0 = "; ".join(f"{x['first_dropped_at']} / {x['all_dropped_at']}" for x in v.get("noise0_filter", []))
            norm = stats.normalised(v["score"], env, v["expert"])
            lines.append(f"| {env} | {m} | {v['score']:.0f} ({norm:.3f}) | {s['mean']:+.1f} [{s['ci'][0]:+.1f}, "
                         f"{s['ci'][1]:+.1f}] | {v['still_rising']} | {v['episode_std_over_expert']:.2f} | {n0} |")
    lines += ["", "Stopping SMILE where the filter's own signal says it has settled, against running to the end "
              "(normalised return of the evaluation at the stop and at the end; d = stop - end, Welch 95%, "
              "margin 0.02):", "", "| rule | " + " | ".join(d) + " |", "|---|" + "---|" * len(d)]
    for name in STOP_RULES:
        cells = []
        for env, task in d.items():
            x = task.get("smile", {}).get("filter_stops", {}).get(name)
            its = ", ".join("end" if i is None else f"{i / 1000:g}k" for i in x["iterations"]) if x else ""
            cells.append(f"{x['verdict']} ({x['d']:+.3f} [{x['ci'][0]:+.2f}, {x['ci'][1]:+.2f}]; at {its})"
                         if x else "-")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default="results/main3/runs/main", help="a profile's main/ aggregates")
    ap.add_argument("--out", help="default: results/shortfall/ for main3's runs, results/shortfall/<profile>/ else")
    ap.add_argument("--arms", action="store_true", help="judge the ablation's arms from results/shortfall/runs/main/")
    a = ap.parse_args()
    if a.arms:
        root, out = ROOT / "results" / "shortfall" / "runs" / "main", Path(a.out) if a.out else ROOT / "results" / "shortfall"
        if not root.is_dir():
            raise SystemExit("error: no runs in results/shortfall/runs/main/ yet "
                             "(python -m reproduction.experiments --profile shortfall)")
        judged = judge_arms(root)
        meta = {"command": "python -m reproduction.shortfall --arms", "git_commit": provenance.git_commit(),
                "source": "results/shortfall/runs/main", "rule": "docs/reproducing.md; reproduction/shortfall.py ARM_RULE"}
        out.mkdir(parents=True, exist_ok=True)
        (out / "arms.json").write_text(json.dumps({**meta, "arms": judged}, indent=1) + "\n")
        (out / "arms.md").write_text(f"Made by `{meta['command']}` at commit {meta['git_commit'][:10]} from {meta['source']} "
                                     f"(2e7 samples). Each cell: arm beats SMILE with the defaults, by the claims rule "
                                     f"(d of the normalised second-half scores, Welch 95%, margin {stats.MARGIN}); the "
                                     f"stages and the decision by the rule fixed before the runs (docs/reproducing.md)."
                                     f"\n\n{arms_markdown(judged)}\n")
        arms_figure(root, judged, ROOT / "figures" / "shortfall" / "arms.png")
        print(arms_markdown(judged))
        raise SystemExit(0)
    root = ROOT / a.runs
    if not root.is_dir():
        raise SystemExit(f"error: --runs {a.runs}: no such folder")
    profile = Path(a.runs).parts[1]
    suffix = "" if profile == "main3" else profile
    d = diagnose(root)
    seeds = sorted({v["seeds"] for task in d.values() for v in task.values()})
    out = Path(a.out) if a.out else ROOT / "results" / "shortfall" / suffix
    out.mkdir(parents=True, exist_ok=True)
    meta = {"command": "python -m reproduction.shortfall" + (f" --runs {a.runs}" if suffix else ""),
            "git_commit": provenance.git_commit(), "source": f"{a.runs} (2e7 samples, {'-'.join(map(str, seeds))} seeds)"}
    (out / "diagnosis.json").write_text(json.dumps({**meta, "tasks": d}, indent=1) + "\n")
    (out / "diagnosis.md").write_text(f"Made by `{meta['command']}` at commit {meta['git_commit'][:10]} from "
                                      f"{meta['source']}.\n\n{markdown(d)}\n")
    figure(root, ROOT / "figures" / "shortfall" / suffix / "filter_by_noise_level.png")
    print(markdown(d))
