"""Tests of reproduce.ipynb and reproduction/experiments.py: the notebook runs end to end in the smoke profile (launching the
real CLIs on tiny budgets) and writes every figure and table; the plans and the resume logic behave."""

import json
import os
import re
import shutil
import sys
import time
from pathlib import Path

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

from reproduction import experiments as ex
import smile

FIGURES = ["fig1_one_step_generator.png", "fig2_mujoco_learning_curves.png", "fig2_full_budget_HalfCheetah.png",
           "fig3_filter_stages.png", "fig4_naive_reverse.png", "fig5_conditioned_q.png", "fig6_checkpoints.png",
           "fig7_expert_fraction.png", "fig_aggregate_intervals.png", "ablation_curves.png"]
TABLES = ["fig2_final_returns.md", "table1_predicted_steps.md", "table1_predicted_steps.csv", "table2_naive_spl.md",
          "table2_naive_spl.csv", "results_table.md", "claims.md", "fig3_filter_stages.json",
          "fig5_conditioned_q.json", "bench_decisions_HalfCheetah-v4.json", "aggregate_intervals.json", "ablation_table.md"]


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
    assert str(ex.ROOT) not in json.dumps(bench) and bench["run"].startswith("runs/")  # repo-relative paths
    # Table 2 has a row per task and the smoke task's numbers
    t2 = (res / "table2_naive_spl.csv").read_text().splitlines()
    assert t2[1].startswith("HalfCheetah-v4,") or any(line.startswith("HalfCheetah-v4,") for line in t2)
    # Tab. 2 by the paper's protocol: once group spl's run has landed, the fixed rule's rows are its, against SMILE's
    # main run on the same draw at the samples naive SPL ran; the checkpoint setup compares with RIL-Co too
    fixed = [line.split(",") for line in t2 if line.startswith("HalfCheetah-v4,fixed")]
    assert [row[12] for row in fixed] == ["spl"]
    claims = (res / "claims.md").read_text()
    assert "| Tab. 2: SMILE beats naive SPL (fixed 0.01, ours) on HalfCheetah-v4 |" in claims
    assert "| Checkpoint setup: SMILE beats RIL-Co on HalfCheetah-v4 |" in claims


def test_plans_cover_every_figure_with_distinct_folders():
    for profile in [p for p in ex.PROFILES if p not in ("ablation", "online5e6", "main5", "shortfall", "custom", "mixtures")]:
        plan = ex.plan(profile)
        assert len({r.out for r in plan}) == len(plan), profile  # no two runs share a folder
        groups = {r.group for r in plan}
        assert {"main", "reverse", "checkpoints", "fraction0.05", "fraction0.14"} <= groups, profile
        methods = {r.method for r in plan if r.group == "main"} | {r.method for r in plan if r.group == "long"}
        assert set(ex.SMILE_VARIANTS) - {"naive_reverse", "smile_confident"} <= methods and set(ex.BASELINES) <= methods, profile
    paper = ex.plan("paper")
    assert {r.env for r in paper} == set(ex.TASKS) and {r.seed for r in paper} == {0, 1, 2, 3, 4}
    smile_runs = [r for r in paper if r.method == "smile" and r.group == "main"]
    assert len(smile_runs) == 30 and all("--num-samples" not in r.argv for r in smile_runs)  # the paper's 2e7
    quick = [r for r in ex.plan("quick") if r.group == "main" and r.method == "smile"]
    assert all(r.argv[r.argv.index("--num-samples") + 1] == "2e6" for r in quick)
    main5 = ex.plan("main5")  # the verdicts at five seeds and equal budgets: every run at its method's default budget
    assert len({r.out for r in main5}) == len(main5) and {r.seed for r in main5} == {0, 1, 2, 3, 4}
    assert {r.group for r in main5} == {"main", "checkpoints", "fraction0.05", "fraction0.14", "reverse", "table2", "spl"}
    assert {r.env for r in main5} == set(ex.TASKS)
    fraction = [r for r in main5 if r.group.startswith("fraction")]  # Fig. 7: 3 seeds, SMILE, RIL-Co, BC, w/o filtering
    assert {(r.method, r.seed) for r in fraction} == {(m, s) for m in ("smile", "rilco", "bc", "smile_no_filter")
                                                      for s in (0, 1, 2)}
    assert {ex.budget_of(r) for r in fraction if r.method != "rilco"} == {2e7}
    short = [r for r in main5 if r.group != "spl" and r.method == "naive_spl" or r.group in ("reverse", "table2")]
    assert all(not {"--num-samples", "--env-steps", "--iterations"} & set(r.argv) for r in main5 if r not in short)
    assert {ex.budget_of(r) for r in short} == {2e6} and len([r for r in short if r.method == "naive_spl"]) == 45
    # Tab. 2 by the paper's protocol: naive SPL (fixed rule) at the default budget (it stops when D is empty) on six
    # tasks x 5 seeds, task by task; SMILE beside it where it runs on the second draw, else SMILE's main runs
    spl = [r for r in main5 if r.group == "spl"]
    envs = [r.env for r in spl]  # task by task: each task's runs in one block
    assert [e for k, e in enumerate(envs) if k == 0 or envs[k - 1] != e] == list(ex.PROFILES["main5"].spl)
    assert "--naive-spl" in spl[0].argv and "--spl-rule" not in spl[0].argv
    second = {e for e, draw in ex.PROFILES["main5"].spl.items() if draw} == set(ex.PROFILES["main5"].table2)
    assert second and {(r.env, r.method, r.seed) for r in spl} == {
        (e, m, s) for e in ex.TASKS for s in range(5) for m in ("naive_spl", "smile") if m == "naive_spl" or e in ex.PROFILES["main5"].table2}
    assert {r.dataset for r in spl if r.method == "smile"} == {r.dataset for r in main5 if r.group == "table2" and r.method == "smile"}
    assert {r.dataset for r in spl if r.env == "Hopper-v4"} == {str(ex.ROOT / "data" / "Hopper-v4" / "noise.npz")}
    ckpt = [r for r in main5 if r.group == "checkpoints" and r.method in ex.ONLINE]  # Fig. 6 against GAIL and RIL-Co
    assert {(r.env, r.method, r.seed) for r in ckpt} == {(e, m, s) for e in ex.PROFILES["main5"].ckpt_tasks
                                                         for m in ex.ONLINE for s in range(5)}
    # Tab. 2's second draw: SMILE and naive SPL (fixed rule) on the tasks whose main draw needs another machine, each
    # comparison within one data set; Fig. 4's naive reverse on Hopper (main draw) and HalfCheetah (second draw)
    table2 = [r for r in main5 if r.group == "table2"]
    assert {r.dataset for r in table2} == {str(ex.ROOT / "data" / "table2" / e / "noise.npz") for e in ex.PROFILES["main5"].table2}
    assert {(r.env, r.method) for r in table2 if r.seed == 4} == {(e, m) for e, ms in ex.PROFILES["main5"].table2.items() for m in ms}
    assert {(r.env, r.method) for r in main5 if r.group == "reverse"} == {("Hopper-v4", "naive_reverse")}
    made = {str(path): cmd for path, cmd in ex.datasets("main5")}  # the second draw is made by the same command
    cmd = made[str(ex.ROOT / "data" / "table2" / "Humanoid-v4" / "noise.npz")]
    assert cmd[cmd.index("--out") + 1] == str(ex.ROOT / "data" / "table2" / "Humanoid-v4" / "noise.npz")
    assert cmd[:cmd.index("--out")] == made[str(ex.ROOT / "data" / "Humanoid-v4" / "noise.npz")][:cmd.index("--out")]
    shortfall = ex.plan("shortfall")  # one choice changed per arm, the defaults' runs adopted from main5
    arms = {r.method: r.argv[r.argv.index("--out") + 2:] for r in shortfall}
    assert arms == {"smile": [], **ex.SHORTFALL_ARMS} and {r.env for r in shortfall} == {"Humanoid-v4", "Ant-v4", "Reacher-v4"}


def test_mixtures_plan_is_the_preregistered_one():
    """The mixture study (results/mixtures/PREREGISTRATION.md): the guard on eight sets at 2e7 samples and 5 seeds, the
    comparisons beside it on the two new mixtures, each data set made by its recipe and checked against its expert."""
    runs = ex.plan("mixtures")
    assert len({r.out for r in runs}) == len(runs) == 80 and {r.seed for r in runs} == {0, 1, 2, 3, 4}
    assert all(ex.budget_of(r) == 2e7 and not {"--num-samples", "--iterations"} & set(r.argv) for r in runs)
    guard = [r for r in runs if r.method == "smile_confident"]
    assert len(guard) == 40 and all(r.argv[-2:] == ["--filter-confidence", "2"] for r in guard)
    sets = {(r.group, r.env): Path(r.dataset).relative_to(ex.ROOT).as_posix() for r in runs}
    assert sets[("mix_independent_sac", "HalfCheetah-v4")] == "data/HalfCheetah-v4/independent_sac.npz"
    assert sets[("mix_noise_table2", "Walker2d-v4")] == "data/table2/Walker2d-v4/noise.npz"
    assert {r.method for r in runs if r.group == "mix_medium_expert"} == {"smile_confident", "smile", "smile_no_filter",
                                                                           "bc", "ileed"}
    assert [g for k, g in enumerate(r.group for r in runs) if k == 0 or runs[k - 1].group != g][:2] == [
        "mix_checkpoints", "mix_noise"]  # the checkpoint sets first, then the noise sets
    made = {Path(p).relative_to(ex.ROOT).as_posix(): cmd for p, cmd in ex.datasets("mixtures")}
    cmd = made["data/Hopper-v4/medium_expert.npz"]
    assert cmd[cmd.index("--checkpoint-steps") + 1:cmd.index("--checkpoint-steps") + 3] == ["150000", "500000"]
    assert "experts/independent_sac" in made["data/HalfCheetah-v4/independent_sac.npz"]
    # the independent run's data set is checked against its own card, not the shipped HalfCheetah expert's
    card = json.loads((ex.ROOT / "experts" / "independent_sac" / "HalfCheetah-v4" / "card.json").read_text())
    indep = ex.ROOT / "data" / "HalfCheetah-v4" / "independent_sac.npz"
    assert not ex.replaced_expert("HalfCheetah-v4", card["eval_return_mean"], indep)
    assert ex.replaced_expert("HalfCheetah-v4", card["eval_return_mean"])


def test_online5e6_plan():
    """The online5e6 profile: GAIL and RIL-Co, HalfCheetah, 3 seeds, 5e6 env steps each, nothing else."""
    runs = ex.plan("online5e6")
    assert sorted((r.method, r.seed) for r in runs) == [(m, s) for m in ("gail", "rilco") for s in (0, 1, 2)]
    assert all(r.env == "HalfCheetah-v4" and r.argv[r.argv.index("--env-steps") + 1] == "5000000" for r in runs)


def test_main3_and_ablation_plans():
    """main3: SMILE, w/o filtering, BC, ILEED at the full budget, 3 seeds, six tasks; the reduced groups at 2e6;
    ablation: every arm x 3 seeds x 3 setups, each arm's flag on its command line."""
    main3 = ex.plan("main3")
    for m in ("smile", "smile_no_filter", "bc", "ileed"):
        rs = [r for r in main3 if r.group == "main" and r.method == m]
        assert {(r.env, r.seed) for r in rs} == {(e, s) for e in ex.TASKS for s in (0, 1, 2)}
        assert all(ex.budget_of(r) == 2e7 for r in rs), m
    assert all(ex.budget_of(r) == 2e6 for r in main3 if r.group.startswith(("checkpoints", "reverse", "fraction"))
               and r.method not in ex.ONLINE)
    assert {r.env for r in main3 if r.group == "checkpoints"} == {"Hopper-v4", "HalfCheetah-v4"}
    from baselines import methods as baselines
    for r in (r for r in main3 if r.method in ex.ONLINE):  # a second-half score of several evaluations, not one
        a = baselines.parse_args(r.argv[3:])
        assert a.env_steps == 300_000 and a.env_steps // a.eval_every_samples >= 4, r.name
    assert {(r.env, r.seed) for r in main3 if r.group == "fraction0.05"} == {
        (e, s) for e in ("HalfCheetah-v4", "Walker2d-v4") for s in (0, 1, 2)}
    ab = ex.plan("ablation")
    arms = ["smile", *ex.SMILE_ABLATIONS, "bc"]
    assert len([r for r in ab if not r.group.endswith("long")]) == len(arms) * 3 * 3
    for r in ab:
        assert ex.budget_of(r) == (2e7 if r.group == "ablation_long" else 2e6)
        for flag in ex.SMILE_ABLATIONS.get(r.method, []):
            assert flag in r.argv
        if r.argv[1] == "smile.py":  # the ablation's arms sit on the paper's raw observations, but for the one arm
            assert smile.parse_args(r.argv[2:]).normalize_obs == (r.method == "smile_normalize_obs"), r.name
    assert all(smile.parse_args(r.argv[2:]).normalize_obs for r in main3 if r.argv[1] == "smile.py")  # the default
    assert any("checkpoints.npz" in r.dataset for r in ab)
    est = ex.estimate("paper")  # never run here, so every run is still to do whatever main3 has finished
    assert est["core_hours"] > 0 and set(est["per_method"]) >= {"smile", "bc", "gail"}
    assert 0 <= ex.estimate("main3")["core_hours"] < est["core_hours"]  # only main3's unfinished runs count
    part = ex.estimate("paper", only="Reacher-v4")  # --only narrows the estimate as it narrows the launch
    assert 0 < part["core_hours"] < est["core_hours"] and ex.estimate("paper", only="no such run")["core_hours"] == 0


def test_run_state_reads_the_summary_and_counts_damaged_files_as_unfinished(tmp_path):
    out = tmp_path / "run"
    assert ex.run_state(out) == "unfinished"  # no folder yet
    out.mkdir()
    for text, state in [('{"status": "interrupted"}', "unfinished"), ('{"status": "finished"}', "finished"),
                        ('{"status": "finished: COIL\'s pool is empty"}', "finished"),
                        ('{"status": "stopped: naive SPL dropped every sample"}', "finished"),
                        ('{"status": "diverged"}', "diverged"), ('{"status": "fini', "unfinished"), ("", "unfinished"),
                        ("[1, 2]", "unreadable"), ('{"status": null}', "unreadable"), ("\x00\x01", "unfinished")]:
        (out / "summary.json").write_text(text)
        assert ex.run_state(out) == state, text


FAKE_RUN = """import json, os, signal, sys, pathlib
out = pathlib.Path(sys.argv[1]); out.mkdir(parents=True, exist_ok=True); mode = sys.argv[2]
tries = out / "tries"; tries.write_text(tries.read_text() + "x" if tries.exists() else "x")
if mode == "die_once" and len(tries.read_text()) == 1:
    (out / "summary.json").write_text('{"status": "runn')  # a truncated file, as a kill mid-write would leave
    os.kill(os.getpid(), signal.SIGKILL)
if mode == "fail":
    print("error: something the user must fix"); sys.exit(1)
if mode == "diverge":
    (out / "summary.json").write_text('{"status": "diverged"}'); sys.exit(1)
(out / "summary.json").write_text('{"status": "finished"}')
"""


def test_ray_launcher_retries_a_dead_run_once_and_reports_failures(tmp_path, monkeypatch, capsys):
    """Through Ray on this machine: a finished run is not launched, a run killed by SIGKILL (leaving a truncated
    summary) is retried once and finishes, a run that exits with an error is reported with its log tail and not
    retried, nor is a diverged run; each run that finishes is aggregated at once, and one whose aggregate fails is a
    failure too; main exits 1 when a run failed."""
    script = tmp_path / "fake_run.py"
    script.write_text(FAKE_RUN)
    monkeypatch.setattr(ex, "ROOT", tmp_path)
    monkeypatch.setattr(ex, "make_datasets", lambda profile, runs: None)
    (tmp_path / "data.npz").write_text("")
    runs = []
    for mode in ("done_before", "die_once", "fail", "diverge", "ok"):
        out = tmp_path / "runs" / mode
        runs.append(ex.Run("main", "Fake-v0", mode, 0, str(tmp_path / "data.npz"),
                           [sys.executable, str(script), str(out), mode], out))
    runs[0].out.mkdir(parents=True)
    (runs[0].out / "summary.json").write_text('{"status": "finished"}')
    aggregated = []  # the launcher writes each finished run's aggregate as it lands, never a failed one's

    def aggregate_run(profile, r):  # and an aggregate that fails does not stop the other runs
        aggregated.append(r.name)
        if r.name == runs[1].name:
            raise ValueError("a damaged file")
    monkeypatch.setattr(ex, "aggregate_run", aggregate_run)
    status = ex.run_profile("smoke", jobs=2, runs=runs)
    assert set(status) == {r.name for r in runs[1:]}  # the finished one was not launched
    assert sorted(aggregated) == sorted([runs[1].name, runs[4].name])
    assert status[runs[1].name].startswith("FAILED (finished, but not aggregated: ValueError: a damaged file")
    assert (runs[1].out / "tries").read_text() == "xx"  # retried once, then finished: not aggregated is a failure
    assert status[runs[4].name] == "done" and (runs[4].out / "tries").read_text() == "x"
    assert status[runs[2].name].startswith("FAILED (unfinished, exit 1)") and (runs[2].out / "tries").read_text() == "x"
    assert "error: something the user must fix" in status[runs[2].name]  # the log tail
    assert status[runs[3].name].startswith("FAILED (diverged") and (runs[3].out / "tries").read_text() == "x"
    monkeypatch.setattr(ex, "plan", lambda profile: runs)
    monkeypatch.setattr(ex, "aggregate", lambda profile: None)
    assert ex.main(["--profile", "smoke", "--list"]) == 0
    listed = capsys.readouterr().out
    assert "finished   main/Fake-v0/die_once_seed0" in listed and "diverged   main/Fake-v0/diverge_seed0" in listed
    assert ex.main(["--profile", "smoke", "--jobs", "1"]) == 1  # the failing run fails again


def test_every_profile_but_smoke_draws_into_the_committed_figures_folder():
    """The notebook's figures of a real profile land under figures/ (committed), the smoke test's under runs/."""
    for profile in ex.PROFILES:
        inside = ex.figures_dir(profile).is_relative_to(ex.ROOT / "figures")
        assert inside == (profile != "smoke"), profile
        assert ex.results_dir(profile).is_relative_to(ex.ROOT / "results") == (profile != "smoke"), profile


def test_bad_profile_is_refused():
    with pytest.raises(SystemExit):
        ex.main(["--profile", "nope", "--list"])


def test_launcher_refuses_data_made_from_an_older_expert(tmp_path, monkeypatch):
    """A data set whose recorded expert_return is not the shipped card's was made from an older expert: the launcher
    stops with the command that remakes it, rather than mixing old and new experts in one profile."""
    import numpy as np
    monkeypatch.setattr(ex, "ROOT", tmp_path)
    (tmp_path / "experts" / "Hopper-v4").mkdir(parents=True)
    card = tmp_path / "experts" / "Hopper-v4" / "card.json"
    path = tmp_path / "data" / "Hopper-v4" / "noise.npz"
    path.parent.mkdir(parents=True)
    np.savez(path, expert_return=np.array(3053.9))
    monkeypatch.setattr(ex, "datasets", lambda profile: [(path, [sys.executable, "collect_demos.py", "--env",
                                                                 "Hopper-v4", "--out", str(path)])])
    run = ex.Run("main", "Hopper-v4", "smile", 0, str(path), ["true"], tmp_path / "runs" / "x")
    card.write_text(json.dumps({"eval_return_mean": 3053.9}))
    ex.make_datasets("quick", [run])  # the same expert: nothing to do
    card.write_text(json.dumps({"eval_return_mean": 3391.2}))
    with pytest.raises(SystemExit, match="older expert") as e:
        ex.make_datasets("quick", [run])
    assert "collect_demos.py --env Hopper-v4" in str(e.value) and "--force" in str(e.value)


def test_a_run_made_with_other_arguments_is_redone(tmp_path):
    """A finished folder whose config.json records other arguments than the plan's command gives now (a profile's
    budget or flags changed since) is out of date, and is redone with --force; one made by the same command, by one
    that spells a default out, or under arguments its config does not record, is not."""
    from dataclasses import asdict

    from baselines import methods as baselines
    out = tmp_path / "gail"
    argv = [sys.executable, "-m", "baselines", "--algo", "gail", "--env", "Hopper-v4", "--out", str(out),
            "--env-steps", "300000"]
    run = ex.Run("main", "Hopper-v4", "gail", 0, str(tmp_path / "noise.npz"), argv, out)
    out.mkdir()
    (out / "summary.json").write_text('{"status": "finished"}')
    made = asdict(baselines.parse_args(argv[3:]))
    (out / "config.json").write_text(json.dumps({**made, "out": "elsewhere", "device": "cuda", "argv": ["x"]}))
    assert not ex.command_changed(run) and ex.up_to_date("smoke", run)
    run.argv = [*argv, "--eval-every-samples", str(made["eval_every_samples"])]  # a default spelled out
    assert not ex.command_changed(run) and ex.up_to_date("smoke", run)
    run.argv = [*argv, "--eval-every-samples", "60000"]  # the plan's evaluation interval changed
    assert ex.command_changed(run) and ex.outdated(run) and not ex.up_to_date("smoke", run)
    (out / "config.json").write_text(json.dumps({k: v for k, v in made.items() if k != "eval_every_samples"}))
    assert not ex.command_changed(run)  # a flag added after the run was made is not compared
    s_out = tmp_path / "smile"  # SMILE made under the old default (raw observations), planned under the new one
    s_argv = [sys.executable, "smile.py", "--env", "Hopper-v4", "--out", str(s_out)]
    s_run = ex.Run("main", "Hopper-v4", "smile", 0, str(tmp_path / "noise.npz"), s_argv, s_out)
    s_out.mkdir()
    (s_out / "config.json").write_text(json.dumps(asdict(smile.parse_args([*s_argv[2:], "--no-normalize-obs"]))))
    assert ex.command_changed(s_run)
    s_run.argv = [*s_argv, "--no-normalize-obs"]
    assert not ex.command_changed(s_run)


def test_runs_on_an_old_expert_are_redone(tmp_path, monkeypatch):
    """Once the data set is remade from a new expert, a finished folder on the old data set and an aggregate that
    records the old expert's return are both out of date: the launcher reruns them (the folder with --force);
    runs on the shipped expert's data are left alone."""
    import numpy as np
    from plumbing.below.provenance import file_sha256
    monkeypatch.setattr(ex, "ROOT", tmp_path)
    monkeypatch.setattr(ex, "make_datasets", lambda profile, runs: None)
    (tmp_path / "experts" / "Hopper-v4").mkdir(parents=True)
    (tmp_path / "experts" / "Hopper-v4" / "card.json").write_text(json.dumps({"eval_return_mean": 3307.2}))
    data = tmp_path / "noise.npz"
    np.savez(data, expert_return=np.array(3053.9))
    script = tmp_path / "fake_run.py"
    script.write_text(FAKE_RUN)
    folder, agg = (ex.Run("main", "Hopper-v4", m, 0, str(data), [sys.executable, str(script), str(tmp_path / m), "ok"],
                          tmp_path / m) for m in ("folder", "agg"))
    folder.out.mkdir()
    (folder.out / "summary.json").write_text('{"status": "finished"}')
    (folder.out / "config.json").write_text(json.dumps({"dataset_sha256": file_sha256(data)}))
    target = ex.results_dir("smoke") / "runs" / f"{agg.name}.json"
    target.parent.mkdir(parents=True)
    target.write_text(json.dumps({"expert_return": 3307.2}))
    assert ex.up_to_date("smoke", folder) and ex.up_to_date("smoke", agg)
    assert ex.run_profile("smoke", runs=[folder, agg]) == {}  # nothing to do
    np.savez(data, expert_return=np.array(3307.2))  # the data set remade from the new expert
    target.write_text(json.dumps({"expert_return": 3053.9}))  # an aggregate of a run on the old one
    assert ex.data_changed(folder) and not ex.up_to_date("smoke", folder)
    assert ex.from_old_expert("smoke", agg) and not ex.up_to_date("smoke", agg)
    status = ex.run_profile("smoke", runs=[folder, agg])
    assert status == {folder.name: "done", agg.name: "done"}
    logs = {p.name: p.read_text() for p in (tmp_path / "runs" / "smoke" / "logs").iterdir()}
    assert "--force" in logs["main_Hopper-v4_folder_seed0.log"] and "--force" not in logs["main_Hopper-v4_agg_seed0.log"]


def hold(folder) -> int:
    """An exclusive flock on a run folder itself, as a live smile.RunFolder holds it."""
    import fcntl

    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    fcntl.flock(fd, fcntl.LOCK_EX)
    return fd


def test_the_launcher_leaves_a_run_that_another_process_writes(tmp_path, monkeypatch, capsys):
    """A run whose folder is locked by a live process is reported as running elsewhere, never launched twice, and
    --list marks it running."""
    monkeypatch.setattr(ex, "ROOT", tmp_path)
    r = ex.make_run("smoke", "main", "HalfCheetah-v4", "smile", 0, tmp_path / "noise.npz")
    r.out.mkdir(parents=True)
    fd = hold(r.out)
    try:
        status = ex.run_profile("smoke", runs=[r])
        assert status == {r.name: "already running elsewhere (a live process holds its folder)"}
        capsys.readouterr()
        assert list(r.out.iterdir()) == []  # nothing was started there
        monkeypatch.setattr(ex, "plan", lambda profile: [r])
        ex.main(["--profile", "smoke", "--list"])
        assert capsys.readouterr().out.split()[:2] == ["running", r.name]
    finally:
        os.close(fd)


@pytest.mark.parametrize("name", ["summary.json", "config.json"])
def test_the_launchers_list_never_waits_on_a_pipe_in_a_run_folder(tmp_path, monkeypatch, capsys, name):
    """summary.json (or config.json) planted as a FIFO: --list reads only regular files, so it answers at once (the
    run reads as unfinished) instead of waiting for a writer that never comes."""
    monkeypatch.setattr(ex, "ROOT", tmp_path)
    r = ex.make_run("smoke", "main", "HalfCheetah-v4", "smile", 0, tmp_path / "noise.npz")
    r.out.mkdir(parents=True)
    os.mkfifo(r.out / name)
    monkeypatch.setattr(ex, "plan", lambda profile: [r])
    started = time.time()
    assert ex.main(["--profile", "smoke", "--list"]) == 0
    assert time.time() - started < 30 and r.name in capsys.readouterr().out


def test_a_run_taken_by_another_process_after_the_check_is_not_a_failure(tiny_dataset, tmp_path, monkeypatch):
    """Two launchers can pass the lock check at the same moment; the CLI that comes second exits 2, and its
    launcher reports the run as running elsewhere (not failed, not retried)."""
    from plumbing import record

    r = ex.make_run("smoke", "lock_check", "HalfCheetah-v4", "smile", 0, tiny_dataset)  # no aggregate of it exists
    r.out = tmp_path / "run"
    r.argv[r.argv.index("--out") + 1] = str(r.out)
    r.out.mkdir()
    fd = hold(r.out)
    looks, real = [0], record.folder_in_use

    def free_at_the_first_look(out):  # as if the other process took the folder just after the launcher's check
        looks[0] += 1
        return looks[0] > 1 and real(out)
    monkeypatch.setattr(record, "folder_in_use", free_at_the_first_look)
    try:
        status = ex.run_profile("smoke", runs=[r])
    finally:
        os.close(fd)
    assert status == {r.name: "already running elsewhere (a live process holds its folder)"}
    assert not (r.out / "config.json").exists()


def test_shortfall_adopts_main5s_clean_runs_of_the_same_command_and_data_set_only(tiny_dataset, tmp_path, monkeypatch):
    """shortfall counts a main5 aggregate as its own run (SMILE with the defaults) when it is the same run: same
    name, same command but --out, a clean tree at start and end, and the same data set (the file here has the
    per-trajectory labels the aggregate recorded). A dirty one, one with other flags, one made on another draw of
    the data set, one whose data set is not here, or one shortfall already has, is not adopted; an adopted
    aggregate says where it came from. main5 adopts from main3 (no main3 aggregate is here)."""
    from plumbing.record import read_demonstrations
    from plumbing.record import recorded_argv
    from reproduction.summarize_runs import labels_of

    monkeypatch.setattr(ex, "ROOT", tmp_path)  # run folders and data sets under tmp_path, away from live runs
    monkeypatch.setattr(ex, "results_dir", lambda profile: tmp_path / "results" / profile)
    monkeypatch.setattr(ex, "replaced_expert", lambda env, made_from: False)
    plan5 = {r.name: r for r in ex.plan("main5")}
    plan_s = {r.name: r for r in ex.plan("shortfall")}
    for env in ("Reacher-v4", "Humanoid-v4"):  # Ant's is not here
        (tmp_path / "data" / env).mkdir(parents=True)
        shutil.copy(tiny_dataset, tmp_path / "data" / env / "noise.npz")
    labels = labels_of(read_demonstrations(tiny_dataset))

    def write5(name, commit="abc", summary_commit="abc", labels=labels, extra=""):
        r = plan5[name]
        agg = {"command": " ".join(["python"] + recorded_argv(r.argv[1:])) + extra, "git_commit": commit,
               "summary": {"git_commit": summary_commit, "status": "finished"}, "expert_return": 1.0, **labels}
        f = tmp_path / "results" / "main5" / "runs" / f"{name}.json"
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps(agg))

    clean, dirty, other = "main/Reacher-v4/smile_seed0", "main/Reacher-v4/smile_seed1", "main/Reacher-v4/smile_seed2"
    redrawn, no_data = "main/Humanoid-v4/smile_seed0", "main/Ant-v4/smile_seed0"
    assert clean in plan_s and plan_s[clean].out != plan5[clean].out
    write5(clean)
    write5(dirty, summary_commit="abc-dirty")
    write5(other, extra=" --hidden 256")
    write5(redrawn, labels={**labels, "traj_returns": [x + 1.0 for x in labels["traj_returns"]]})
    write5(no_data)
    assert ex.adopt("shortfall") == 1
    mine = tmp_path / "results" / "shortfall" / "runs"
    assert json.loads((mine / f"{clean}.json").read_text())["adopted_from"].endswith(f"main5/runs/{clean}.json")
    assert not any((mine / f"{n}.json").exists() for n in (dirty, other, redrawn, no_data))
    assert ex.adopt("shortfall") == 0  # once
    assert ex.adopt("main5") == 0  # nothing of main3's here


def test_a_profiles_runs_of_a_data_set_never_mix_two_draws_of_it(tiny_dataset, tmp_path, monkeypatch, capsys):
    """Where a profile's aggregates of a data set record one SHA-256 and the file here is another draw (remade on
    another kind of CPU), its runs of that data set wait (the launcher starts none, --list says "other draw") and
    nothing of that data set is adopted; on the recorded draw they run and are adopted, and an adopted aggregate
    that recorded no SHA-256 (main3's) gets the file's. A task no run has read yet takes whatever draw is here."""
    from plumbing.below.provenance import file_sha256
    from plumbing.record import read_demonstrations
    from plumbing.record import recorded_argv
    from reproduction.summarize_runs import labels_of

    monkeypatch.setattr(ex, "ROOT", tmp_path)
    monkeypatch.setattr(ex, "results_dir", lambda profile: tmp_path / "results" / profile)
    monkeypatch.setattr(ex, "replaced_expert", lambda env, made_from: False)
    for env in ("Reacher-v4", "Ant-v4"):
        (tmp_path / "data" / env).mkdir(parents=True)
        shutil.copy(tiny_dataset, tmp_path / "data" / env / "noise.npz")
    here, labels = file_sha256(tiny_dataset), labels_of(read_demonstrations(tiny_dataset))
    plan5 = {r.name: r for r in ex.plan("main5")}

    def write(profile, name, **extra):
        r = plan5[name]
        agg = {"command": " ".join(["python"] + recorded_argv(r.argv[1:])), "git_commit": "abc",
               "dataset": f"data/{r.env}/noise.npz", "summary": {"git_commit": "abc", "status": "finished"},
               "expert_return": 1.0, **labels, **extra}
        f = tmp_path / "results" / profile / "runs" / f"{name}.json"
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps(agg))

    write("main5", "main/Ant-v4/smile_seed0", dataset_sha256="0" * 64)  # main5's Ant runs: another machine's draw
    write("main3", "main/Ant-v4/bc_seed0")  # main3's, on the draw here: not adopted, main5's Ant is on the other
    write("main3", "main/Reacher-v4/bc_seed0")  # no main5 run of Reacher yet: adopted, with the SHA-256 here
    assert ex.adopt("main5") == 1
    got = json.loads((tmp_path / "results" / "main5" / "runs" / "main/Reacher-v4/bc_seed0.json").read_text())
    assert got["dataset_sha256"] == here and got["adopted_from"] == "results/main3/runs/main/Reacher-v4/bc_seed0.json"
    assert not (tmp_path / "results" / "main5" / "runs" / "main/Ant-v4/bc_seed0.json").exists()
    ant, reacher = plan5["main/Ant-v4/smile_seed1"], plan5["main/Reacher-v4/smile_seed0"]
    assert ex.other_draw("main5", ant) == "0" * 64 and ex.other_draw("main5", reacher) is None
    status = ex.run_profile("main5", runs=[ant])
    assert status[ant.name].startswith("waits: data/Ant-v4/noise.npz here is another draw") and not ant.out.exists()
    monkeypatch.setattr(ex, "plan", lambda profile: [ant])
    capsys.readouterr()
    ex.main(["--profile", "main5", "--list"])
    assert capsys.readouterr().out.split()[:3] == ["other", "draw", ant.name]


def test_every_committed_adopted_aggregate_comes_from_its_profiles_source():
    """An aggregate under results/<profile>/runs/ that says "adopted_from" was adopted from that profile's `adopt`
    source (shortfall: main5) and records its data set's SHA-256. shortfall first adopted main3's runs, on another
    draw of the data sets and without their SHA-256; such leftovers would keep main5's runs from being adopted."""
    for profile, p in ex.PROFILES.items():
        for f in sorted((ex.ROOT / "results" / profile / "runs").rglob("*.json")):
            text = f.read_text()
            if '"adopted_from"' not in text:
                continue
            agg = json.loads(text)
            assert p.adopt and agg["adopted_from"].startswith(f"results/{p.adopt}/runs/"), f
            assert len(agg.get("dataset_sha256", "")) == 64, f


def test_backfill_sha_gives_the_sha_only_where_the_data_sets_labels_match(tiny_dataset, tmp_path, monkeypatch):
    """summarize_runs --backfill-sha: an aggregate without dataset_sha256 gets the SHA-256 of its data set file when
    the file's per-trajectory labels are the recorded ones; one whose labels differ, or whose file is missing, is
    left as it is and reported."""
    from plumbing.below.provenance import file_sha256
    from plumbing.record import read_demonstrations
    from reproduction import summarize_runs as sr

    monkeypatch.setattr(sr, "ROOT", tiny_dataset.parent)
    labels = sr.labels_of(read_demonstrations(tiny_dataset))
    folder = tmp_path / "runs"
    folder.mkdir()
    same = {"command": f"python smile.py --dataset {tiny_dataset.name} --seed 0", **labels}
    other = {**same, "traj_returns": [x + 1e-9 for x in labels["traj_returns"]]}
    gone = {**same, "command": "python smile.py --dataset missing.npz"}
    for name, agg in [("same", same), ("other", other), ("gone", gone)]:
        (folder / f"{name}.json").write_text(json.dumps(agg))
    r = sr.backfill_sha(folder)
    assert r["filled"] == 1 and r["differ"] == {tiny_dataset.name: 1} and r["missing"] == {"missing.npz": 1}
    got = {n: json.loads((folder / f"{n}.json").read_text()) for n in ("same", "other", "gone")}
    assert got["same"]["dataset_sha256"] == file_sha256(tiny_dataset) and "dataset_sha256_by" in got["same"]
    assert "dataset_sha256" not in got["other"] and "dataset_sha256" not in got["gone"]
    assert sr.backfill_sha(folder)["filled"] == 0  # a second pass changes nothing


def test_compare_draws_reports_per_noise_level_how_far_the_recorded_data_set_is_from_the_file_here(tiny_dataset,
                                                                                                   tmp_path, monkeypatch):
    """summarize_runs --compare-draws: one row per data set and noise level with the recorded and the present mean
    return, and how many trajectories moved by more than 1% of the expert's return; one aggregate per data set."""
    from plumbing.below.provenance import file_sha256
    from reproduction import summarize_runs as sr

    data = dict(np.load(tiny_dataset))
    data["traj_noise"], data["traj_returns"] = np.array([0.0, 0.0, 0.5, 0.5]), np.array([100.0, 200.0, 300.0, 400.0])
    np.savez(tmp_path / "labelled.npz", **data)
    monkeypatch.setattr(sr, "ROOT", tmp_path)
    labels = sr.labels_of(sr.read_demonstrations(tmp_path / "labelled.npz"))
    # then, the noise-0 trajectories returned 50 and 5 more (5 is under 1% of the expert's 1000), the others the same
    old = {"command": "python smile.py --dataset labelled.npz", "expert_return": 1000.0, **labels,
           "traj_returns": [150.0, 205.0, 300.0, 400.0]}
    folder = tmp_path / "runs"
    folder.mkdir()
    for seed in (0, 1):  # a second run on the same data set adds no row
        (folder / f"smile_seed{seed}.json").write_text(json.dumps(old))
    table = sr.compare_draws(folder)
    assert file_sha256(tmp_path / "labelled.npz") in table
    rows = [r.split(" | ")[1:] for r in table.splitlines() if r.startswith("| labelled.npz ")]
    assert rows == [["all", "4", "263.8", "250.0", "-13.8", "1 of 4 |"],
                    ["0", "2", "177.5", "150.0", "-27.5", "1 of 2 |"],
                    ["0.5", "2", "350.0", "350.0", "+0.0", "0 of 2 |"]]


def test_the_launchers_docstring_names_every_profile():
    doc = ex.__doc__.split("Profiles:")[1]
    assert all(f"\n  {name} " in doc for name in ex.PROFILES), [n for n in ex.PROFILES if f"\n  {n} " not in doc]


def test_the_result_blocks_of_readme_and_report_are_their_rendering():
    """Every number the README and the report take from the results sits in a block that render_docs writes from
    the committed results; a hand edit, or results that moved without a render, fail here by name."""
    from reproduction import render_docs

    assert render_docs.render(check=True) == []
    for doc in render_docs.DOCS:
        assert render_docs.BLOCK.search(doc.read_text()), doc  # each document takes its numbers from blocks
    # a block the renderer does not know is an error, not silently kept
    with pytest.raises(KeyError):
        render_docs.rendered("<!-- rendered: no-such-block -->\nx\n<!-- /rendered -->")


def test_a_hand_edited_block_is_caught(tmp_path):
    from reproduction import render_docs

    doc = tmp_path / "doc.md"
    good = render_docs.rendered("intro\n<!-- rendered: reference -->\n<!-- /rendered -->\n")
    number = re.search(r"\d+\.\d+", good.split("rendered: reference")[1]).group(0)  # the first number of the block
    doc.write_text(good.replace(number, number + "1", 1))
    assert render_docs.render(check=True, docs=[doc]) and doc.read_text() != good  # reported, not rewritten
    render_docs.render(docs=[doc])
    assert doc.read_text() == good


def test_the_tab2_reading_names_the_tasks_still_at_2e6_and_where_d_empties(tmp_path, monkeypatch):
    """Tab. 2's reading says that the rows at 2e6 do not test a collapse, naming exactly the tasks still at 2e6, and
    says it no more once every task's fixed-rule rows ran to an empty D or 2e7; it names the tasks where D emptied and
    where the paper's naive SPL is near random."""
    import re

    from reproduction import render_docs

    fixed = "| Tab. 2: naive SPL (fixed 0.01, ours)"
    committed = render_docs.MAIN.joinpath("claims.md").read_text().splitlines()

    def reading(early):  # the reading of the committed table with the fixed rule's rows of the tasks `early` at 2e6
        path = tmp_path / f"claims_{len(early)}.md"
        path.write_text("\n".join(
            re.sub(r"\| 2e\+0[67] samples", "| 2e+06 samples" if any(f" on {t}" in line.split(" | ")[0] for t in early)
                   else "| 2e+07 samples", line, count=1) if line.startswith(fixed) else line for line in committed))
        monkeypatch.setattr(render_docs, "claims", lambda: render_docs._claims(path, 0))
        return render_docs.table2_reading()

    landed = reading([])
    assert "2e6" not in landed and landed.startswith("The fixed rule (2e7 samples at most on Hopper, Walker2d, HalfCheetah, Ant, "
                                                     "Humanoid, Reacher) empties D on ")
    early = reading(["Ant-v4", "Humanoid-v4"])
    assert "2e6 samples at most on Ant, Humanoid)" in early
    assert "The rows of Ant, Humanoid at 2e6 stop with most of D left" in early
    emptied = [t.removesuffix("-v4") for t in render_docs.TASKS for line in committed  # runs that stopped early
               if line.startswith(f"{fixed} collapses to near random on {t}") and " ran " in line.split(" | ")[2]]
    assert f"empties D on {', '.join(emptied) or 'no task'} (" in landed
    paper_near = [t.removesuffix("-v4") for t in render_docs.TASKS for line in committed  # the paper's, of its SMILE
                  if line.startswith(f"{fixed} collapses to near random on {t}")
                  and float(line.rstrip(" |").split(" | ")[-1].split(" of ")[0]) < 0.25]
    assert f"the paper's naive SPL is near random on {', '.join(paper_near)};" in landed


# Decimals the prose may carry: the rule's constants and the paper's hyperparameters, a version and an arXiv id
RULE_CONSTANTS = {"0.95", "0.02", "-0.02", "±0.02", "0.25", "0.01", "0.05", "0.5", "0.995", "0.6", "3.11", "2310.15815"}


def prose(text: str) -> str:
    """The text outside rendered blocks, code fences, inline code and link targets."""
    import re

    from reproduction import render_docs

    text = render_docs.BLOCK.sub("", text)
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    text = re.sub(r"`[^`]*`", "", text)
    text = re.sub(r"\b(Sec|Prop|Eq|Alg|Fig|Tab|Table)s?\.? \d+(\.\d+)?(-\d+(\.\d+)?)?", "", text)  # the paper's numbering
    return re.sub(r"\]\([^)]*\)", "]", text)


def test_no_typed_result_numbers_no_dates_and_at_most_12800_words():
    import re

    from reproduction import render_docs

    docs = render_docs.DOCS + sorted((ex.ROOT / "docs").glob("*.md"))
    for doc in render_docs.DOCS:
        decimals = set(re.findall(r"(?<![\w.])[-+±]?\d+\.\d+(?![\w.])", prose(doc.read_text()))) - RULE_CONSTANTS
        assert not decimals, (doc.name, sorted(decimals))  # a result's number belongs in a rendered block
    for doc in docs:
        assert not re.search(r"\b20\d\d-[01]\d-[0-3]\d\b", doc.read_text()), doc.name  # no diary
    words = sum(len(doc.read_text().split()) for doc in docs)
    assert words <= 12800, words  # 12,500 until the mixture study's story (README, REPORT)


@pytest.mark.parametrize("environ, message", [
    ({"SMILE_JOBS": "0"}, "SMILE_JOBS='0' must be a whole number of runs at a time, at least 1"),
    ({"SMILE_JOBS": "two"}, "SMILE_JOBS='two' must be"),
    ({"SMILE_PROFILE": "papr"}, "SMILE_PROFILE='papr' is not a profile: use one of smoke, quick"),
    ({"SMILE_LAUNCH": "yes"}, "SMILE_LAUNCH='yes' must be 1"),
    ({"SMILE_PROFILE": "custom"}, "SMILE_PROFILE=custom launches with the launcher's --source")])
def test_the_notebooks_environment_variables_are_checked_in_one_line_naming_the_variable(environ, message):
    """SMILE_JOBS=0 once handed Ray no CPU (the notebook then waited forever), SMILE_JOBS=two and an unknown profile
    ended in a bare ValueError or KeyError: each is now one line that names its variable, as the launcher's flags."""
    with pytest.raises(SystemExit, match=re.escape(message)):
        ex.notebook_settings(environ)
    assert ex.notebook_settings({}) == ("quick", 2, True)
    assert ex.notebook_settings({"SMILE_PROFILE": "main5", "SMILE_JOBS": "1", "SMILE_LAUNCH": "0"}) == ("main5", 1, False)
    with pytest.raises(SystemExit, match="jobs 0"):
        ex.run_profile("smoke", 0)  # papermill's parameters skip notebook_settings: run_profile checks them again


def test_the_claims_table_says_what_ran_and_no_holds_is_a_tautology():
    """On the committed main5 table (each assertion fails on the table before these rules): every claim name is one
    row (the two Fig. 5 budgets once shared names, so rendering dropped one); Prop. 3.4's rows, which hold by
    construction (REPORT), and Fig. 4's speed row (1 pass against T = 10, no setting in the paper) never read as a
    plain "holds"; the header says the rule was revised after the 5-seed runs and that Ant's reference has 100
    episodes; a stability row says where its spreads were taken and how often a neighbouring choice says else."""
    from reproduction import render_docs

    lines = render_docs.MAIN.joinpath("claims.md").read_text().splitlines()
    rows = [line.split(" | ") for line in lines if line.startswith("| ") and not line.startswith(("| claim", "|---"))]
    names = [r[0] for r in rows]
    assert len(names) == len(set(names)) and len(render_docs.claims()) == len(rows)
    prop34 = [r for r in rows if "Prop. 3.4" in r[0]]
    speed = [r for r in rows if "decides faster than naive reverse" in r[0]]
    assert prop34 and all("holds by construction" in " | ".join(r) for r in prop34)
    assert speed and all(" holds " not in " | ".join(r) and "no verdict" in " | ".join(r) for r in speed)
    assert "revised after them" in lines[0] and "Ant's 100" in lines[0] and "30-episode" not in lines[0]
    over = {r[0].removeprefix("| "): r for r in rows if " over 6 tasks" in r[0]}
    assert {"SMILE beats GAIL over 6 tasks", "SMILE beats RIL-Co over 6 tasks"} <= set(over)  # once missing
    for name in ("SMILE beats COIL over 6 tasks", "SMILE beats naive SPL (median rule, ours) over 6 tasks"):
        assert "at the end of the shorter run on" in over[name][2]  # once a plain "2e+07 samples"
    for r in rows:  # a rival within the margin of the expert is marked: there "holds" is hardly possible
        if m := re.match(r"d = [-+]\d\.\d+ \(\d\.\d+ vs (\d\.\d+)", r[1]):
            assert (" at the ceiling;" in r[1]) == (float(m.group(1)) >= 0.98), r[:2]
    assert any(", ceiling)" in line for line in (ex.ROOT / "README.md").read_text().splitlines())
    humanoid = [line.split(" | ")[6] for line in (ex.ROOT / "README.md").read_text().splitlines()
                if line.startswith("| SMILE beats SMILE w/o filtering | ")]
    assert humanoid and humanoid[0].endswith(", 4 seeds)")  # a thin cell says so: 4 seeds of SMILE on Humanoid
    collapse = [r for r in rows if "collapses to near random" in r[0]]  # Tab. 2: where D emptied, else the share left
    assert collapse and all(("; D emptied" in r[2]) != ("; judged at the cap, " in r[2]) for r in collapse)
    reacher = [r for r in collapse if "on Reacher-v4" in r[0]]  # its runs stopped with D empty, before the cap
    assert reacher and all(r[2].endswith("; D emptied") for r in reacher)  # once "judged at the cap, 0% of D left"
    headline = (ex.ROOT / "README.md").read_text()
    assert "| naive SPL (fixed 0.01, ours) collapses to near random (Tab. 2" in headline
    assert all(re.search(r"\| 2e\+07 samples \(Reacher: [0-9.e+-]+\) \|", line) for line in headline.splitlines()
               if line.startswith("| naive SPL (") and "(Tab. 2" in line)  # the rule's real budget on Reacher
    stable = [r for r in rows if " more stable than RIL-Co" in r[0]]  # spreads at matched points of each budget
    assert len(stable) == 10 and all(re.search(r" at (\d\.\d\d, )+\d\.\d\d of each run's budget", r[1]) for r in stable)
    ant = [r for r in stable if r[0].endswith("on Ant-v4")][0]  # a verdict that depends on the choice says so
    assert ant[7] == "holds" and re.search(r"; inconclusive at \d+ of \d+ neighbouring choices", ant[1])
