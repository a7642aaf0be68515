"""Tests of collect_demos.py: the data format, determinism, the expert fraction, the shipped experts."""

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

import collect_demos
import smile
from conftest import read_progress

from conftest import ROOT  # noqa: E402
SHIPPED = sorted(p.parent.name for p in (ROOT / "experts").glob("*/expert.pt"))
TINY = ["--env", "HalfCheetah-v4", "--levels", "0", "0.5", "--n-per-level", "1", "--max-steps", "50"]


def collect(tmp_path, *argv, name="d.npz"):
    out = tmp_path / name
    collect_demos.collect(collect_demos.parse_args([*TINY, *argv, "--out", str(out)]))
    return out


def test_format(tmp_path):
    with np.load(collect(tmp_path)) as d:
        N = len(d["observations"])
        assert d["observations"].shape == (N, 17) and d["observations"].dtype == np.float32
        assert d["actions"].shape == (N, 6) and d["actions"].dtype == np.float32
        assert d["rewards"].shape == d["terminals"].shape == d["timeouts"].shape == (N,)
        assert d["traj_lengths"].sum() == N == 100
        ends = np.cumsum(d["traj_lengths"])
        returns = [d["rewards"][a:b].sum() for a, b in zip(np.r_[0, ends[:-1]], ends)]
        assert d["traj_returns"] == pytest.approx(returns, rel=1e-6)
        assert d["traj_noise"].tolist() == [0.0, 0.5]
        assert d["timeouts"][ends - 1].all() and d["timeouts"].sum() == 2  # HalfCheetah never terminates
        assert str(d["env_id"]) == "HalfCheetah-v4" and np.isfinite(d["expert_return"])
        # the expert (noise 0) earns more than the noise 0.5 trajectory over the same 50 steps
        assert d["traj_returns"][0] > d["traj_returns"][1]
        # the stored noisy actions are not clipped (the authors' recipe)
        assert np.abs(d["actions"][50:]).max() > 1.0


def test_task_time_limit_is_kept(tmp_path):
    """Reacher's episodes end after its own 50 steps, not after --max-steps 1000 (as the authors')."""
    out = tmp_path / "r.npz"
    collect_demos.collect(collect_demos.parse_args(["--env", "Reacher-v4", "--levels", "0", "--n-per-level", "2",
                                                    "--out", str(out)]))
    with np.load(out) as d:
        assert d["traj_lengths"].tolist() == [50, 50] and d["timeouts"].sum() == 2


def test_same_seed_same_file(tmp_path):
    a, b = collect(tmp_path, name="a.npz"), collect(tmp_path, name="b.npz")
    c = collect(tmp_path, "--seed", "1", name="c.npz")
    with np.load(a) as da, np.load(b) as db, np.load(c) as dc:
        for k in da.files:
            np.testing.assert_array_equal(da[k], db[k])
        assert not np.array_equal(da["actions"], dc["actions"])


@pytest.mark.parametrize("fraction,n_expert", [(0.05, 5), (0.14, 16)])
def test_expert_fraction_counts(fraction, n_expert):
    args = collect_demos.parse_args(["--env", "HalfCheetah-v4", "--expert-fraction", str(fraction)])
    counts = collect_demos.level_counts(args)
    assert counts[0] == n_expert and counts[1:] == [10] * 10
    assert n_expert / sum(counts) == pytest.approx(fraction, abs=0.01)


def test_expert_fraction_file(tmp_path):
    out = tmp_path / "f.npz"
    collect_demos.collect(collect_demos.parse_args(
        ["--env", "HalfCheetah-v4", "--levels", "0", "0.3", "0.6", "--n-per-level", "2", "--max-steps", "20",
         "--expert-fraction", "0.5", "--out", str(out)]))
    with np.load(out) as d:
        assert (d["traj_noise"] == 0).mean() == pytest.approx(0.5)


def test_checkpoint_setup(tmp_path):
    out = tmp_path / "ck.npz"
    collect_demos.collect(collect_demos.parse_args(
        ["--env", "HalfCheetah-v4", "--setup", "checkpoints", "--n-per-level", "1", "--max-steps", "30",
         "--out", str(out)]))
    card = json.loads((ROOT / "experts" / "HalfCheetah-v4" / "card.json").read_text())
    with np.load(out) as d:
        drawn = d["traj_checkpoint"].tolist()
        assert np.isnan(d["traj_noise"]).all()
    assert len(drawn) == min(10, len(card["checkpoints"])) and set(drawn) <= set(card["checkpoints"])
    assert drawn[-1] == card["checkpoints"][-1]  # the final expert is among them


@pytest.mark.parametrize("env_id", SHIPPED)
def test_shipped_expert_matches_its_card(env_id):
    """One deterministic episode with SB3's evaluate_policy lands near the card's mean return."""
    env = smile.make_env(env_id)
    actor = collect_demos.load_actor(ROOT / "experts" / env_id / "expert.pt", env)
    card = json.loads((ROOT / "experts" / env_id / "card.json").read_text())
    mean, _ = collect_demos.evaluate_actor(actor, env_id, n_episodes=1, seed=7)
    tol = max(0.2 * abs(card["eval_return_mean"]), 4 * card["eval_return_std"], 10.0)
    assert abs(mean - card["eval_return_mean"]) < tol, (mean, card["eval_return_mean"])
    assert card["env_id"] == env_id and card["steps_trained"] > 0


def test_train_expert_smoke_and_resume(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where SB3's default logger makes its folder
    base = ["--env", "Reacher-v4", "--train-expert", "--n-checkpoints", "2", "--eval-episodes", "1",
            "--expert-dir", str(tmp_path)]
    collect_demos.main([*base, "--steps", "200"])
    collect_demos.main([*base, "--steps", "300"])  # resumes from the 200-step state
    card = json.loads((tmp_path / "Reacher-v4" / "card.json").read_text())
    assert card["steps_trained"] == 300
    state = json.loads((tmp_path / "Reacher-v4" / "_train" / "state.json").read_text())
    assert state["obs_float32"]  # the replay buffer holds float32 observations: half the memory
    import pickle
    with open(tmp_path / "Reacher-v4" / "_train" / "replay_buffer.pkl", "rb") as f:
        assert pickle.load(f).observations.dtype == np.float32
    assert (tmp_path / "Reacher-v4" / "expert.pt").exists()
    assert len(list((tmp_path / "Reacher-v4" / "checkpoints").glob("actor_*.pt"))) >= 2
    assert not list(tmp_path.glob("SB3-*"))  # SAC logs nowhere: no empty folder per run in the user's tmp


def test_train_expert_learning_starts(tmp_path, monkeypatch):
    """--learning-starts reaches SAC (no gradient step before it) and the card's command remakes the run."""
    import stable_baselines3
    seen = {}
    learn = stable_baselines3.SAC.learn

    def spy(self, *a, **k):
        seen["learning_starts"] = self.learning_starts
        out = learn(self, *a, **k)
        seen["n_updates"] = self._n_updates
        return out

    monkeypatch.setattr(stable_baselines3.SAC, "learn", spy)
    collect_demos.main(["--env", "Reacher-v4", "--train-expert", "--n-checkpoints", "1", "--eval-episodes", "1",
                        "--expert-dir", str(tmp_path), "--steps", "150", "--learning-starts", "200"])
    assert seen == {"learning_starts": 200, "n_updates": 0}  # 150 steps < 200: SAC never updated
    card = json.loads((tmp_path / "Reacher-v4" / "card.json").read_text())
    assert "--learning-starts 200" in card["made_by"] and "learning_starts 200" in card["algorithm"]
    with pytest.raises(SystemExit):
        collect_demos.parse_args(["--learning-starts", "-1"])


def run_cli(*argv):
    return subprocess.run([sys.executable, str(ROOT / "collect_demos.py"), *argv], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)


def test_bad_input(tmp_path):
    res = run_cli("--env", "Nope-v4", "--out", str(tmp_path / "x.npz"))
    assert res.returncode != 0 and "unknown environment 'Nope-v4'" in res.stderr
    res = run_cli("--env", "Hopper-v4", "--expert-dir", str(tmp_path), "--out", str(tmp_path / "x.npz"))
    assert res.returncode != 0 and "--train-expert" in res.stderr  # missing expert: how to train one
    # an expert that does not match the env's spaces
    (tmp_path / "Hopper-v4").mkdir()
    (tmp_path / "Hopper-v4" / "expert.pt").write_bytes((ROOT / "experts/HalfCheetah-v4/expert.pt").read_bytes())
    res = run_cli("--env", "Hopper-v4", "--expert-dir", str(tmp_path), "--out", str(tmp_path / "x.npz"))
    assert res.returncode != 0 and "has spaces" in res.stderr
    # an existing output is not overwritten
    existing = collect(tmp_path, name="exists.npz")
    res = run_cli(*TINY, "--out", str(existing))
    assert res.returncode != 0 and "--force" in res.stderr
    assert not list(tmp_path.glob("*.tmp*"))
    res = run_cli("--expert-fraction", "1.5")
    assert res.returncode == 2 and "between 0 and 1" in res.stderr


@pytest.mark.parametrize("damage, message", [
    ("a flipped byte in expert.pt", "is damaged (its record"), ("card.json cut short", "is not a readable card"),
    ("card.json holding a list", "holds list, not an expert's card"), ("--out a folder", "is a folder; a data set is")])
def test_a_damaged_expert_or_card_or_a_folder_as_out_is_one_line_before_any_rollout(tmp_path, damage, message):
    """Each once ended in a traceback (the card), or loaded silently (a flipped weight), or failed only after all
    its rollouts (--out a folder, with --force); now one line, exit 1, before any rollout."""
    (tmp_path / "Hopper-v4").mkdir()
    for name in ("expert.pt", "card.json"):
        (tmp_path / "Hopper-v4" / name).write_bytes((ROOT / "experts/Hopper-v4" / name).read_bytes())
    out = tmp_path / "x.npz"
    if damage.startswith("a flipped"):
        raw = bytearray((tmp_path / "Hopper-v4" / "expert.pt").read_bytes())
        raw[len(raw) // 2] ^= 1
        (tmp_path / "Hopper-v4" / "expert.pt").write_bytes(bytes(raw))
    elif damage.startswith("card.json"):
        (tmp_path / "Hopper-v4" / "card.json").write_text('{"env_id' if "short" in damage else "[1, 2]")
    else:
        out.mkdir()
    res = run_cli("--env", "Hopper-v4", "--expert-dir", str(tmp_path), "--out", str(out), "--force",
                  "--n-per-level", "1", "--max-steps", "10")
    assert res.returncode == 1 and message in res.stderr and "Traceback" not in res.stderr, res.stderr[-1500:]
    assert "noise 0.00" not in res.stdout  # no rollout ran


def test_a_failed_write_leaves_no_partial_file(tmp_path, monkeypatch):
    """A write that fails half-way (a full disk) leaves neither a partial data set nor its temporary file."""
    def full_disk(path, **arrays):
        Path(path).write_bytes(b"half a file")
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(np, "savez_compressed", full_disk)
    with pytest.raises(OSError):
        collect(tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_default_paths_are_under_the_working_directory_and_printed_as_they_are(tmp_path):
    """Without --dataset and --out, smile.py reads data/<env>/noise.npz and writes runs/<env>/<method>/seed<k> (with
    _<iterations>it for a budget that is not the default) under the working directory, and names them so (with no
    data set there it makes one first: tests/test_standalone.py)."""
    import smile

    def cli(*argv, script=ROOT / "smile.py"):
        return subprocess.run([sys.executable, str(script), *argv], cwd=tmp_path, capture_output=True, text=True,
                              timeout=300)
    short = ["--env", "HalfCheetah-v4", "--iterations", "30", "--eval-every", "15", "--filter-every", "15",
             "--min-trajectories", "2", "--eval-episodes", "2", "--max-episode-steps", "20", "--batch-size", "16"]
    made = cli("--env", "HalfCheetah-v4", "--n-per-level", "1", "--max-steps", "20", "--out",
               "data/HalfCheetah-v4/noise.npz", script=ROOT / "collect_demos.py")
    assert made.returncode == 0, made.stderr[-1500:]
    res = cli(*short)
    assert res.returncode == 0 and res.stdout.strip().endswith("wrote runs/HalfCheetah-v4/smile/seed0_30it"), res.stdout
    assert (tmp_path / "runs" / "HalfCheetah-v4" / "smile" / "seed0_30it" / "summary.json").exists()
    assert smile.parse_args([]).out is None  # the default budget's folder has no suffix (open_data names it)


def test_import_sb3_zip_ships_the_same_actor_without_unpickling_its_spaces(tmp_path):
    """An SB3 SAC .zip (here saved by this SB3; the authors' are SB3 1.3) becomes experts/<env>/expert.pt: the
    imported actor acts exactly as the model. Its 'data' member is replaced by junk to show that the old
    pickled gym spaces are never read; a bare policy state dict works too."""
    import zipfile

    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.sac.policies import Actor

    model = SAC("MlpPolicy", gym.make("Hopper-v4"), seed=0, device="cpu", policy_kwargs={"net_arch": [64, 32]})
    src = tmp_path / "sac.zip"
    model.save(src)
    old = tmp_path / "old_sb3.zip"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(old, "w") as zout:
        for item in zin.infolist():
            zout.writestr(item, b"\x80\x04junk that is not a pickle" if item.filename == "data" else zin.read(item))
    collect_demos.main(["--env", "Hopper-v4", "--import-sb3", str(old), "--expert-dir", str(tmp_path / "ex"),
                        "--eval-episodes", "2"])
    actor = Actor.load(str(tmp_path / "ex" / "Hopper-v4" / "expert.pt"), device="cpu")
    obs = np.random.default_rng(0).normal(size=(20, 11)).astype(np.float32)
    np.testing.assert_allclose(actor.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0],
                               atol=1e-6)
    card = json.loads((tmp_path / "ex" / "Hopper-v4" / "card.json").read_text())
    assert card["eval_episodes"] == 2 and "old_sb3.zip" in card["made_by"] and "[64, 32]" in card["algorithm"]
    with pytest.raises(SystemExit, match="exists; pass --force"):  # never replaces an expert silently
        collect_demos.main(["--env", "Hopper-v4", "--import-sb3", str(old), "--expert-dir", str(tmp_path / "ex")])
    bare = tmp_path / "policy.pth"
    torch.save(model.policy.state_dict(), bare)
    collect_demos.main(["--env", "Hopper-v4", "--import-sb3", str(bare), "--expert-dir", str(tmp_path / "ex"),
                        "--eval-episodes", "1", "--force"])
    with pytest.raises(SystemExit, match="obs 11 / act 3 dimensions, but HalfCheetah-v4"):
        collect_demos.main(["--env", "HalfCheetah-v4", "--import-sb3", str(old), "--expert-dir", str(tmp_path / "ex2")])
    (tmp_path / "not_a_model.zip").write_bytes(b"PK junk")
    with pytest.raises(SystemExit, match="cannot read"):
        collect_demos.main(["--env", "Hopper-v4", "--import-sb3", str(tmp_path / "not_a_model.zip"),
                            "--expert-dir", str(tmp_path / "ex3")])


def test_sbx_actor_exports_to_the_sb3_format():
    """--backend sbx ships its JAX actor as an SB3 Actor: the same deterministic actions."""
    sbx = pytest.importorskip("sbx", reason="the optional sbx-rl backend is not installed")
    import gymnasium as gym

    env = gym.make("Hopper-v4")
    model = sbx.SAC("MlpPolicy", env, seed=0, verbose=0)
    actor = collect_demos.sbx_to_sb3_actor(model, env)
    obs = np.random.default_rng(1).normal(size=(20, 11)).astype(np.float32)
    np.testing.assert_allclose(actor.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0],
                               atol=1e-5)


def test_checkpoint_setup_draws_ten_checkpoints_spread_over_training():
    """A run resumed to more steps has dense early checkpoints; the checkpoint setup takes n of them, distinct,
    the last included, one near each k/n of the training."""
    steps = [30_000 * i for i in range(1, 11)] + [400_000, 500_000, 600_000, 700_000, 800_000, 900_000, 1_000_000]
    ckpts = [Path(f"actor_{s}.pt") for s in steps]
    got = [int(p.stem.split("_")[1]) for p in collect_demos.spread(ckpts, 10)]
    assert got == [90_000, 210_000, 300_000, 400_000, 500_000, 600_000, 700_000, 800_000, 900_000, 1_000_000]
    assert collect_demos.spread(ckpts[:5], 10) == ckpts[:5]  # fewer than n: all of them
    crowded = [Path(f"actor_{s}.pt") for s in [10, 20, 30, 40, 1000]]  # targets collide: still 3 distinct
    assert len(set(collect_demos.spread(crowded, 3))) == 3 and collect_demos.spread(crowded, 3)[-1] == crowded[-1]


def test_ship_checkpoint(tmp_path):
    """--ship-checkpoint makes checkpoint STEP the expert, moves the later ones aside, and the card says so."""
    base = ["--env", "Reacher-v4", "--eval-episodes", "1", "--expert-dir", str(tmp_path)]
    collect_demos.main([*base, "--train-expert", "--n-checkpoints", "3", "--steps", "300"])
    with pytest.raises(SystemExit, match="there are: 100, 200, 300"):
        collect_demos.main([*base, "--ship-checkpoint", "150"])
    collect_demos.main([*base, "--ship-checkpoint", "200"])
    d = tmp_path / "Reacher-v4"
    assert (d / "expert.pt").read_bytes() == (d / "checkpoints" / "actor_200.pt").read_bytes()
    assert [p.name for p in (d / "checkpoints_after_expert").iterdir()] == ["actor_300.pt"]
    card = json.loads((d / "card.json").read_text())
    assert card["steps_trained"] == 200 and card["checkpoints"] == [100, 200]
    assert card["made_by"].endswith("--train-expert --steps 300 && python collect_demos.py --env Reacher-v4 "
                                    "--ship-checkpoint 200") and "trained to 300 steps" in card["note"]


def test_v5_noise_grid_from_the_carried_over_expert_trains(tmp_path):
    """HalfCheetah-v5 uses the -v4 expert (experts/HalfCheetah-v5/card.json points to it, with its return measured
    on -v5): a small noise grid on -v5, then a short SMILE run on it."""
    import json

    import numpy as np

    from conftest import TINY, run_cli

    card = json.loads((ROOT / "experts" / "HalfCheetah-v5" / "card.json").read_text())
    assert card["expert_from"] == "HalfCheetah-v4/expert.pt" and card["eval_return_mean"] > 7000
    out = tmp_path / "v5.npz"
    res = run_cli("--env", "HalfCheetah-v5", "--n-per-level", "1", "--max-steps", "30", "--levels", "0", "0.5", "1",
                  "--out", str(out), script="collect_demos.py")
    assert res.returncode == 0, res.stderr
    data = np.load(out)
    assert str(data["env_id"]) == "HalfCheetah-v5" and float(data["expert_return"]) == card["eval_return_mean"]
    assert data["traj_noise"].tolist() == [0.0, 0.5, 1.0]
    res = run_cli("--dataset", str(out), "--out", str(tmp_path / "run"), *TINY)  # the task from the data set
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "run" / "config.json").read_text())["env"] == "HalfCheetah-v5"
