"""Demonstrations from the ecosystem's formats: a Minari data set (made here with
minari.create_dataset_from_buffers, in a store of the test's own) and a D4RL-layout HDF5 file (made with h5py).
Both train like the .npz of the same steps, and bad input is one line and exit 1 with nothing written."""

import hashlib
import json

import h5py
import numpy as np
import pytest

from conftest import read_progress
from plumbing.below import formats
from reproduction import replay

TINY = ["--iterations", "40", "--eval-every", "20", "--filter-every", "20", "--eval-episodes", "2",
        "--max-episode-steps", "15", "--ema-start", "5", "--min-trajectories", "2", "--batch-size", "32"]
DATASET_ID = "smile-tests/cheetah-tiny-v0"


def random_episodes(env_id="HalfCheetah-v5", n=4, steps=25):
    """n episodes of `steps` steps of a scaled random policy: [(observations (steps + 1, .), actions, rewards)]."""
    import gymnasium as gym

    env, rng, episodes = gym.make(env_id), np.random.default_rng(0), []
    for k in range(n):
        obs, _ = env.reset(seed=k)
        o, a, r = [obs], [], []
        for _ in range(steps):
            a.append((rng.uniform(-1, 1, env.action_space.shape[0]) * (k + 1) / n).astype(np.float32))
            obs, rew, *_ = env.step(a[-1])
            o.append(obs), r.append(rew)
        episodes.append((np.array(o), np.array(a), np.array(r)))
    return env, episodes


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A Minari store holding DATASET_ID (HalfCheetah-v5), the same steps as an HDF5 file and as an .npz."""
    import minari
    from minari.data_collector import EpisodeBuffer

    root = tmp_path_factory.mktemp("minari")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(root))
    env, episodes = random_episodes()
    buffers = [EpisodeBuffer(id=k, observations=o, actions=a, rewards=list(r), terminations=[False] * len(a),
                             truncations=[False] * (len(a) - 1) + [True]) for k, (o, a, r) in enumerate(episodes)]
    minari.create_dataset_from_buffers(DATASET_ID, buffers, env=env, algorithm_name="random")
    mp.undo()
    h5 = root / "cheetah.hdf5"
    with h5py.File(h5, "w") as f:
        f["observations"] = np.concatenate([o[:-1] for o, a, r in episodes])
        f["actions"] = np.concatenate([a for o, a, r in episodes])
        f["rewards"] = np.concatenate([r for o, a, r in episodes])
        f["terminals"] = np.zeros(100, bool)
        f["timeouts"] = np.arange(100) % 25 == 24
    return root, h5


def cli(store, *argv, script="smile.py"):
    import os
    import subprocess

    from conftest import ROOT, command

    env = {**os.environ, **({"MINARI_DATASETS_PATH": str(store[0])} if store else {})}
    return subprocess.run([*command(script), *argv], capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)


def test_minari_and_hdf5_train_like_the_same_steps(store, tmp_path):
    res = cli(store, "--dataset", f"minari:{DATASET_ID}", "--out", str(tmp_path / "minari"), *TINY)  # no --env
    assert res.returncode == 0, res.stderr
    config = json.loads((tmp_path / "minari" / "config.json").read_text())
    assert config["env"] == "HalfCheetah-v5" and config["dataset"] == f"minari:{DATASET_ID}"
    assert len(config["dataset_sha256"]) == 64
    res = cli(store, "--dataset", str(store[1]), "--env", "HalfCheetah-v5", "--out", str(tmp_path / "hdf5"), *TINY)
    assert res.returncode == 0, res.stderr
    assert read_progress(tmp_path / "minari") == read_progress(tmp_path / "hdf5")  # the same steps, the same run
    res = cli(store, "--algo", "bc", "--dataset", f"minari:{DATASET_ID}", "--out", str(tmp_path / "bc"),
              "--num-samples", "2560", "--batch-size", "64", "--eval-every-samples", "1280", "--eval-episodes", "1",
              "--max-episode-steps", "10", script="baselines")
    assert res.returncode == 0, res.stderr


def test_hdf5_trajectories_end_at_terminals_and_timeouts(tmp_path):
    path = tmp_path / "d.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"], f["actions"] = np.zeros((10, 3)), np.zeros((10, 2))
        f["rewards"] = np.arange(10.0)
        f["terminals"] = np.eye(1, 10, 2, dtype=bool)[0]  # ends after step 2
        f["timeouts"] = np.eye(1, 10, 6, dtype=bool)[0]  # and after step 6; steps 7-9 are a last, open trajectory
        f.attrs["env_id"] = "Hopper-v5"
    data = formats.read_d4rl_hdf5(path)
    assert data["traj_lengths"].tolist() == [3, 4, 3] and data["traj_returns"].tolist() == [3.0, 18.0, 24.0]
    assert str(data["env_id"]) == "Hopper-v5" and np.isnan(data["traj_noise"]).all()


def test_bad_input_is_one_line_and_nothing_is_written(store, tmp_path):
    truncated = tmp_path / "cut.hdf5"
    truncated.write_bytes(store[1].read_bytes()[:3000])
    for name, argv, message in [  # through the command line: exit 1, one line, no run folder
            ("unknown id", ["--dataset", "minari:smile-tests/nope-v0"], "no Minari data set 'smile-tests/nope-v0'"),
            ("truncated file", ["--dataset", str(truncated), "--env", "HalfCheetah-v5"], "not a complete HDF5 file")]:
        out = tmp_path / name.replace(" ", "_")
        res = cli(store, *argv, "--out", str(out), *TINY)
        assert res.returncode == 1 and message in res.stderr, (name, res.stderr)
        assert "Traceback" not in res.stderr and not out.exists(), name
    res = cli(store, "--dataset", str(store[1]), "--out", str(tmp_path / "y"), *TINY)  # no env id in the file
    assert res.returncode == 2 and "records no env id: pass --env" in res.stderr


@pytest.mark.parametrize("case", ["env mismatch", "wrong dims", "no steps", "no store"])
def test_load_dataset_refuses_bad_input_with_one_line(store, tmp_path, monkeypatch, capsys, case):
    """The checks the command lines run before they write anything (load_dataset: exit 1 and one line)."""
    import gymnasium as gym

    import smile

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(store[0] if case != "no store" else tmp_path / "empty_store"))
    bad_dims, empty = tmp_path / "dims.hdf5", tmp_path / "empty.hdf5"
    with h5py.File(bad_dims, "w") as f:
        for k, shape in (("observations", (10, 5)), ("actions", (10, 6)), ("rewards", (10,)), ("terminals", (10,)),
                         ("timeouts", (10,))):
            f[k] = np.zeros(shape)
    with h5py.File(empty, "w") as f:
        for k in ("observations", "actions", "rewards", "terminals", "timeouts"):
            f[k] = np.zeros((0,))
    source, env, message = {
        "env mismatch": (f"minari:{DATASET_ID}", "Walker2d-v4", "was made for HalfCheetah-v5, not Walker2d-v4"),
        "wrong dims": (bad_dims, "HalfCheetah-v5", "needs (N, 17)"),
        "no steps": (empty, "HalfCheetah-v5", "holds no steps"),
        "no store": (f"minari:{DATASET_ID}", "HalfCheetah-v5", "in the local store"),
    }[case]
    with pytest.raises(SystemExit) as e:
        replay.load_dataset(source, gym.make(env))
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if not line.startswith("note:")]  # notes: once per process
    assert e.value.code == 1 and message in err and len(lines) == 1, err


def test_to_minari_round_trip_gives_the_same_arrays(tiny_dataset, tmp_path, monkeypatch):
    """collect_demos.py --to-minari writes an .npz as a Minari data set; reading it back gives the .npz's arrays and
    per-trajectory labels (the last observation Minari adds is dropped)."""
    import collect_demos
    import smile

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "store"))
    data = dict(np.load(tiny_dataset))
    data["traj_noise"] = np.array([0.0, 0.1, 0.2, 0.3])
    data["terminals"][24] = True  # a trajectory that ends in a terminal state
    np.savez(tmp_path / "labelled.npz", **data)
    collect_demos.main(["--to-minari", "smile-tests/round-trip-v0", "--from-npz", str(tmp_path / "labelled.npz")])
    back = formats.read_minari("smile-tests/round-trip-v0")
    for k in ("observations", "actions", "rewards", "terminals", "timeouts", "traj_lengths", "traj_noise"):
        np.testing.assert_array_equal(back[k], data[k], err_msg=k)
    assert str(back["env_id"]) == "HalfCheetah-v4"
    with pytest.raises(SystemExit, match="--to-minari smile-tests/round-trip-v0"):  # the store already holds it
        collect_demos.main(["--to-minari", "smile-tests/round-trip-v0", "--from-npz", str(tmp_path / "labelled.npz")])


def test_the_launcher_takes_your_own_data_set(store, tmp_path, monkeypatch):
    """python -m reproduction.experiments --profile custom --source ENV=DATASET: the plan trains SMILE, w/o filtering
    and BC on the data set as given (nothing to make for it), and a finished run on it is reduced to its aggregate."""
    import dataclasses

    from reproduction import experiments as ex
    from reproduction.summarize_runs import summarize

    monkeypatch.setitem(ex.PROFILES, "custom", dataclasses.replace(ex.PROFILES["custom"], sources={}, tasks=[]))
    ex.use_source("HalfCheetah-v5", f"minari:{DATASET_ID}")
    runs = ex.plan("custom")
    assert {(r.env, r.method) for r in runs} == {("HalfCheetah-v5", m) for m in ("smile", "smile_no_filter", "bc")}
    assert all(r.dataset == f"minari:{DATASET_ID}" for r in runs) and len(runs) == 9
    assert ex.datasets("custom") == []  # the user's own: collect_demos makes nothing
    res = cli(store, *runs[0].argv[2:runs[0].argv.index("--out")], "--out", str(tmp_path / "run"), *TINY)
    assert res.returncode == 0, res.stderr
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(store[0]))
    agg = summarize(tmp_path / "run")
    assert agg["dataset"] == f"minari:{DATASET_ID}" and len(agg["traj_returns"]) == 4 and agg["expert_return"] is None


@pytest.mark.parametrize("kind", ["external storage", "virtual dataset", "external link"])
def test_an_hdf5_array_kept_in_another_file_is_refused_in_one_line(tmp_path, kind):
    """The run's recorded SHA-256 is of the .hdf5 file's bytes, read once: observations kept in another file (HDF5
    external storage, a virtual dataset, an external link) would train on bytes the hash does not cover, and a FIFO
    there would hang the run. Each is refused before any array is read; a plain copy of the same arrays is read."""
    arrays = {"observations": np.zeros((10, 17)), "actions": np.zeros((10, 6)), "rewards": np.zeros(10),
              "terminals": np.zeros(10), "timeouts": np.r_[np.zeros(9), 1.0]}
    other, path = tmp_path / "other.h5", tmp_path / "d.hdf5"
    with h5py.File(other, "w") as f:
        f["observations"] = arrays["observations"]
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            if k != "observations":
                f[k] = v
        if kind == "external storage":
            raw = tmp_path / "obs.bin"
            arrays["observations"].tofile(raw)
            f.create_dataset("observations", shape=(10, 17), dtype="f8", external=[(str(raw), 0, h5py.h5f.UNLIMITED)])
        elif kind == "virtual dataset":
            layout = h5py.VirtualLayout(shape=(10, 17), dtype="f8")
            layout[:] = h5py.VirtualSource(str(other), "observations", shape=(10, 17))
            f.create_virtual_dataset("observations", layout)
        else:
            f["observations"] = h5py.ExternalLink(str(other), "observations")
    with pytest.raises(ValueError, match="observations keep their data in another file or place"):
        formats.read_d4rl_hdf5(path)
    res = cli(None, "--dataset", str(path), "--env", "HalfCheetah-v4", "--out", str(tmp_path / "run"), *TINY)
    assert res.returncode == 1 and "keep their data in another file" in res.stderr and "Traceback" not in res.stderr
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f[k] = v
    assert formats.read_d4rl_hdf5(path)["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
