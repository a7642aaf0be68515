"""Tests of smile.py: the paper's equations and propositions with numbers, the filter, the CLI.

Run with `python -m pytest -q`. Everything runs on the CPU with tiny budgets (about a minute)."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import plumbing
import smile

ROOT = Path(__file__).resolve().parent
torch.set_num_threads(1)


def schedule(**kw):
    return smile.diffusion_schedule(smile.Args(**kw))


# ---------------------------------------------------------------------------------------------
# Eq. 6-7 and Eq. 10
# ---------------------------------------------------------------------------------------------
def test_schedule_values():
    betas, sigmas = schedule()
    assert len(sigmas) == 11 and sigmas[0] == 0
    assert betas[1] == pytest.approx(0.05) and betas[10] == pytest.approx(0.6)
    _, sigmas_authors = schedule(authors_betas=True)  # the authors' arange: 0.05 ... 0.545
    assert sigmas_authors[1:].numpy() == pytest.approx(
        [0.0500, 0.1163, 0.1978, 0.2921, 0.3978, 0.5137, 0.6390, 0.7730, 0.9152, 1.0652], abs=1e-4)


def test_closed_form_eq7_matches_chained_eq6():
    """a_t = a_{t-1} + beta_t z chained t times has the law N(a_0, sigma_t^2 I) of Eq. 7."""
    betas, sigmas = schedule()
    gen = torch.Generator().manual_seed(0)
    a_0 = torch.full((200_000, 1), 0.7)
    a = a_0.clone()
    for t in range(1, 11):
        a = a + betas[t] * torch.randn(a.shape, generator=gen)  # Eq. 6
        closed = smile.q_sample(a_0, sigmas[t], torch.randn(a.shape, generator=gen))  # Eq. 7
        for x in (a, closed):
            assert x.mean().item() == pytest.approx(0.7, abs=0.01)
            assert x.std().item() == pytest.approx(sigmas[t].item(), rel=0.01)


def test_posterior_mean_is_the_conditional_expectation():
    """mu_t(a_t, a_0) = E[a_{t-1} | a_t, a_0]: the regression slope of a_{t-1} on a_t is sigma_{t-1}^2 / sigma_t^2."""
    betas, sigmas = schedule()
    gen = torch.Generator().manual_seed(1)
    for t in (2, 5, 10):
        a_prev = sigmas[t - 1] * torch.randn(400_000, generator=gen)  # a_0 = 0
        a_t = a_prev + betas[t] * torch.randn(400_000, generator=gen)
        slope = (a_prev * a_t).mean() / (a_t * a_t).mean()
        t_vec = torch.tensor([t])
        mu = smile.posterior_mean(torch.ones(1, 1), torch.zeros(1, 1), t_vec, betas, sigmas)
        assert slope.item() == pytest.approx(mu.item(), abs=0.01)


def test_fused_passes_give_the_accumulated_gradient():
    """Alg. 1 accumulates 10 passes of loss/10 on one batch; one pass over the 10x repeated batch
    with the same t and noise has the same gradient."""
    torch.manual_seed(0)
    _, sigmas = schedule()
    den = smile.Denoiser(5, 3, 10, hidden=32)
    obs, act_0 = torch.randn(16, 5), torch.randn(16, 3)
    t, eps = smile.draw_t_eps(160, 3, 10, torch.Generator().manual_seed(2), "cpu")
    for kind in ("l1", "l2"):
        den.zero_grad()
        smile.denoiser_loss(den, obs.repeat(10, 1), act_0.repeat(10, 1), t, eps, sigmas, kind).backward()
        fused = [p.grad.clone() for p in den.parameters()]
        den.zero_grad()
        for t_p, eps_p in zip(t.chunk(10), eps.chunk(10)):
            (smile.denoiser_loss(den, obs, act_0, t_p, eps_p, sigmas, kind, t_table=False) / 10).backward()
        for g_fused, p in zip(fused, den.parameters()):
            torch.testing.assert_close(g_fused, p.grad, rtol=1e-4, atol=1e-6)


def test_policy_loss_has_stop_gradient_and_posterior_weight():
    betas, sigmas = schedule()
    den, pol = smile.Denoiser(4, 2, 10, hidden=16), smile.Policy(4, 2, hidden=16)
    obs, act_0 = torch.randn(8, 4), torch.randn(8, 2)
    t, eps = torch.full((8,), 1), torch.randn(8, 2)
    loss = smile.policy_loss(pol, den, obs, act_0, t, eps, betas, sigmas)
    loss.backward()
    assert all(p.grad is None for p in den.parameters())  # sg[eps_theta]
    # at t = 1, sigma_0 = 0 so the posterior mean is a_0 itself: the weight beta_1^2/sigma_1^2 is 1
    weighted = smile.policy_loss(pol, den, obs, act_0, t, eps, betas, sigmas, posterior_weight=True)
    assert weighted.item() == pytest.approx(loss.item(), rel=1e-5)
    t10 = torch.full((8,), 10)
    ratio = (smile.policy_loss(pol, den, obs, act_0, t10, eps, betas, sigmas, True)
             / smile.policy_loss(pol, den, obs, act_0, t10, eps, betas, sigmas)).item()
    assert ratio == pytest.approx((betas[10] ** 2 / sigmas[10] ** 2).item() ** 2, rel=1e-4)


# ---------------------------------------------------------------------------------------------
# Prop. 3.3, Prop. 3.4 and the filter on a synthetic state-conditioned task
# ---------------------------------------------------------------------------------------------
OBS_DIM, ACT_DIM = 3, 2
BIAS = torch.tensor([0.3, -0.3])  # the policy's corruption: |b| = 0.42, about sigma_3..sigma_4
S0 = 0.3  # pi^0's own spread. NOTE: for a deterministic pi^0 the ideal eps_theta gives hat a_0 = pi^0(s)
# for every t' >= 1, so Q_t'(pi^0 | pi^t) is flat for t' >= t and Prop. 3.3's argmax is not unique.


def clean_policy(obs):
    """pi^0: a deterministic, state-dependent expert action."""
    return torch.stack([torch.sin(2 * obs[:, 0]) + 0.5 * obs[:, 1], torch.cos(obs[:, 2]) - 0.5 * obs[:, 0]], -1)


def train_denoiser(obs, act, iterations=2500, seed=0):
    """eps_theta trained exactly as smile.main trains it (Eq. 8, L1, Adam 1e-3, fused passes)."""
    torch.manual_seed(seed)
    _, sigmas = schedule()
    den = smile.Denoiser(OBS_DIM, ACT_DIM, 10, hidden=64)
    opt = torch.optim.Adam(den.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(iterations):
        idx = torch.randint(len(obs), (256,), generator=gen)
        t, eps = smile.draw_t_eps(256 * 4, ACT_DIM, 10, gen, "cpu")
        opt.zero_grad()
        smile.denoiser_loss(den, obs[idx].repeat(4, 1), act[idx].repeat(4, 1), t, eps, sigmas).backward()
        opt.step()
    return den


def sample_pi0(obs, gen):
    """a_0 ~ pi^0(.|s) = N(clean_policy(s), S0^2 I)."""
    return clean_policy(obs) + S0 * torch.randn(len(obs), ACT_DIM, generator=gen)


@pytest.fixture(scope="module")
def clean_denoiser():
    gen = torch.Generator().manual_seed(123)
    obs = torch.rand(50_000, OBS_DIM, generator=gen) * 4 - 2
    return train_denoiser(obs, sample_pi0(obs, gen), iterations=3000)


@pytest.mark.parametrize("t", [2, 3, 5, 7])
def test_prop_3_3_argmax_recovers_the_diffusion_step(clean_denoiser, t):
    """argmax_t' Q_t'(pi^0 | pi^t) = t: a_0 ~ pi^0 and a_t = a_0 + sigma_t eps (Prop. 3.3), within one step."""
    _, sigmas = schedule()
    gen = torch.Generator().manual_seed(t)
    obs = torch.rand(5000, OBS_DIM, generator=gen) * 4 - 2
    act_0 = sample_pi0(obs, gen)
    act_t = smile.q_sample(act_0, sigmas[t], torch.randn(act_0.shape, generator=gen))
    Q = smile.conditioned_q(clean_denoiser, obs, act_0, act_t, sigmas).mean(0)  # (T+1,)
    assert abs(int(Q.argmax()) - t) <= 1, Q


@pytest.mark.parametrize("t,c", [(5, 2), (7, 3), (9, 1), (4, 0)])
def test_prop_3_4_argmax_is_zero_for_a_cleaner_policy(clean_denoiser, t, c):
    """argmax_t' Q_t'(pi^t | pi^c) = 0 for c <= t: the second argument (the one denoised) is the cleaner
    policy pi^c, the first its diffusion pi^t (Prop. 3.4). In the filter this is 'the demonstration is
    noisier than the policy'."""
    _, sigmas = schedule()
    gen = torch.Generator().manual_seed(10 * t + c)
    obs = torch.rand(5000, OBS_DIM, generator=gen) * 4 - 2
    act_c = smile.q_sample(sample_pi0(obs, gen), sigmas[c], torch.randn(5000, ACT_DIM, generator=gen))
    extra = torch.sqrt(sigmas[t] ** 2 - sigmas[c] ** 2)  # pi^t diffuses pi^c further (Eq. 6)
    z = torch.randn(5000, ACT_DIM, generator=gen)
    act_t = torch.cat([act_c + extra * z, act_c - extra * z])  # antithetic pairs cancel the cross term's noise
    obs, act_c = obs.repeat(2, 1), act_c.repeat(2, 1)
    Q = smile.conditioned_q(clean_denoiser, obs, act_t, act_c, sigmas).mean(0)
    assert int(Q.argmax()) == 0, Q


def synthetic_demos(n_per_group=8, length=200, noise=0.6, seed=0):
    """Better demos: pi^0 = N(clean_policy, S0^2) in state region s_0 < 0. Worse demos: the policy's own
    action plus noise sigma (a diffusion of the policy, Prop. 3.1 / 3.4) in region s_0 > 0."""
    gen = torch.Generator().manual_seed(seed)
    obs, act, traj_id, better = [], [], [], []
    for k in range(2 * n_per_group):
        is_better = k < n_per_group
        o = torch.rand(length, OBS_DIM, generator=gen) * 2 - 1
        o[:, 0] = (o[:, 0].abs() * 1.5 + 0.2) * (-1 if is_better else 1)
        a = sample_pi0(o, gen) if is_better else clean_policy(o) + BIAS + noise * torch.randn(length, ACT_DIM, generator=gen)
        obs.append(o), act.append(a), traj_id.append(torch.full((length,), k)), better.append(is_better)
    return torch.cat(obs), torch.cat(act), torch.cat(traj_id), torch.tensor(better)


class IdealDenoiser(torch.nn.Module):
    """The Bayes-optimal eps_theta for synthetic_demos: data N(m(s), v(s) I) gives
    E[a_0 | a_t] = m + v / (v + sigma_t^2) (a_t - m), eps = (a_t - E[a_0 | a_t]) / sigma_t."""

    def __init__(self, sigmas, noise=0.6):
        super().__init__()
        self.sigmas, self.noise = sigmas, noise

    def forward(self, obs, act_t, t):
        better = obs[:, :1] < 0
        mean = torch.where(better, clean_policy(obs), clean_policy(obs) + BIAS)
        var = torch.where(better, torch.tensor(S0**2), torch.tensor(self.noise**2))
        s2 = self.sigmas[t, None] ** 2
        return (act_t - (mean + var / (var + s2) * (act_t - mean))) / self.sigmas[t, None]


@pytest.mark.parametrize("kind", ["ideal", "trained"])
def test_filter_keeps_better_and_drops_worse_trajectories(kind):
    """Alg. 2 with a corrupted policy pi = clean + b: expert demos are better (t(tau) > 1, kept); demos that
    are the policy plus noise are not better (t(tau) <= 1, dropped); the minimum stops the filter."""
    obs, act, traj_id, better = synthetic_demos()
    _, sigmas = schedule()
    den = IdealDenoiser(sigmas) if kind == "ideal" else train_denoiser(obs, act, iterations=1500)
    policy = lambda s: clean_policy(s) + BIAS  # noqa: E731
    kept = torch.ones(len(better), dtype=torch.bool)
    args = smile.Args(min_trajectories=4)
    t_tau, keep, stop = smile.self_motivated_filter(den, policy, obs, act, traj_id, kept, sigmas, args)
    assert not stop
    assert keep[better].all(), t_tau  # better than the policy: kept
    if kind == "ideal":
        assert (t_tau[~better] == 0).all(), t_tau  # Prop. 3.4: the policy is the cleaner one
    else:
        # NOTE: a trained eps_theta only partly reproduces this (see README, "What we found about the
        # filter"): at the worse demos' states it partly fits the individual noisy actions, which makes
        # the policy look like their noised version. We check the order, not the exact cut.
        assert t_tau[~better].float().mean() < t_tau[better].float().mean() - 1, t_tau
    # the minimum: with min_trajectories above what would remain, nothing is applied (Sec. 4.3)
    _, keep2, stop2 = smile.self_motivated_filter(den, policy, obs, act, traj_id, kept, sigmas,
                                                  smile.Args(min_trajectories=int(keep.sum()) + 1))
    assert stop2 and keep2.all()  # D unchanged
    # a filtered-out trajectory never comes back (progressive filtering)
    _, keep3, _ = smile.self_motivated_filter(den, policy, obs, act, traj_id, keep.clone(), sigmas, args)
    assert not (keep3 & ~keep).any()


def test_naive_reverse_lands_on_the_clean_policy(clean_denoiser):
    """T steps of posterior-mean denoising from N(0, sigma_T^2) end near pi^0 (App., naive reverse)."""
    betas, sigmas = schedule()
    obs = torch.rand(2000, OBS_DIM, generator=torch.Generator().manual_seed(3)) * 4 - 2
    act = smile.reverse_sample(clean_denoiser, obs, betas, sigmas, torch.Generator().manual_seed(0))
    err = (act - clean_policy(obs)).pow(2).mean().sqrt()  # reverse samples spread like pi^0 (S0 = 0.3)
    assert err < 0.5, err


# ---------------------------------------------------------------------------------------------
# End-to-end CLI runs on a tiny data set
# ---------------------------------------------------------------------------------------------
from conftest import TINY, read_progress, run_cli  # noqa: E402  (tiny_dataset is a fixture there)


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
    assert all(int(r["n_trajectories"]) >= 2 for r in rows)  # never below the minimum
    with open(out / "filter.csv") as f:
        assert next(csv.reader(f)) == ["iteration", "traj_index", "predicted_t", "kept", "applied"]
    weights = torch.load(out / "model.pt")
    assert set(weights) >= {"denoiser", "policy"}
    assert "git_commit" in json.loads((out / "config.json").read_text())


@pytest.mark.parametrize("variant", ["--no-filter", "--naive-reverse", "--naive-spl"])
def test_variants_write_the_same_outputs(tiny_dataset, tmp_path, variant):
    args = smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(tmp_path / "v"), variant, *TINY])
    summary = smile.main(args)
    assert summary["variant"] == {"--no-filter": "smile_no_filter", "--naive-reverse": "naive_reverse",
                                  "--naive-spl": "naive_spl"}[variant]
    assert np.isfinite(summary["final_return_mean"])
    assert [int(r["iteration"]) for r in read_progress(tmp_path / "v")][0] == 0
    if variant == "--no-filter":
        assert summary["n_trajectories_final"] == 4


def test_same_seed_same_numbers(tiny_dataset, tmp_path):
    runs = []
    for k in range(2):
        smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(tmp_path / f"r{k}"), *TINY]))
        runs.append(read_progress(tmp_path / f"r{k}"))
    assert runs[0] == runs[1]
    other = tmp_path / "other"
    smile.main(smile.parse_args(["--dataset", str(tiny_dataset), "--out", str(other), "--seed", "1", *TINY]))
    assert read_progress(other) != runs[0]


def test_fused_and_loop_training_agree(tiny_dataset, tmp_path):
    """The benchmark's reference loop (10 separate passes, per-row time path) trains the same model."""
    import bench_smile

    common = ["--dataset", str(tiny_dataset), "--no-filter", "--iterations", "30", "--eval-every", "30",
              "--eval-episodes", "1", "--max-episode-steps", "10", "--batch-size", "16"]
    a = bench_smile.run([*common, "--out", str(tmp_path / "f")], reference=False)
    b = bench_smile.run([*common, "--out", str(tmp_path / "l")], reference=True)
    wa, wb = torch.load(tmp_path / "f" / "model.pt"), torch.load(tmp_path / "l" / "model.pt")
    for k in wa["policy"]:
        torch.testing.assert_close(wa["policy"][k], wb["policy"][k], rtol=1e-3, atol=1e-4)
    assert a["final_return_mean"] == pytest.approx(b["final_return_mean"], rel=1e-2, abs=1.0)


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
    res = run_cli("--env", "Hopper-v4", "--dataset", str(tiny_dataset), *TINY)
    assert res.returncode != 0 and "(N, 11)" in res.stderr and "HalfCheetah-v4" in res.stderr


def test_bad_flags():
    for argv in (["--T", "0"], ["--naive-spl", "--no-filter"], ["--denoiser-loss", "huber"], ["--lr", "fast"]):
        res = run_cli(*argv)
        assert res.returncode == 2, argv
        assert "error" in res.stderr


def test_readme_lists_every_flag():
    readme = (ROOT / "README.md").read_text()
    for f in smile.fields(smile.Args):
        assert f"`--{f.name.replace('_', '-')}" in readme, f.name


def test_evaluation_keeps_the_task_time_limit():
    assert plumbing.episode_limit("Reacher-v4", 1000) == 50
    assert plumbing.episode_limit("HalfCheetah-v4", 1000) == 1000
    assert plumbing.episode_limit("HalfCheetah-v4", 15) == 15
