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


def test_the_report_sentence_names_each_decided_checkpoint_row_once():
    """REPORT's guard block (render_docs.guard) from results/mixtures/claims.md: each decided row of the three
    checkpoint sets under its verdict, its task once, and the count of pending rows as the table has it."""
    from reproduction import render_docs

    text, table = render_docs.guard(), mx.rows()
    decided = [r for r in table if r[0].startswith("Fig. 6 checkpoints") and r[1] in (
        "the remedy reaches 0.9 of the expert", "the remedy beats SMILE", "the remedy beats SMILE w/o filtering",
        "the remedy beats BC") and not r[5].startswith("pending")]
    clauses = dict(c.split(": ", 1) for c in text.split(" (")[0].split("; "))
    for data, claim, *_, verdict in decided:
        said = clauses[claim.removeprefix("the remedy ")]
        task = data.split(", ")[-1].removesuffix("-v4")
        assert any(part.startswith(f"{verdict} on") and task in part.split(" on ", 1)[1].split(", ")
                   for part in re.split(r", (?=holds|level|inconclusive|does not hold)", said)), (claim, task, said)
    assert text.endswith(f"({sum(r[5].startswith('pending') for r in table)} of its {len(table)} rows pending).")
