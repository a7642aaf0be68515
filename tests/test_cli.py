"""smile.py end to end on a tiny data set: every output, the variants, determinism, bad input.

Run with `python -m pytest -q test_cli.py`; the unit tests of the method are in test_smile.py."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import smile
from conftest import ROOT, TINY, read_progress, run_cli
from reproduction import replay

torch.set_num_threads(1)


# ---------------------------------------------------------------------------------------------
# End-to-end CLI runs on a tiny data set
# ---------------------------------------------------------------------------------------------


def test_cli_end_to_end_writes_every_output(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    res = run_cli("--env", "HalfCheetah-v4", "--dataset", str(tiny_dataset), "--out", str(out), *TINY)
    assert res.returncode == 0, res.stderr[-3000:]
    for name in ("config.json", "progress.csv", "filter.csv", "summary.json", "model.pt", "eval.npz"):
        assert (out / name).exists(), name
    summary = json.loads((out / "summary.json").read_text())
    for key in ("final_return_mean", "final_return_std", "best_return_mean", "iterations", "wall_s",
                "train_iterations_per_s", "n_trajectories_final"):
        assert key in summary
    assert summary["iterations"] == 40 and summary["status"] == "finished"
    rows = read_progress(out)
    assert [int(r["iteration"]) for r in rows] == [0, 20, 40]
    assert [int(r["samples"]) for r in rows] == [0, 640, 1280]  # iterations x batch size
    assert all(int(r["n_trajectories"]) >= 2 for r in rows)  # never below the minimum
    with open(out / "filter.csv") as f:
        assert next(csv.reader(f)) == ["iteration", "traj_index", "predicted_t", "kept", "applied"]
    filt = read_filter(out)  # one pass, at iteration 20, over the 4 trajectories, with t(tau) in 0..T
    assert [(r["iteration"], r["traj_index"]) for r in filt] == [("20", str(k)) for k in range(4)]
    assert all(0 <= int(r["predicted_t"]) <= 10 for r in filt)
    kept = [int(r["traj_index"]) for r in filt if r["kept"] == "1"]
    applied = filt[0]["applied"] == "1"
    assert summary["kept_trajectories"] == (kept if applied else [0, 1, 2, 3])
    assert all((int(r["predicted_t"]) > 1) == (r["kept"] == "1") for r in filt if applied)  # t(tau) > 1
    weights = torch.load(out / "model.pt")
    assert set(weights) >= {"denoiser", "policy"}
    assert "git_commit" in json.loads((out / "config.json").read_text())
    obs = np.load(tiny_dataset)["observations"]  # both networks standardise with D's mean and std + 1e-3
    for net in ("denoiser", "policy"):
        torch.testing.assert_close(weights[net]["obs_mean"].numpy(), obs.mean(0), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(weights[net]["obs_std"].numpy(), obs.std(0, ddof=1) + 1e-3, rtol=1e-5, atol=1e-6)


def read_filter(out):
    with open(Path(out) / "filter.csv") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("variant", ["--no-filter", "--naive-reverse", "--naive-spl"])
def test_variants_do_what_they_claim(tiny_dataset, tmp_path, variant, monkeypatch):
    calls = []
    real = smile.reverse_sample
    monkeypatch.setattr(smile, "reverse_sample", lambda *a, **kw: calls.append(1) or real(*a, **kw))
    spl = ["--spl-threshold", "0.1"] if variant == "--naive-spl" else []
    args = smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(tmp_path / "v"), variant, *spl, *TINY])
    summary = smile.main(args)
    assert summary["variant"] == {"--no-filter": "smile_no_filter", "--naive-reverse": "naive_reverse",
                                  "--naive-spl": "naive_spl"}[variant]
    rows, filt = read_progress(tmp_path / "v"), read_filter(tmp_path / "v")
    assert [int(r["iteration"]) for r in rows] == [0, 20, 40] and np.isfinite(summary["final_return_mean"])
    if variant == "--no-filter":  # the whole data set throughout, no filter pass
        assert filt == [] and {int(r["n_transitions"]) for r in rows} == {100}
    elif variant == "--naive-reverse":  # acting by the reverse process: 3 evaluations x 15 steps, and the filter pass
        assert len(calls) >= 3 * 15 and {r["iteration"] for r in filt} == {"20"}
    else:  # naive SPL drops single samples (the policy fits the smallest actions), no predicted step
        assert int(rows[-1]["n_transitions"]) < 100 and all(r["predicted_t"] == "" for r in filt)
        assert calls == []


def test_naive_spl_stops_when_its_data_set_is_empty(tiny_dataset, tmp_path):
    summary = smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(tmp_path / "e"), "--naive-spl",
                                           "--spl-threshold", "100", *TINY]))
    assert summary["status"] == "stopped: naive SPL dropped every sample" and summary["iterations"] == 20
    assert summary["n_trajectories_final"] == 0


def test_same_seed_same_numbers(tiny_dataset, tmp_path):
    runs = []
    for k in range(2):
        smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(tmp_path / f"r{k}"), *TINY]))
        runs.append(read_progress(tmp_path / f"r{k}"))
    assert runs[0] == runs[1]
    other = tmp_path / "other"
    smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(other), "--seed", "1", *TINY]))
    assert read_progress(other) != runs[0]


def test_fused_and_loop_training_agree(tiny_dataset, tmp_path, monkeypatch):
    """The reference loop of Alg. 1 (10 separate passes, per-row time path; tests/reference_loop.py) trains the
    same model as the fused update."""
    from tests.reference_loop import reference_update_denoiser

    common = ["--dataset", str(tiny_dataset), "--no-filter", "--iterations", "30", "--eval-every", "30",
              "--eval-episodes", "1", "--max-episode-steps", "10", "--batch-size", "16"]
    a = smile.main(smile.parse_args([*common, "--out", str(tmp_path / "f")]))
    monkeypatch.setattr(smile, "update_denoiser", reference_update_denoiser)
    b = smile.main(smile.parse_args([*common, "--out", str(tmp_path / "l")]))
    wa, wb = torch.load(tmp_path / "f" / "model.pt"), torch.load(tmp_path / "l" / "model.pt")
    for k in wa["policy"]:
        torch.testing.assert_close(wa["policy"][k], wb["policy"][k], rtol=1e-3, atol=1e-4)
    assert a["final_return_mean"] == pytest.approx(b["final_return_mean"], rel=1e-2, abs=1.0)


def test_normalize_obs_run_saves_the_data_statistics_and_reloads(tiny_dataset, tmp_path):
    """Standardised observations, the default since the SMILE-vs-BC study, end to end: model.pt carries the data set's mean and
    std (+1e-3, as BC), load_run rebuilds the standardising networks, and the run differs from the one on the
    paper's raw observations (--no-normalize-obs), which load_run rebuilds raw even from a model saved before the
    flag existed."""
    out = tmp_path / "n"
    smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(out), *TINY]))
    obs = torch.as_tensor(np.load(tiny_dataset)["observations"])
    w = torch.load(out / "model.pt")
    torch.testing.assert_close(w["policy"]["obs_mean"], obs.mean(0))
    torch.testing.assert_close(w["denoiser"]["obs_std"], obs.std(0) + 1e-3)
    args, den, pol = replay.load_run(out)
    assert args.normalize_obs and torch.equal(pol.obs_mean, w["policy"]["obs_mean"])
    raw = tmp_path / "r"
    smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(raw), "--no-normalize-obs", *TINY]))
    assert read_progress(out) != read_progress(raw)
    w_raw = torch.load(raw / "model.pt")
    assert "obs_mean" not in w_raw["policy"] and not json.loads((raw / "config.json").read_text())["normalize_obs"]
    del w_raw["args"]["normalize_obs"]  # as saved before the flag existed
    torch.save(w_raw, raw / "model.pt")
    args, den, pol = replay.load_run(raw)
    assert not args.normalize_obs and not hasattr(pol, "obs_mean")
    s = torch.as_tensor(obs[:5])
    torch.testing.assert_close(pol(s), pol.net(s))  # raw: the network sees s itself


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------
def test_unknown_env(tiny_dataset):
    res = run_cli("--env", "NoSuchEnv-v4", "--dataset", str(tiny_dataset), *TINY)
    assert res.returncode != 0 and "unknown environment 'NoSuchEnv-v4'" in res.stderr


def test_missing_dataset_says_how_to_make_it(tmp_path):
    res = run_cli("--env", "Hopper-v4", "--dataset", str(tmp_path / "none.npz"), *TINY)
    assert res.returncode != 0 and "python collect_demos.py --env Hopper-v4" in res.stderr


def test_mismatched_dataset(tiny_dataset):
    res = run_cli("--env", "Hopper-v4", "--dataset", str(tiny_dataset), *TINY)  # its recorded task: refused
    assert res.returncode == 1 and "was made for HalfCheetah-v4, not Hopper-v4" in res.stderr
    res = run_cli("--env", "Hopper-v4", "--dataset", str(tiny_dataset), "--allow-env-mismatch", *TINY)
    assert res.returncode == 1 and "(N, 11)" in res.stderr and "HalfCheetah-v4" in res.stderr  # then the spaces


def test_bad_flags():
    for argv in (["--T", "0"], ["--naive-spl", "--no-filter"], ["--denoiser-loss", "huber"], ["--lr", "fast"]):
        res = run_cli(*argv)
        assert res.returncode == 2, argv
        assert "error" in res.stderr


def test_help_lists_every_flag_once_in_its_group_with_its_default():
    """`--help` is the flag list (docs/running.md points to it): three groups, each field of Args once in its own with
    its default once (in its help's own words, or as "(default: ...)"; none for a flag off by default or unset), no
    --no- form of a flag that is off by default, an example, about a screen at 120 columns; every flag the README
    gives smile.py is in it."""
    import os
    import re

    text = run_cli("--help", env={**os.environ, "COLUMNS": "120"}).stdout
    titles = [line[:-1] for line in text.splitlines() if line and not line.startswith(" ") and line.endswith(":")]
    assert titles[1:-1] == list(smile.GROUPS.values()) and titles[-1] == "examples", titles
    assert len(text.splitlines()) <= 75 and "python smile.py --env HalfCheetah-v4" in text
    entries = {}  # first flag of each option -> its help, whitespace collapsed
    for chunk in re.split(r"\n(?=  -)", text[text.index("options:"):text.index("examples:")])[1:]:
        entries[chunk.split()[0].rstrip(",")] = " ".join(chunk.split())
    for f in smile.fields(smile.Args):
        help_ = entries["--" + (f.metadata["flag"] or f.name).replace("_", "-")].replace("- ", "-")  # wrapped at a hyphen
        if f.default is None or f.default is False:
            assert "(default:" not in help_ and "--no-" not in help_.split()[0], (f.name, help_)
        else:
            shown = f"{f.default:g}" if isinstance(f.default, float) else f"{f.default}"
            assert help_.count(f"{shown})") == 1 and help_.count("(default:") <= 1, (f.name, help_)
    assert "--no-force" not in text and "(default: 0)" in entries["--seed"]  # a default of 0 is a default
    assert not smile.parse_args(["--no-filter"]).filtering and smile.parse_args([]).filtering
    readme = (ROOT / "README.md").read_text()
    flags = {f for line in re.findall(r"python smile\.py[^\n`]*", readme) for f in re.findall(r"--[a-z][a-z0-9-]*", line)}
    assert flags and all(f in text for f in flags), flags - {f for f in flags if f in text}


def test_evaluation_gives_sb3_evaluate_policys_numbers():
    """smile.evaluate, one deterministic episode per env from env seed 100000 + k with the actions clipped to the
    box, gives what SB3's evaluate_policy gives on a Monitor-wrapped make_vec_env of the same seed: the same returns
    in the same order (that of the episodes' ends)."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    torch.manual_seed(0)
    net = smile.Policy(11, 3, 16)
    policy = lambda obs: 4 * net(obs)  # noqa: E731  actions well outside the box [-1, 1]
    ours = smile.evaluate(policy, smile.make_eval_envs("Hopper-v4", 4, 60), torch.device("cpu"))
    venv = make_vec_env("Hopper-v4", n_envs=4, seed=smile.EVAL_SEED, env_kwargs={"max_episode_steps": 60})

    class Model:  # what an SB3 policy's predict does: the deterministic action, clipped to the box
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            with torch.no_grad():
                act = policy(torch.as_tensor(obs, dtype=torch.float32)).numpy()
            return np.clip(act, venv.action_space.low, venv.action_space.high), None
    sb3, _ = evaluate_policy(Model(), venv, n_eval_episodes=4, deterministic=True, return_episode_rewards=True)
    assert len(set(ours.tolist())) == 4 and ours.tolist() == sb3  # four different episodes, the same numbers


def test_evaluation_keeps_the_task_time_limit():
    assert smile.episode_limit("Reacher-v4", 1000) == 50
    assert smile.episode_limit("HalfCheetah-v4", 1000) == 1000
    assert smile.episode_limit("HalfCheetah-v4", 15) == 15


