"""The mixture study's rows (reproduction/mixtures.py): the pre-registered comparisons, from the aggregates."""

import json
import re
import shutil

import pytest

from reproduction import mixtures as mx

MAIN5_CKPT = mx.MAIN5 / "checkpoints" / "HalfCheetah-v4"


@pytest.fixture
def study(tmp_path, monkeypatch):
    """A results/mixtures/ whose 'remedy' on HalfCheetah's checkpoint set is main5's SMILE runs, copied."""
    monkeypatch.setattr(mx, "OUT", tmp_path)
    monkeypatch.setattr(mx, "MIXTURES", [("ckpt", "HalfCheetah-v4", "mix_checkpoints",
                                          {m: MAIN5_CKPT for m in ("smile", "smile_no_filter", "bc")})])
    monkeypatch.setattr(mx, "NOISE", [])
    dst = tmp_path / "runs" / "mix_checkpoints" / "HalfCheetah-v4"
    dst.mkdir(parents=True)
    for s in range(5):
        shutil.copy(MAIN5_CKPT / f"smile_seed{s}.json", dst / f"{mx.REMEDY}_seed{s}.json")
    return dst


def test_rows_follow_the_preregistered_rule(study):
    rows = {r[1]: r for r in mx.rows()}
    assert rows["the remedy reaches 0.9 of the expert"][5] == "does not hold"  # main5's SMILE: 0.593 [0.57, 0.61]
    assert rows["the remedy reaches 0.9 of the expert"][2].startswith("0.593")
    assert rows["the remedy beats SMILE"][2].startswith("d = +0.000")  # the same runs: no difference
    assert rows["the remedy beats SMILE"][5] != "holds"
    assert rows["the remedy beats SMILE w/o filtering"][2].startswith("d = +0.260")  # main5's claims.md row
    assert rows["the remedy beats SMILE w/o filtering"][5] == "holds"
    assert mx.goal(mx.rows()).startswith("not met: 1 of its 3 rows")


def test_a_row_waits_for_its_seeds_and_never_mixes_data_sets(study):
    (study / f"{mx.REMEDY}_seed4.json").unlink()
    assert all(r[5] == "pending (the remedy 4 of 5 seeds landed)" or r[5] == "pending (the remedy 4, its rival 5 of 5 seeds landed)" for r in mx.rows())
    assert mx.goal(mx.rows()).startswith("pending")
    shutil.copy(MAIN5_CKPT / "smile_seed4.json", study / f"{mx.REMEDY}_seed4.json")
    other = json.loads((study / f"{mx.REMEDY}_seed0.json").read_text())
    other["dataset_sha256"] = "0" * 64  # a run on another file
    (study / f"{mx.REMEDY}_seed0.json").write_text(json.dumps(other))
    assert {r[5] for r in mx.rows() if "beats" in r[1]} == {"not comparable (other data sets)"}


def test_no_worse_than():
    res = {"ci": (-0.01, 0.05), "n": (5, 5)}
    assert mx.no_worse(res)["verdict"] == "holds"
    assert mx.no_worse({**res, "ci": (-0.10, -0.03)})["verdict"] == "does not hold"
    assert mx.no_worse({**res, "ci": (-0.05, 0.05)})["verdict"] == "inconclusive"
    assert mx.no_worse({**res, "n": (2, 5)})["verdict"].startswith("inconclusive (2 seeds")


def test_the_committed_rows_are_their_rendering():
    assert mx.main(["--check"]) == 0, "rerun: python -m reproduction.mixtures"


def test_the_goal_is_not_met_once_one_of_its_rows_does_not_hold_even_with_others_pending():
    """The goal is a conjunction: one row that does not hold decides it; an inconclusive one does not."""
    row = lambda where, claim, verdict: (where, claim, "", "", "", verdict)  # noqa: E731
    table = [row("A", "the remedy reaches 0.9 of the expert", "does not hold"),
             row("B", "the remedy beats BC", "pending (the remedy 2, its rival 5 of 5 seeds landed)")]
    assert mx.goal(table) == ("not met, already: the remedy reaches 0.9 of the expert on A does not hold (1 of its 2 "
                              "rows still pending)")
    assert mx.goal([row("A", "the remedy beats BC", "inconclusive"), table[1]]).startswith("pending: 1 of its 2")


def test_the_report_and_readme_sentences_name_each_decided_row_once_with_the_reach_intervals():
    """REPORT's guard block and README's flag block (render_docs) from mixtures.rows(): the goal's verdict, each
    decided row of the goal's claims under its verdict with its data set named once, the reach rows' intervals, and
    the count of pending rows as the table has it."""
    from reproduction import render_docs

    text, readme, table = render_docs.guard(), render_docs.flag(), mx.rows()
    verdict = {"not met, already": "already not met"}.get(mx.goal(table).split(":")[0], mx.goal(table).split(":")[0])
    assert text.startswith(f"its goal is {verdict}; ") and readme.startswith(f"Its pre-registered goal is {verdict} ")
    clauses = dict(c.split(": ", 1) for c in text.removeprefix("its goal is ").rsplit(" (", 1)[0].split("; ")[1:])
    said = {}
    for claim, listing in clauses.items():
        for part in re.split(r", (?=holds|level|inconclusive|does not hold)", listing):
            verdict = re.match(r"holds|level|inconclusive|does not hold", part).group(0)
            names = re.sub(r" \(\d\.\d{3} \[[^]]*\]\)", "", part.split(" on ", 1)[1]).split(", ")
            said.update({(claim, name): verdict for name in names})
    decided = {(r[1].removeprefix("the remedy "), render_docs.study_name(r[0])): r[5] for r in table
               if r[1] in ("the remedy reaches 0.9 of the expert", "the remedy beats SMILE",
                           "the remedy beats SMILE w/o filtering", "the remedy beats BC",
                           "the remedy is no worse than SMILE") and not r[5].startswith("pending")}
    assert said == decided
    for r in table:
        if r[1] == "the remedy reaches 0.9 of the expert" and not r[5].startswith("pending"):
            assert f"{r[2].split(' ')[0]} {r[3]}" in text and f"{r[2].split(' ')[0]} {r[3]}" in readme
    assert text.endswith(f"({sum(r[5].startswith('pending') for r in table)} of its {len(table)} rows pending).")
    for label, who, n, _ in mx.final_d_rows():  # README's hint: how much of D SMILE's own filter left
        assert who != "SMILE" or f"{n.split(' ')[0]} ({render_docs.study_name(label)})" in readme
    reached = [r for r in table if r[0].startswith("Fig. 6") and r[1] == "the remedy reaches 0.9 of the expert"]
    if all(r[5] == "does not hold" for r in reached):
        assert render_docs.fig6_guard().endswith("brings none to 0.9 of the expert")


def test_the_study_names_are_short_and_distinct():
    from reproduction import render_docs

    labels = [m[0] for m in mx.MIXTURES] + [n[0] for n in mx.NOISE]
    names = [render_docs.study_name(label) for label in labels]
    assert names[:3] == ["HalfCheetah", "Hopper", "Walker2d"] and len(set(names)) == len(names)
    assert names[3:] == ["HalfCheetah (independent SAC)", "Hopper (medium-expert)", "Hopper (noise)",
                         "HalfCheetah (noise)", "Walker2d (noise)"]


def test_what_each_filter_left_reads_the_final_d_and_its_labels(study, monkeypatch):
    """final_d_rows: D's size at the end (median) and its demonstrators' mean return over the expert's, from each
    run's kept_trajectories; SMILE w/o filtering (no kept list) counts all of the data."""
    monkeypatch.setattr(mx, "MIXTURES", [("ckpt", "HalfCheetah-v4", "mix_checkpoints",
                                          {m: MAIN5_CKPT for m in ("smile", "smile_no_filter")})])
    rows = {who: (n, share) for _, who, n, share in mx.final_d_rows()}
    run = json.loads((MAIN5_CKPT / "smile_seed0.json").read_text())
    kept = run["summary"]["kept_trajectories"]
    assert rows["SMILE"] == rows["the remedy"]  # the study's 'remedy' here is main5's SMILE, copied
    assert rows["SMILE w/o filtering"][0] == f"100 of {len(run['traj_returns'])}"
    import numpy as np

    shares = []
    for s in range(5):
        r = json.loads((MAIN5_CKPT / f"smile_seed{s}.json").read_text())
        shares.append(np.mean(np.array(r["traj_returns"])[r["summary"]["kept_trajectories"]]) / r["expert_return"])
    assert rows["SMILE"][1] == f"{np.mean(shares):.2f}" and len(kept) < 100
    (study / f"{mx.REMEDY}_seed4.json").unlink()
    assert mx.final_d_rows() == []  # waits for every seed


def test_the_notes_sentence_counts_where_the_note_matched_the_outcome():
    """mixtures.note_match: a set matches when the note spoke in every run and the remedy fell short of its target, or
    in none and it met it; a set where it spoke in some runs only is counted apart; SMILE's rows and pending sets are
    not judged."""
    rows = [("A", "the remedy", 5, 0, "-", "reaches 0.9 of the expert: 0.370, does not hold"),
            ("B", "the remedy", 5, 5, "2500", "reaches the expert: 0.999, holds"),
            ("C", "the remedy", 5, 5, "15000", "reaches 0.9 of the expert: 0.674, does not hold"),
            ("D", "the remedy", 5, 2, "2500", "reaches 0.9 of the expert: 0.690, does not hold"),
            ("E", "the remedy", 5, 0, "-", "reaches the expert: 0.999, holds"),
            ("F", "the remedy", 3, 0, "-", "pending"), ("G", "SMILE", 5, 5, "2500", "")]
    assert mx.note_match(rows) == ("It matched the outcome on 2 of 4 decided data sets: it was silent on A; spoke on "
                                   "B; it spoke in some runs only on 1.")


def test_the_notes_come_from_each_landed_runs_log_and_outlive_it(study, tmp_path):
    """--notes reads each landed run's filter notes from its launcher log (progress bars' carriage returns
    included), records the log's SHA-256 and the run's provenance, and keeps what it read once the log is gone."""
    logs = tmp_path / "logs"
    logs.mkdir()
    note = ("note: filter pass at iteration 15000: for 48 of the 89 trajectories in D the decision t(tau) <= 1 lies "
            "within 2 standard errors of its own noise, so the filter decides on little here")
    (logs / f"mix_checkpoints_HalfCheetah-v4_{mx.REMEDY}_seed0.log").write_text(f"smile 10%\r{note}\nnote: MuJoCo: x\n")
    (logs / f"mix_checkpoints_HalfCheetah-v4_{mx.REMEDY}_seed1.log").write_text("iter 0 return 1.0\n")
    assert mx.main(["--notes", str(logs)]) == 0
    runs = json.loads((tmp_path / "notes.json").read_text())["runs"]
    assert sorted(runs) == [f"mix_checkpoints/HalfCheetah-v4/{mx.REMEDY}_seed{s}" for s in (0, 1)]
    first = runs[f"mix_checkpoints/HalfCheetah-v4/{mx.REMEDY}_seed0"]
    assert first["notes"] == [{"iteration": 15000, "unclear": 48, "in_d": 89}] and len(first["log_sha256"]) == 64
    assert first["seed"] == 0 and first["dataset_sha256"] == json.loads((study / f"{mx.REMEDY}_seed0.json").read_text())["dataset_sha256"]
    assert mx.note_rows(mx.rows()) == [("ckpt", "the remedy", 2, 1, "15000",
                               "reaches 0.9 of the expert: 0.593, does not hold")]
    shutil.rmtree(logs)
    logs.mkdir()
    mx.collect_notes(logs)  # the logs are gone: what was read stays
    assert json.loads((tmp_path / "notes.json").read_text())["runs"] == runs
    assert mx.main(["--notes", str(tmp_path / "nowhere")]) == 2


def test_the_mechanism_sentence_gives_each_hypothesis_its_verdict_from_the_probe():
    """render_docs.mechanism: each hypothesis of mechanism.md's first table once, with that table's verdict."""
    from reproduction import render_docs

    rows = [line.strip("|").split("|") for line in (mx.OUT / "mechanism.md").read_text().splitlines()
            if re.match(r"\| [a-d] \|", line)]
    said = dict(part.rsplit(": ", 1) for part in render_docs.mechanism().split("; "))
    assert said == {render_docs.HYPOTHESES[r[0].strip()]: r[-1].strip() for r in rows}
    assert len(said) == 4 and said[render_docs.HYPOTHESES["a"]] == "holds"
