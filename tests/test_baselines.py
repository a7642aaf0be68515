"""Tests of the baselines (baselines/methods.py): each method end to end on a tiny budget, plus one behavioural check each."""

import csv
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

from baselines import methods as baselines
import smile

from conftest import ROOT  # noqa: E402
torch.set_num_threads(1)
OBS_DIM, ACT_DIM = 17, 6  # HalfCheetah-v4
W = np.random.default_rng(0).normal(0, 0.15, (OBS_DIM, ACT_DIM)).astype(np.float32)


def write_npz(path, obs, act, lengths, noise=None, returns=True):
    N = len(obs)
    d = dict(observations=obs.astype(np.float32), actions=act.astype(np.float32), rewards=np.zeros(N, np.float32),
             terminals=np.zeros(N, bool), timeouts=np.zeros(N, bool), traj_lengths=np.asarray(lengths),
             traj_noise=np.full(len(lengths), np.nan) if noise is None else np.asarray(noise, float),
             env_id=np.array("HalfCheetah-v4"))
    if returns:
        d["traj_returns"] = -np.arange(len(lengths), dtype=float)
    np.savez(path, **d)
    return path


def linear_demos(path, noise_levels=(0.05, 0.3, 1.0), n_traj=4, length=250, seed=0, **kw):
    """Demonstrators a = W s + level * z on random states, n_traj trajectories per level."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(0, 1, (len(noise_levels) * n_traj * length, OBS_DIM))
    levels = np.repeat(noise_levels, n_traj * length)
    act = obs @ W + levels[:, None] * rng.normal(0, 1, (len(obs), ACT_DIM))
    return write_npz(path, obs, act, [length] * (len(noise_levels) * n_traj), np.repeat(noise_levels, n_traj), **kw)


TINY_EVAL = ["--eval-episodes", "1", "--max-episode-steps", "10"]


def run(algo, dataset, out, *extra):
    return baselines.main(baselines.parse_args(["--algo", algo, "--dataset", str(dataset), "--out", str(out),
                                                *TINY_EVAL, *extra]))


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return linear_demos(tmp_path_factory.mktemp("d") / "lin.npz")


@pytest.mark.parametrize("algo", baselines.ALGOS)
def test_each_method_writes_smiles_outputs(algo, demos, tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where SB3's default logger makes its folder
    budget = (["--env-steps", "1024", "--n-steps", "256", "--eval-every-samples", "512"] if algo in ("gail", "rilco")
              else ["--num-samples", "12800", "--eval-every-samples", "6400", "--coil-pretrain", "10",
                    "--coil-updates-per-stage", "10"])
    summary = run(algo, demos, tmp_path, *budget)
    for name in ("config.json", "progress.csv", "summary.json", "eval.npz"):
        assert (tmp_path / name).exists()
    for key in ("final_return_mean", "final_return_std", "best_return_mean", "iterations", "wall_s",
                "train_iterations_per_s", "n_trajectories_final"):
        assert key in summary
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert header == smile.PROGRESS
    assert np.isfinite(summary["final_return_mean"])
    assert not list(tmp_path.glob("SB3-*"))  # TRPO logs nowhere: no empty folder per run in the user's tmp


@pytest.mark.parametrize("clip", [False, True])
def test_bc_recovers_a_linear_policy_on_the_actions_it_is_given(tmp_path, clip):
    """BC fits the demonstrated a = W s + 0.1 z: by default the unclipped actions SMILE trains on (the fit is
    W s, beyond the box where W s is); with --clip-actions the clipped ones (the fit is clip(W s))."""
    data = linear_demos(tmp_path / "bc.npz", noise_levels=(0.1,), n_traj=40)
    run("bc", data, tmp_path / "run", "--num-samples", str(4000 * 256), "--eval-every-samples", str(10**9),
        *(["--clip-actions"] if clip else []))
    policy = baselines.GaussianPolicy(torch.zeros(OBS_DIM), torch.ones(OBS_DIM), ACT_DIM)
    policy.load_state_dict(torch.load(tmp_path / "run" / "model.pt")["policy"])
    obs = torch.randn(2000, OBS_DIM, generator=torch.Generator().manual_seed(5))
    linear = obs.numpy() @ W
    target, other = (np.clip(linear, -1, 1), linear) if clip else (linear, np.clip(linear, -1, 1))
    fit = policy(obs).detach().numpy()
    err = np.sqrt(((fit - target) ** 2).mean())
    outside = np.abs(linear) > 1.3  # where clipping makes a difference
    assert err < 0.08, err  # the noise std is 0.1 per dimension; the fit is much closer than that
    assert np.abs(fit - target)[outside].mean() < 0.5 * np.abs(fit - other)[outside].mean()
    if not clip:
        assert np.exp(policy.log_std.detach().numpy()).mean() == pytest.approx(0.1, abs=0.04)  # MLE std


def test_ileed_ranks_demonstrators_by_their_noise(demos, tmp_path):
    summary = run("ileed", demos, tmp_path, "--num-samples", str(3000 * 256), "--eval-every-samples", str(10**9))
    expertise = summary["ileed_mean_expertise"]  # demonstrators in label order 0.05, 0.3, 1.0
    assert expertise[0] > expertise[1] > expertise[2], expertise


def test_coil_selects_the_trajectories_nearest_the_policy():
    """COIL's 'alpha2' score is the log-likelihood that 95.45% of a trajectory's steps exceed
    (np.partition(logp, -t_id)[-t_id] in the official code); a stage takes the top-k of it."""
    gen = torch.Generator().manual_seed(0)
    traj_id = torch.arange(5).repeat_interleave(40)
    log_prob = torch.randn(200, generator=gen) - torch.tensor([3.0, 0.1, 1.0, 5.0, 0.5])[traj_id]
    scores = baselines.coil_scores(log_prob, traj_id, 5)
    for k in range(5):
        lp = log_prob[traj_id == k].numpy()
        t_id = int(0.9545 * len(lp))
        assert scores[k].item() == pytest.approx(np.partition(lp, -t_id)[-t_id])
    assert set(torch.topk(scores, 2).indices.tolist()) == {1, 4}  # the two most likely under the policy
    # with the same spread, the trajectory whose pre-tanh actions sit on the policy's mean is the most likely
    mu = torch.full((120, ACT_DIM), 0.3)
    offsets = torch.tensor([0.0, 0.8, -0.8])[torch.arange(3).repeat_interleave(40)]
    act = torch.tanh(mu + offsets[:, None] + 0.1 * torch.randn(120, ACT_DIM, generator=gen))
    scores = baselines.coil_scores(baselines.tanh_gaussian_log_prob(mu, act, std=0.3), torch.arange(3).repeat_interleave(40), 3)
    assert int(scores.argmax()) == 0


def test_gail_wrapper_trains_on_discriminator_reward_and_logs_true_return():
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env("HalfCheetah-v4", n_envs=2, seed=0, env_kwargs={"max_episode_steps": 20})
    wrapped = baselines.reward_wrapper_class()(venv, lambda x: torch.full((len(x),), 7.0))
    wrapped.reset()
    true_sum, episodes = np.zeros(2), []
    for _ in range(20):
        obs, rew, dones, infos = wrapped.step(np.random.default_rng(0).uniform(-1, 1, (2, ACT_DIM)))
        assert (rew == 7.0).all()  # what the agent is trained on
        true_sum += [i["true_reward"] for i in infos]
        episodes += [i["episode"]["r"] for i in infos if "episode" in i]
    assert episodes == pytest.approx(list(true_sum), abs=1e-3)  # Monitor: the true environment return
    assert sum(len(p) for p in wrapped.pairs) == 40 and wrapped.pairs[0].shape == (2, OBS_DIM + ACT_DIM)


def test_rilco_pseudo_labels_mark_the_planted_noisy_half():
    """Demos: half expert (actions near a fixed a* = 0.5), half noisy (uniform actions); agent samples:
    uniform actions. After training, the co-trained classifiers' pseudo-negatives are the noisy half."""
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(4000, OBS_DIM, generator=gen)
    noisy = torch.arange(4000) % 2 == 1
    act = torch.where(noisy[:, None], torch.rand(4000, ACT_DIM, generator=gen) * 2 - 1,
                      0.5 + 0.05 * torch.randn(4000, ACT_DIM, generator=gen))
    demos = torch.cat([obs, act], -1)
    args = baselines.Args(algo="rilco")
    discs = baselines.Discriminators(args, demos, demos.mean(0), demos.std(0), gen)
    for _ in range(60):
        agent = torch.cat([torch.randn(640, OBS_DIM, generator=gen), torch.rand(640, ACT_DIM, generator=gen) * 2 - 1], -1)
        discs.update(agent)
    is_noisy = {tuple(x.tolist()) for x in demos[noisy][:, -ACT_DIM:]}
    for k in (0, 1):
        cand = discs.splits[1 - k][:640]
        picked = baselines.pseudo_negatives(lambda x, o=1 - k: discs.logits(x, o), cand, 128)
        assert len(picked) >= 32
        share = np.mean([tuple(x.tolist()) in is_noisy for x in picked[:, -ACT_DIM:]])
        assert share >= 0.9, share
    # the reward is higher on expert pairs than on noisy ones
    assert discs.reward(demos[~noisy]).mean() > discs.reward(demos[noisy]).mean()


def test_bad_input(demos, tmp_path):
    def cli(*argv):
        return subprocess.run([sys.executable, "-m", "baselines", *argv], capture_output=True, text=True,
                              timeout=300, cwd=ROOT)

    res = cli("--algo", "dagger")
    assert res.returncode == 2 and "unknown --algo 'dagger'" in res.stderr
    res = cli("--algo", "bc", "--env", "Nope-v4", "--dataset", str(demos))
    assert res.returncode != 0 and "unknown environment" in res.stderr
    res = cli("--algo", "bc", "--env", "Hopper-v4", "--dataset", str(demos))
    assert res.returncode == 1 and "was made for HalfCheetah-v4, not Hopper-v4" in res.stderr
    res = cli("--algo", "bc", "--env", "Hopper-v4", "--dataset", str(demos), "--allow-env-mismatch")
    assert res.returncode != 0 and "(N, 11)" in res.stderr
    res = cli("--algo", "bc", "--dataset", str(tmp_path / "missing.npz"))
    assert res.returncode != 0 and "collect_demos.py" in res.stderr
    no_returns = linear_demos(tmp_path / "nr.npz", returns=False)
    res = cli("--algo", "coil", "--dataset", str(no_returns))
    assert res.returncode != 0 and "COIL needs traj_returns" in res.stderr
    rng = np.random.default_rng(0)
    unlabelled = write_npz(tmp_path / "nl.npz", rng.normal(size=(100, OBS_DIM)), rng.normal(size=(100, ACT_DIM)), [50, 50])
    res = cli("--algo", "ileed", "--dataset", str(unlabelled))
    assert res.returncode != 0 and "ILEED needs the demonstrator" in res.stderr


# ---------------------------------------------------------------------------------------------
# The methods' rules, each against a hand-made case with a known answer
# ---------------------------------------------------------------------------------------------
def coil_state(n, returns, running_mean=None):
    pool = torch.ones(n, dtype=torch.bool)
    return {"pool": pool, "running_mean": min(0.0, float(min(returns))) if running_mean is None else running_mean,
            "stage_min_returns": []}


def test_coil_stage_takes_the_top_k_of_the_pool_and_removes_them():
    args = baselines.Args(algo="coil", coil_traj_per_stage=2)
    returns = torch.tensor([5.0, 6.0, 7.0, 8.0, 9.0])
    S = coil_state(5, returns)
    chosen = baselines.coil_select(torch.tensor([0.1, 0.9, 0.5, 0.7, 0.2]), S, returns, args)
    assert sorted(chosen.tolist()) == [1, 3] and S["pool"].tolist() == [True, False, True, False, True]
    chosen = baselines.coil_select(torch.tensor([0.1, 0.9, 0.5, 0.7, 0.2]), S, returns, args)  # 1, 3 are gone
    assert sorted(chosen.tolist()) == [2, 4] and S["stage_min_returns"] == [6.0, 7.0]


def test_coil_return_filter_after_an_epoch_of_four_stages():
    """running_mean <- tau * running_mean + (1 - tau) * min(stage minima), then the pool keeps return >= it."""
    args = baselines.Args(algo="coil", coil_traj_per_stage=1, coil_tau=0.5)
    returns = torch.tensor([-100.0, -10.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0])
    S = coil_state(8, returns)
    assert S["running_mean"] == -100.0  # min(0, lowest return)
    scores = torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0])  # the stages take 7, 6, 5, 4
    for _ in range(4):
        baselines.coil_select(scores, S, returns, args)
    assert S["running_mean"] == pytest.approx(0.5 * -100 + 0.5 * 60.0)  # -20
    assert S["pool"].tolist() == [False, True, True, True, False, False, False, False]  # -100 < -20 dropped
    assert S["stage_min_returns"] == []


def test_gail_discriminator_labels_demonstrations_1_and_rewards_them():
    """Demonstrations at a = +0.5, agent at a = -0.5: after training, D's logit is high on demonstrations and
    the reward -log(1 - D) = softplus(logit) is higher there (a flipped label or reward sign fails)."""
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(2000, OBS_DIM, generator=gen)
    demos = torch.cat([obs, 0.5 + 0.1 * torch.randn(2000, ACT_DIM, generator=gen)], -1)
    discs = baselines.Discriminators(baselines.Args(algo="gail"), demos, demos.mean(0), demos.std(0) + 0.1, gen)
    agent = torch.cat([torch.randn(1280, OBS_DIM, generator=gen), -0.5 + 0.1 * torch.randn(1280, ACT_DIM, generator=gen)], -1)
    for _ in range(20):
        discs.update(agent)
    with torch.no_grad():
        assert discs.logits(demos).mean() > 0.5 > -0.5 > discs.logits(agent).mean()
    assert discs.reward(demos).mean() > discs.reward(agent).mean() + 0.5
    assert (discs.reward(agent) >= 0).all()  # softplus: a positive reward, as -log(1 - D)


def test_rilco_classifier_k_takes_pseudo_negatives_from_the_other_half_scored_by_the_other(monkeypatch):
    gen = torch.Generator().manual_seed(1)
    demos = torch.randn(400, OBS_DIM + ACT_DIM, generator=gen)
    discs = baselines.Discriminators(baselines.Args(algo="rilco"), demos, demos.mean(0), demos.std(0), gen)
    calls = []
    real = baselines.pseudo_negatives

    def spy(g_other, candidates, k):
        calls.append((g_other, candidates))
        return real(g_other, candidates, k)
    monkeypatch.setattr(baselines, "pseudo_negatives", spy)
    halves = [{tuple(x.tolist()) for x in split} for split in discs.splits]
    probe = torch.randn(16, OBS_DIM + ACT_DIM, generator=gen)
    for k in (0, 1):
        calls.clear()
        discs.loss(k, torch.randn(128, OBS_DIM + ACT_DIM, generator=gen))
        g_other, cand = calls[0]
        assert all(tuple(x.tolist()) in halves[1 - k] for x in cand)  # candidates from the other half
        torch.testing.assert_close(g_other(probe), discs.logits(probe, 1 - k))  # scored by the other classifier


def test_rilco_loss_weighs_agent_and_pseudo_negatives_by_lambda():
    """RIL-Co's loss: AP(g(x_E)) + (1 - lambda) AP(-g(x_agent)) + lambda AP(-g(x_P)). With lambda = 1 (and no
    gradient penalty) the agent's pairs drop out; with lambda = 0 the pseudo-negatives do. A loss without the
    pseudo-negative term, or with the weights swapped, fails one of the two."""
    gen = torch.Generator().manual_seed(2)
    demos = torch.randn(400, OBS_DIM + ACT_DIM, generator=gen)
    agents = [torch.randn(128, OBS_DIM + ACT_DIM, generator=gen) * s for s in (1.0, 3.0)]

    def losses(lam):
        discs = baselines.Discriminators(baselines.Args(algo="rilco", rilco_prior=lam, grad_pen=0.0), demos,
                                         demos.mean(0), demos.std(0), torch.Generator().manual_seed(0))
        with torch.no_grad():
            discs.nets[1][-1].bias.fill_(-10.0)  # the other classifier calls every candidate negative
        out = []
        for x_agent in agents:
            discs.gen.manual_seed(7)  # the same x_E and candidates each time
            out.append(float(discs.loss(0, x_agent)))
        return out
    one, zero = losses(1.0), losses(0.0)
    assert one[0] == pytest.approx(one[1], abs=1e-6)  # lambda = 1: no agent term
    assert abs(zero[0] - zero[1]) > 1e-3  # lambda = 0: the agent term is all the negatives


def test_gradient_penalty_is_taken_in_the_standardised_space():
    """For D(z) = w . z with ||w|| = 1 on standardised inputs the penalty is 0 whatever the raw scales."""
    net = torch.nn.Linear(3, 1, bias=False)
    with torch.no_grad():
        net.weight.copy_(torch.tensor([[0.6, 0.8, 0.0]]))
    z = torch.randn(64, 3)
    assert baselines.gradient_penalty(net, z, z + 1).item() == pytest.approx(0.0, abs=1e-10)


def test_offline_budget_is_updates_times_batch_and_evaluations_start_the_same(demos, tmp_path):
    summary = run("bc", demos, tmp_path, "--num-samples", "12800", "--batch-size", "256",
                  "--eval-every-samples", "6400")
    rows = list(csv.DictReader(open(tmp_path / "progress.csv")))
    assert summary["iterations"] == 50 and summary["samples"] == 12800
    assert [int(r["samples"]) for r in rows] == [0, 6400, 12800] and [int(r["iteration"]) for r in rows] == [0, 25, 50]
    envs = smile.make_eval_envs("HalfCheetah-v4", 3, 30)
    zero = lambda o: torch.zeros(len(o), ACT_DIM)  # noqa: E731
    first, second = smile.evaluate(zero, envs, "cpu"), smile.evaluate(zero, envs, "cpu")
    assert (first == second).all() and len(set(first.tolist())) == 3  # the same 3 starts each time, 3 different ones


@pytest.mark.parametrize("algo", ["bc", "coil"])
def test_methods_without_labels_ignore_the_noise_labels(algo, tmp_path):
    """BC and COIL never read traj_noise (COIL reads returns only): scrambled labels change nothing."""
    budget = ["--num-samples", "6400", "--eval-every-samples", "3200", "--coil-pretrain", "5", "--coil-updates-per-stage", "5"]
    a = linear_demos(tmp_path / "a.npz")
    with np.load(a) as f:
        d = dict(f)
    d["traj_noise"] = d["traj_noise"][::-1].copy()
    np.savez(tmp_path / "b.npz", **d)
    ra = run(algo, a, tmp_path / "ra", *budget)
    rb = run(algo, tmp_path / "b.npz", tmp_path / "rb", *budget)
    assert ra["final_return_mean"] == rb["final_return_mean"]
    strip = lambda p: [r[:-1] for r in csv.reader(open(p / "progress.csv"))]  # noqa: E731  (wall time aside)
    assert strip(tmp_path / "ra") == strip(tmp_path / "rb")


def test_a_state_of_another_method_is_one_line_not_a_traceback(demos, tmp_path):
    """BC resuming a folder whose state.pt holds another training state (smile.py's, with other keys): one line and
    exit 1, never a KeyError; --force starts over."""
    def cli(*argv):
        return subprocess.run([sys.executable, "-m", "baselines", "--algo", "bc", "--dataset", str(demos), "--out",
                               str(out), "--num-samples", "2560", "--eval-every-samples", "1280", *TINY_EVAL, *argv],
                              capture_output=True, text=True, timeout=300, cwd=ROOT)
    out = tmp_path / "r"
    assert cli().returncode == 0
    (out / "summary.json").unlink()  # an unfinished run of the same configuration, whose state.pt is smile.py's
    smile_state = smile.TrainState(smile.Args(hidden=8), 17, 6, 1, 2, torch.device("cpu")).state_dict()
    (out / "state.pt").write_bytes(smile.torch_bytes(smile_state))
    res = cli()
    assert res.returncode == 1 and "state.pt is not a training state of bc" in res.stderr, res.stderr[-1500:]
    assert "Traceback" not in res.stderr and cli("--force").returncode == 0


def test_a_full_disk_in_a_baseline_is_one_line_and_the_same_command_resumes(demos, tmp_path, monkeypatch, capsys):
    """BC's third state.pt meets a full disk: one line and exit 1 (once a traceback), the second save whole; the
    same command then resumes to the numbers of an uninterrupted run."""
    import errno
    import os

    budget = ["--num-samples", "19200", "--eval-every-samples", "6400"]
    ref = run("bc", demos, tmp_path / "ref", *budget)
    saves, real = [0], os.replace

    def full_on_the_third(src, dst, **kw):
        saves[0] += dst == "state.pt"
        if dst == "state.pt" and saves[0] == 3:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(src, dst, **kw)
    monkeypatch.setattr(os, "replace", full_on_the_third)
    with pytest.raises(SystemExit) as e:
        run("bc", demos, tmp_path / "full", *budget)
    err = capsys.readouterr().err
    assert e.value.code == 1 and "Traceback" not in err
    assert f"error: {os.strerror(errno.ENOSPC)} ({tmp_path / 'full' / 'state.pt'}); the last save is whole" in err
    monkeypatch.setattr(os, "replace", real)
    got = run("bc", demos, tmp_path / "full", *budget)
    assert got["final_return_mean"] == ref["final_return_mean"] and got["status"] == "finished"
    assert (tmp_path / "full" / "progress.csv").read_text().split("\n")[0] == (tmp_path / "ref" / "progress.csv").read_text().split("\n")[0]
