"""The mixture study's rows, by the rule of its pre-registration (results/mixtures/PREREGISTRATION.md), rendered from
the committed aggregates: the remedy's runs (results/mixtures/runs/) and the comparisons that ran before it on the
same files (results/main5/runs/).

    python -m reproduction.mixtures          # writes results/mixtures/claims.md
    python -m reproduction.mixtures --check  # exit 1 when the committed claims.md is not its rendering
    python -m reproduction.mixtures --notes runs/mixtures/logs  # first: the filter's notes from the launcher's logs

smile.py prints its filter note (most of D's decisions lie within their noise) to the run's output only; --notes
keeps each landed run's notes, with the SHA-256 of the log they come from, in results/mixtures/notes.json.

A row counts only at the seeds the pre-registration names (SEEDS); until then it says how many have landed.
"""

import argparse
import json
import re
import statistics
import sys
from pathlib import Path


from plumbing import record
from plumbing.below import provenance
from plumbing.record import ROOT
from reproduction import stats

SEEDS = 5
REMEDY, GOAL = "smile_confident", 0.9
OUT = ROOT / "results" / "mixtures"
MAIN5 = ROOT / "results" / "main5" / "runs"
# (label, env, the remedy's group, where each comparison's aggregates lie: method -> folder)
MIXTURES = [(f"Fig. 6 checkpoints, {env}", env, "mix_checkpoints", {m: MAIN5 / "checkpoints" / env for m in
                                                                     ("smile", "smile_no_filter", "bc", "ileed")})
            for env in ("HalfCheetah-v4", "Hopper-v4", "Walker2d-v4")] + [
    (f"{name}, {env}", env, group, {m: OUT / "runs" / group / env for m in ("smile", "smile_no_filter", "bc", "ileed")})
    for name, env, group in [("independent SAC run's checkpoints", "HalfCheetah-v4", "mix_independent_sac"),
                             ("medium-expert", "Hopper-v4", "mix_medium_expert")]]
NOISE = [("noise, Hopper-v4 (main draw)", "Hopper-v4", "mix_noise", MAIN5 / "main" / "Hopper-v4"),
         ("noise, HalfCheetah-v4 (second draw)", "HalfCheetah-v4", "mix_noise_table2", MAIN5 / "spl" / "HalfCheetah-v4"),
         ("noise, Walker2d-v4 (second draw)", "Walker2d-v4", "mix_noise_table2", MAIN5 / "spl" / "Walker2d-v4")]
NOTE = re.compile(r"note: filter pass at iteration (\d+): for (\d+) of the (\d+) trajectories in D")
NAMES = {"smile": "SMILE", "smile_no_filter": "SMILE w/o filtering", "bc": "BC", "ileed": "ILEED"}


def load(folder: Path, method: str) -> list:
    """The aggregates of one method's seeds 0..SEEDS-1 in a folder (those that have landed)."""
    runs = [record.read_json(folder / f"{method}_seed{s}.json") for s in range(SEEDS)]
    return [r for r in runs if isinstance(r, dict)]


def same_data(a: list, b: list) -> bool:
    return {r["dataset_sha256"] for r in a} | {r["dataset_sha256"] for r in b} == {a[0]["dataset_sha256"]}


def cell(result: dict, kind: str) -> tuple:
    """(measure, interval, power, verdict) of a stats result: a difference or one method against a threshold."""
    lo, hi = result["ci"]
    if kind == "one":
        return (f"{result['normalised_mean']:.3f} ({result['n']} seeds)", f"[{lo:.2f}, {hi:.2f}]",
                f"±{result['detectable']:.2f}", result["verdict"])
    return (f"d = {result['d']:+.3f} ({result['mean_a']:.3f} vs {result['mean_b']:.3f}; {result['n'][0]} / "
            f"{result['n'][1]} seeds)", f"[{lo:.2f}, {hi:.2f}]", f"±{result['detectable']:.2f}", result["verdict"])


def no_worse(result: dict) -> dict:
    """"A is no worse than B": the interval of d lies above -MARGIN (holds), below it (does not hold), else
    inconclusive."""
    lo, hi = result["ci"]
    n = min(result["n"])
    verdict = (f"inconclusive ({n} seeds < {stats.MIN_SEEDS})" if n < stats.MIN_SEEDS else "holds" if lo > -stats.MARGIN
               else "does not hold" if hi < -stats.MARGIN else "inconclusive")
    return {**result, "verdict": verdict}


def rows() -> list:
    """Every pre-registered row: (set, claim, measure, interval, power, verdict); a row short of SEEDS seeds of both
    sides says so in its verdict."""
    out = []

    def add(label, claim, runs_a, runs_b, fn, kind="diff"):
        if len(runs_a) < SEEDS or (runs_b is not None and len(runs_b) < SEEDS):
            have = f"the remedy {len(runs_a)}" + (f", its rival {len(runs_b)}" if runs_b is not None else "")
            out.append((label, claim, "", "", "", f"pending ({have} of {SEEDS} seeds landed)"))
        elif runs_b is not None and not same_data(runs_a, runs_b):
            out.append((label, claim, "", "", "", "not comparable (other data sets)"))
        else:
            out.append((label, claim, *cell(fn(), kind)))

    for label, env, group, rivals in MIXTURES:
        mine = load(OUT / "runs" / group / env, REMEDY)
        add(label, f"the remedy reaches {GOAL} of the expert", mine, None,
            lambda: stats.one_method(mine, env, GOAL), "one")
        for m, folder in rivals.items():
            theirs = load(folder, m)
            add(label, f"the remedy beats {NAMES[m]}", mine, theirs, lambda: stats.beats(mine, theirs, env))
    for label, env, group, folder in NOISE:
        mine, smile_runs = load(OUT / "runs" / group / env, REMEDY), load(folder, "smile")
        add(label, "the remedy is no worse than SMILE", mine, smile_runs,
            lambda: no_worse(stats.beats(mine, smile_runs, env)))
        add(label, "the remedy reaches the expert", mine, None, lambda: stats.reaches_expert(mine, env), "one")
    return out


def goal(table: list) -> str:
    """The pre-registered goal from the rows: met, not met, or pending."""
    need = [r for r in table if r[1] in (f"the remedy reaches {GOAL} of the expert", "the remedy beats BC",
                                         "the remedy beats SMILE w/o filtering", "the remedy is no worse than SMILE")]
    pending = sum(r[5].startswith("pending") for r in need)
    failed = [f"{r[1]} on {r[0]}" for r in need if r[5] == "does not hold"]
    if pending and failed:  # a conjunction: one row that does not hold decides it
        return (f"not met, already: {'; '.join(failed)} {'does' if len(failed) == 1 else 'do'} not hold ({pending} of "
                f"its {len(need)} rows still pending)")
    if pending:
        return f"pending: {len(need) - pending} of its {len(need)} rows decided so far"
    missed = [f"{r[1]} on {r[0]} ({r[5]})" for r in need if r[5] != "holds"]
    return "met" if not missed else f"not met: {len(missed)} of its {len(need)} rows do not hold: " + "; ".join(missed)


def collect_notes(logs: Path) -> dict:
    """results/mixtures/notes.json with every landed run's filter notes read from its launcher log in `logs` (named
    <group>_<env>_<method>_seed<k>.log): its provenance, the log's SHA-256, and each note's pass and count. A run
    whose log is gone keeps what was read before."""
    path = OUT / "notes.json"
    known = (record.read_json(path) or {}).get("runs", {})
    for agg in sorted((OUT / "runs").glob("*/*/*_seed*.json")):
        name = str(agg.relative_to(OUT / "runs").with_suffix(""))
        log = Path(logs) / (name.replace("/", "_") + ".log")
        if not log.is_file():
            continue
        run = record.read_json(agg)
        lines = log.read_bytes().decode(errors="replace").replace("\r", "\n").splitlines()
        known[name] = {**{k: run[k] for k in ("command", "seed", "git_commit", "dataset_sha256")},
                       "log": f"runs/mixtures/logs/{log.name}", "log_sha256": provenance.file_sha256(log),
                       "notes": [dict(zip(("iteration", "unclear", "in_d"), map(int, m.groups())))
                                 for m in map(NOTE.match, lines) if m]}
    record.write_text(path, json.dumps({"runs": dict(sorted(known.items()))}, indent=1) + "\n")
    return known


def note_rows(table: list) -> list:
    """Per data set and method: (set, method, runs, runs with a note, first note's passes, the set's reach row of
    the study's table)."""
    runs = (record.read_json(OUT / "notes.json") or {}).get("runs", {})
    reach = {r[0]: f"{r[1].removeprefix('the remedy ')}: {r[2].split(' (')[0]}, {r[5]}" for r in table
             if "reaches" in r[1] and not r[5].startswith("pending")}
    sets = [(label, group, env) for label, env, group, _ in MIXTURES] + [(label, g, env) for label, env, g, _ in NOISE]
    out = []
    for label, group, env in sets:
        for method in (REMEDY, "smile"):
            mine = {k: v for k, v in runs.items() if re.fullmatch(f"{group}/{env}/{method}_seed\\d+", k)}
            if mine:
                first = sorted(v["notes"][0]["iteration"] for v in mine.values() if v["notes"])
                out.append((label, "the remedy" if method == REMEDY else "SMILE", len(mine),
                            sum(bool(v["notes"]) for v in mine.values()), ", ".join(map(str, first)) or "-",
                            reach.get(label, "pending") if method == REMEDY else ""))
    return out


def note_match(table: list) -> str:
    """On how many data sets the note matched the outcome (note_rows): it spoke in every run where the remedy fell
    short of its target, or in none where it met it; sets where it spoke in some runs only are counted apart."""
    mine = [r for r in table if r[1] == "the remedy" and r[5] != "pending"]
    judged = [(label, spoke == runs, verdict.endswith(", holds")) for label, _, runs, spoke, _, verdict in mine
              if spoke in (0, runs)]
    wrong = [f"{'spoke' if spoke else 'was silent'} on {label}" for label, spoke, met in judged if spoke == met]
    mixed = len(mine) - len(judged)
    return (f"It matched the outcome on {len(judged) - len(wrong)} of {len(judged)} decided data sets"
            + (f": it {'; '.join(wrong)}" if wrong else "") + (f"; it spoke in some runs only on {mixed}" if mixed else "")
            + ".")


def final_d_rows() -> list:
    """Per mixture whose runs have all landed, for SMILE, the remedy and SMILE w/o filtering (all of the data): D's
    trajectories at the end (median over seeds) and the mean return of their demonstrators as a share of the
    expert's (mean over seeds; the labels are read here, after the runs, never in training)."""
    out = []
    for label, env, group, rivals in MIXTURES:
        sides = [("SMILE", load(rivals["smile"], "smile")), ("the remedy", load(OUT / "runs" / group / env, REMEDY)),
                 ("SMILE w/o filtering", load(rivals["smile_no_filter"], "smile_no_filter"))]
        if any(len(runs) < SEEDS for _, runs in sides):
            continue
        for who, runs in sides:
            kept = [r["summary"].get("kept_trajectories") or range(len(r["traj_returns"])) for r in runs]
            share = [sum(r["traj_returns"][k] for k in ks) / len(ks) / r["expert_return"] for r, ks in zip(runs, kept)]
            out.append((label, who, f"{statistics.median(map(len, kept)):g} of {len(runs[0]['traj_returns'])}",
                        f"{statistics.fmean(share):.2f}"))
    return out


def render() -> str:
    table = rows()
    commits = sorted({r["git_commit"][:7] for agg in (OUT / "runs").glob("*/*/*_seed*.json")
                      if (r := record.read_json(agg))})
    lines = ["# Mixture study: the pre-registered rows", "",
             "Rendered by `python -m reproduction.mixtures` from the committed aggregates, by the rule of "
             "[PREREGISTRATION.md](PREREGISTRATION.md) (reproduction/stats.py: second-half normalised score, 95% Welch "
             f"intervals, margin ±{stats.MARGIN}). The remedy is `smile.py --filter-confidence 2`; 2e7 samples, "
             f"{SEEDS} seeds; the study's runs record commit {', '.join(commits) or '(none yet)'}. Power: the smallest "
             "true effect the cell decides with 80% power.", "",
             f"**The goal** (on every mixture the remedy reaches {GOAL} of the expert and beats BC and SMILE w/o "
             f"filtering; on every noise set it is no worse than SMILE): {goal(table)}.", "",
             "| data set | claim | measure | 95% interval | power | verdict |", "|---|---|---|---|---|---|"]
    lines += ["| " + " | ".join(r) + " |" for r in table]
    kept = final_d_rows()
    if kept:
        lines += ["", "**What each filter left in D.** Not pre-registered; the demonstrators' returns are read here, "
                  "after the runs, never in training.", "",
                  "| data set | run | trajectories in D at the end (median) | their mean return, share of the expert's |",
                  "|---|---|---|---|"]
        lines += ["| " + " | ".join(r) + " |" for r in kept]
    notes = note_rows(table)
    if notes:
        lines += ["", "**The filter's note.** smile.py notes once per run when more than half of D's decisions lie "
                  "within 2 standard errors of their noise (`smile.decision_z`), meaning the filter decides on little. "
                  "Not pre-registered as a claim: how often it spoke in the study's runs, read from their logs "
                  "([notes.json](notes.json)), beside whether the filter reached its target.", "",
                  "| data set | run | runs | runs with the note | first note at iteration | the remedy's target |",
                  "|---|---|---|---|---|---|"]
        lines += ["| " + " | ".join(map(str, r)) + " |" for r in notes]
        lines += ["", note_match(notes)]
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 when results/mixtures/claims.md is not its rendering")
    ap.add_argument("--notes", metavar="LOGS", type=Path,
                    help="first read the filter's notes from the launcher's logs (runs/mixtures/logs of the checkout "
                         "that ran them) into results/mixtures/notes.json")
    a = ap.parse_args(argv)
    if a.notes is not None:
        if not a.notes.is_dir():
            print(f"error: --notes {a.notes}: no such folder (the launcher's runs/mixtures/logs)", file=sys.stderr)
            return 2
        print(f"read the notes of {len(collect_notes(a.notes))} runs", file=sys.stderr)
    text, path = render(), OUT / "claims.md"
    if a.check:
        same = path.exists() and path.read_text() == text
        print(f"{record.repo_path(path)} {'is' if same else 'is not'} its rendering", file=sys.stderr)
        return 0 if same else 1
    record.write_text(path, text)
    print(f"wrote {record.repo_path(path)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
