"""The mixture study's rows, by the rule of its pre-registration (results/mixtures/PREREGISTRATION.md), rendered from
the committed aggregates: the remedy's runs (results/mixtures/runs/) and the comparisons that ran before it on the
same files (results/main5/runs/).

    python -m reproduction.mixtures          # writes results/mixtures/claims.md
    python -m reproduction.mixtures --check  # exit 1 when the committed claims.md is not its rendering

A row counts only at the seeds the pre-registration names (SEEDS); until then it says how many have landed.
"""

import argparse
import sys
from pathlib import Path


from plumbing import record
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


def render() -> str:
    table = rows()
    lines = ["# Mixture study: the pre-registered rows", "",
             "Rendered by `python -m reproduction.mixtures` from the committed aggregates, by the rule of "
             "[PREREGISTRATION.md](PREREGISTRATION.md) (reproduction/stats.py: second-half normalised score, 95% Welch "
             f"intervals, margin ±{stats.MARGIN}). The remedy is `smile.py --filter-confidence 2`; 2e7 samples, "
             f"{SEEDS} seeds. Power: the smallest true effect the cell decides with 80% power.", "",
             f"**The goal** (on every mixture the remedy reaches {GOAL} of the expert and beats BC and SMILE w/o "
             f"filtering; on every noise set it is no worse than SMILE): {goal(table)}.", "",
             "| data set | claim | measure | 95% interval | power | verdict |", "|---|---|---|---|---|---|"]
    lines += ["| " + " | ".join(r) + " |" for r in table]
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 when results/mixtures/claims.md is not its rendering")
    a = ap.parse_args(argv)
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
