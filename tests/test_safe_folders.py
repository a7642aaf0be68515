"""A run folder is safe to share: no code runs from it, a damaged torch file is found by its own CRC-32s, a planted
link, pipe or folder is never followed or waited on, two kills between the renames of saves never throw away a whole
save, a data set names a task and never a module, and bad input is one line with the documented exit code."""

import io
import json
import os
import re
import struct
import subprocess
import sys
import zipfile

import numpy as np
import pytest
import torch

import smile
from conftest import ROOT, TINY, outcome, run_cli
from plumbing import record
from reproduction import replay


class Payload:
    """Unpickling it runs a shell command that makes a marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_a_pickle_in_state_pt_or_model_pt_never_runs(tiny_dataset, tmp_path):
    """A whole torch file (every CRC-32 right) that holds a pickle of code: weights_only refuses it, the run says so
    and starts over, load_run refuses model.pt; the code never runs."""
    out, marker = tmp_path / "run", tmp_path / "marker"
    argv = ["--dataset", str(tiny_dataset), "--out", str(out), *TINY]
    assert run_cli(*argv).returncode == 0
    (out / "summary.json").unlink()  # as if it was killed: the next start resumes from state.pt
    torch.save({"x": Payload(marker)}, out / "state.pt")
    res = run_cli(*argv)
    assert res.returncode == 0 and not marker.exists(), res.stderr[-1500:]
    assert "warning: state.pt does not load as weights" in res.stderr and "resuming" not in res.stderr
    torch.save({"x": Payload(marker)}, out / "model.pt")
    with pytest.raises(ValueError, match="does not load as weights"):
        replay.load_run(out)
    assert not marker.exists()


def test_a_baselines_save_never_runs_a_pickle(tiny_dataset, tmp_path):
    out, marker = tmp_path / "bc", tmp_path / "marker"
    argv = ["--algo", "bc", "--dataset", str(tiny_dataset), "--out", str(out), "--num-samples", "3200",
            "--eval-every-samples", "1600", "--batch-size", "32", "--eval-episodes", "1", "--max-episode-steps", "10"]
    assert run_cli(*argv, script="baselines").returncode == 0
    (out / "summary.json").unlink()
    torch.save({"x": Payload(marker)}, out / "state.pt")
    res = run_cli(*argv, script="baselines")
    assert res.returncode == 0 and not marker.exists() and "state.pt does not load as weights" in res.stderr, res.stderr[-1500:]


def flipped(raw: bytes, record: zipfile.ZipInfo) -> bytes:
    """raw with one byte flipped in the middle of a zip record's data (after its local header)."""
    name_len, extra_len = struct.unpack("<HH", raw[record.header_offset + 26: record.header_offset + 30])
    start = record.header_offset + 30 + name_len + extra_len
    at = start + record.compress_size // 2
    return raw[:at] + bytes([raw[at] ^ 0x01]) + raw[at + 1:]


def test_a_flipped_byte_in_any_record_of_state_pt_or_model_pt_is_reported_and_never_loaded(tiny_dataset, tmp_path):
    """torch.load(weights_only=True) alone loads a tensor with a flipped byte silently; the zip's CRC-32 of every
    record is checked first, so each such file is refused with the record's name. A run resumes from none of them."""
    out = tmp_path / "run"
    assert run_cli("--dataset", str(tiny_dataset), "--out", str(out), *TINY).returncode == 0
    for name in ("state.pt", "model.pt"):
        raw = (out / name).read_bytes()
        records = [r for r in zipfile.ZipFile(io.BytesIO(raw)).infolist() if r.compress_size > 0]
        assert len(records) > 10, name
        tensor = next(r for r in records if "/data/" in r.filename)
        torch.load(io.BytesIO(flipped(raw, tensor)), weights_only=True)  # torch alone does not see it
        for r in records:
            with pytest.raises(ValueError, match=f"is damaged .its record {re.escape(r.filename)} fails its CRC-32"):
                smile.load_torch(flipped(raw, r), name)
    (out / "summary.json").unlink()
    raw = (out / "state.pt").read_bytes()
    last = [r for r in zipfile.ZipFile(io.BytesIO(raw)).infolist() if "/data/" in r.filename][-1]
    (out / "state.pt").write_bytes(flipped(raw, last))
    res = run_cli("--dataset", str(tiny_dataset), "--out", str(out), *TINY)
    assert res.returncode == 0 and "fails its CRC-32); starting" in res.stderr and "resuming" not in res.stderr


@pytest.mark.parametrize("planted", ["symlink to /dev/zero", "fifo", "directory"])
def test_a_run_file_that_is_not_a_regular_file_is_one_line_never_a_hang(tiny_dataset, tmp_path, planted):
    """state.pt or model.pt as a link to /dev/zero, a named pipe or a folder: the rerun says so and starts over (the
    run's own file takes the name), load_run refuses model.pt; nothing waits on the pipe or reads the device."""
    out = tmp_path / "run"
    argv = ["--dataset", str(tiny_dataset), "--out", str(out), *TINY]
    assert run_cli(*argv).returncode == 0
    (out / "summary.json").unlink()
    for name in ("state.pt", "model.pt"):
        (out / name).unlink()
        if planted == "fifo":
            os.mkfifo(out / name)
        elif planted == "directory":
            (out / name).mkdir()
        else:
            (out / name).symlink_to("/dev/zero")
    with pytest.raises(ValueError, match="model.pt"):
        replay.load_run(out, allow_unfinished=True)
    res = run_cli(*argv, timeout=120)
    assert res.returncode == 0 and "starting" in res.stderr and "Traceback" not in res.stderr, res.stderr[-1500:]
    assert (out / "state.pt").is_file() and not (out / "state.pt").is_symlink()
    replay.load_run(out)


class Killed(BaseException):
    """A SIGKILL at a chosen rename: the process stops there, with the files as they are on disk."""


def test_two_kills_at_any_renames_of_the_saves_resume_from_the_last_whole_save(tiny_dataset, tmp_path, monkeypatch,
                                                                              capsys):
    """Renames: 1 config.json; each save 5 (progress, filter, eval, model.pt, then state.pt, the commit point). The
    first start is killed at each rename of its second save (7-11); the second, resumed from the first save, renders
    its 4 files from the state, then makes its own first save: it is killed at each of those 9 renames. All 45 pairs:
    the third start resumes (never 'starting over') and ends with the uninterrupted numbers."""
    argv = ["--dataset", str(tiny_dataset), *TINY]
    smile.main(smile.parse_args([*argv, "--out", str(tmp_path / "ref")]))
    want, real = outcome(tmp_path / "ref"), os.replace
    for first in range(7, 12):
        for second in range(1, 10):
            out = tmp_path / f"run_{first}_{second}"
            for kill_at in (first, second):
                calls = [0]

                def replace(src, dst, **kw):
                    calls[0] += 1
                    if calls[0] == kill_at:
                        raise Killed
                    return real(src, dst, **kw)
                monkeypatch.setattr(os, "replace", replace)
                with pytest.raises(Killed):
                    smile.main(smile.parse_args([*argv, "--out", str(out)]))
                monkeypatch.setattr(os, "replace", real)
            capsys.readouterr()
            smile.main(smile.parse_args([*argv, "--out", str(out)]))
            err = capsys.readouterr().err
            assert "resuming" in err and "starting" not in err, (first, second, err)
            assert outcome(out) == want, (first, second)


def test_a_data_set_names_a_task_never_a_module(tiny_dataset, tmp_path):
    data = dict(np.load(tiny_dataset))
    np.savez(tmp_path / "zen.npz", **{**data, "env_id": np.array("this:Zen-v0")})
    res = run_cli("--dataset", str(tmp_path / "zen.npz"), "--out", str(tmp_path / "o"), *TINY)
    assert res.returncode == 1 and "not a task id of the form Name-vN" in res.stderr, res.stderr
    assert "Beautiful is better than ugly" not in res.stdout + res.stderr and not (tmp_path / "o").exists()


def bad_data_sets(tiny_dataset, tmp_path) -> dict:
    data = dict(np.load(tiny_dataset))
    files = {}

    def save(name, **change):
        files[name] = tmp_path / f"{name}.npz"
        np.savez(files[name], **{**data, **change})
    save("expert_return_text", expert_return=np.array("high"))
    save("expert_return_two", expert_return=np.array([1.0, 2.0]))
    save("env_id_ints", env_id=np.array([1, 2]))
    save("complex_obs", observations=data["observations"] + 1j)
    one = {k: data[k][:1] for k in ("observations", "actions", "rewards", "terminals", "timeouts")}
    save("one_row", **one, traj_lengths=np.array([1]), traj_returns=np.zeros(1), traj_noise=np.zeros(1))
    files["huge_header"] = tmp_path / "huge.npz"  # a header that declares 73 TiB of observations
    import io
    import zipfile

    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (10**13,)})
    with zipfile.ZipFile(files["huge_header"], "w") as z:
        for k, v in data.items():
            member = io.BytesIO()
            np.save(member, v)
            z.writestr(f"{k}.npy", header.getvalue() + bytes(64) if k == "observations" else member.getvalue())
    files["npy_named_npz"] = tmp_path / "npy.npz"
    with open(files["npy_named_npz"], "wb") as f:
        np.save(f, data["observations"])
    return files


@pytest.mark.parametrize("case, message", [
    ("expert_return_text", "expert_return must be one number"), ("expert_return_two", "expert_return must be one number"),
    ("env_id_ints", "env_id must be one string"), ("complex_obs", "is not real-valued"),
    ("one_row", "needs at least 2"), ("npy_named_npz", "not a complete .npz data set (BadZipFile"),
    ("huge_header", "observations.npy declares (10000000000000,) of float64")])
def test_bad_data_is_one_line_exit_1_and_nothing_written(tiny_dataset, tmp_path, case, message):
    path = bad_data_sets(tiny_dataset, tmp_path)[case]
    out = tmp_path / "o"
    res = run_cli("--env", "HalfCheetah-v4", "--dataset", str(path), "--out", str(out), *TINY)
    errors = [line for line in res.stderr.splitlines() if "error" in line.lower()]
    assert res.returncode == 1 and message in res.stderr and len(errors) == 1, res.stderr
    assert "Traceback" not in res.stderr and not out.exists()


def test_bad_flags_are_one_line_exit_2_and_nothing_written(tiny_dataset, tmp_path):
    (tmp_path / "afile").write_text("x")
    for argv, message in ([["--seed", str(2**32)], "--seed must be in [0, 2^32)"],
                          [["--tensorboard", str(tmp_path / "afile")], "is a file: it needs a folder"]):
        out = tmp_path / "o"
        res = run_cli("--dataset", str(tiny_dataset), "--out", str(out), *argv, *TINY)
        assert res.returncode == 2 and message in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert not out.exists()


def test_an_hdf5_whose_observations_are_a_group_is_one_line(tmp_path):
    import h5py

    with h5py.File(tmp_path / "g.hdf5", "w") as f:
        f.create_group("observations")
        for k in ("actions", "rewards", "terminals", "timeouts"):
            f[k] = np.zeros(10)
    res = run_cli("--env", "Hopper-v4", "--dataset", str(tmp_path / "g.hdf5"), "--out", str(tmp_path / "o"), *TINY)
    assert res.returncode == 1 and "lacks the arrays ['observations']" in res.stderr and "Traceback" not in res.stderr


def test_list_prints_commands_a_shell_runs_as_they_read(tmp_path):
    weird = tmp_path / "a;b $(x).npz"
    res = subprocess.run([sys.executable, "-m", "reproduction.experiments", "--profile", "custom", "--source",
                          f"Hopper-v4={weird}", "--list"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    lines = [line for line in res.stdout.splitlines() if "smile.py" in line]
    assert lines and all(re.search(r"'[^']*a;b \$\(x\)\.npz'", line) for line in lines), res.stdout + res.stderr


LAUNCHER = """
import sys
from pathlib import Path
from reproduction import experiments as ex
out, data = Path(sys.argv[1]), sys.argv[2]
cli = lambda o: [sys.executable, str(ex.ROOT / "smile.py"), "--dataset", data, "--out", str(o), *sys.argv[3:]]
ex.make_datasets = lambda profile, runs: None
ex.aggregate_run = lambda profile, r: None
queued = out.with_name("queued")  # one CPU: this run waits in Ray's queue behind the first
ex.run_profile("smoke", jobs=1, runs=[ex.Run("main", "HalfCheetah-v4", "signal_test", seed, data, cli(o), o)
                                     for seed, o in enumerate((out, queued))])
"""
# a cancel that never reaches its task (seen once on a loaded machine): only the forced one is delivered
LOST_CANCEL = """
import ray
cancel = ray.cancel
ray.cancel = lambda ref, force=False, **kw: cancel(ref, force=True, **kw) if force else None
""" + LAUNCHER


@pytest.mark.parametrize("sig, launcher_code", [("SIGINT", LAUNCHER), ("SIGTERM", LAUNCHER), ("SIGTERM", LOST_CANCEL)],
                         ids=["SIGINT", "SIGTERM", "SIGTERM-cancel-lost"])
def test_a_launcher_stopped_by_a_signal_stops_its_runs_at_their_last_save(tiny_dataset, tmp_path, sig, launcher_code):
    """Ctrl-C or SIGTERM of the launcher: it stops the run in flight through its Ray task (never a PID read from a
    file; where the cancel does not reach the task, a forced one kills its worker and the CLI gets SIGTERM from its
    parent's death), the run ends with its "interrupted" summary, no process is left writing its folder, the launcher
    says so in one line and exits 130 / 143, and the run resumes from there."""
    import signal
    import time

    from conftest import RESUMABLE, n_rows, wait_for

    out = tmp_path / "run"
    argv = [*RESUMABLE, "--iterations", "100000"]
    launcher = subprocess.Popen([sys.executable, "-c", launcher_code, str(out), str(tiny_dataset), *argv], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        wait_for(lambda: n_rows(out) >= 2 or launcher.poll() is not None, timeout=180)
        assert record.folder_in_use(out), launcher.communicate(timeout=60)
        launcher.send_signal(getattr(signal, sig))
        _, err = launcher.communicate(timeout=180)
    finally:
        launcher.kill()
    assert launcher.returncode == 128 + getattr(signal, sig), err[-2000:]
    assert "Traceback" not in err and len([line for line in err.splitlines() if line.startswith("interrupted")]) == 1
    assert "1 run(s) in flight stopped at their last save (status 'interrupted'), 1 not started" in err, err[-2000:]
    assert not (tmp_path / "queued").exists()
    assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"
    time.sleep(0.5)
    assert not record.folder_in_use(out)  # no orphan writes on
    saved = n_rows(out)
    rerun = subprocess.Popen([sys.executable, str(ROOT / "smile.py"), "--dataset", str(tiny_dataset), "--out", str(out),
                              *argv], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: n_rows(out) > saved + 1 or rerun.poll() is not None, timeout=180)
        assert rerun.poll() is None, rerun.communicate()[1][-1500:]  # it runs on from the last save
    finally:
        rerun.send_signal(signal.SIGTERM)
        _, err = rerun.communicate(timeout=120)
    assert "resuming" in err and rerun.returncode == 143, err[-1500:]
