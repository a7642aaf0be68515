"""Tests of reproduce.ipynb and experiments.py: the notebook runs end to end in the smoke profile (launching the
real CLIs on tiny budgets) and writes every figure and table; the plans and the resume logic behave."""

import json
import os
import shutil
import time

import nbformat
import pytest
from nbclient import NotebookClient

import experiments as ex

FIGURES = ["fig1_one_step_generator.png", "fig2_mujoco_learning_curves.png", "fig2_full_budget_HalfCheetah.png",
           "fig3_filter_stages.png", "fig4_naive_reverse.png", "fig5_conditioned_q.png", "fig6_checkpoints.png",
           "fig7_expert_fraction.png"]
TABLES = ["fig2_final_returns.md", "table1_predicted_steps.md", "table1_predicted_steps.csv", "table2_naive_spl.md",
          "table2_naive_spl.csv", "results_table.md", "claims.md", "fig3_filter_stages.json",
          "fig5_conditioned_q.json", "bench_decisions_HalfCheetah-v4.json"]


def test_notebook_smoke_profile(monkeypatch):
    res, fig = ex.results_dir("smoke"), ex.figures_dir("smoke")
    shutil.rmtree(res, ignore_errors=True)  # aggregates and figures are remade; finished smoke runs are reused
    shutil.rmtree(fig, ignore_errors=True)
    monkeypatch.setenv("SMILE_PROFILE", "smoke")
    monkeypatch.setenv("SMILE_JOBS", "2")
    t0 = time.time()
    nb = nbformat.read(ex.ROOT / "reproduce.ipynb", as_version=4)
    NotebookClient(nb, timeout=1200, kernel_name="python3", resources={"metadata": {"path": str(ex.ROOT)}}).execute()
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors, errors
    for name in FIGURES:
        assert (fig / name).stat().st_size > 10_000 and (fig / name).stat().st_mtime >= t0, name
    for name in TABLES:
        assert (res / name).stat().st_size > 50, name
    # every planned run finished and was reduced to an aggregate that records how it was made
    plan = ex.plan("smoke")
    assert all(r.finished() for r in plan)
    for r in plan:
        agg = json.loads((res / "runs" / f"{r.name}.json").read_text())
        assert agg["seed"] == r.seed and len(agg["git_commit"]) >= 7 and r.method.split("_")[0] in agg["command"]
        assert agg["progress"][-1]["samples"] > 0
    # Fig. 5: six curves over t' = 0..T from the trained denoiser, Prop. 3.4's argmax at 0 for the clean argument
    q = json.loads((res / "fig5_conditioned_q.json").read_text())
    assert sorted(q["curves"]) == sorted(["pi0|pi3", "pi3|pi0", "pi0|pi5", "pi5|pi0", "pi0|pi7", "pi7|pi0"])
    assert all(len(c) == q["T"] + 1 for c in q["curves"].values())
    bench = json.loads((res / "bench_decisions_HalfCheetah-v4.json").read_text())
    assert bench["ratio"] > 2  # T = 10 denoiser passes cannot be as cheap as one policy pass
    # Table 2 has a row per task and the smoke task's numbers
    t2 = (res / "table2_naive_spl.csv").read_text().splitlines()
    assert t2[1].startswith("HalfCheetah-v4,") or any(l.startswith("HalfCheetah-v4,") for l in t2)


def test_plans_cover_every_figure_with_distinct_folders():
    for profile in ex.PROFILES:
        plan = ex.plan(profile)
        assert len({r.out for r in plan}) == len(plan), profile  # no two runs share a folder
        groups = {r.group for r in plan}
        assert {"main", "reverse", "checkpoints", "fraction0.05", "fraction0.14"} <= groups, profile
        methods = {r.method for r in plan if r.group == "main"} | {r.method for r in plan if r.group == "long"}
        assert set(ex.SMILE_VARIANTS) - {"naive_reverse"} <= methods and set(ex.BASELINES) <= methods, profile
    paper = ex.plan("paper")
    assert {r.env for r in paper} == set(ex.TASKS) and {r.seed for r in paper} == {0, 1, 2, 3, 4}
    smile_runs = [r for r in paper if r.method == "smile" and r.group == "main"]
    assert len(smile_runs) == 30 and all("--num-samples" not in r.argv for r in smile_runs)  # the paper's 2e7
    quick = [r for r in ex.plan("quick") if r.group == "main" and r.method == "smile"]
    assert all(r.argv[r.argv.index("--num-samples") + 1] == "2e6" for r in quick)


def test_finished_runs_are_never_redone_and_stale_locks_are_cleared(tmp_path, monkeypatch):
    run = ex.plan("smoke")[0]
    monkeypatch.setattr(run, "out", tmp_path / "run" / "seed0")
    run.out.mkdir(parents=True)
    (run.out / "summary.json").write_text(json.dumps({"status": "interrupted"}))
    assert not run.finished()
    for status in ("finished", "finished: COIL's pool is empty", "stopped: empty data set (naive SPL)"):
        (run.out / "summary.json").write_text(json.dumps({"status": status}))
        assert run.finished()
    run.argv = ["false"]  # would fail if it were launched
    assert ex.launch(run, tmp_path / "logs") == "done"
    lock = tmp_path / "x.lock"
    lock.write_text("999999999")  # a launcher that no longer exists
    assert ex._lock(lock) and lock.read_text() == str(os.getpid())
    assert not ex._lock(lock)  # held by a live process (this one)


def test_bad_profile_is_refused():
    with pytest.raises(SystemExit):
        ex.main(["--profile", "nope", "--list"])
