"""The result numbers of README.md and results/REPORT.md, written from the committed results.

A document marks each block it takes from the results:

    <!-- rendered: NAME -->
    ...written here, never by hand...
    <!-- /rendered -->

and BLOCKS[NAME] makes its text from results/main5/claims.md (the notebook's table of verdicts), the aggregates
under results/<profile>/runs/ and the other committed JSON. The notebook calls `render()` after it writes
claims.md; tests/test_reproduce.py fails when a committed document differs from its rendering, or when a decimal
number or a date stands outside a block.

    python -m reproduction.render_docs           # rewrite the blocks of README.md and results/REPORT.md
    python -m reproduction.render_docs --check   # exit 1, naming the block, when one differs
"""

from __future__ import annotations

import argparse
import functools
import json
import re
import sys
from pathlib import Path

import numpy as np

from plumbing.record import ROOT  # noqa: E402  (the repository)
DOCS = [ROOT / "README.md", ROOT / "results" / "REPORT.md"]
MAIN = ROOT / "results" / "main5"
BLOCK = re.compile(r"(<!-- rendered: ([\w-]+) -->\n)(.*?)(<!-- /rendered -->)", re.S)
COLUMNS = ["claim", "ours", "budget", "interval", "power", "p", "holm", "verdict", "paper"]
TASKS = ["Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "Ant-v4", "Humanoid-v4", "Reacher-v4"]


def claims(path: Path = MAIN / "claims.md") -> dict:
    """{claim: {column: cell}} from a claims.md table (cells keep their markdown, `&#124;` for a pipe), parsed once
    per version of the file: every block reads it, many times."""
    return _claims(path, path.stat().st_mtime_ns)


@functools.lru_cache(maxsize=4)
def _claims(path: Path, mtime_ns: int) -> dict:
    rows = {}
    for line in path.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and len(cells) == len(COLUMNS) and cells[0] != "claim":
            rows[cells[0]] = dict(zip(COLUMNS, cells))
    return rows


def score(row: dict) -> str:
    """"0.645 [0.54, 0.75]" or "d = +0.132 [0.04, 0.26]": a row's number and its interval."""
    return f"{row['ours'].split(' (')[0]} {row['interval']}".strip()


def table(rows: list, columns: list, names: list | None = None) -> str:
    names = names or columns
    out = ["| " + " | ".join(names) + " |", "|" + "---|" * len(names)]
    return "\n".join(out + ["| " + " | ".join(r[c] for c in columns) + " |" for r in rows])


def select(pattern: str) -> list:
    return [r for name, r in claims().items() if re.search(pattern, name)]


def where(pattern: str, verdict: str) -> list:
    """The tasks (in the paper's order) of the rows matching pattern whose verdict is `verdict`."""
    rows = {t: r for t in TASKS for name, r in claims().items() if re.search(pattern.format(t=re.escape(t)), name)}
    return [t.removesuffix("-v4") for t, r in rows.items() if r["verdict"] == verdict]


def by_verdict(pattern: str) -> dict:
    """{verdict: the tasks of the rows matching pattern with that verdict} for the four verdicts."""
    return {v: where(pattern, v) for v in ("holds", "level", "inconclusive", "does not hold")}


def listing(tasks: list) -> str:
    return "no task" if not tasks else ", ".join(tasks)


# === The blocks =================================================================================
def compact(pattern: str) -> str:
    """The rows matching pattern as claim | number [interval] | 80% power at | verdict | paper."""
    rows = [{**r, "number": score(r)} for r in select(pattern)]
    return table(rows, ["claim", "number", "power", "verdict", "paper"],
                 ["claim", "ours [95% interval]", "80% power at", "verdict", "paper"])


def headline() -> str:
    return "\n".join(line for line in (MAIN / "headline.md").read_text().splitlines() if line.startswith("|"))


def findings() -> str:
    c = claims()
    fixed, reach = re.escape("naive SPL (fixed 0.01, ours)"), by_verdict("^SMILE reaches the expert on {t}$")
    lines = [
        f"- **SMILE reaches the expert** on {listing(reach['holds'])}; not on {listing(reach['does not hold'])}; "
        f"inconclusive on {listing(reach['inconclusive'])} "
        f"({score(c['SMILE reaches the expert on Ant-v4'])}, the reference's own error included).",
        "- **Tab. 2**: SMILE at the same samples beats the fixed rule: " + "; ".join(
            f"{v} on {listing(ts)}" for v, ts in by_verdict(f"^Tab. 2: SMILE beats {fixed} on {{t}}").items() if ts)
        + f". {table2_reading()}",
        f"- **ILEED reaches the expert** where the paper says it struggles: its \"falls short\" does not hold on "
        f"{listing(where('^Fig. 2: ILEED falls short of the expert on {t}$', 'does not hold'))}. "
        f"**RIL-Co does not reach it on Humanoid** ({score(c['Fig. 2: RIL-Co reaches the expert on Humanoid-v4'])}).",
        f"- **Fig. 6, checkpoints** (the paper: SMILE learns the expert and beats the others on most tasks): it does "
        f"not reach the expert on "
        f"{listing(where('^Fig. 6: SMILE reaches the expert from checkpoint demonstrations on {t}$', 'does not hold'))}"
        f"{fig6_guard()}.",
        f"- **The filter** drops noisier demonstrations than it keeps on "
        f"{listing(where('^Fig. 3: the filter drops noisier demonstrations than it keeps on {t}$', 'holds'))}, but "
        f"ends without a noise-free one on "
        f"{listing(where('^Fig. 3: the noise-free demonstrations are still in D at the end on {t}$', 'does not hold'))}.",
    ]
    return "\n".join(lines)


def full_budget() -> str:
    """The README's table of the seed-0 runs at the paper's budget (results/quick/runs/long/)."""
    out = ["| command | final return (10 episodes) | best | expert (its card) | trajectories left | wall time |",
           "|---|---|---|---|---|---|"]
    for env in ("HalfCheetah-v4", "Hopper-v4", "Walker2d-v4"):
        agg = json.loads((ROOT / "results" / "quick" / "runs" / "long" / env / "smile_seed0.json").read_text())
        s, card = agg["summary"], json.loads((ROOT / "experts" / env / "card.json").read_text())
        levels = [float(k) for k, n in agg["kept_final_by_noise_level"].items() if n]
        out.append(f"| `python smile.py --env {env}` | {s['final_return_mean']:.0f} +- {s['final_return_std']:.0f} | "
                   f"{s['best_return_mean']:.0f} | {card['eval_return_mean']:.1f} +- {card['eval_return_std']:.1f} | "
                   f"{s['n_trajectories_final']} of {len(agg['traj_returns'])}, all at noise <= {max(levels):g} | "
                   f"{s['wall_s'] / 60:.0f} min |")
    return "\n".join(out)


def seeds() -> str:
    """Seeds per method and task of main5's main group, and of the second draw's Tab. 2 / Fig. 4 group."""
    names = {"smile": "SMILE", "smile_no_filter": "w/o filtering", "naive_spl_median": "naive SPL (median)",
             "bc": "BC", "ileed": "ILEED", "coil": "COIL", "gail": "GAIL", "rilco": "RIL-Co",
             "naive_spl": "naive SPL (fixed)", "naive_reverse": "naive reverse"}
    out = ["| task | " + " | ".join(names.values()) + " |", "|---|" + "---|" * len(names)]
    for env in TASKS:
        cells = []
        for m in names:
            main = len(list((MAIN / "runs" / "main" / env).glob(f"{m}_seed*.json")))
            second = len(list((MAIN / "runs" / "table2" / env).glob(f"{m}_seed*.json")))
            rev = len(list((MAIN / "runs" / "reverse" / env).glob(f"{m}_seed*.json")))
            full = len(list((MAIN / "runs" / "spl" / env).glob(f"{m}_seed*.json")))  # Tab. 2 to an empty D or 2e7
            n = main or rev
            cells.append(" + ".join([f"{n}"] * bool(n) + [f"{second} (second draw)"] * bool(second)
                                    + [f"{full} (spl)"] * bool(full)) or "-")
        out.append(f"| {env} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def reaches() -> str:
    return compact(r"^SMILE reaches the expert on ")


def over_tasks() -> str:
    rows = [{**r, "number": score(r), "tasks": re.sub(r" of \d tasks, tasks as a sample", "", r["ours"].split("(")[1].split(";")[0]
                                                      .rstrip(")"))} for r in select(r"^SMILE beats .* over \d tasks")]
    return table(rows, ["claim", "number", "tasks", "verdict"], ["claim", "ours [95% interval]", "tasks: wins, losses", "verdict"])


def fixed_rule(column: str) -> dict:
    """{task: the fixed rule's value in `column`} of results/main5/table2_naive_spl.csv: d_left, the share of D it
    still trains on at its end; second_half_change, its score's change over its second half."""
    import csv

    rows = csv.DictReader((MAIN / "table2_naive_spl.csv").read_text().splitlines())
    return {r["task"]: float(r[column]) for r in rows if r["rule"].startswith("fixed") and r.get(column)}


def d_left() -> dict:
    return fixed_rule("d_left")


def other_figures() -> str:
    return compact(r"^Fig. [46]: |^Fig. 5: .* at 2e7 samples")  # Fig. 5 at 2e6 too: claims.md


def fig7() -> str:
    """Fig. 7 (5% and 14% expert data) in a sentence per fraction: SMILE against RIL-Co, BC and w/o filtering."""
    out = []
    def said(pattern):  # "holds on HalfCheetah; inconclusive on Walker2d", and the tasks still short of seeds
        v = by_verdict(pattern)
        v["short of seeds"] = [t.removesuffix("-v4") for t in TASKS for name, r in claims().items()
                               if re.search(pattern.format(t=re.escape(t)), name) and r["verdict"].startswith("inconclusive (")]
        return "; ".join(f"{x} on {listing(ts)}" for x, ts in v.items() if ts) or "no runs"

    for f in ("5%", "14%"):
        beats = [f"{m} ({said(f'^{f} expert data: SMILE beats {re.escape(m)} on {{t}}$')})"
                 for m in ("RIL-Co", "BC", "SMILE w/o filtering")]
        stable = said(f"^Fig. 7: SMILE is more stable than RIL-Co, {f} expert data, {{t}}$")
        out.append(f"With {f} expert data SMILE beats {', '.join(beats)}; more stable than RIL-Co ({stable})")
    return ". ".join(out) + "."


def ceiling() -> str:
    """Why an offline method can sit at the expert: each data set's mean return per noise level on the score's scale
    (0 random, 1 the expert's reference), and the share of its trajectories at 0.95 or more, from the runs' records."""
    from reproduction import stats

    sets = [("main", e, "all levels") for e in TASKS[:3]] + [("fraction0.05", e, "5% expert data") for e in TASKS[1:3]]
    rows, levels = [], None
    for group, env, name in sets:
        path = MAIN / "runs" / group / env / "bc_seed0.json"
        if not path.exists():
            continue
        agg = json.loads(path.read_text())
        ret, noise = np.array(agg["traj_returns"]), np.array(agg["traj_noise"])
        score = stats.normalised(ret, env, stats.reference_of([agg], env))
        levels = levels or sorted(set(noise.tolist()))
        bins = [noise == x for x in levels if x < 0.5] + [noise > 0.5]  # the levels above 0.5 together
        cells = [f"{score[b].mean():.2f}" if b.any() else "-" for b in bins]
        rows.append(f"| {env}, {name} | {(score >= 1 - stats.TOLERANCE).mean():.0%} | " + " | ".join(cells) + " |")
    if not rows:
        return "no runs"
    names = [f"{x:g}" for x in levels if x < 0.5] + [f"{min(x for x in levels if x > 0.5):g}-{max(levels):g}"]
    return "\n".join(["| data set | at 0.95 or more | noise " + " | ".join(names) + " |",
                      "|---|---|" + "---|" * len(names)] + rows)


def checkpoints(methods=("SMILE w/o filtering", "BC", "ILEED", "COIL", "GAIL", "RIL-Co")) -> str:
    """The checkpoint setup's comparisons, a sentence per baseline: on which tasks each verdict."""
    out = []
    for m in methods:
        v = by_verdict(f"^Checkpoint setup: SMILE beats {re.escape(m)} on {{t}}$")
        if any(v.values()):
            out.append(f"SMILE beats {m}: " + "; ".join(f"{x} on {listing(ts)}" for x, ts in v.items() if ts) + ".")
    return " ".join(out)


def guard() -> str:
    """REPORT's sentence on the mixture study (reproduction/mixtures.py, from the committed aggregates): the goal's
    verdict, then each decided row of its claims under its verdict (the reach rows with their intervals), and how
    many rows are still pending."""
    from reproduction import mixtures

    table = mixtures.rows()
    out = []
    for claim in (f"reaches {mixtures.GOAL} of the expert", "beats SMILE", "beats SMILE w/o filtering", "beats BC",
                  "is no worse than SMILE"):
        mine = [r for r in table if r[1] == f"the remedy {claim}" and not r[5].startswith("pending")]
        said = lambda r: study_name(r[0]) + (f" ({r[2].split(' ')[0]} {r[3]})" if "reaches" in claim else "")  # noqa: E731
        if mine:
            out.append(f"{claim}: {under_verdicts(mine, said)}")
    pending = sum(r[5].startswith("pending") for r in table)
    return (f"its goal is {goal_verdict(table)}; " + "; ".join(out)
            + f" ({pending} of its {len(table)} rows pending).")


HYPOTHESES = {"a": "(a) resolution: t(tau) ties, the late drops are noise", "b": "(b) distance, not direction",
              "c": "(c) saturation", "d": "(d) fit"}  # results/mixtures/PREREGISTRATION.md, part 1


def mechanism() -> str:
    """The mixture probe's verdict on each pre-registered hypothesis (results/mixtures/mechanism.md's first table)."""
    text = (ROOT / "results" / "mixtures" / "mechanism.md").read_text()
    first_table = text.split("\n| ", 1)[1].split("\n\n")[0].splitlines()[2:]
    verdicts = {cells[0]: cells[-1] for cells in ([c.strip() for c in line.strip("|").split("|")] for line in first_table)
                if cells[0]}
    return "; ".join(f"{HYPOTHESES[h]}: {v}" for h, v in verdicts.items())


def fig6_guard() -> str:
    """The findings' clause on the guard: whether it brought any checkpoint set to the study's goal."""
    from reproduction import mixtures

    reach = [r for r in mixtures.rows() if r[0].startswith("Fig. 6") and r[1].startswith("the remedy reaches")]
    if any(r[5].startswith("pending") for r in reach):
        return ""
    fixed = [study_name(r[0]) for r in reach if r[5] == "holds"]
    return (f"; the label-free guard `--filter-confidence 2` brings {listing(fixed)} to {mixtures.GOAL} of the expert"
            if fixed else f"; the label-free guard `--filter-confidence 2` brings none to {mixtures.GOAL} of the expert")


def goal_verdict(table: list) -> str:
    """The mixture study's goal in a word or three: met, not met, already not met (a row that decides it has failed
    while others are pending), or pending."""
    from reproduction import mixtures

    return mixtures.goal(table).split(":")[0].replace("not met, already", "already not met")


def under_verdicts(rows: list, name=lambda r: study_name(r[0])) -> str:
    """The mixture study's rows named under their verdicts: "holds on A, B, inconclusive on C"."""
    return ", ".join(f"{v} on {', '.join(name(r) for r in rows if r[5] == v)}"
                     for v in ("holds", "level", "inconclusive", "does not hold") if any(r[5] == v for r in rows))


def study_name(label: str) -> str:
    """A mixture study's data set as prose: "Fig. 6 checkpoints, Hopper-v4" -> "Hopper", "medium-expert, Hopper-v4"
    -> "Hopper (medium-expert)", "noise, Hopper-v4 (main draw)" -> "Hopper (noise)"."""
    kind, task = label.split(" (")[0].split(", ")
    task = task.removesuffix("-v4")
    kind = kind.replace(" run's checkpoints", "")
    return task if kind == "Fig. 6 checkpoints" else f"{task} ({kind})"


def flag() -> str:
    """README's word on --filter-confidence 2: the mixture study's goal, the reach rows with their intervals and the
    noise rows (reproduction/mixtures.py, from the committed aggregates)."""
    from reproduction import mixtures

    table = mixtures.rows()
    decided = [r for r in table if not r[5].startswith("pending")]
    reach = [r for r in decided if r[1] == f"the remedy reaches {mixtures.GOAL} of the expert"]
    noise = [r for r in decided if r[1] == "the remedy is no worse than SMILE"]
    helped = {r[0]: r[5] == "holds" for r in decided if r[1] == "the remedy beats SMILE"}
    left = {label: n.split(" ")[0] for label, who, n, _ in mixtures.final_d_rows() if who == "SMILE" and label in helped}
    out = (f"Its pre-registered goal is {goal_verdict(table)} "
           f"([results/mixtures/](results/mixtures/claims.md), {mixtures.SEEDS} seeds, 2e7 samples): it reached "
           + ", ".join(f"{r[2].split(' ')[0]} {r[3]} ({study_name(r[0])})" for r in reach)
           + f" of the expert ({mixtures.GOAL} needed; unnamed sets are Fig. 6's checkpoints); no worse than SMILE on "
           f"noise data: " + (under_verdicts(noise) or "pending") + ".")
    if left:
        out += (' "Beats SMILE" holds on ' + (", ".join(study_name(k) for k in left if helped[k]) or "no set")
                + " and not on " + (", ".join(study_name(k) for k in left if not helped[k]) or "any other")
                + "; SMILE's filter had left "
                + ", ".join(f"{n} ({study_name(k)})" for k, n in left.items()) + " trajectories in D (median).")
    return out


def reference() -> str:
    """The experts' references: mean, spread, episodes and standard error on the scale (results/expert_returns.json)."""
    refs = json.loads((ROOT / "results" / "expert_returns.json").read_text())
    rand = json.loads((ROOT / "results" / "random_returns.json").read_text())
    out = ["| task | reference (episodes) | std over episodes | lowest episode | standard error, share of the scale |",
           "|---|---|---|---|---|"]
    for env in TASKS:
        r, gap = refs[env], refs[env]["mean"] - rand[env]["mean"]
        out.append(f"| {env} | {r['mean']:.1f} ({r['episodes']}) | {r['std']:.1f} | {r['min']:.1f} | "
                   f"{r['std'] / np.sqrt(r['episodes']) / gap:.3f} |")
    return "\n".join(out)


def holdout() -> str:
    """Reacher's early stop against the end of the run (results/holdout/Reacher-v4_early_stop_verdict.json)."""
    v = json.loads((ROOT / "results" / "holdout" / "Reacher-v4_early_stop_verdict.json").read_text())
    return (f"stopping at the lowest held-out loss (iterations {', '.join(map(str, v['stop_iterations']))}) scores "
            f"{', '.join(f'{x:.2f}' for x in v['stop'])} against {', '.join(f'{x:.2f}' for x in v['end'])} at the end "
            f"of 1e7 samples: d = {v['d']:+.3f} [{v['ci'][0]:.2f}, {v['ci'][1]:.2f}], {len(v['seeds'])} seeds, "
            f"exact p = {v['p']:.2g}: {v['verdict']}")


def spl_budget(row: dict) -> str:
    """"2e6" or "2e7 (ran 1.1e7-1.3e7)": the samples a Tab. 2 row's runs were given, and ran where they stopped
    earlier (their D was empty), from its budget cell."""
    given, _, ran = row["budget"].partition(" ran ")
    short = lambda x: re.sub(r"e\+0(\d)", r"e\1", x)  # noqa: E731  2e+06 -> 2e6
    return short(given.split(" samples")[0]) + (f" (ran {short(ran.removesuffix(' samples'))})" if ran else "")


def table2_by_task() -> str:
    """Tab. 2 one line per task: the fixed rule, 0.01 (ours; its budget, how much of D it still has) and our median rule."""
    c, fixed, median = claims(), "naive SPL (fixed 0.01, ours)", "naive SPL (median rule, ours)"
    left = d_left()
    change = fixed_rule("second_half_change")
    out = ["| task | fixed rule: samples | score [95%] | D left | second half | near random | SMILE at its samples: d "
           "[95%] | median rule: score [95%] | near random | SMILE beats it | paper (of its SMILE) |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for env in TASKS:
        row = lambda claim: c.get(claim) or c.get(claim + " (second draw)")  # noqa: E731
        f_near, f_beat = row(f"Tab. 2: {fixed} collapses to near random on {env}"), row(f"Tab. 2: SMILE beats {fixed} on {env}")
        m_near, m_beat = row(f"Tab. 2: {median} collapses to near random on {env}"), row(f"Tab. 2: SMILE beats {median} on {env}")
        draw = " (second draw)" if c.get(f"Tab. 2: {fixed} collapses to near random on {env} (second draw)") else ""
        cell = lambda r, f: "-" if r is None else f(r)  # noqa: E731
        out.append(f"| {env}{draw} | {cell(f_near, spl_budget)} | {cell(f_near, score)} | "
                   f"{format(left[env], '.0%') if env in left else '-'} | "
                   f"{format(change[env], '+.2f') if env in change else '-'} | "
                   f"{cell(f_near, lambda r: r['verdict'])} | {cell(f_beat, lambda r: score(r) + ': ' + r['verdict'])} | "
                   f"{cell(m_near, score)} | {cell(m_near, lambda r: r['verdict'])} | "
                   f"{cell(m_beat, lambda r: r['verdict'])} | {cell(m_near, lambda r: r['paper'].removesuffix(' of SMILE'))} |")
    return "\n".join(out)


def table2_reading() -> str:
    """What Tab. 2's rows say together: where each rule is near random (and the paper's), where D emptied, and SMILE
    beside the fixed rule there."""
    c, fixed = claims(), "naive SPL (fixed 0.01, ours)"
    near = where(f"^Tab. 2: {re.escape(fixed)} collapses to near random on {{t}}", "holds")
    rows = {t: c.get(f"Tab. 2: {fixed} collapses to near random on {t}") or
            c.get(f"Tab. 2: {fixed} collapses to near random on {t} (second draw)") for t in TASKS}
    budgets, empty = {}, []  # given budget -> tasks; the tasks whose runs stopped early, D empty
    for t, r in rows.items():
        if r is not None:
            given, _, ran = spl_budget(r).partition(" (ran ")
            budgets.setdefault(given, []).append(t.removesuffix("-v4"))
            if ran:
                empty.append(t.removesuffix("-v4"))
    smile_there = []
    for t in near:
        r = c.get(f"Tab. 2: SMILE beats {fixed} on {t}-v4") or c.get(f"Tab. 2: SMILE beats {fixed} on {t}-v4 (second draw)")
        smile_there.append(f"{t}: SMILE at the same samples {r['ours'].split('(')[1].split(' vs')[0]}, "
                           f"{score(r)}, {r['verdict']}")
    median = where("^Tab. 2: naive SPL .median rule, ours. collapses to near random on {t}", "holds")
    early = (f" The rows of {listing(budgets['2e6'])} at 2e6 stop with most of D left: they do not test a collapse "
             f"until their runs to an empty D or 2e7 land." if "2e6" in budgets else "")
    kept = [v for t, v in d_left().items() if t.removesuffix("-v4") not in empty]  # the share of D left at the end
    paper_near = [t.removesuffix("-v4") for t, r in rows.items()  # the paper's naive SPL on the scale of its SMILE
                  if r is not None and float(r["paper"].split(" of ")[0]) < 0.25]
    return (f"The fixed rule ({'; '.join(f'{b} samples at most on {listing(ts)}' for b, ts in budgets.items())}) empties D on "
            f"{listing(empty)}"
            + (f" ({min(kept):.0%}-{max(kept):.0%} of it left{' on the others' * bool(empty)})" if kept else "")
            + f" and is near random on {listing(near)}" + (f" ({'; '.join(smile_there)})" if smile_there else "")
            + f"; the paper's naive SPL is near random on {listing(paper_near)}"
            + f"; our median rule at 2e7 is near random on {listing(median)}.{early}")


def secondary() -> str:
    """Fig. 2's other claims in a sentence each."""
    c = claims()
    ileed = by_verdict("^Fig. 2: ILEED falls short of the expert on {t}$")
    coil = where("^Fig. 2: COIL falls short of the expert on {t}$", "holds")
    stable = by_verdict("^Fig. 2: SMILE is more stable than RIL-Co on {t}$")
    moved = [f"{t.removesuffix('-v4')} {m.group(1)}" for t in TASKS if (m := re.search(  # where the verdict depends on them
        r"; ([a-z ]+ at \d+ of \d+) neighbouring choices", c.get(f"Fig. 2: SMILE is more stable than RIL-Co on {t}", {}).get("ours", "")))]
    over = {f"{a} beats {b}": c.get(f"Fig. 2: {a} beats {b} over 6 tasks") for a in ("ILEED", "COIL") for b in ("BC", "GAIL")}
    return "\n".join([
        f"- *ILEED and COIL struggle to reach the expert*: COIL falls short on {listing(coil)}; ILEED falls short on "
        f"{listing(ileed['holds'])}, does not on {listing(ileed['does not hold'])} (inconclusive on "
        f"{listing(ileed['inconclusive'])}).",
        "- *ILEED and COIL outperform BC and GAIL* (over the six tasks): "
        + "; ".join(f"{k}: {r['verdict']}, {score(r)}" for k, r in over.items() if r) + ".",
        f"- *RIL-Co reaches the expert on Humanoid*: {c['Fig. 2: RIL-Co reaches the expert on Humanoid-v4']['verdict']} "
        f"({score(c['Fig. 2: RIL-Co reaches the expert on Humanoid-v4'])}); *it fails on HalfCheetah*: falls short "
        f"{c['Fig. 2: RIL-Co falls short of the expert on HalfCheetah-v4']['verdict']} "
        f"({score(c['Fig. 2: RIL-Co falls short of the expert on HalfCheetah-v4'])}).",
        f"- *SMILE fluctuates less than RIL-Co* (the spread of its second-half evaluations): holds on "
        f"{listing(stable['holds'])}, does not hold on {listing(stable['does not hold'])}, inconclusive on "
        f"{listing(stable['inconclusive'])}" + (f"; at other choices of the matched evaluations {', '.join(moved)}"
                                                 if moved else "") + "."])


def filter_summary() -> str:
    """Fig. 3 and Table 1 in a sentence each."""
    pat = {"drops": "^Fig. 3: the filter drops noisier demonstrations than it keeps on {t}$",
           "clean": "^Fig. 3: the noise-free demonstrations are still in D at the end on {t}$",
           "grow": "^Table 1: predicted steps grow with the demonstration's return on {t}$",
           "shrink": "^Table 1: predicted steps shrink as the policy improves on {t}$"}
    v = {k: by_verdict(p) for k, p in pat.items()}
    return "\n".join([
        f"- It drops noisier demonstrations than it keeps: holds on {listing(v['drops']['holds'])}.",
        f"- The noise-free demonstrations are still in D at the end: holds on {listing(v['clean']['holds'])}; does "
        f"not hold on {listing(v['clean']['does not hold'])}.",
        f"- t(tau) grows with the demonstration's return (Table 1): holds on {listing(v['grow']['holds'])}; "
        f"inconclusive on {listing(v['grow']['inconclusive'])}.",
        f"- t(tau) shrinks as the policy improves: holds on {listing(v['shrink']['holds'])}; inconclusive on "
        f"{listing(v['shrink']['inconclusive'])}."])


def power_summary() -> str:
    """How many rows are inconclusive, and what their cells could have decided."""
    inconclusive = [r for r in claims().values() if r["verdict"].startswith("inconclusive")]
    rows = [r for r in inconclusive if r["power"] and not r["power"].endswith("steps")]  # not Fig. 5's argmax rows
    diff = sorted(float(r["power"].lstrip("±")) for r in rows if r["power"].startswith("±"))
    one = sorted(max(float(x) for x in re.findall(r"[-+±] ?(\d+\.\d+)", r["power"].split(" ", 1)[1]))
                 for r in rows if not r["power"].startswith("±"))  # "0.95 -0.13 / +0.18": the larger side
    pees = [float(r["holm"]) for r in claims().values() if r["holm"]]
    few = sum(r["verdict"].startswith("inconclusive (") for r in inconclusive)  # "inconclusive (2 seeds < 3)"
    return (f"{len(inconclusive)} rows are inconclusive ({few} for lack of seeds). Of the "
            f"others, {len(diff)} are differences whose cells decide a true d "
            f"beyond ±{np.median(diff):.2f} (median; from ±{diff[0]:.2f} to ±{diff[-1]:.2f}) with 80% power, and "
            f"{len(one)} are one method against a threshold, decided beyond ±{np.median(one):.2f} of it (median). "
            f"{len(pees)} rows have a permutation p; after Holm's correction the smallest is {min(pees):.3f}."
            if diff and one and pees else "no inconclusive row")


BLOCKS = {"headline": headline, "findings": findings, "full-budget": full_budget, "seeds": seeds, "reaches": reaches,
          "over-tasks": over_tasks, "reference": reference, "secondary": secondary,
          "table2-by-task": table2_by_task, "table2-reading": table2_reading, "filter-summary": filter_summary,
          "other-figures": other_figures, "checkpoints": checkpoints, "fig7": fig7, "ceiling": ceiling, "power": power_summary,
          "holdout": holdout, "guard": guard, "flag": flag, "mechanism": mechanism}


def rendered(text: str) -> str:
    """The document with every block rewritten from the results; a block named in no BLOCKS entry is an error."""
    def fill(m):
        if m.group(2) not in BLOCKS:
            raise KeyError(f"no block named {m.group(2)!r} (reproduction/render_docs.py BLOCKS)")
        return m.group(1) + BLOCKS[m.group(2)]().rstrip("\n") + "\n" + m.group(4)
    return BLOCK.sub(fill, text)


def render(check: bool = False, docs: list = DOCS) -> list:
    """Rewrite (or with check, only compare) each document's blocks; returns [(document, block)] that differ."""
    differ = []
    for doc in docs:
        text = doc.read_text()
        new = rendered(text)
        if new != text:
            old_blocks = {m.group(2): m.group(3) for m in BLOCK.finditer(text)}
            name = doc.relative_to(ROOT) if doc.is_relative_to(ROOT) else doc
            differ += [(name, m.group(2)) for m in BLOCK.finditer(new) if old_blocks.get(m.group(2)) != m.group(3)]
            if not check:
                doc.write_text(new)
    return differ


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="only compare; exit 1 when a block differs")
    a = ap.parse_args(argv)
    differ = render(check=a.check)
    for doc, block in differ:
        print(f"{doc}: block {block!r} {'differs from its rendering' if a.check else 'rewritten'}")
    return 1 if a.check and differ else 0


if __name__ == "__main__":
    sys.exit(main())
