"""Inputs that cannot crash, hang or mislead: every reader checks before it allocates, labels are checked like data,
collect_demos.py refuses what it cannot make before any rollout, and the launcher reads run folders defensively.
Each case: the command, its one line, its exit code, nothing written."""

import io
import json
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from conftest import ROOT, TINY, run_cli

BC = ["--num-samples", "640", "--eval-every-samples", "320", "--eval-episodes", "1", "--max-episode-steps", "10"]


def one_line(res, code, message):
    errors = [line for line in res.stderr.splitlines() if "error" in line.lower()]
    assert res.returncode == code and message in res.stderr and len(errors) == 1, res.stderr[-2000:]
    assert "Traceback" not in res.stderr and "Segmentation" not in res.stderr


def npz_with(tiny_dataset, path, **members):
    """The tiny data set with members replaced or added: arrays, or raw bytes written as the member's file."""
    data = dict(np.load(tiny_dataset))
    with zipfile.ZipFile(path, "w") as z:
        for k, v in {**data, **members}.items():
            if isinstance(v, bytes):
                z.writestr(f"{k}.npy", v)
            else:
                buf = io.BytesIO()
                np.save(buf, v)
                z.writestr(f"{k}.npy", buf.getvalue())
    return path


def header_only(shape, descr="<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue() + bytes(64)


@pytest.mark.parametrize("script", ["smile.py", "baselines"])
def test_lengths_that_overflow_int64_are_one_line_never_a_segfault(tiny_dataset, tmp_path, script):
    """[2**62] * 4 + [N] sums to N in int64; summed as Python integers it does not."""
    path = npz_with(tiny_dataset, tmp_path / "overflow.npz", traj_lengths=np.array([2**62] * 4 + [100], np.int64))
    argv = ["--dataset", str(path), "--out", str(tmp_path / "o"), *(TINY if script == "smile.py" else BC)]
    res = run_cli(*(["--algo", "bc", *argv] if script == "baselines" else argv), script=script)
    one_line(res, 1, "traj_lengths sum to 18446744073709551716")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("member, message", [
    ("observations", "declares (1000000000000, 11) of float64"), ("junk", None)])
def test_a_small_npz_never_asks_for_more_memory_than_it_holds(tiny_dataset, tmp_path, member, message):
    """A member whose header declares 88 TB: refused from its header, before anything is read; a member the method
    does not use is never read, whatever it declares."""
    path = npz_with(tiny_dataset, tmp_path / "huge.npz", **{member: header_only((10**12, 11))})
    res = run_cli("--dataset", str(path), "--out", str(tmp_path / "o"), *TINY)
    if message:
        one_line(res, 1, message)
        assert not (tmp_path / "o").exists()
    else:
        assert res.returncode == 0, res.stderr[-1500:]


def test_a_small_hdf5_never_asks_for_more_memory_than_it_holds(tmp_path):
    import h5py

    path = tmp_path / "huge.hdf5"
    with h5py.File(path, "w") as f:
        f.create_dataset("observations", shape=(10**12, 11), dtype="f8", chunks=(1024, 11))  # nothing stored
        for k in ("actions", "rewards", "terminals", "timeouts"):
            f.create_dataset(k, shape=(10**12, 3) if k == "actions" else (10**12,), dtype="f4", chunks=True)
    assert path.stat().st_size < 100_000
    res = run_cli("--env", "Hopper-v4", "--dataset", str(path), "--out", str(tmp_path / "o"), *TINY)
    one_line(res, 1, "observations declares (1000000000000, 11) of float64")
    assert not (tmp_path / "o").exists()


def test_a_member_without_an_npy_header_is_one_line(tiny_dataset, tmp_path):
    path = npz_with(tiny_dataset, tmp_path / "raw.npz", observations=b"just bytes, no header")
    one_line(run_cli("--dataset", str(path), "--out", str(tmp_path / "o"), *TINY), 1, "not a complete .npz data set")


@pytest.mark.parametrize("algo, key, value, message", [
    ("ileed", "traj_noise", np.array(["a", "b", "c", "d"]), "traj_noise holds <U1 of shape (4,), expected one number"),
    ("coil", "traj_returns", np.array(["a", "b", "c", "d"]), "traj_returns holds <U1 of shape (4,), expected one number"),
    ("coil", "traj_returns", np.full(4, np.nan), "COIL needs traj_returns (it is return-based), finite for every "
                                                 "trajectory: 4 of 4 are not"),
    ("ileed", "traj_noise", np.array([0.0, np.nan, 0.1, 0.2]), "ILEED needs the demonstrator of each trajectory")])
def test_labels_a_method_reads_are_checked_like_data(tiny_dataset, tmp_path, algo, key, value, message):
    path = npz_with(tiny_dataset, tmp_path / "labels.npz", **{key: value})
    res = run_cli("--algo", algo, "--dataset", str(path), "--out", str(tmp_path / "o"), *BC, script="baselines")
    one_line(res, 1, message)
    assert not (tmp_path / "o" / "progress.csv").exists()


@pytest.mark.parametrize("argv, message", [
    (["--levels", "0", "inf"], "--levels are noise stds, finite and >= 0 (got inf)"),
    (["--levels", "0", "nan"], "(got nan)"), (["--levels", "-1"], "(got -1.0)"),
    (["--out", "mydemos"], "a data set is an .npz file (pass --out mydemos.npz)")])
def test_collect_demos_refuses_what_it_cannot_make_before_any_rollout(tmp_path, argv, message):
    res = subprocess.run([sys.executable, str(ROOT / "collect_demos.py"), "--env", "Hopper-v4", *argv], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    one_line(res, 2, message)
    assert list(tmp_path.iterdir()) == []


def test_a_card_that_points_outside_the_expert_folder_is_refused(tmp_path):
    import collect_demos

    (tmp_path / "Hopper-v4").mkdir()
    (tmp_path / "Hopper-v4" / "card.json").write_text(json.dumps({"expert_from": "/etc/expert.pt"}))
    with pytest.raises(SystemExit, match="expert_from must name <task>/expert.pt"):
        collect_demos.expert_path(collect_demos.parse_args(["--env", "Hopper-v4", "--expert-dir", str(tmp_path)]))


@pytest.mark.parametrize("summary", ['{"status": null}', '[]', '"finished"', '{"status": 3}'])
def test_the_launcher_reads_an_odd_summary_as_unreadable(tmp_path, monkeypatch, capsys, summary):
    from reproduction import experiments as ex

    monkeypatch.setattr(ex, "ROOT", tmp_path)
    r = ex.make_run("smoke", "main", "HalfCheetah-v4", "smile", 0, tmp_path / "noise.npz")
    r.out.mkdir(parents=True)
    (r.out / "summary.json").write_text(summary)
    assert ex.run_state(r.out) == "unreadable"
    monkeypatch.setattr(ex, "plan", lambda profile: [r])
    assert ex.main(["--profile", "smoke", "--list"]) == 0
    assert capsys.readouterr().out.split()[:2] == ["unreadable", r.name]
