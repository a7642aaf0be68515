"""Runs that survive: resume after SIGKILL with the uninterrupted numbers, SIGINT/SIGTERM, refusal to
overwrite (--force), checks of data and flags at load, divergence, atomic files, for smile.py and the
offline baselines; collect_demos.py's early check of --out."""

import json
import re
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from plumbing import demos, rundir
import smile
from conftest import ROOT, TINY, command, read_progress, run_cli

torch.set_num_threads(1)
RESUMABLE = ["--iterations", "600", "--eval-every", "50", "--filter-every", "50", "--eval-episodes", "2",
             "--max-episode-steps", "15", "--ema-start", "5", "--min-trajectories", "2", "--batch-size", "32"]


def start(script, *argv):
    return subprocess.Popen([*command(script), *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)


def wait_for(cond, timeout=120):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    raise TimeoutError


def n_rows(out):
    try:
        return len((Path(out) / "progress.csv").read_text().splitlines()) - 1
    except OSError:
        return 0


def strict_load(path):
    """json.loads that refuses NaN / Infinity tokens (invalid JSON)."""
    def refuse(token):
        raise ValueError(f"invalid JSON token {token}")
    return json.loads(Path(path).read_text(), parse_constant=refuse)


def outcome(out):
    """What a run computed: progress without wall time, the filter log, the summary's numbers."""
    s = strict_load(Path(out) / "summary.json")
    filt = (Path(out) / "filter.csv").read_text() if (Path(out) / "filter.csv").exists() else None
    keys = ("status", "final_return_mean", "final_return_std", "best_return_mean", "best_iteration", "iterations",
            "n_trajectories_final", "kept_trajectories")
    return read_progress(out), filt, {k: s.get(k) for k in keys}


def no_temporary_files(out):
    return not [p for p in Path(out).iterdir() if p.name.startswith(rundir.TMP_PREFIX)]


# ---------------------------------------------------------------------------------------------
# Resume
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("script,argv", [
    ("smile.py", RESUMABLE),
    ("baselines", ["--algo", "bc", "--num-samples", "40000", "--eval-every-samples", "2000", "--batch-size", "32",
                      "--eval-episodes", "2", "--max-episode-steps", "15"]),
    ("baselines", ["--algo", "coil", "--num-samples", "40000", "--eval-every-samples", "2000", "--batch-size", "32",
                      "--coil-pretrain", "200", "--coil-updates-per-stage", "20", "--coil-traj-per-stage", "1",
                      "--eval-episodes", "2", "--max-episode-steps", "15"]),
], ids=["smile", "bc", "coil"])
def test_sigkill_then_rerun_ends_with_the_uninterrupted_numbers(tiny_dataset, tmp_path, script, argv):
    argv = ["--dataset", str(tiny_dataset), *argv]
    ref = run_cli(*argv, "--out", str(tmp_path / "ref"), script=script)
    assert ref.returncode == 0, ref.stderr[-2000:]
    out = tmp_path / "killed"
    proc = start(script, *argv, "--out", str(out))
    wait_for(lambda: n_rows(out) >= 4)  # several evaluations (and saves) in
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert not (out / "summary.json").exists(), "the run finished before it was killed: make it longer"
    rows_at_kill = n_rows(out)
    res = run_cli(*argv, "--out", str(out), script=script)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "resuming" in res.stderr and rows_at_kill >= 4
    assert outcome(out) == outcome(tmp_path / "ref")
    assert no_temporary_files(out)


def test_one_writer_per_run_folder(tiny_dataset, tmp_path):
    """A second smile.py on the folder of a live run exits 2 with one line naming the live PID and touches
    nothing, even with --force; the kernel drops the lock when the first process dies (SIGKILL)."""
    out = tmp_path / "r"
    argv = ["--dataset", str(tiny_dataset), "--out", str(out), *RESUMABLE[:1], "100000", *RESUMABLE[2:]]
    proc = start("smile.py", *argv)
    try:
        wait_for(lambda: n_rows(out) >= 2)
        assert rundir.lock_holder(out) == proc.pid
        config = (out / "config.json").read_text()
        second = run_cli(*argv)
        assert second.returncode == 2 and "Traceback" not in second.stderr
        assert second.stderr.strip().splitlines()[-1] == (f"error: {out} is in use by process {proc.pid}: another run "
                                                          "writes there; wait for it to end, or choose another --out")
        forced = run_cli(*argv, "--force", "--eval-every", "7")  # --force does not take a live run's folder either
        assert forced.returncode == 2 and f"in use by process {proc.pid}" in forced.stderr
        assert proc.poll() is None and (out / "config.json").read_text() == config  # the first run goes on, alone
    finally:
        proc.kill()
        proc.communicate(timeout=60)
    assert rundir.lock_holder(out) is None  # no stale lock: the next process takes the folder at once
    rundir.release_lock(rundir.take_lock(out))


def test_temporary_files_of_live_writers_are_kept(tmp_path):
    """RunFolder removes the temporary files that processes which are gone left behind, never a live one's."""
    out = tmp_path / "r"
    out.mkdir()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live, dead, old = (out / f"{rundir.TMP_PREFIX}{sleeper.pid}-model.pt", out / f"{rundir.TMP_PREFIX}999999999-model.pt",
                           out / f"{rundir.TMP_PREFIX}state.pt")
        for f in (live, dead, old):
            f.write_bytes(b"partial")
        rundir.RunFolder(out, {"x": 1}).close()
        assert live.exists() and not dead.exists() and not old.exists()
    finally:
        sleeper.kill()
        sleeper.wait()


def test_sigterm_during_the_first_evaluation_then_resume(tiny_dataset, tmp_path):
    out = tmp_path / "term"
    argv = ["--dataset", str(tiny_dataset), "--out", str(out), *TINY[:-8], "--eval-episodes", "2",
            "--max-episode-steps", "1000", "--min-trajectories", "2", "--batch-size", "32"]
    proc = start("smile.py", *argv)
    wait_for(lambda: (out / "config.json").exists())
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err[-2000:]
    assert "Traceback" not in err
    summary = strict_load(out / "summary.json")
    assert summary["status"] == "interrupted" and summary["final_return_mean"] is None
    res = run_cli(*argv)
    assert res.returncode == 0, res.stderr[-2000:]
    assert strict_load(out / "summary.json")["status"] == "finished"


def test_sigint_mid_run_keeps_progress_and_weights(tiny_dataset, tmp_path):
    out = tmp_path / "int"
    proc = start("smile.py", "--dataset", str(tiny_dataset), "--out", str(out), "--iterations", "1000000",
                 "--eval-every", "50", "--eval-episodes", "1", "--max-episode-steps", "5", "--no-filter")
    wait_for(lambda: n_rows(out) >= 3)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err and "Traceback" not in err
    summary = strict_load(out / "summary.json")
    assert summary["status"] == "interrupted" and summary["iterations"] >= 100
    assert len(read_progress(out)) >= 3 and (out / "model.pt").exists() and (out / "state.pt").exists()
    assert no_temporary_files(out)


# ---------------------------------------------------------------------------------------------
# Run folders
# ---------------------------------------------------------------------------------------------
def test_a_finished_run_is_never_overwritten(tiny_dataset, tmp_path, capsys):
    argv = ["--dataset", str(tiny_dataset), "--out", str(tmp_path / "r"), *TINY]
    first = smile.main(smile.parse_args(argv))
    before = (tmp_path / "r" / "progress.csv").read_text()
    for extra in ([], ["--lr", "0.01"]):
        with pytest.raises(SystemExit) as e:
            smile.main(smile.parse_args([*argv, *extra]))
        assert e.value.code == 2 and "--force" in capsys.readouterr().err
    assert (tmp_path / "r" / "progress.csv").read_text() == before
    again = smile.main(smile.parse_args([*argv, "--force"]))
    assert again["final_return_mean"] == first["final_return_mean"]


def test_an_unfinished_run_of_another_configuration_is_refused(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "r"
    argv = ["--dataset", str(tiny_dataset), "--out", str(out), *TINY]
    done = smile.main(smile.parse_args(argv))
    summary = json.loads((out / "summary.json").read_text())
    (out / "summary.json").write_text(json.dumps({**summary, "status": "interrupted"}))  # as after Ctrl-C
    with pytest.raises(SystemExit) as e:
        smile.main(smile.parse_args([*argv, "--lr", "0.01"]))
    err = capsys.readouterr().err
    assert e.value.code == 2 and "another configuration" in err and "lr" in err and "--force" in err
    resumed = smile.main(smile.parse_args(argv))  # same configuration: resumes from the last save
    assert resumed["final_return_mean"] == done["final_return_mean"] and resumed["status"] == "finished"


def test_a_changed_data_set_is_another_configuration(tiny_dataset, tmp_path, capsys):
    data = dict(np.load(tiny_dataset))
    path = tmp_path / "d.npz"
    np.savez(path, **data)
    out = tmp_path / "r"
    smile.main(smile.parse_args(["--dataset", str(path), "--out", str(out), *TINY]))
    (out / "summary.json").unlink()  # as after SIGKILL
    data["actions"] = data["actions"] * 0.5
    np.savez(path, **data)
    with pytest.raises(SystemExit) as e:
        smile.main(smile.parse_args(["--dataset", str(path), "--out", str(out), *TINY]))
    assert e.value.code == 2 and "dataset_sha256" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# Data and flags, checked before anything is written
# ---------------------------------------------------------------------------------------------
def bad_file(tiny_dataset, tmp_path, kind):
    data = dict(np.load(tiny_dataset))
    path = tmp_path / f"{kind}.npz"
    if kind == "truncated":
        raw = Path(tiny_dataset).read_bytes()
        path.write_bytes(raw[: len(raw) // 2])
        return path
    if kind == "not_npz":
        path.write_text("observations,actions\n1,2\n")
        return path
    if kind == "missing_key":
        del data["actions"]
    elif kind == "wrong_shape":
        data["actions"] = data["actions"][:, :5]
    elif kind == "nan":
        data["actions"][[3, 7, 9], 0] = np.nan
    elif kind == "inf_obs":
        data["observations"][0, 0] = np.inf
    elif kind == "fractional_lengths":
        data["traj_lengths"] = np.array([24.5, 25.5, 25, 25])
    elif kind == "inconsistent_lengths":
        data["traj_lengths"] = np.array([25, 25, 25, 24])
    elif kind == "no_trajectory":
        data = {k: v[:0] if v.ndim else v for k, v in data.items()}
    np.savez(path, **data)
    return path


@pytest.mark.parametrize("kind,message", [
    ("truncated", "cannot read"), ("not_npz", "cannot read"), ("missing_key", "lacks ['actions']"),
    ("wrong_shape", "(N, 6)"), ("nan", "actions holds 3 non-finite"), ("inf_obs", "observations holds 1 non-finite"),
    ("fractional_lengths", "whole numbers"), ("inconsistent_lengths", "sum to 99"), ("no_trajectory", "no trajectory"),
])
def test_bad_data_is_one_clear_line_before_anything_is_written(tiny_dataset, tmp_path, capsys, kind, message):
    path = bad_file(tiny_dataset, tmp_path, kind)
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as e:
        smile.main(smile.parse_args(["--dataset", str(path), "--out", str(out), *TINY]))
    err = capsys.readouterr().err
    assert e.value.code == 1 and message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_bad_data_from_the_command_line_has_no_traceback(tiny_dataset, tmp_path):
    res = run_cli("--dataset", str(bad_file(tiny_dataset, tmp_path, "truncated")), "--out", str(tmp_path / "x"), *TINY)
    assert res.returncode == 1 and "Traceback" not in res.stderr and "cannot read" in res.stderr


def test_float64_is_cast_and_far_outside_actions_are_reported(tiny_dataset, tmp_path, capsys):
    import gymnasium as gym

    data = dict(np.load(tiny_dataset))
    env = gym.make("HalfCheetah-v4")
    np.savez(tmp_path / "f64.npz", **{k: v.astype(np.float64) if v.dtype == np.float32 else v for k, v in data.items()})
    loaded = demos.load_dataset(tmp_path / "f64.npz", env)
    assert loaded["observations"].dtype == loaded["actions"].dtype == np.float32
    assert "warning" not in capsys.readouterr().err  # the box's own actions: no warning
    data["actions"][:10] *= 100  # 10 of 100 rows far outside [-1, 1]
    np.savez(tmp_path / "far.npz", **data)
    demos.load_dataset(tmp_path / "far.npz", env)
    err = capsys.readouterr().err
    share = 100 * np.mean(np.abs(data["actions"]) > 5)
    assert "warning" in err and f"{share:.2f}%" in err


@pytest.mark.parametrize("flags,message", [
    (["--lr", "-1"], "--lr"), (["--beta-start", "0.9", "--beta-end", "0.1"], "--beta-start"),
    (["--ema-decay", "2"], "--ema-decay"), (["--max-episode-steps", "0"], "--max-episode-steps"),
    (["--min-trajectories", "0"], "--min-trajectories"), (["--env", "HalfCheetah-v2"], "-v4"),
    (["--env", "Hopper-v3"], "Hopper-v4"), (["--filter-threshold", "11"], "--filter-threshold"),
    (["--iterations", "0"], "--iterations"),
])
def test_flags_out_of_range_are_usage_errors(flags, message, capsys):
    with pytest.raises(SystemExit) as e:
        smile.parse_args(flags)
    assert e.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_asked_but_absent_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        smile.parse_args(["--device", "cuda"])
    assert e.value.code == 2 and "CUDA is not available" in capsys.readouterr().err


def test_baselines_check_flags_and_folders(tiny_dataset, tmp_path, capsys):
    from baselines import methods as baselines

    for flags in (["--lr", "0"], ["--env", "Walker2d-v2"], ["--coil-tau", "1.5"]):
        with pytest.raises(SystemExit) as e:
            baselines.parse_args(flags)
        assert e.value.code == 2
    argv = ["--algo", "bc", "--dataset", str(tiny_dataset), "--out", str(tmp_path / "b"), "--num-samples", "640",
            "--batch-size", "32", "--eval-every-samples", "320", "--eval-episodes", "1", "--max-episode-steps", "5"]
    baselines.main(baselines.parse_args(argv))
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        baselines.main(baselines.parse_args(argv))
    assert e.value.code == 2 and "--force" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        baselines.main(baselines.parse_args([*argv[:3], str(bad_file(tiny_dataset, tmp_path, "nan")), *argv[4:],
                                             "--out", str(tmp_path / "never")]))
    assert e.value.code == 1 and "non-finite" in capsys.readouterr().err and not (tmp_path / "never").exists()
    assert baselines.main(baselines.parse_args([*argv, "--force"]))["status"] == "finished"


@pytest.mark.parametrize("algo", ["gail", "rilco"])
def test_online_run_resumes_after_sigkill(tiny_dataset, tmp_path, algo):
    """GAIL / RIL-Co: SIGKILL after a few evaluations, rerun the same command: it resumes from the state saved at
    the rollout after its last evaluation (TRPO, VecNormalize, discriminators, generator) and ends at the budget
    with every evaluation once."""
    argv = ["--algo", algo, "--dataset", str(tiny_dataset), "--out", str(tmp_path / "o"), "--env-steps", "16384",
            "--n-steps", "256", "--eval-every-samples", "1024", "--eval-episodes", "1", "--max-episode-steps", "5"]
    proc = start("baselines", *argv)
    wait_for(lambda: n_rows(tmp_path / "o") >= 4, timeout=300)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert not (tmp_path / "o" / "summary.json").exists(), "the run finished before it was killed: make it longer"
    res = run_cli(*argv, script="baselines")
    assert res.returncode == 0, res.stderr[-2000:]
    assert "resuming" in res.stderr
    redone = [float(x) for x in re.findall(r"samples ([0-9.e+]+) return", res.stdout)]
    assert redone and min(redone) > 0 and len(redone) < 17  # the rerun evaluated only what followed the resume
    samples = [int(r["samples"]) for r in read_progress(tmp_path / "o")]
    assert samples == list(range(0, 16384 + 1, 1024))  # no evaluation lost or repeated
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["samples"] == 16384


def test_baselines_sigterm_is_clean(tiny_dataset, tmp_path):
    out = tmp_path / "b"
    proc = start("baselines", "--algo", "bc", "--dataset", str(tiny_dataset), "--out", str(out), "--num-samples",
                 "1e9", "--eval-every-samples", "3200", "--eval-episodes", "1", "--max-episode-steps", "5")
    wait_for(lambda: n_rows(out) >= 2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143 and "Traceback" not in err, err[-2000:]
    assert strict_load(out / "summary.json")["status"] == "interrupted" and (out / "state.pt").exists()


# ---------------------------------------------------------------------------------------------
# Divergence and atomic files
# ---------------------------------------------------------------------------------------------
def test_a_non_finite_loss_stops_the_run_as_diverged(tiny_dataset, tmp_path, monkeypatch, capsys):
    calls, real = [0], smile.policy_loss

    def nan_at_call_30(*a, **kw):
        calls[0] += 1
        loss = real(*a, **kw)
        return loss * float("nan") if calls[0] == 30 else loss
    monkeypatch.setattr(smile, "policy_loss", nan_at_call_30)
    out = tmp_path / "d"
    with pytest.raises(SystemExit) as e:
        smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(out), *TINY]))
    assert e.value.code == 1 and "diverged at iteration 29" in capsys.readouterr().err
    summary = strict_load(out / "summary.json")
    assert summary["status"] == "diverged" and summary["iterations"] == 29
    weights = torch.load(out / "model.pt")
    assert all(torch.isfinite(v).all() for v in weights["policy"].values())
    assert [int(r["iteration"]) for r in read_progress(out)] == [0, 20]
    with pytest.raises(SystemExit) as e:  # a diverged run is not rerun without --force
        smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(out), *TINY]))
    assert e.value.code == 2


def test_strict_json_writes_null_for_nan():
    text = rundir.strict_json({"a": float("nan"), "b": [1.0, float("inf")], "c": 2})
    assert json.loads(text) == {"a": None, "b": [1.0, None], "c": 2}


def test_atomic_write_keeps_the_old_file_whole_on_failure(tmp_path):
    target = tmp_path / "summary.json"
    target.write_text("old")

    def half_then_fail(p):
        p.write_text("new but trunc")
        raise OSError("disk full")
    with pytest.raises(OSError):
        rundir.atomic_write(target, half_then_fail)
    assert target.read_text() == "old" and no_temporary_files(tmp_path)
    (tmp_path / f"{rundir.TMP_PREFIX}model.pt").write_bytes(b"left by SIGKILL")
    rundir.RunFolder(tmp_path / "new", {"x": 1})
    rundir.RunFolder(tmp_path, {"x": 1}, force=True)
    assert no_temporary_files(tmp_path)


def test_load_run_reads_weights_saved_on_cuda(tiny_dataset, tmp_path):
    """Rewrite a CPU checkpoint's storage locations to cuda:0 (as torch.save on a GPU writes them)."""
    out = tmp_path / "r"
    smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(out), *TINY]))
    src, dst = out / "model.pt", tmp_path / "cuda_model" / "model.pt"
    dst.parent.mkdir()
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_STORED) as zout:
        for item in zin.infolist():
            raw = zin.read(item.filename)
            if item.filename.endswith("data.pkl"):
                raw = raw.replace(b"X\x03\x00\x00\x00cpu", b"X\x06\x00\x00\x00cuda:0")
            zout.writestr(item, raw)
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="CUDA"):
            torch.load(dst)  # what load_run did before map_location
    args, den, pol = smile.load_run(dst.parent)
    ref = torch.load(src)
    for k, v in pol.state_dict().items():
        torch.testing.assert_close(v, ref["policy"][k])


def test_collect_demos_checks_out_before_the_rollouts(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    t0 = time.time()
    res = run_cli("--env", "HalfCheetah-v4", "--out", str(blocker / "sub" / "noise.npz"), script="collect_demos.py")
    assert res.returncode != 0 and "cannot write" in res.stderr and "Traceback" not in res.stderr
    assert time.time() - t0 < 30
