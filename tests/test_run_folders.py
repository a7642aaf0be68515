"""Run folders that cannot be corrupted and input that is one clear line: one writer per folder, refusal to
overwrite (--force), data set identity, checks of data and flags before anything is written, divergence, a full
disk, damaged files, atomic files; for smile.py, the offline baselines and collect_demos.py's early check."""

import errno
import json
import os
import re
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

import smile
from conftest import ROOT, RESUMABLE, TINY, n_rows, no_temporary_files, outcome, read_progress, run_cli, start, strict_load, wait_for
from plumbing import record
from reproduction import replay

torch.set_num_threads(1)


def test_one_writer_per_run_folder(tiny_dataset, tmp_path):
    """A second smile.py on the folder of a live run exits 2 with one line and touches nothing, even with --force;
    the lock is the folder's own (no file in it to remove), and the kernel drops it when the first process dies."""
    out = tmp_path / "r"
    argv = ["--dataset", str(tiny_dataset), "--out", str(out), *RESUMABLE[:1], "100000", *RESUMABLE[2:]]
    proc = start("smile.py", *argv)
    try:
        wait_for(lambda: n_rows(out) >= 2)
        assert record.folder_in_use(out) and not (out / ".lock").exists()
        config = (out / "config.json").read_text()
        second = run_cli(*argv)
        assert second.returncode == 2 and "Traceback" not in second.stderr
        assert second.stderr.strip().splitlines()[-1] == (f"error: {out} is in use by another run: wait for it to "
                                                          "end, or choose another --out")
        forced = run_cli(*argv, "--force", "--eval-every", "7")  # --force does not take a live run's folder either
        assert forced.returncode == 2 and "is in use by another run" in forced.stderr
        assert proc.poll() is None and (out / "config.json").read_text() == config  # the first run goes on, alone
    finally:
        proc.kill()
        proc.communicate(timeout=60)
    assert not record.folder_in_use(out)  # no stale lock: the next process takes the folder at once


def test_a_lock_file_or_temporary_that_is_a_link_leaves_its_target_untouched(tiny_dataset, tmp_path):
    """Files planted in a run folder are never followed: a .lock that is a symbolic link (earlier versions locked
    that name), a temporary that is a link, and a temporary left by a SIGKILL; the run finishes, the targets keep
    their bytes, and no temporary stays."""
    out, target = tmp_path / "r", tmp_path / "precious"
    out.mkdir()
    target.write_text("keep me")
    (out / ".lock").symlink_to(target)
    (out / ".tmp-model.pt").symlink_to(target)
    (out / ".tmp-state.pt").write_bytes(b"partial, left by a SIGKILL")
    assert run_cli("--dataset", str(tiny_dataset), "--out", str(out), *TINY).returncode == 0
    assert target.read_text() == "keep me" and no_temporary_files(out)


def test_a_renamed_live_folder_keeps_its_run_and_the_old_path_is_a_new_run(tiny_dataset, tmp_path):
    """The writer holds its folder, not its path: renamed while it runs, its saves go on in the renamed folder, and a
    new run started at the old path is a run of its own; both end as an uninterrupted run does."""
    out, moved = tmp_path / "r", tmp_path / "moved"
    argv = ["--dataset", str(tiny_dataset), *RESUMABLE]
    run_cli(*argv, "--out", str(tmp_path / "ref"))
    proc = start("smile.py", *argv, "--out", str(out))
    try:
        wait_for(lambda: n_rows(out) >= 2)
        out.rename(moved)
        second = run_cli(*argv, "--out", str(out))
        assert proc.wait(timeout=120) == 0 and second.returncode == 0, second.stderr[-1500:]
    finally:
        proc.kill()
        proc.communicate(timeout=60)
    assert outcome(moved) == outcome(tmp_path / "ref") == outcome(out)


def test_data_made_for_another_task_is_refused_unless_allowed(tiny_dataset, tmp_path, capsys):
    """HalfCheetah's data has Walker2d's shapes (17, 6): for the baselines the env id the file records decides, before
    anything is written; --allow-env-mismatch trains on it with a warning (plumbing/record.py's checks)."""
    from baselines import methods

    argv = ["--algo", "bc", "--env", "Walker2d-v4", "--dataset", str(tiny_dataset), "--num-samples", "640",
            "--eval-every-samples", "320", "--eval-episodes", "1", "--max-episode-steps", "10"]
    with pytest.raises(SystemExit) as e:
        methods.main(methods.parse_args([*argv, "--out", str(tmp_path / "no")]))
    err = capsys.readouterr().err
    assert e.value.code == 1 and "made for HalfCheetah-v4, not Walker2d-v4" in err and not (tmp_path / "no").exists()
    assert methods.main(methods.parse_args([*argv, "--allow-env-mismatch", "--out", str(tmp_path / "yes")]))["status"] == "finished"
    assert "training on Walker2d-v4 (--allow-env-mismatch)" in capsys.readouterr().err


@pytest.mark.parametrize("where", ["a file", "under a file"])
def test_an_out_that_cannot_be_a_folder_is_one_line(tiny_dataset, tmp_path, where):
    blocker = tmp_path / "file"
    blocker.write_text("")
    out = blocker if where == "a file" else blocker / "run"
    res = run_cli("--dataset", str(tiny_dataset), "--out", str(out), *TINY)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith(f"error: cannot use --out {out}")


def test_an_env_without_box_spaces_is_one_line(tmp_path):
    res = run_cli("--env", "CartPole-v1", "--out", str(tmp_path / "x"))
    assert res.returncode == 2 and "Traceback" not in res.stderr and "Box" in res.stderr.strip().splitlines()[-1]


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
    elsewhere = tmp_path / "sub" / ".." / "d.npz"  # the same file spelled another way is the same data set
    (tmp_path / "sub").mkdir()
    assert smile.main(smile.parse_args(["--dataset", str(elsewhere), "--out", str(out), *TINY]))["status"] == "finished"
    assert "resuming" in capsys.readouterr().err
    (out / "summary.json").unlink()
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
    elif kind == "huge_float64":  # finite in float64, inf once cast to the float32 the networks see
        data["observations"] = data["observations"].astype(np.float64)
        data["observations"][[4, 8], 1] = 1e39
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
    ("wrong_shape", "(N, 6)"), ("nan", "actions holds 3 values that are not finite"),
    ("inf_obs", "observations holds 1 values that are not finite"),
    ("huge_float64", "observations holds 2 values that are not finite in float32"),
    ("fractional_lengths", "whole numbers"), ("inconsistent_lengths", "sum to 99"), ("no_trajectory", "no trajectory"),
])
def test_bad_data_is_one_clear_line_before_anything_is_written(tiny_dataset, tmp_path, capsys, kind, message):
    path = bad_file(tiny_dataset, tmp_path, kind)
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as e:
        smile.main(smile.parse_args(["--dataset", str(path), "--out", str(out), *TINY]))
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if not line.startswith("note:")]  # notes: once per process
    assert e.value.code == 1 and message in err and len(lines) == 1, err
    assert not out.exists()


def test_bad_data_from_the_command_line_has_no_traceback(tiny_dataset, tmp_path):
    res = run_cli("--dataset", str(bad_file(tiny_dataset, tmp_path, "truncated")), "--out", str(tmp_path / "x"), *TINY)
    assert res.returncode == 1 and "Traceback" not in res.stderr and "cannot read" in res.stderr


def test_observation_rows_far_out_of_scale_are_reported_or_refused(tiny_dataset, tmp_path, capsys):
    """2 of 100 rows at 1e30 in one column would set its std and squash the other 98 rows to 0 after
    standardisation: the baselines warn with the count, or exit 1 with --strict before anything is written."""
    data = dict(np.load(tiny_dataset))
    data["observations"][[10, 60], 3] = 1e5  # (beyond 1e6 smile.py itself refuses: tests/test_standalone.py)
    np.savez(tmp_path / "huge.npz", **data)
    from baselines import methods

    argv = ["--algo", "bc", "--dataset", str(tmp_path / "huge.npz"), "--num-samples", "640", "--eval-every-samples",
            "320", "--eval-episodes", "1", "--max-episode-steps", "10"]
    with pytest.raises(SystemExit) as e:
        methods.main(methods.parse_args([*argv, "--strict", "--out", str(tmp_path / "strict")]))
    err = capsys.readouterr().err
    assert e.value.code == 1 and "2 of 100 rows hold observations far out of scale in column(s) [3]" in err
    assert not (tmp_path / "strict").exists()
    methods.main(methods.parse_args([*argv, "--out", str(tmp_path / "warned")]))
    assert "warning: " in capsys.readouterr().err
    import gymnasium as gym

    clean = replay.load_dataset(tiny_dataset, gym.make("HalfCheetah-v4"))  # the clean data set: no warning
    assert "far out of scale" not in capsys.readouterr().err and "lower --lr" in record.divergence_advice(clean)
    huge = replay.load_dataset(tmp_path / "huge.npz", gym.make("HalfCheetah-v4"))
    assert huge["out_of_scale"] == (2, [3]) and "check the data" in record.divergence_advice(huge)  # not the lr


def test_a_data_set_of_the_shipped_expert_is_not_out_of_scale(tmp_path):
    """The out-of-scale rule on real demonstrations: every noise level of HalfCheetah's shipped expert, including
    the noisiest, does not trip it (the six full data sets were checked the same way: docs/running.md)."""
    import collect_demos

    out = collect_demos.collect(collect_demos.parse_args(["--env", "HalfCheetah-v4", "--n-per-level", "1",
                                                          "--out", str(tmp_path / "d.npz")]))
    assert record.out_of_scale_rows(np.load(out)["observations"]) is None


def test_float64_is_cast_and_far_outside_actions_are_reported(tiny_dataset, tmp_path, capsys):
    import gymnasium as gym

    data = dict(np.load(tiny_dataset))
    env = gym.make("HalfCheetah-v4")
    np.savez(tmp_path / "f64.npz", **{k: v.astype(np.float64) if v.dtype == np.float32 else v for k, v in data.items()})
    loaded = replay.load_dataset(tmp_path / "f64.npz", env)
    assert loaded["observations"].dtype == loaded["actions"].dtype == np.float32
    assert "warning" not in capsys.readouterr().err  # the box's own actions: no warning
    data["actions"][:10] *= 100  # 10 of 100 rows far outside [-1, 1]
    np.savez(tmp_path / "far.npz", **data)
    replay.load_dataset(tmp_path / "far.npz", env)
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
    assert e.value.code == 1 and "not finite" in capsys.readouterr().err and not (tmp_path / "never").exists()
    assert baselines.main(baselines.parse_args([*argv, "--force"]))["status"] == "finished"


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
    err = capsys.readouterr().err
    assert e.value.code == 1 and "diverged at iteration 29" in err and "try a lower --lr" in err
    summary = strict_load(out / "summary.json")
    assert summary["status"] == "diverged" and summary["iterations"] == 29
    weights = torch.load(out / "model.pt")
    assert all(torch.isfinite(v).all() for v in weights["policy"].values())
    assert [int(r["iteration"]) for r in read_progress(out)] == [0, 20]
    with pytest.raises(SystemExit) as e:  # a diverged run is not rerun without --force
        smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(out), *TINY]))
    assert e.value.code == 2
    with pytest.raises(ValueError, match="status is 'diverged'"):  # nor are its weights loaded unasked
        replay.load_run(out)
    _, _, policy = replay.load_run(out, allow_unfinished=True)
    assert all(torch.isfinite(p).all() for p in policy.parameters())


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EPERM, errno.EACCES])
def test_a_full_disk_is_one_line_and_the_last_save_stays_whole(tiny_dataset, tmp_path, monkeypatch, capsys, code):
    """An OSError while saving (a full disk, a quota, a file too large, a read-only file system): exit 1 with one line
    naming the file; the files of the previous save are whole, no temporary stays, and the rerun resumes from them
    to the numbers of an uninterrupted run."""
    argv = ["--dataset", str(tiny_dataset), *TINY]
    smile.main(smile.parse_args([*argv, "--out", str(tmp_path / "ref")]))
    saves, real = [0], os.replace

    def full_on_the_third(src, dst, **kw):
        if dst == "state.pt":
            saves[0] += 1
            if saves[0] == 3:  # the third state is written, then the disk has no room for it
                raise OSError(code, os.strerror(code))
        return real(src, dst, **kw)
    monkeypatch.setattr(os, "replace", full_on_the_third)
    out = tmp_path / "full"
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        smile.main(smile.parse_args([*argv, "--out", str(out)]))
    err = re.split(r"[\r\n]", capsys.readouterr().err)  # the progress bar's lines end in \r
    assert e.value.code == 1 and "Traceback" not in "\n".join(err) and no_temporary_files(out)
    assert [line for line in err if line.startswith("error")] == [
        f"error: {os.strerror(code)} ({out / 'state.pt'}); the last save is whole: fix that and rerun the same command "
        f"to resume"]
    assert torch.load(out / "state.pt", weights_only=False)["iteration"] == 20  # the second save, whole
    monkeypatch.setattr(os, "replace", real)
    smile.main(smile.parse_args([*argv, "--out", str(out)]))
    assert outcome(out) == outcome(tmp_path / "ref")


def test_damaged_weights_or_state_are_never_used_silently(tiny_dataset, tmp_path, capsys):
    """40 flipped bytes at the end of state.pt (its zip's directory): the rerun says so and starts over (to the
    numbers of an uninterrupted run); a flipped byte in model.pt's first record fails its CRC-32: load_run refuses it."""
    argv = ["--dataset", str(tiny_dataset), *TINY]
    smile.main(smile.parse_args([*argv, "--out", str(tmp_path / "ref")]))
    out = tmp_path / "r"
    smile.main(smile.parse_args([*argv, "--out", str(out)]))
    (out / "summary.json").unlink()  # as after SIGKILL
    raw = bytearray((out / "state.pt").read_bytes())
    raw[-200:-160] = bytes(b ^ 0xFF for b in raw[-200:-160])
    (out / "state.pt").write_bytes(bytes(raw))
    capsys.readouterr()
    smile.main(smile.parse_args([*argv, "--out", str(out)]))
    err = capsys.readouterr().err
    assert "warning: state.pt is not a whole torch file" in err and "starting" in err and "resuming" not in err
    assert outcome(out) == outcome(tmp_path / "ref")
    replay.load_run(out)
    raw = bytearray((out / "model.pt").read_bytes())
    raw[100] ^= 0xFF
    (out / "model.pt").write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="damaged"):
        replay.load_run(out)


def test_strict_json_writes_null_for_nan():
    text = smile.strict_json({"a": float("nan"), "b": [1.0, float("inf")], "c": 2})
    assert json.loads(text) == {"a": None, "b": [1.0, None], "c": 2}


def test_atomic_write_keeps_the_old_file_whole_on_failure(tmp_path):
    target = tmp_path / "summary.json"
    target.write_text("old")

    def half_then_fail(p):
        p.write_text("new but trunc")
        raise OSError("disk full")
    with pytest.raises(OSError):
        record.atomic_write(target, half_then_fail)
    assert target.read_text() == "old" and no_temporary_files(tmp_path)
    (tmp_path / ".tmp-model.pt").write_bytes(b"left by SIGKILL")
    smile.RunFolder(tmp_path, {"x": 1}, force=True).close()  # --force clears the run's files and their temporaries
    assert no_temporary_files(tmp_path) and not target.exists()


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
    args, den, pol = replay.load_run(dst.parent, allow_unfinished=True)  # weights only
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


def test_paths_are_recorded_repo_relative_also_behind_a_link(tmp_path, monkeypatch):
    """A data/ folder linked to another disk (or a worktree's data/ linked to the main checkout's) is still recorded
    as data/..., never as this machine's absolute path; a path outside the repository stays as given."""
    repo, disk = tmp_path / "repo", tmp_path / "disk"
    (disk / "Hopper-v4").mkdir(parents=True)
    (disk / "Hopper-v4" / "noise.npz").write_bytes(b"x")
    repo.mkdir()
    (repo / "data").symlink_to(disk)
    monkeypatch.setattr(record, "ROOT", repo)
    assert record.repo_path(repo / "data" / "Hopper-v4" / "noise.npz") == "data/Hopper-v4/noise.npz"
    assert record.recorded_argv(["--dataset", str(repo / "data" / "Hopper-v4" / "noise.npz")]) == [
        "--dataset", "data/Hopper-v4/noise.npz"]
    assert record.repo_path(disk / "Hopper-v4" / "noise.npz") == str(disk / "Hopper-v4" / "noise.npz")


# ---------------------------------------------------------------------------------------------
# Every way a run can end: one line, the documented exit code, a folder a rerun can use
# ---------------------------------------------------------------------------------------------
def test_sigterm_while_config_json_is_written_is_one_line_and_the_rerun_starts_clean(tiny_dataset, tmp_path,
                                                                                     monkeypatch, capsys):
    """A SIGTERM that arrives while config.json is renamed into place stops the run with exit 143 and one line; the
    same command then runs to the numbers of an uninterrupted run."""
    import signal

    argv = ["--dataset", str(tiny_dataset), *TINY]
    smile.main(smile.parse_args([*argv, "--out", str(tmp_path / "ref")]))
    real = os.replace

    def sigterm_at_config(src, dst, **kw):
        result = real(src, dst, **kw)
        if dst == "config.json":
            os.kill(os.getpid(), signal.SIGTERM)  # delivered in this thread, as from another process
        return result
    monkeypatch.setattr(os, "replace", sigterm_at_config)
    out = tmp_path / "r"
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        smile.main(smile.parse_args([*argv, "--out", str(out)]))
    err = capsys.readouterr().err
    assert e.value.code == 143 and "Traceback" not in err and len([x for x in err.splitlines() if x.startswith(
        "interrupted (SIGTERM)")]) == 1, err
    monkeypatch.setattr(os, "replace", real)
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # main puts the caller's handlers back
    smile.main(smile.parse_args([*argv, "--out", str(out)]))
    assert outcome(out) == outcome(tmp_path / "ref")


def test_a_signal_after_the_training_ends_lets_the_summary_be_written(tiny_dataset, tmp_path, monkeypatch):
    """SIGTERM while summary.json is written: the run is over, so the signal is ignored and the summary says
    finished; no traceback, exit 0."""
    import signal

    real = os.replace

    def sigterm_at_summary(src, dst, **kw):
        if dst == "summary.json":
            os.kill(os.getpid(), signal.SIGTERM)
        return real(src, dst, **kw)
    monkeypatch.setattr(os, "replace", sigterm_at_summary)
    out = tmp_path / "r"
    assert smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(out), *TINY]))["status"] == "finished"
    assert strict_load(out / "summary.json")["status"] == "finished"
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # main puts the caller's handlers back


def test_a_disk_full_at_the_start_leaves_a_folder_the_same_command_uses(tiny_dataset, tmp_path, monkeypatch, capsys):
    """The start's folder stays (empty: removing it would pull it from under a second starter), and the same
    command, once there is room, starts the run there."""
    real = os.replace

    def full(src, dst, **kw):
        if dst == "config.json":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(src, dst, **kw)
    monkeypatch.setattr(os, "replace", full)
    out = tmp_path / "new" / "r"
    with pytest.raises(SystemExit) as e:
        smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(out), *TINY]))
    assert e.value.code == 1 and f"{os.strerror(errno.ENOSPC)} ({out / 'config.json'})" in capsys.readouterr().err
    assert list(out.iterdir()) == []
    monkeypatch.setattr(os, "replace", real)
    assert smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(out), *TINY]))["status"] == "finished"


def test_no_locks_on_the_file_system_is_one_line(tiny_dataset, tmp_path, monkeypatch, capsys):
    import fcntl

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))
    monkeypatch.setattr(fcntl, "flock", no_locks)
    with pytest.raises(SystemExit) as e:
        smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(tmp_path / "r"), *TINY]))
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and err[-1].startswith(f"error: cannot lock {tmp_path / 'r'}")
    assert list((tmp_path / "r").iterdir()) == []  # nothing written (a folder whose lock failed is never removed)


def test_a_closed_stdout_is_one_note_and_the_run_goes_on(tiny_dataset, tmp_path):
    """`python smile.py ... | head -n 1`: the reader goes away after the first line; the run ends as it would, with
    its summary, exit 0."""
    out = tmp_path / "r"
    proc = start("smile.py", "--dataset", str(tiny_dataset), "--out", str(out), *TINY)
    proc.stdout.readline()
    proc.stdout.close()
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0 and "Traceback" not in err and "note: stdout is closed" in err, err[-1500:]
    assert strict_load(out / "summary.json")["status"] == "finished"


@pytest.mark.parametrize("script", ["smile.py", "baselines"])
def test_a_closed_stderr_too_leaves_the_run_going(tiny_dataset, tmp_path, script):
    """`python smile.py ... 2>&1 | head -n 1`: stdout and stderr are one pipe whose reader goes away after the first
    line (a note); the next write to stderr (tqdm's bar) must not end the run: it finishes with its summary, exit 0."""
    from conftest import command

    out = tmp_path / "r"
    extra = ["--algo", "bc", "--num-samples", "2560", "--eval-every-samples", "1280", "--eval-episodes", "2",
             "--max-episode-steps", "15"] if script == "baselines" else TINY
    proc = subprocess.Popen([*command("smile.py"), "--dataset", str(tiny_dataset), "--out", str(out), *extra]
                            if script == "smile.py" else [sys.executable, "-m", "baselines", "--dataset",
                                                          str(tiny_dataset), "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    proc.stdout.readline()
    proc.stdout.close()
    assert proc.wait(timeout=180) == 0
    assert strict_load(out / "summary.json")["status"] == "finished"


@pytest.mark.parametrize("planted", ["config.json holding []", "summary.json holding a string",
                                     "checksums.json holding a string"])
def test_odd_run_files_are_one_line_or_ignored(tiny_dataset, tmp_path, planted, capsys):
    """A config.json that is not an object is another configuration (exit 2, --force starts over); a summary.json
    or an earlier version's checksums.json that is not an object is no status, and the run resumes."""
    argv = ["--dataset", str(tiny_dataset), "--out", str(tmp_path / "r"), *TINY]
    want = smile.main(smile.parse_args(argv))
    name, text = {"config.json holding []": ("config.json", "[]"), "summary.json holding a string":
                  ("summary.json", '"done"'), "checksums.json holding a string": ("checksums.json", '"x"')}[planted]
    if name != "summary.json":
        (tmp_path / "r" / "summary.json").unlink()
    (tmp_path / "r" / name).write_text(text)
    if name == "config.json":
        with pytest.raises(SystemExit) as e:
            smile.main(smile.parse_args(argv))
        assert e.value.code == 2 and "config.json (missing or unreadable)" in capsys.readouterr().err
        argv.append("--force")
    assert smile.main(smile.parse_args(argv))["final_return_mean"] == want["final_return_mean"]


@pytest.mark.parametrize("script", ["smile.py", "baselines"])
def test_a_full_pipe_never_holds_the_run_and_sigterm_still_stops_it(tiny_dataset, tmp_path, script):
    """`python smile.py ... 2>&1 | less`, never scrolled: stdout and stderr are one pipe that nobody reads. The run
    goes on past the point where the pipe is full (its writes drop what does not fit instead of blocking), and a
    SIGTERM then ends it as an interruption, exit 143 (a blocked write in the signal's path once held it for good)."""
    import fcntl
    import os
    import signal

    from conftest import command

    read_end, write_end = os.pipe()
    fcntl.fcntl(write_end, fcntl.F_SETPIPE_SZ, 4096)  # one page: full after a few dozen lines
    out = tmp_path / "r"
    argv = ["--iterations", "100000", "--eval-every", "10", "--eval-episodes", "1", "--max-episode-steps", "5",
            "--min-trajectories", "2", "--batch-size", "16"] if script == "smile.py" else \
        ["--algo", "bc", "--num-samples", "1e7", "--batch-size", "16", "--eval-every-samples", "160",
         "--eval-episodes", "1", "--max-episode-steps", "5"]
    head = command("smile.py") if script == "smile.py" else [sys.executable, "-m", "baselines"]
    proc = subprocess.Popen([*head, "--dataset", str(tiny_dataset), "--out", str(out), *argv],
                            stdout=write_end, stderr=write_end, cwd=ROOT)
    os.close(write_end)
    try:
        wait_for(lambda: n_rows(out) >= 150 or proc.poll() is not None)  # 150 lines of ~80 bytes: the pipe is full
        assert proc.poll() is None, "the run ended before the pipe was full"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    finally:
        proc.kill()
        os.close(read_end)
    assert strict_load(out / "summary.json")["status"] == "interrupted"


def test_an_out_on_a_read_only_file_system_is_one_line(tiny_dataset, tmp_path, monkeypatch, capsys):
    def read_only(self, *a, **kw):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
    monkeypatch.setattr(Path, "mkdir", read_only)
    with pytest.raises(SystemExit) as e:
        smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(tmp_path / "r"), *TINY]))
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and err[-1] == f"error: cannot use --out {tmp_path / 'r'}: {os.strerror(errno.EROFS)}"


def test_a_live_runs_folder_removed_is_one_line_and_the_same_command_then_starts_it_again(tiny_dataset, tmp_path):
    """`rm -r` of a running run's folder: its next save finds no folder (the run wrote only through its
    descriptor, so nothing lands elsewhere): one line, exit 1; the same command then starts the run again."""
    import shutil

    out = tmp_path / "r"
    argv = ["--dataset", str(tiny_dataset), "--out", str(out), *RESUMABLE]
    proc = start("smile.py", *argv)
    try:
        wait_for(lambda: n_rows(out) >= 2 or proc.poll() is not None)
        shutil.rmtree(out)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 1 and "Traceback" not in err, err[-1500:]
    assert [line for line in err.splitlines() if line.startswith("error")][0].startswith(
        f"error: {os.strerror(errno.ENOENT)} ({out}/"), err[-1500:]
    assert not out.exists()
    assert run_cli(*argv).returncode == 0 and strict_load(out / "summary.json")["status"] == "finished"
