"""The filter probe (reproduction/filter_probe.py): it replays smile.py's filter passes exactly, and its measures of
where a trajectory lies mean what they say."""

import json

import numpy as np
import pytest
import torch

import smile
from conftest import TINY, run_cli
from reproduction import filter_probe
from reproduction import replay


@pytest.fixture
def labelled(tiny_dataset, tmp_path):
    """The tiny data set with two 'checkpoints' (trajectories 0-1 and 2-3) and made-up returns."""
    d = dict(np.load(tiny_dataset))
    d["traj_checkpoint"], d["traj_returns"] = np.array([10, 10, 20, 20]), np.array([1.0, 2.0, 3.0, 4.0])
    path = tmp_path / "labelled.npz"
    np.savez(path, **d)
    return path


def test_the_probe_replays_the_runs_own_filter_passes(labelled, tmp_path):
    flags = ["--dataset", str(labelled), *TINY]
    run_cli(*flags, "--out", str(tmp_path / "run"))
    r = filter_probe.main([*flags, "--compare-to", str(tmp_path / "run"), "--root", str(tmp_path), "--name", "p"])
    assert r["grouped_by"] == "checkpoint" and len(r["passes"]) == 1  # TINY: 40 iterations, a pass at 20
    assert r["rows_compared"] == 4  # every trajectory of D at the pass, each t(tau) equal to the run's filter.csv
    for p in r["passes"]:
        Q = np.array(p["Q_curve"])
        assert (Q.argmax(1) == np.array(p["t_tau"])).all()  # t(tau) is the argmax of the mean Q curve (Sec. 3.3)
        assert np.allclose(p["policy_gap"], -Q[:, 0], atol=1e-4)  # Q_0 = -||a - a^pi||^2 (Eq. 13, sigma_0 = 0)
        assert np.allclose(p["gain"], Q.max(1) - Q[:, 0], atol=1e-4) and min(p["gain"]) >= 0
        assert all(-1 <= x <= 1 for x in p["toward"]) and all(0 <= x <= 1 for x in p["samples_above"])
    assert [g["group"] for g in r["groups"]] == [10, 20]  # weakest first
    md = tmp_path / "results" / "filter_probe" / "p.md"
    assert md.exists() and (tmp_path / "figures" / "filter_probe" / "p.png").exists()
    text = md.read_text()
    filter_probe.render(md.with_suffix(".json"), tmp_path)  # the report again from the .json alone: the same
    assert md.read_text() == text
    other = filter_probe.main([*flags, "--seed", "1", "--root", str(tmp_path), "--name", "q"])  # another run's passes
    if other["passes"][0]["t_tau"] != r["passes"][0]["t_tau"]:
        with pytest.raises(SystemExit, match="not the same run"):
            filter_probe.compare(other["passes"], tmp_path / "run")


def test_own_region_and_action_spread():
    rng = np.random.default_rng(0)
    lengths = np.full(4, 60)
    obs = rng.normal(size=(240, 3)).astype(np.float32)
    obs[120:] += 50  # the second group lies far from the first: every neighbour is from the same group
    act = np.repeat(np.array([[0.5, 0.5]], np.float32), 240, 0)
    apart = filter_probe.neighbourhood(obs, act, lengths, np.array([0, 0, 1, 1]))
    assert np.allclose(apart["own_region"], 1) and np.allclose(apart["action_spread"], 0)  # one action everywhere
    mixed = filter_probe.neighbourhood(obs[np.r_[0:60, 120:180, 60:120, 180:240]], act, lengths, np.array([0, 1, 1, 0]))
    assert np.allclose(mixed["own_region"], 0)  # each region holds one trajectory of each group: no neighbour is of its own
    act2 = act.copy()
    act2[60:120] = -0.5  # trajectory 1 does otherwise where trajectory 0 goes
    spread = filter_probe.neighbourhood(obs, act2, lengths, np.array([0, 0, 1, 1]))["action_spread"]
    assert spread[0] == pytest.approx(2.0) and spread[1] == pytest.approx(2.0) and spread[2] == pytest.approx(0)


def test_holdout_scores_a_copy_of_the_training_set_as_the_training_set(tiny_dataset, tmp_path):
    """reproduction.holdout: trajectories 1 and 3 (every 2nd of each noise level) are held out; here they are copies of
    0 and 2, so both parts hold the same rows and every loss must come out the same on both."""
    from reproduction import holdout

    d = dict(np.load(tiny_dataset))
    rows = np.r_[0:25, 0:25, 50:75, 50:75]
    for k in ("observations", "actions", "rewards", "terminals", "timeouts"):
        d[k] = d[k][rows]
    d["traj_noise"] = np.array([0.0, 0.0, 0.5, 0.5])
    np.savez(tmp_path / "copies.npz", **d)
    r = holdout.main(["--dataset", str(tmp_path / "copies.npz"), *TINY, "--holdout-every", "2", "--root", str(tmp_path)])
    assert r["held_out_trajectories"] == [1, 3]
    for c in r["curve"]:
        assert c["train_denoiser_loss"] == c["held_out_denoiser_loss"] and c["train_policy_error"] == c["held_out_policy_error"]
        if c["n_trajectories"] == 2:  # every training trajectory still in D: "on D" is the whole training part
            assert c["train_denoiser_loss_in_D"] == pytest.approx(c["train_denoiser_loss"], rel=1e-6)
    trained = [c for c in r["curve"] if c["iteration"] > 0]
    assert r["early_stop"]["iteration"] == min(trained, key=lambda c: c["held_out_denoiser_loss"])["iteration"]
    assert r["curve"][-1]["held_out_denoiser_loss"] < r["curve"][0]["held_out_denoiser_loss"]  # eps_theta learns
    assert (tmp_path / "results" / "holdout" / "HalfCheetah-v4_copies_smile_seed0.md").exists()


def test_holdout_split_keeps_every_level_on_both_sides():
    from reproduction import holdout

    held = holdout.split(np.array([0] * 10 + [1] * 10 + [2]), 5)
    assert held.tolist() == [i in (1, 6, 11, 16) for i in range(21)]  # a group of one stays in training


def test_fig5_replay_gives_the_curves_of_the_runs_own_model(tiny_dataset, tmp_path):
    """reproduction.conditioned_q's replay at the run's last iteration has the eps_theta the run saved."""
    from reproduction import conditioned_q

    flags = ["--dataset", str(tiny_dataset), *TINY]
    run_cli(*flags, "--out", str(tmp_path / "run"))
    saved = conditioned_q.conditioned_q_curves(tmp_path / "run")["curves"]
    r = conditioned_q.main([*flags, "--at", "5", "40", "--root", str(tmp_path)])
    assert [m["iteration"] for m in r["models"]] == [5, 40] and [m["samples"] for m in r["models"]] == [160, 1280]
    for name, q in saved.items():
        np.testing.assert_allclose(r["models"][1]["curves"][name], q, rtol=1e-5, atol=1e-6)
        assert r["models"][1]["argmax"][name][0] == int(np.argmax(q))
    assert r["models"][0]["curves"] != r["models"][1]["curves"]  # the 5-iteration model is another one (after 20 the filter may freeze eps_theta)
    assert {n: w for n, (_, w) in r["models"][0]["argmax"].items()} == {
        "pi0|pi3": 3, "pi3|pi0": 0, "pi0|pi5": 5, "pi5|pi0": 0, "pi0|pi7": 7, "pi7|pi0": 0}
    # --final-from: the last model from the finished run, the replay only to the earlier --at: the same curves
    short = conditioned_q.main([*flags, "--at", "5", "40", "--final-from", str(tmp_path / "run"), "--root", str(tmp_path)])
    assert [m["curves"] for m in short["models"]] == [m["curves"] for m in r["models"]]
    assert [m["from"] for m in short["models"]][0] == "replay" and "model.pt" in short["models"][1]["from"]
    with pytest.raises(SystemExit):  # another command than the run's: refused
        conditioned_q.main([*flags, "--seed", "1", "--at", "5", "--final-from", str(tmp_path / "run"), "--root", str(tmp_path)])
    other = dict(np.load(tiny_dataset))
    other["actions"] = other["actions"] * 0.5
    np.savez(tmp_path / "other.npz", **other)
    with pytest.raises(SystemExit):  # the same flags on another data set: refused
        conditioned_q.main(["--dataset", str(tmp_path / "other.npz"), *TINY, "--at", "5", "--final-from",
                            str(tmp_path / "run"), "--root", str(tmp_path)])


def test_fig5_by_noise_level_restricts_pi0_to_each_levels_demonstrations(tiny_dataset, tmp_path):
    """conditioned_q --by-noise-level: per noise level, the argmaxes of the curves on that level's rows only, and
    how many of its trajectories the filter kept at its last pass (the run's filter.csv)."""
    import csv

    import smile
    from reproduction import conditioned_q

    d = dict(np.load(tiny_dataset))
    d["traj_noise"] = np.array([0.0, 0.0, 0.5, 0.5])
    np.savez(tmp_path / "noisy.npz", **d)
    run_cli("--dataset", str(tmp_path / "noisy.npz"), *TINY, "--out", str(tmp_path / "run"))
    r = conditioned_q.main(["--by-noise-level", str(tmp_path / "run"), "--root", str(tmp_path)])
    levels = r["levels"]
    assert {lv: x["trajectories"] for lv, x in levels.items()} == {"0": 2, "0.5": 2}
    rows = list(csv.DictReader(open(tmp_path / "run" / "filter.csv")))
    last = max(int(x["iteration"]) for x in rows)
    kept = {lv: sum(x["kept"] == "1" and d["traj_noise"][int(x["traj_index"])] == float(lv) for x in rows
                    if int(x["iteration"]) == last) for lv in levels}
    assert {lv: x["kept_at_end"] for lv, x in levels.items()} == kept
    args, den, _ = replay.load_run(tmp_path / "run")
    _, sigmas = smile.diffusion_schedule(args.T, args.beta_start, args.beta_end, args.authors_betas)
    noisy = slice(50, 100)  # the rows of trajectories 2 and 3
    direct = conditioned_q.curves(den, torch.as_tensor(d["observations"][noisy]), torch.as_tensor(d["actions"][noisy]),
                                  sigmas)
    assert levels["0.5"]["argmax"] == {n: list(v) for n, v in conditioned_q.argmaxes(direct).items()}
    whole = conditioned_q.conditioned_q_curves(tmp_path / "run")["curves"]
    assert conditioned_q.conditioned_q_curves(tmp_path / "run", noise_level=0.5)["curves"] != whole
    assert json.loads((tmp_path / "results" / "fig5" / "by_noise_level" / "HalfCheetah-v4_seed0.json").read_text())["levels"] == levels


def test_early_stop_verdict_over_seeds(tmp_path):
    """holdout --verdict: the claims rule on the normalised returns at the lowest held-out loss against the end."""
    from reproduction import holdout, stats

    paths = []
    for seed, (stop, end) in enumerate([(-7.0, -20.0), (-7.5, -22.0), (-6.8, -19.0)]):
        paths.append(tmp_path / f"s{seed}.json")
        paths[-1].write_text(json.dumps({"command": "python -m reproduction.holdout --env Reacher-v4", "seed": seed,
                                         "git_commit": "x", "early_stop": {"return_mean": stop, "last_return_mean": end}}))
    v = holdout.early_stop_verdict(paths)
    assert v["verdict"] == "holds" and v["d"] > 0 and v["seeds"] == [0, 1, 2]
    ref = stats.expert_reference("Reacher-v4")
    assert v["stop"][0] == pytest.approx(float(stats.normalised([-7.0], "Reacher-v4", ref)[0]), abs=1e-3)
    assert holdout.early_stop_verdict(paths[:2])["verdict"].startswith("inconclusive (2 seeds")
    written = holdout.main(["--verdict", *map(str, paths), "--root", str(tmp_path)])
    on_disk = json.loads((tmp_path / "results" / "holdout" / "Reacher-v4_early_stop_verdict.json").read_text())
    assert on_disk["verdict"] == written["verdict"] == "holds" and on_disk["command"].startswith(
        "python -m reproduction.holdout --verdict") and on_disk["p"] == pytest.approx(0.1)  # 3 vs 3: the floor


# --- The mixture study's mechanism probe (reproduction/mechanism_probe.py) ----------------------------
def test_the_mechanism_probe_measures_the_runs_own_passes(labelled, tmp_path):
    """It replays smile.py's passes (its t(tau) is checked against the filter's own inside) and writes, per pass and
    trajectory of D, the measures the pre-registration names; --judge renders the verdicts from them."""
    from reproduction import mechanism_probe

    r = mechanism_probe.main(["--dataset", str(labelled), *TINY, "--root", str(tmp_path), "--name", "m"])
    (p,) = r["passes"]
    assert p["iteration"] == 20 and sorted(p["traj_index"]) == [0, 1, 2, 3]
    assert set(p) >= {"t_tau", "t_cont", "resolved", "decide_z", "dist_bc", "fit", "policy_gap"}
    assert all(abs(c - t) <= 0.5 for c, t in zip(p["t_cont"], p["t_tau"]))  # the peak between steps, near the argmax
    assert [z > 0 for z in p["decide_z"]] == [t <= 1 for t in p["t_tau"]]  # its sign is the paper's decision
    assert min(p["dist_bc"]) >= 0 and 0 <= min(r["trajectories"]["saturation"]) <= max(r["trajectories"]["saturation"]) <= 1
    v = mechanism_probe.main(["--judge", "--root", str(tmp_path)])
    assert set(v) == {"m"} and set(v["m"]) >= {"a", "b", "c", "d"}
    assert (tmp_path / "results" / "mixtures" / "mechanism.md").read_text().count("| a |") == 1


def test_the_probes_decision_statistic_is_the_guards():
    """The probe's decide_z (batch means by block_se) is what smile.py's --filter-confidence thresholds."""
    from reproduction import mechanism_probe

    gen = torch.Generator().manual_seed(1)
    lengths = torch.tensor([80, 30, 130])
    tid = torch.repeat_interleave(torch.arange(3), lengths)
    Q = torch.randn(int(lengths.sum()), 11, generator=gen)
    Q_traj = torch.zeros(3, 11).index_add_(0, tid, Q) / lengths[:, None]
    low, high = Q_traj[:, :2].argmax(1), Q_traj[:, 2:].argmax(1) + 2
    decide = Q.gather(1, low[tid][:, None]).squeeze(1) - Q.gather(1, high[tid][:, None]).squeeze(1)
    mean, se = mechanism_probe.block_se(decide, tid, 3)
    np.testing.assert_allclose((mean / se).numpy(), smile.decision_z(Q, tid, 3).numpy(), rtol=1e-6)


def test_the_judge_applies_the_preregistered_rule():
    """A prediction holds on a probe at more than half of its passes; one on the late drops is n/a without them."""
    from reproduction import mechanism_probe

    ret = [1.0, 2.0, 3.0, 4.0]
    probe = {"name": "x", "trajectories": {"return": ret, "saturation": [0.4, 0.3, 0.2, 0.1], "checkpoint": [1, 2, 3, 4]},
             "passes": [{"iteration": it, "traj_index": [0, 1, 2, 3], "t_tau": [2, 3, 4, 5], "t_cont": [2, 3, 4, 5],
                         "resolved": [3, 3, 3, 3], "decide_z": [-3, -3, -3, -3], "dist_bc": [4, 3, 2, 1],
                         "fit": [1, 2, 3, 4]} for it in (2500, 5000, 7500)]}
    v = mechanism_probe.judge([probe])["x"]
    assert v["a"]["most late drops are undecided"] is None  # nothing dropped late
    assert v["a"]["a finer t(tau) does not rank by return"] is False  # here it ranks them exactly
    assert v["b"]["t falls with the distance to BC"] and v["c"]["t falls with saturation"]
    assert not v["c"]["better checkpoints saturate more"] and not v["d"]["t falls with the fit loss"]
