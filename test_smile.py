"""Unit tests of smile.py's method: the paper's equations and propositions against closed forms, the filter, Alg. 1's schedule.

Run with `python -m pytest -q test_smile.py` (under a minute on one core; the command-line tests are in test_cli.py)."""

import copy
import dataclasses
import hashlib
import io
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import smile
from tests.reference_loop import rowwise_forward

torch.set_num_threads(1)


def schedule(**kw):
    a = smile.Args(**kw)
    return smile.diffusion_schedule(a.T, a.beta_start, a.beta_end, a.authors_betas)


def filter_kw(**kw) -> dict:
    """self_motivated_filter's keywords from Args fields (defaults: the paper's)."""
    a = smile.Args(**kw)
    return {"threshold": a.filter_threshold, "min_trajectories": a.min_trajectories, "t0_candidate": a.t0_candidate}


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
    with the same t and noise (and the time path indexed from its table) has the same gradient."""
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
        rowwise = lambda o, a, tt: rowwise_forward(den, o, a, tt)  # noqa: E731
        for t_p, eps_p in zip(t.chunk(10), eps.chunk(10)):
            (smile.denoiser_loss(rowwise, obs, act_0, t_p, eps_p, sigmas, kind) / 10).backward()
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
    """eps_theta trained exactly as smile.main trains it (Eq. 8, L1, Adam 1e-3, fused passes). The weights are
    cached in the temp folder under a hash of smile.py, this file and the inputs, so a rerun (or a mutation
    run, whose smile.py is fixed while mutants are switched on one by one) trains each model once."""
    key = hashlib.sha256(Path(smile.__file__).read_bytes() + Path(__file__).read_bytes() + obs.numpy().tobytes()
                         + act.numpy().tobytes() + f"{iterations},{seed}".encode()).hexdigest()[:20]
    cache = Path(tempfile.gettempdir()) / f"smile_test_denoiser_{key}.pt"
    den = smile.Denoiser(OBS_DIM, ACT_DIM, 10, hidden=64)
    if cache.exists():
        den.load_state_dict(torch.load(cache))
        return den
    torch.manual_seed(seed)
    _, sigmas = schedule()
    opt = torch.optim.Adam(den.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(iterations):
        idx = torch.randint(len(obs), (256,), generator=gen)
        t, eps = smile.draw_t_eps(256 * 4, ACT_DIM, 10, gen, "cpu")
        opt.zero_grad()
        smile.denoiser_loss(den, obs[idx].repeat(4, 1), act[idx].repeat(4, 1), t, eps, sigmas).backward()
        opt.step()
    tmp = cache.with_name(f"{cache.name}.{os.getpid()}.tmp")
    torch.save(den.state_dict(), tmp)
    os.replace(tmp, cache)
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
    kw = filter_kw(min_trajectories=4)
    t_tau, keep, stop, _ = smile.self_motivated_filter(den, policy, obs, act, traj_id, kept, sigmas, **kw)
    assert not stop
    assert keep[better].all(), t_tau  # better than the policy: kept
    if kind == "ideal":
        assert (t_tau[~better] == 0).all(), t_tau  # Prop. 3.4: the policy is the cleaner one
    else:
        # NOTE: a trained eps_theta only partly reproduces this (results/REPORT.md, "The filter
        # (Fig. 3, Table 1)"): at the worse demos' states it partly fits the individual noisy actions, which makes
        # the policy look like their noised version. We check the order, not the exact cut.
        assert t_tau[~better].float().mean() < t_tau[better].float().mean() - 1, t_tau
    # the minimum: with min_trajectories above what would remain, nothing is applied (Sec. 4.3)
    _, keep2, stop2, _ = smile.self_motivated_filter(den, policy, obs, act, traj_id, kept, sigmas,
                                                  **filter_kw(min_trajectories=int(keep.sum()) + 1))
    assert stop2 and keep2.all()  # D unchanged
    # a filtered-out trajectory never comes back (progressive filtering)
    _, keep3, _, _ = smile.self_motivated_filter(den, policy, obs, act, traj_id, keep.clone(), sigmas, **kw)
    assert not (keep3 & ~keep).any()


class Bimodal(torch.nn.Module):
    """Bayes-optimal eps_theta for a_0 in {-1, +1} (each w.p. 1/2, spread W) per action dimension."""
    act_dim, W = ACT_DIM, 0.1

    def __init__(self, sigmas):
        super().__init__()
        self.sigmas = sigmas

    def forward(self, obs, act_t, t):
        s = self.sigmas[t, None]
        var = self.W**2 + s**2
        r = torch.softmax(torch.stack([-(act_t - m) ** 2 / (2 * var) for m in (-1.0, 1.0)]), 0)
        post = sum(r[i] * (m + self.W**2 / var * (act_t - m)) for i, m in enumerate((-1.0, 1.0)))  # E[a_0 | a_t]
        return (act_t - post) / s


def test_naive_reverse_takes_all_t_steps_to_the_modes():
    """T posterior-mean steps from N(0, sigma_T^2) with the ideal eps_theta of a two-mode pi^0 end on the
    modes (+-1); the one-step estimate E[a_0 | a_T] (what a single step would give) mostly lands between them."""
    betas, sigmas = schedule()
    obs = torch.zeros(20_000, OBS_DIM)
    act = smile.reverse_sample(Bimodal(sigmas), obs, betas, sigmas, torch.Generator().manual_seed(0))
    assert (act.abs() > 0.7).float().mean() > 0.99 and ((act.abs() - 1) ** 2).mean().sqrt() < 0.05
    a_T = sigmas[-1] * torch.randn(20_000, ACT_DIM, generator=torch.Generator().manual_seed(0))
    one = smile.one_shot_estimate(Bimodal(sigmas), obs, a_T, torch.full((20_000,), 10), sigmas)
    assert (one.abs() > 0.7).float().mean() < 0.5
    # the same sampler starting at a_T ~ N(0, sigma_T^2): its output is not the a_T it drew
    assert act.std() == pytest.approx(1.0, abs=0.05)


def test_naive_reverse_with_the_trained_denoiser_lands_on_the_clean_policy(clean_denoiser):
    """T steps of posterior-mean denoising from N(0, sigma_T^2) end near pi^0 (App., naive reverse)."""
    betas, sigmas = schedule()
    obs = torch.rand(2000, OBS_DIM, generator=torch.Generator().manual_seed(3)) * 4 - 2
    act = smile.reverse_sample(clean_denoiser, obs, betas, sigmas, torch.Generator().manual_seed(0))
    err = (act - clean_policy(obs)).pow(2).mean().sqrt()  # reverse samples spread like pi^0 (S0 = 0.3)
    assert err < 0.5, err


# ---------------------------------------------------------------------------------------------
# The paper's quantities against closed forms (tests that fail on plausible wrong versions)
# ---------------------------------------------------------------------------------------------
def test_defaults_are_the_papers():
    a = smile.Args()
    assert (a.T, a.beta_start, a.beta_end, a.batch_size, a.lr, a.denoiser_passes) == (10, 0.05, 0.6, 128, 1e-3, 10)
    assert (a.ema_decay, a.ema_every, a.ema_start, a.num_samples, a.iterations) == (0.995, 10, 1000, 2e7, 156_250)
    assert (a.filter_every, a.filter_threshold, a.min_trajectories, a.eval_every) == (2500, 1, 10, 2500)
    assert a.filtering and a.t0_candidate and a.freeze_denoiser and a.denoiser_loss == "l1" and not a.posterior_weight
    assert not a.authors_betas and not a.naive_reverse and not a.naive_spl


def test_the_step_functions_default_to_the_papers_settings():
    """Called without the flags, each step computes what it computes with the paper's defaults of Args."""
    a = smile.Args()
    _, sigmas = schedule()
    torch.testing.assert_close(smile.diffusion_schedule(a.T, a.beta_start, a.beta_end)[1], sigmas)
    # Alg. 2: 10 trajectories at t(tau) = 2, one at 1, one at 0: keep the 10 (> 1), which is the minimum (10)
    obs, act, traj_id, sigmas = steps_data([2] * 10 + [1, 0])
    t_tau, keep, stop, _ = smile.self_motivated_filter(ConstantDenoiser(), zero_policy, obs, act, traj_id,
                                                       torch.ones(12, dtype=torch.bool), sigmas)
    assert t_tau.tolist() == [2] * 10 + [1, 0] and keep.tolist() == [True] * 10 + [False, False] and not stop
    # the updates: the same losses and the same weights as with the defaults spelled out
    args = smile.Args(batch_size=16, hidden=16)
    obs, act, _ = tiny_problem()
    states = []
    for _ in range(2):
        torch.manual_seed(0)
        states.append(smile.TrainState(args, OBS_DIM, ACT_DIM, 4, 120, torch.device("cpu")))
    implicit, explicit = states
    assert smile.update_denoiser(implicit, obs[:16], act[:16]) == smile.update_denoiser(
        explicit, obs[:16], act[:16], a.denoiser_passes, a.denoiser_loss)
    assert smile.update_policy(implicit, obs[:16], act[:16]) == smile.update_policy(
        explicit, obs[:16], act[:16], a.posterior_weight, a.policy_target)
    for p, q in zip(implicit.policy.parameters(), explicit.policy.parameters()):
        assert torch.equal(p, q)


def test_draw_t_never_draws_zero_and_covers_every_step():
    t, eps = smile.draw_t_eps(200_000, 3, 10, torch.Generator().manual_seed(0), "cpu")
    counts = torch.bincount(t, minlength=11)
    assert counts[0] == 0 and (counts[1:] > 18_000).all() and len(counts) == 11  # U{1..T}
    assert eps.mean().abs() < 0.01 and (eps.std() - 1).abs() < 0.01


class OracleDenoiser(torch.nn.Module):
    """Knows a_0: returns the exact noise (a_t - a_0) / sigma_t, so hat a_0 = a_0 (Eq. 7 inverted)."""

    def __init__(self, act_0, sigmas):
        super().__init__()
        self.act_0, self.sigmas = act_0, sigmas

    def forward(self, obs, act_t, t):
        return (act_t - self.act_0.repeat(len(act_t) // len(self.act_0), 1)) / self.sigmas[t, None]


def test_denoiser_loss_is_eq_8_on_a_t_equal_a_0_plus_sigma_t_eps():
    """An oracle that inverts a_t = a_0 + sigma_t eps has zero loss; a constant predictor c has
    loss mean |eps - c| (L1) and mean ||eps - c||^2 (L2), computed here by hand."""
    _, sigmas = schedule()
    gen = torch.Generator().manual_seed(0)
    obs, act_0 = torch.randn(64, 3, generator=gen), torch.randn(64, 2, generator=gen)
    t, eps = smile.draw_t_eps(64, 2, 10, gen, "cpu")
    for kind in ("l1", "l2"):
        assert smile.denoiser_loss(OracleDenoiser(act_0, sigmas), obs, act_0, t, eps, sigmas, kind).item() < 1e-5
    c = torch.tensor([0.3, -0.2])
    const = lambda o, a, t: c.expand(len(a), 2)  # noqa: E731
    assert smile.denoiser_loss(const, obs, act_0, t, eps, sigmas, "l1").item() == pytest.approx(
        (eps - c).abs().mean().item(), rel=1e-6)
    assert smile.denoiser_loss(const, obs, act_0, t, eps, sigmas, "l2").item() == pytest.approx(
        (eps - c).pow(2).sum(-1).mean().item(), rel=1e-6)
    assert smile.denoiser_loss(const, obs, act_0, t, eps, sigmas).item() == pytest.approx(  # L1 by default (App.)
        (eps - c).abs().mean().item(), rel=1e-6)


def test_posterior_mean_with_a_nonzero_a_0():
    """E[a_{t-1} | a_t, a_0] by Monte Carlo, binned at two values of a_t, for a_0 = 0.7 (so that the
    beta_t^2 a_0 term counts), against mu_t(a_t, a_0) = (sigma_{t-1}^2 a_t + beta_t^2 a_0) / sigma_t^2."""
    betas, sigmas = schedule()
    gen = torch.Generator().manual_seed(4)
    a_0 = 0.7
    for t in (1, 3, 8):
        a_prev = a_0 + sigmas[t - 1] * torch.randn(2_000_000, generator=gen)
        a_t = a_prev + betas[t] * torch.randn(2_000_000, generator=gen)
        for x in (a_0 - sigmas[t].item(), a_0 + 0.5 * sigmas[t].item()):
            near = (a_t - x).abs() < 0.01
            mu = smile.posterior_mean(torch.tensor([[x]]), torch.tensor([[a_0]]), torch.tensor([t]), betas, sigmas)
            assert a_prev[near].mean().item() == pytest.approx(mu.item(), abs=0.01), (t, x)


def test_policy_loss_regresses_pi_onto_the_one_shot_estimate():
    """With the oracle eps_theta, hat a_0 = a_0 for every t: the loss is ||pi(s) - a_0||^2, and with
    --posterior-weight (beta_t^2/sigma_t^2)^2 times that per row (Eq. 10 as written). A flipped sign,
    sigma_{t-1} in place of sigma_t, or a_t as the target all give other numbers."""
    betas, sigmas = schedule()
    gen = torch.Generator().manual_seed(5)
    obs, act_0 = torch.randn(256, 4, generator=gen), torch.randn(256, 2, generator=gen)
    pol = smile.Policy(4, 2, hidden=16)
    t, eps = smile.draw_t_eps(256, 2, 10, gen, "cpu")
    oracle = OracleDenoiser(act_0, sigmas)
    with torch.no_grad():
        sq = (pol(obs) - act_0).pow(2).sum(-1)
        w = (betas[t] ** 2 / sigmas[t] ** 2) ** 2
    loss = smile.policy_loss(pol, oracle, obs, act_0, t, eps, betas, sigmas)
    assert loss.item() == pytest.approx(sq.mean().item(), rel=1e-5)
    weighted = smile.policy_loss(pol, oracle, obs, act_0, t, eps, betas, sigmas, posterior_weight=True)
    assert weighted.item() == pytest.approx((w * sq).mean().item(), rel=1e-4)
    loss.backward()  # the gradient reaches pi_phi
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in pol.parameters())


def test_policy_target_action_regresses_pi_onto_the_demonstrated_action():
    """--policy-target action (the SMILE-vs-BC ablation): the loss is ||pi(s) - a_0||^2 whatever eps_theta says; the default
    one-shot target follows eps_theta (a random one gives another number)."""
    betas, sigmas = schedule()
    gen = torch.Generator().manual_seed(6)
    obs, act_0 = torch.randn(256, 4, generator=gen), torch.randn(256, 2, generator=gen)
    pol = smile.Policy(4, 2, hidden=16)
    t, eps = smile.draw_t_eps(256, 2, 10, gen, "cpu")
    with torch.no_grad():
        sq = (pol(obs) - act_0).pow(2).sum(-1).mean().item()
    for seed in (0, 1):
        torch.manual_seed(seed)
        den = smile.Denoiser(4, 2, 10, hidden=16)
        loss = smile.policy_loss(pol, den, obs, act_0, t, eps, betas, sigmas, target="action")
        assert loss.item() == pytest.approx(sq, rel=1e-6)
        assert smile.policy_loss(pol, den, obs, act_0, t, eps, betas, sigmas).item() != pytest.approx(sq, rel=1e-2)
    args = smile.Args(batch_size=16, hidden=16, policy_target="action")  # update_policy passes the flag on
    state = smile.TrainState(args, 4, 2, 1, 16, torch.device("cpu"))
    before = copy.deepcopy(state.policy)
    with torch.no_grad():
        expected = (before(obs[:16]) - act_0[:16]).pow(2).sum(-1).mean().item()
    assert smile.update_policy(state, obs[:16], act_0[:16], target=args.policy_target).item() == pytest.approx(
        expected, rel=1e-6)


def test_normalize_obs_standardises_what_both_networks_see():
    """--normalize-obs (the default since the SMILE-vs-BC study): both networks see (s - mean) / std, their EMA copies too, and the
    statistics are saved with the weights; without the flag they see s itself."""
    gen = torch.Generator().manual_seed(7)
    obs, act = 5 + 3 * torch.randn(64, 4, generator=gen), torch.randn(64, 2, generator=gen)
    t = torch.randint(1, 11, (64,), generator=gen)
    mean, std = obs.mean(0), obs.std(0)
    for make in (lambda st: smile.Policy(4, 2, 16, st), lambda st: smile.Denoiser(4, 2, 10, 16, st)):
        torch.manual_seed(0)
        raw = make(None)
        torch.manual_seed(0)
        norm = make((mean, std))
        z = (obs - mean) / std
        call = (lambda net, o: net(o)) if isinstance(raw, smile.Policy) else (lambda net, o: net(o, act, t))
        torch.testing.assert_close(call(norm, obs), call(raw, z))
        assert not torch.allclose(call(norm, obs), call(raw, obs))
        assert "obs_mean" in norm.state_dict() and "obs_mean" not in raw.state_dict()
    args = smile.Args(hidden=16)
    state = smile.TrainState(args, 4, 2, 1, 64, torch.device("cpu"), (mean, std))
    for net in (state.policy, state.ema_policy, state.denoiser, state.ema_denoiser):
        torch.testing.assert_close(net.obs_mean, mean)
        torch.testing.assert_close(net.obs_std, std)


def test_policy_is_a_tanh_mlp_with_orthogonal_weights():
    """pi_phi(s) = W3 tanh(W2 tanh(W1 s + b1) + b2) + b3 on the standardised s (the authors' mean network),
    orthogonal weights with gains sqrt(2), sqrt(2), 1 and zero biases at the start."""
    stats = (torch.tensor([1.0, -2.0, 0.5]), torch.tensor([2.0, 0.5, 1.0]))
    policy = smile.Policy(3, 2, hidden=8, obs_stats=stats)
    W = [m for m in policy.net if isinstance(m, torch.nn.Linear)]
    s = torch.randn(5, 3)
    h = torch.tanh(((s - stats[0]) / stats[1]) @ W[0].weight.T + W[0].bias)
    h = torch.tanh(h @ W[1].weight.T + W[1].bias)
    torch.testing.assert_close(policy(s), h @ W[2].weight.T + W[2].bias)
    for layer, gain in zip(W, (math.sqrt(2), math.sqrt(2), 1.0)):
        w = layer.weight
        gram = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
        torch.testing.assert_close(gram, gain**2 * torch.eye(min(w.shape)), atol=1e-5, rtol=0)
        assert (layer.bias == 0).all()


@pytest.mark.parametrize("obs_dim,act_dim", [(7, 3), (3, 1)])
def test_the_denoisers_time_embedding_is_the_authors_sinusoid(obs_dim, act_dim):
    """t -> [sin(t w_k), cos(t w_k)] with w_k = 10000^(-k / (half - 1)), k < half = (obs_dim + act_dim) // 2 (the
    authors' SinusoidalPosEmb), one row per t = 0..T."""
    half = (obs_dim + act_dim) // 2
    w = [10000 ** (-k / (half - 1)) for k in range(half)]
    expected = torch.tensor([[math.sin(t * wk) for wk in w] + [math.cos(t * wk) for wk in w] for t in range(11)])
    torch.testing.assert_close(smile.Denoiser(obs_dim, act_dim, T=10, hidden=16).t_sinusoid, expected.float(),
                               rtol=0, atol=2e-6)


def test_the_training_state_is_built_from_args():
    """TrainState's schedule, networks and optimisers follow Args; a fresh state is at iteration 0 and 0 s, holds all
    of D, and its EMA copies need no gradient; a state of another version is refused, naming the keys."""
    args = smile.Args(T=6, beta_start=0.1, beta_end=0.4, authors_betas=True, hidden=24, activation="tanh", lr=3e-4)
    state = smile.TrainState(args, OBS_DIM, ACT_DIM, 4, 120, torch.device("cpu"))
    betas, sigmas = smile.diffusion_schedule(6, 0.1, 0.4, authors_betas=True)
    assert torch.equal(state.betas, betas) and torch.equal(state.sigmas, sigmas) and len(sigmas) == 7
    assert isinstance(state.denoiser.act, torch.nn.Tanh) and isinstance(state.ema_denoiser.act, torch.nn.Tanh)
    assert state.denoiser.linears[0].out_features == state.policy.net[0].out_features == 24
    assert [g["lr"] for opt in (state.opt_denoiser, state.opt_policy) for g in opt.param_groups] == [3e-4, 3e-4]
    assert state.iteration == 0 and state.wall_s == 0 and state.train_s == 0 and state.filter_active
    assert state.kept_traj.tolist() == [True] * 4 and state.kept_rows.tolist() == [True] * 120
    assert not any(p.requires_grad for net in (state.ema_denoiser, state.ema_policy) for p in net.parameters())
    assert smile.Policy(3, 2).net[0].out_features == smile.Denoiser(3, 2, 10).linears[0].out_features == 128
    default = smile.TrainState(smile.Args(hidden=8), OBS_DIM, ACT_DIM, 4, 120, torch.device("cpu"))
    assert isinstance(default.denoiser.act, torch.nn.GELU)  # the authors' paper-era activation
    with pytest.raises(ValueError, match=r"keys differ: \['spl_threshold'\]"):
        state.load_state_dict({k: v for k, v in state.state_dict().items() if k != "spl_threshold"})


def test_both_networks_take_adam_steps_of_their_learning_rate():
    """App.: Adam for eps_theta and pi_phi at --lr. Adam's first step is lr * g / |g| per weight, so each weight with a
    clear gradient moves by lr (3e-4 here: not torch's default 1e-3)."""
    obs, act, _ = tiny_problem()
    state = smile.TrainState(smile.Args(hidden=16, lr=3e-4), OBS_DIM, ACT_DIM, 4, len(obs), torch.device("cpu"))
    for net, update in ((state.denoiser, smile.update_denoiser), (state.policy, smile.update_policy)):
        before = [p.detach().clone() for p in net.parameters()]
        update(state, obs[:16], act[:16])
        for p, b in zip(net.parameters(), before):
            clear = p.grad.abs() > 1e-3
            assert clear.any()
            torch.testing.assert_close((p.detach() - b).abs()[clear], torch.full((int(clear.sum()),), 3e-4),
                                       rtol=3e-3, atol=0)


def test_ema_decay_0_every_iteration_is_the_live_networks(monkeypatch):
    """The no-EMA arm of the issue-12 ablation is --ema-decay 0 --ema-every 1: the EMA copies equal the live
    weights after every iteration."""
    state, _ = run_train(monkeypatch, iterations=37, ema_every=1, ema_start=5, ema_decay=0.0, filtering=False)
    for ema, live in ((state.ema_policy, state.policy), (state.ema_denoiser, state.denoiser)):
        for a, b in zip(ema.parameters(), live.parameters()):
            assert torch.equal(a, b)


def test_one_shot_estimate_inverts_eq_7():
    _, sigmas = schedule()
    act_0, eps = torch.randn(10, 2), torch.randn(10, 2)
    t = torch.arange(1, 11)
    act_t = smile.q_sample(act_0, sigmas[t, None], eps)
    const_eps = lambda o, a, tt: eps  # noqa: E731  a denoiser that returns the true noise
    torch.testing.assert_close(smile.one_shot_estimate(const_eps, None, act_t, t, sigmas), act_0)


class GaussianIdeal(torch.nn.Module):
    """Bayes-optimal eps_theta for a_0 ~ N(m(s), v I): eps = (a_t - m) sigma_t / (v + sigma_t^2)."""

    def __init__(self, sigmas, v):
        super().__init__()
        self.sigmas, self.v = sigmas, v

    def forward(self, obs, act_t, t):
        s = self.sigmas[t, None]
        return (act_t - clean_policy(obs)) * s / (self.v + s**2)


def test_conditioned_q_matches_the_closed_form_of_eq_13():
    """Q_t'(pi^t | pi^c) - Q_0 = -sigma_t'^2 E||eps_theta(s, a_c, t')||^2 for noise independent of a_c;
    for the ideal eps_theta on pi^c = N(m, (v + sigma_c^2) I) that is -d sigma_t'^4 (v + sigma_c^2)/(v + sigma_t'^2)^2.
    Checks Eq. 13 (sign, sigma index, which argument is denoised) column by column."""
    _, sigmas = schedule()
    v, c, t = S0**2, 2, 6
    gen = torch.Generator().manual_seed(6)
    obs = torch.rand(100_000, OBS_DIM, generator=gen) * 4 - 2
    act_c = clean_policy(obs) + torch.sqrt(v + sigmas[c] ** 2) * torch.randn(100_000, ACT_DIM, generator=gen)
    extra = torch.sqrt(sigmas[t] ** 2 - sigmas[c] ** 2)
    act_t = act_c + extra * torch.randn(100_000, ACT_DIM, generator=gen)
    Q = smile.conditioned_q(GaussianIdeal(sigmas, v), obs, act_t, act_c, sigmas).mean(0)
    expected_q0 = -ACT_DIM * extra**2
    assert Q[0].item() == pytest.approx(expected_q0.item(), rel=0.02)
    s2 = sigmas[1:] ** 2
    gap = -ACT_DIM * s2**2 * (v + sigmas[c] ** 2) / (v + s2) ** 2
    torch.testing.assert_close(Q[1:] - Q[0], gap, rtol=0.03, atol=1e-3)
    # Prop. 3.3's setting: a_0 ~ pi^0, a~ = a_0 + sigma_t eps: Q_t' = -E||a_0 - hat a_0(a~, t')||^2 in closed form
    act_0 = clean_policy(obs) + S0 * torch.randn(100_000, ACT_DIM, generator=gen)
    act_tilde = act_0 + sigmas[t] * torch.randn(100_000, ACT_DIM, generator=gen)
    Q = smile.conditioned_q(GaussianIdeal(sigmas, v), obs, act_0, act_tilde, sigmas).mean(0)
    k = v / (v + sigmas**2)  # shrinkage of the ideal one-shot estimate at step t'
    # a_0 - m = x, a~ - m = x + sigma_t z: residual = x - k (x + sigma_t z) = (1-k) x - k sigma_t z
    closed = -ACT_DIM * ((1 - k) ** 2 * v + k**2 * sigmas[t] ** 2)
    closed[0] = -ACT_DIM * sigmas[t] ** 2
    torch.testing.assert_close(Q, closed, rtol=0.03, atol=1e-3)
    assert int(Q.argmax()) == t  # Prop. 3.3 with the ideal eps_theta


def test_trained_denoiser_reaches_the_ideal_q_curve(clean_denoiser):
    """The trained eps_theta of the fixture gives the ideal Q_t'(pi^t | pi^c) - Q_0 curve (within 25%):
    an untrained or random eps_theta, for which Prop. 3.4's argmax is trivially 0 too, fails here."""
    _, sigmas = schedule()
    v, c, t = S0**2, 2, 6
    gen = torch.Generator().manual_seed(7)
    obs = torch.rand(20_000, OBS_DIM, generator=gen) * 4 - 2
    act_c = clean_policy(obs) + torch.sqrt(v + sigmas[c] ** 2) * torch.randn(20_000, ACT_DIM, generator=gen)
    act_t = act_c + torch.sqrt(sigmas[t] ** 2 - sigmas[c] ** 2) * torch.randn(20_000, ACT_DIM, generator=gen)
    Q = smile.conditioned_q(clean_denoiser, obs, act_t, act_c, sigmas).mean(0)
    s2 = sigmas[1:] ** 2
    ideal = -ACT_DIM * s2**2 * (v + sigmas[c] ** 2) / (v + s2) ** 2
    torch.testing.assert_close(Q[1:] - Q[0], ideal, rtol=0.25, atol=0.02)
    untrained = smile.Denoiser(OBS_DIM, ACT_DIM, 10, hidden=64)
    Q_bad = smile.conditioned_q(untrained, obs, act_t, act_c, sigmas).mean(0)
    assert not torch.allclose(Q_bad[1:] - Q_bad[0], ideal, rtol=0.25, atol=0.02)


class ConstantDenoiser(torch.nn.Module):
    """eps_theta = 1 everywhere: with a^pi = 0, the demonstration a = -sigma_k 1 is denoised exactly
    at t' = k, so t(tau) = k by construction (sigma_t is strictly increasing)."""

    def forward(self, obs, act_t, t):
        return torch.ones_like(act_t)


def steps_data(ks, length=20, lengths=None, jitter=0.0):
    """One trajectory per entry of ks, with t(tau) = k under ConstantDenoiser and policy 0."""
    _, sigmas = schedule()
    lengths = lengths or [length] * len(ks)
    obs = torch.zeros(sum(lengths), OBS_DIM)
    act = torch.cat([-sigmas[k] * torch.ones(n, ACT_DIM) + jitter * torch.randn(n, ACT_DIM) for k, n in zip(ks, lengths)])
    traj_id = torch.repeat_interleave(torch.arange(len(ks)), torch.tensor(lengths))
    return obs, act, traj_id, sigmas


def zero_policy(obs):
    return torch.zeros(len(obs), ACT_DIM)


def test_predicted_steps_is_the_argmax_of_the_per_trajectory_mean():
    """Hand-made Q: trajectories of unequal length; the mean over a trajectory's rows picks the step."""
    Q = torch.tensor([[0., -1, -2], [0, -1, -2], [-5, 0, -1],   # trajectory 0 (3 rows): argmax 0
                      [-3, -1, 0], [-3, -1, 0],                  # trajectory 1 (2 rows): argmax 2
                      [-1, 0, -4]])                              # trajectory 2 (1 row): argmax 1
    traj_id = torch.tensor([0, 0, 0, 1, 1, 2])
    # row 2 alone would say 1, but the mean of trajectory 0 is [-1.67, -0.67, -1.67]: argmax 1
    assert smile.predicted_steps(Q, traj_id, 3).tolist() == [1, 2, 1]
    assert smile.predicted_steps(Q, traj_id, 3, t0_candidate=False).tolist() == [1, 2, 1]
    Q0 = torch.tensor([[0., -1, -2], [0, -3, -4]])
    assert smile.predicted_steps(Q0, torch.tensor([0, 1]), 2).tolist() == [0, 0]
    assert smile.predicted_steps(Q0, torch.tensor([0, 1]), 2, t0_candidate=False).tolist() == [1, 1]


@pytest.mark.parametrize("threshold,kept", [(1, [2, 3, 4]), (0, [1, 2, 3, 4]), (4, [4])])
def test_filter_keeps_exactly_the_trajectories_above_the_threshold(threshold, kept):
    """Alg. 2 on trajectories whose t(tau) is known (0, 1, 2, 3, 9): keep t(tau) > threshold."""
    obs, act, traj_id, sigmas = steps_data([0, 1, 2, 3, 9])
    all_kept = torch.ones(5, dtype=torch.bool)
    t_tau, keep, stop, _ = smile.self_motivated_filter(ConstantDenoiser(), zero_policy, obs, act, traj_id, all_kept,
                                                    sigmas, **filter_kw(filter_threshold=threshold, min_trajectories=1))
    assert t_tau.tolist() == [0, 1, 2, 3, 9]
    assert torch.nonzero(keep).flatten().tolist() == kept and not stop


def test_filter_minimum_at_equality_and_t0_candidate():
    obs, act, traj_id, sigmas = steps_data([0, 1, 2, 3, 9])
    all_kept = torch.ones(5, dtype=torch.bool)
    run = lambda **kw: smile.self_motivated_filter(ConstantDenoiser(), zero_policy, obs, act, traj_id,  # noqa: E731
                                                   all_kept, sigmas, **filter_kw(**kw))[:3]
    _, keep, stop = run(min_trajectories=3)  # exactly 3 remain: applied
    assert not stop and keep.tolist() == [False, False, True, True, True]
    _, keep, stop = run(min_trajectories=4)  # 3 would remain: D unchanged, filtering stops
    assert stop and keep.all()
    t_tau, _, _ = run(min_trajectories=1, t0_candidate=False)  # without sigma_0 the t(tau) = 0 demo reads as 1
    assert t_tau.tolist() == [1, 1, 2, 3, 9]
    # only the trajectories still in D are scored and can be kept
    part = torch.tensor([False, True, True, False, True])
    t_tau, keep, _, _ = smile.self_motivated_filter(ConstantDenoiser(), zero_policy, obs, act, traj_id, part, sigmas,
                                                 **filter_kw(min_trajectories=1))
    assert keep.tolist() == [False, False, True, False, True]
    # a trajectory outside D stays out, also where every t(tau) of D passes (t'=0 left out, threshold 0)
    _, keep, _, _ = smile.self_motivated_filter(ConstantDenoiser(), zero_policy, obs, act, traj_id, part, sigmas,
                                             **filter_kw(min_trajectories=1, t0_candidate=False, filter_threshold=0))
    assert keep.tolist() == part.tolist()


def reference_decision_z(Q, traj_id, threshold=1, block=25):
    """decision_z by a plain loop: per trajectory, d_i = Q_i[best t' <= thr] - Q_i[best t' > thr] (of its mean
    curve), then mean(d) / (std of the means of its full batches of `block` / sqrt(batches)); single samples as
    batches when it has fewer than two full batches."""
    out = []
    for k in range(int(traj_id.max()) + 1):
        q = Q[traj_id == k].double().numpy()
        curve = q.mean(0)
        d = q[:, curve[: threshold + 1].argmax()] - q[:, threshold + 1 + curve[threshold + 1:].argmax()]
        nb = len(d) // block
        means = d[: nb * block].reshape(nb, block).mean(1) if nb >= 2 else d
        out.append(d.mean() / (means.std(ddof=1) / np.sqrt(len(means))))
    return np.array(out)


def test_decision_z_is_the_mean_decision_over_its_batch_means_error():
    """The mixture study's statistic against a loop: its sign is the paper's decision (> 0: t(tau) <= threshold),
    its size the decision over its standard error by batch means (a trajectory of 30 samples: each sample alone)."""
    gen = torch.Generator().manual_seed(0)
    lengths = [120, 30, 75, 200]
    traj_id = torch.repeat_interleave(torch.arange(4), torch.tensor(lengths))
    Q = torch.randn(sum(lengths), 11, generator=gen)
    Q[traj_id == 0, 1] += 1.0  # trajectory 0 leans to t' = 1 (dropped), trajectory 3 to t' = 6 (kept)
    Q[traj_id == 3, 6] += 1.0
    z = smile.decision_z(Q, traj_id, 4)
    np.testing.assert_allclose(z.numpy(), reference_decision_z(Q, traj_id), rtol=1e-6)
    t_tau = smile.predicted_steps(Q, traj_id, 4)
    assert ((z > 0) == (t_tau <= 1)).all() and z[0] > 2 and z[3] < -2
    np.testing.assert_allclose(smile.decision_z(Q, traj_id, 4, threshold=3).numpy(),
                               reference_decision_z(Q, traj_id, threshold=3), rtol=1e-6)
    assert torch.isinf(smile.decision_z(Q, traj_id, 4, threshold=10)).all()  # every t' at or below it: certain
    # correlated samples: the same decision read 25 times over is no more certain than once (batch means see it)
    Q_rep = Q[traj_id == 0].repeat_interleave(25, 0)
    z_rep = smile.decision_z(Q_rep, torch.zeros(len(Q_rep), dtype=torch.long), 1)
    naive = reference_decision_z(Q_rep, torch.zeros(len(Q_rep), dtype=torch.long), block=1)
    assert abs(float(z_rep[0])) < abs(naive[0]) / 3


def test_decision_z_at_its_edges():
    """decision_z's edges against the loop: a trajectory of exactly two full batches (50 samples) is read by batches,
    one of 49 sample by sample; a threshold one below T leaves a single t' above it; without the t' = 0 candidate
    the best t' at or below the threshold comes from 1..threshold (here t' = 0 leads every curve)."""
    gen = torch.Generator().manual_seed(1)
    traj_id = torch.repeat_interleave(torch.arange(3), torch.tensor([50, 49, 60]))
    Q = torch.randn(len(traj_id), 11, generator=gen)
    Q[:, 0] += 0.5
    no_t0 = torch.cat([torch.full((len(Q), 1), -1e9), Q[:, 1:]], 1)  # the loop's way of leaving t' = 0 out
    for z, want in [(smile.decision_z(Q, traj_id, 3), reference_decision_z(Q, traj_id)),
                    (smile.decision_z(Q, traj_id, 3, threshold=9), reference_decision_z(Q, traj_id, threshold=9)),
                    (smile.decision_z(Q, traj_id, 3, t0_candidate=False), reference_decision_z(no_t0, traj_id))]:
        np.testing.assert_allclose(z.numpy(), want, rtol=1e-6)
    assert not np.allclose(reference_decision_z(no_t0, traj_id), reference_decision_z(Q, traj_id))


def test_the_confidence_guard_drops_only_clear_decisions(monkeypatch):
    """--filter-confidence Z: a trajectory at t(tau) <= 1 is dropped only when its decision_z >= Z; off (None, the
    paper's rule) every t(tau) <= 1 goes, whatever its z."""
    obs, act, traj_id, sigmas = steps_data([0, 1, 0, 1, 3, 4])
    monkeypatch.setattr(smile, "decision_z", lambda *a, **kw: torch.tensor([5.0, 1.9, 2.0, float("nan"), -9, -9]))
    run = lambda conf: smile.self_motivated_filter(ConstantDenoiser(), zero_policy, obs, act, traj_id,  # noqa: E731
                                                   torch.ones(6, dtype=torch.bool), sigmas, 1, 1, True, conf)
    assert run(None)[1].tolist() == [False, False, False, False, True, True]
    assert run(2.0)[1].tolist() == [False, True, False, True, True, True]  # 1.9 and NaN (unclear) stay
    assert run(0.0)[1].tolist() == [False, False, False, True, True, True]
    assert smile.Args().filter_confidence is None  # off by default: the paper's rule


def test_the_guard_reads_the_filters_own_threshold_and_candidates(monkeypatch):
    """decision_z is asked about the filter's threshold and its t' = 0 candidate, as passed (not their defaults)."""
    seen = []
    monkeypatch.setattr(smile, "decision_z", lambda Q, tid, n, threshold, t0_candidate:
                        seen.append((threshold, t0_candidate)) or torch.zeros(n, dtype=torch.float64))
    obs, act, traj_id, sigmas = steps_data([0, 1, 0, 1, 3, 4])
    smile.self_motivated_filter(ConstantDenoiser(), zero_policy, obs, act, traj_id, torch.ones(6, dtype=torch.bool),
                                sigmas, 2, 1, False, 2.0)
    assert seen == [(2, False)]


def test_the_filter_notes_when_it_decides_on_little(monkeypatch):
    """self_motivated_step returns a one-line note when more than half of D's decisions lie within 2 standard errors
    of a tie, and nothing otherwise; the note changes nothing in the state."""
    obs, act, traj_id, _ = steps_data([0, 3, 3, 3, 3])
    args = smile.Args(batch_size=16, hidden=16, min_trajectories=1)
    state = smile.TrainState(args, OBS_DIM, ACT_DIM, 5, len(obs), torch.device("cpu"))
    for z, noted in [([9, -9, -9, -9, -9], False), ([9, -1, 1.5, -9, -9], False), ([9, -1, 1.5, 0.2, -9], True)]:
        monkeypatch.setattr(smile, "decision_z", lambda *a, z=z, **kw: torch.tensor(z, dtype=torch.float64))
        state.kept_traj[:] = True
        note = smile.self_motivated_step(state, zero_policy, obs, act, traj_id, args)
        assert (note is not None) == noted and (not noted or "3 of the 5 trajectories" in note)
        assert state.kept_traj.tolist() == [False, True, True, True, True]


def test_naive_spl_filter_drops_the_samples_the_policy_fits():
    obs = torch.zeros(6, 2)
    act = torch.tensor([[0.0], [0.05], [0.1], [0.2], [1.0], [-1.0]])
    kept = torch.tensor([True, True, True, True, True, False])
    pol = lambda o: torch.zeros(len(o), 1)  # noqa: E731  per-sample loss a^2: 0, .0025, .01, .04, 1, 1
    assert smile.naive_spl_filter(pol, obs, act, kept, 0.01).tolist() == [False, False, True, True, True, False]
    # a policy away from 0 (so that pi(s) - a is not pi(s) + a), and a loss exactly at the threshold is kept
    pol = lambda o: torch.full((len(o), 1), 0.5)  # noqa: E731  losses .25, .2025, .16, .09, .25, 2.25
    assert smile.naive_spl_filter(pol, obs, act, torch.ones(6, dtype=torch.bool), 0.25).tolist() == [
        True, False, False, False, True, True]


def test_ema_blends_from_ema_start_on_with_the_decay():
    """Before ema_start the copy follows the live weights; at and after it, theta_ema <- d theta_ema + (1-d) theta
    from the first update on (the authors' rule; torch's AveragedModel would copy at its first update)."""
    net, ema = torch.nn.Linear(2, 1), torch.nn.Linear(2, 1).requires_grad_(False)
    with torch.no_grad():
        net.weight.fill_(1.0)
    smile.ema_step(ema, net, 5, start=10, decay=0.9)
    assert ema.weight.eq(1.0).all()  # warm-up: reset to the live weights
    with torch.no_grad():
        net.weight.fill_(3.0)
    smile.ema_step(ema, net, 10, start=10, decay=0.9)
    torch.testing.assert_close(ema.weight, torch.full((1, 2), 0.9 * 1.0 + 0.1 * 3.0))
    smile.ema_step(ema, net, 20, start=10, decay=0.9)
    torch.testing.assert_close(ema.weight, torch.full((1, 2), 0.9 * 1.2 + 0.1 * 3.0))


# ---------------------------------------------------------------------------------------------
# Alg. 1: the loop's schedule (EMA, filter cadence, sampling from D, freezing eps_theta)
# ---------------------------------------------------------------------------------------------
def tiny_problem(n_traj=4, length=30, seed=0):
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n_traj * length, OBS_DIM, generator=gen)
    obs[:, 0] = torch.arange(n_traj).repeat_interleave(length).float()  # obs[:, 0] names the trajectory
    act = torch.randn(n_traj * length, ACT_DIM, generator=gen)
    traj_id = torch.arange(n_traj).repeat_interleave(length)
    return obs, act, traj_id


def run_train(monkeypatch, record=None, **kw):
    """smile.train on tiny_problem with no-op evaluation and saves; `record(state, obs)` sees every policy update."""
    obs, act, traj_id = tiny_problem()
    args = smile.Args(**{"batch_size": 16, "hidden": 16, "eval_every": 10**6, **kw})
    torch.manual_seed(0)
    state = smile.TrainState(args, OBS_DIM, ACT_DIM, 4, len(obs), torch.device("cpu"))
    if record is not None:
        real = smile.update_policy

        def recording(state, o, a, *rest):
            loss = real(state, o, a, *rest)
            record(state, o)
            return loss
        monkeypatch.setattr(smile, "update_policy", recording)
    status = smile.train(args, state, obs, act, traj_id)  # the default hooks: no evaluation, no saves
    return state, status


def test_ema_follows_alg_1s_schedule(monkeypatch):
    """EMA every ema_every iterations (at i % 10 == 0, after that iteration's update), a copy before
    ema_start, a blend with the decay from it on; recomputed here from the live weights."""
    live = []
    state, _ = run_train(monkeypatch, lambda st, o: live.append([p.detach().clone() for p in st.policy.parameters()]),
                         iterations=45, ema_every=10, ema_start=20, ema_decay=0.8, filtering=False)
    ema = None
    for i, w in enumerate(live):
        if i % 10 == 0:
            ema = [x.clone() for x in w] if i < 20 else [0.8 * e + 0.2 * x for e, x in zip(ema, w)]
    for e, p in zip(ema, state.ema_policy.parameters()):
        torch.testing.assert_close(p, e)


def test_the_loop_samples_only_from_the_current_data_set(monkeypatch):
    """Once Alg. 2 has dropped trajectories, every batch comes from the kept ones."""
    seen = []
    monkeypatch.setattr(smile, "self_motivated_filter",
                        lambda den, pol, obs, act, traj_id, kept, sigmas, *rest: (
                            torch.full((4,), 5), kept & torch.tensor([True, False, True, False]), False, torch.full((4,), 9.0)))
    run_train(monkeypatch, lambda st, o: seen.append((st.iteration, set(o[:, 0].int().tolist()))),
              iterations=40, filter_every=20)
    before = set().union(*[s for it, s in seen if it < 20])
    after = set().union(*[s for it, s in seen if it >= 20])
    assert before == {0, 1, 2, 3} and after == {0, 2}


def test_naive_spl_batches_come_only_from_the_samples_it_keeps(monkeypatch):
    """Naive SPL's D is a set of samples: once a pass has dropped some, no batch holds one of them."""
    obs, *_ = tiny_problem()
    row_of = {tuple(o.tolist()): i for i, o in enumerate(obs)}  # the observations are distinct
    seen = []  # (D's samples, the batch's rows) at every iteration

    def record(st, o):
        seen.append((st.kept_rows.clone(), [row_of[tuple(x.tolist())] for x in o]))
    state, _ = run_train(monkeypatch, record, iterations=30, filter_every=10, naive_spl=True, spl_threshold=0.8)
    assert 0 < int(state.kept_rows.sum()) < len(obs)
    assert all(kept[rows].all() for kept, rows in seen)


def test_both_networks_train_on_whole_demonstrated_pairs(monkeypatch):
    """Alg. 1's (s, a) ~ D: every row eps_theta and pi_phi train on is one demonstrated pair (s_i, a_i), never an s
    with another row's a."""
    obs, act, _ = tiny_problem()
    row_of = {tuple(o.tolist()): i for i, o in enumerate(obs)}  # the observations are distinct
    pairs = []
    for name in ("update_denoiser", "update_policy"):
        def spy(state, o, a, *rest, real=getattr(smile, name)):
            pairs.append((o.clone(), a.clone()))
            return real(state, o, a, *rest)
        monkeypatch.setattr(smile, name, spy)
    run_train(monkeypatch, iterations=20, filtering=False)
    assert len(pairs) == 40
    for o, a in pairs:
        assert torch.equal(a, act[[row_of[tuple(x.tolist())] for x in o]])


@pytest.mark.parametrize("freeze", [True, False])
def test_eps_theta_is_frozen_when_filtering_stops(monkeypatch, freeze):
    """min_trajectories above the data set's size: the first pass (iteration 10) stops filtering, which
    freezes eps_theta and its EMA copy (authors' v1), unless --no-freeze-denoiser."""
    snap = {}

    def record(st, o):
        if st.iteration in (10, 29):
            snap[st.iteration] = [p.detach().clone() for p in (*st.denoiser.parameters(), *st.ema_denoiser.parameters())]
            snap["policy", st.iteration] = [p.clone() for p in st.ema_policy.parameters()]
    state, _ = run_train(monkeypatch, record, iterations=30, filter_every=10, min_trajectories=5, ema_start=0,
                         freeze_denoiser=freeze)
    assert not state.filter_active and state.train_denoiser == (not freeze)
    same = all(torch.equal(a, b) for a, b in zip(snap[10], snap[29]))
    assert same == freeze
    # the EMA policy, which acts, goes on following pi_phi (its EMA steps at iterations 10 and 20)
    assert not any(torch.equal(a, b) for a, b in zip(snap["policy", 10], snap["policy", 29]))


def test_filtering_happens_every_filter_every_iterations_and_not_at_the_end(monkeypatch):
    calls = []
    real = smile.self_motivated_filter

    def spy(*a, **kw):
        calls.append(1)
        return real(*a, **kw)
    monkeypatch.setattr(smile, "self_motivated_filter", spy)
    state, _ = run_train(monkeypatch, iterations=100, filter_every=25, min_trajectories=1)
    assert len(calls) == 3  # at 25, 50, 75; never at the last iteration
    assert sorted({row[0] for row in state.filter_log}) == [25, 50, 75]
    _, _ = run_train(monkeypatch, iterations=100, filter_every=25, filtering=False)
    assert len(calls) == 3  # --no-filter: no pass


class Counter:
    n = 0

    def step(self):
        self.n += 1


def train_with(monkeypatch=None, seed_global=None, log=None, **kw):
    """smile.train on tiny_problem; returns (state, status, evaluated iterations, saved iterations, step counter)."""
    obs, act, traj_id = tiny_problem()
    args = smile.Args(**{"batch_size": 16, "hidden": 16, "eval_every": 10**6, **kw})
    torch.manual_seed(0)
    state = smile.TrainState(args, OBS_DIM, ACT_DIM, 4, len(obs), torch.device("cpu"))
    if seed_global is not None:
        torch.manual_seed(seed_global)  # only state.gen may drive training
    evaluated, saved, bar = [], [], Counter()

    def evaluate(st, act_fn):
        assert st is state and act_fn is state.ema_policy
        assert torch.equal(st.gen_reverse.get_state(), torch.Generator().manual_seed(args.seed + 100_000).get_state())
        evaluated.append(st.iteration)
        return np.full(2, float(st.iteration))

    def save(st):
        assert st is state
        saved.append(st.iteration)
    hooks = smile.Hooks(evaluate=evaluate, save=save, tick=bar.step, log=log or (lambda line: None))
    status = smile.train(args, state, obs, act, traj_id, hooks)
    return state, status, evaluated, saved, bar


def test_train_evaluates_and_saves_at_0_every_eval_every_and_at_the_end():
    state, status, evaluated, saved, bar = train_with(iterations=45, eval_every=20, filtering=False)
    assert status == "finished" and state.iteration == 45 and bar.n == 45
    assert evaluated == [0, 20, 40, 45] and saved == [0, 20, 40, 45]
    # the loop keeps what the evaluation hook returns: evals and one progress.csv row per evaluation
    assert sorted(state.evals) == [0, 20, 40, 45] and all((state.evals[i] == i).all() for i in state.evals)
    assert [row[0] for row in state.progress] == [0, 20, 40, 45] and [row[1] for row in state.progress] == [0, 320, 640, 720]
    assert [row[2] for row in state.progress] == ["0.00", "20.00", "40.00", "45.00"] and state.progress[1][4] == 4
    assert all(row[5] == 120 for row in state.progress)  # the samples of D
    walls = [float(row[8]) for row in state.progress]
    assert 0 <= walls[0] <= walls[-1] == pytest.approx(state.wall_s, abs=0.05) and state.wall_s < 600
    state, _, evaluated, _, _ = train_with(iterations=40, eval_every=20, filtering=False)
    assert evaluated == [0, 20, 40]  # the last iteration is not evaluated twice


def test_train_is_driven_by_its_own_generator_only():
    """Batches, t and eps come from state.gen (saved for a resume), never from torch's global generator."""
    a, *_ = train_with(seed_global=1, iterations=30, filter_every=10, min_trajectories=1)
    b, *_ = train_with(seed_global=2, iterations=30, filter_every=10, min_trajectories=1)
    for p, q in zip((*a.policy.parameters(), *a.denoiser.parameters()), (*b.policy.parameters(), *b.denoiser.parameters())):
        assert torch.equal(p, q)


def test_train_logs_the_losses_every_100_iterations_and_counts_its_time(monkeypatch):
    """Losses are kept at every 100th iteration and averaged into progress.csv's row at the next smile."""
    monkeypatch.setattr(smile, "update_policy", lambda state, *a: torch.tensor(float(state.iteration + 1)))  # i-th: i
    t0 = time.perf_counter()
    state, *_ = train_with(iterations=250, eval_every=200, filtering=False)
    wall = time.perf_counter() - t0
    assert [row[0] for row in state.progress] == [0, 200, 250]
    assert state.progress[1][7] == f"{(100 + 200) / 2:.5f}"  # iterations 100 and 200 (the 100th and 200th calls)
    assert state.progress[2][7] == state.progress[1][7]  # none logged since: the last mean is kept
    assert state.losses == [] and 0 < state.train_s <= wall
    assert train_with(iterations=99, filtering=False)[0].progress[-1][7] == "nan"  # none before the 100th iteration
    assert train_with(iterations=100, filtering=False)[0].progress[-1][7] == f"{100:.5f}"  # at 100 exactly


@pytest.mark.parametrize("variant", [{}, {"naive_spl": True, "spl_threshold": 0.8}])
def test_a_state_saved_and_loaded_mid_run_ends_as_the_uninterrupted_run(variant):
    """Exact resume: 15 iterations, state_dict through torch.save / torch.load(weights_only), a new TrainState, 15
    more, gives the 30-iteration run's weights, EMA copies, optimisers, generators, D and logs, bit for bit. SMILE
    stops filtering at iteration 10 (a flag and eps_theta frozen); naive SPL has dropped about 40% of the rows by 15."""
    obs, act, traj_id = tiny_problem()
    args = smile.Args(batch_size=16, hidden=16, eval_every=5, filter_every=10, min_trajectories=2, ema_start=0,
                      ema_every=3, iterations=30, **variant)

    def fresh():
        torch.manual_seed(0)
        return smile.TrainState(args, OBS_DIM, ACT_DIM, 4, len(obs), torch.device("cpu"))
    whole = fresh()
    smile.train(args, whole, obs, act, traj_id)
    part = fresh()
    smile.train(dataclasses.replace(args, iterations=15), part, obs, act, traj_id)
    buf = io.BytesIO()
    torch.save(part.state_dict(), buf)
    torch.manual_seed(1)  # a resume seeds nothing: every generator comes from the file
    resumed = smile.TrainState(args, OBS_DIM, ACT_DIM, 4, len(obs), torch.device("cpu"))
    resumed.load_state_dict(torch.load(io.BytesIO(buf.getvalue()), weights_only=True))
    smile.train(args, resumed, obs, act, traj_id)
    a, b = whole.state_dict(), resumed.state_dict()
    assert a.keys() == b.keys() and whole.filter_log == resumed.filter_log and len(whole.filter_log) > 0

    def same(x, y):
        if isinstance(x, torch.Tensor):
            return isinstance(y, torch.Tensor) and x.dtype == y.dtype and (torch.equal(x, y) or (
                x.is_floating_point() and torch.equal(x.isnan(), y.isnan())  # the NaN returns of the default hooks
                and torch.equal(x.nan_to_num(), y.nan_to_num())))
        if isinstance(x, dict):
            return isinstance(y, dict) and x.keys() == y.keys() and all(same(x[k], y[k]) for k in x)
        if isinstance(x, (list, tuple)):
            return type(x) is type(y) and len(x) == len(y) and all(map(same, x, y))
        return x == y or (x != x and y != y)  # NaN losses before the first logged ones
    assert all(same(a[k], b[k]) for k in a if k not in ("wall_s", "train_s", "progress")), \
        [k for k in a if k not in ("wall_s", "train_s", "progress") and not same(a[k], b[k])]
    assert [row[:-1] for row in whole.progress] == [row[:-1] for row in resumed.progress]  # but wall_s


def test_wall_time_counts_every_segment_of_a_resumed_run():
    """A run resumed after 50 s of wall time goes on counting from 50 s (progress.csv's wall_s, summary's wall_s)."""
    obs, act, traj_id = tiny_problem()
    args = smile.Args(batch_size=16, hidden=16, eval_every=10, iterations=20, filtering=False)
    state = smile.TrainState(args, OBS_DIM, ACT_DIM, 4, len(obs), torch.device("cpu"))
    state.wall_s, state.evals = 50.0, {0: np.zeros(1)}  # as loaded from a state saved after 50 s
    smile.train(args, state, obs, act, traj_id)
    assert [row[0] for row in state.progress] == [10, 20]
    assert 50 <= state.wall_s < 80 and all(50 <= float(row[8]) < 80 for row in state.progress)


def test_train_counts_its_training_time_over_every_iteration(monkeypatch):
    """train_s sums the time of every iteration (its updates, EMA and bookkeeping), not that of the last one."""
    class Clock:  # perf_counter advances by 0.5 at each call (twice an iteration): 0.5 "seconds" an iteration
        t = 0.0

        @classmethod
        def perf_counter(cls):
            cls.t += 0.5
            return cls.t
        time = staticmethod(time.time)
    monkeypatch.setattr(smile, "time", Clock)
    state, *_ = train_with(iterations=30, filtering=False)
    assert state.train_s == pytest.approx(30 * 0.5)


def test_train_naive_spl_drops_samples_and_stops_on_an_empty_data_set():
    state, status, evaluated, _, _ = train_with(iterations=100, filter_every=20, naive_spl=True, spl_threshold=0.5)
    assert status == "finished" and 0 < int(state.kept_rows.sum()) < 120  # some samples dropped, not all
    rows = [r for r in state.filter_log if r[0] == 20]
    assert len(rows) == 4 and all(r[2] == "" and r[4] == 1 for r in rows)
    assert sorted({r[0] for r in state.filter_log}) == [20, 40, 60, 80]  # naive SPL goes on while D is not empty
    last = [r for r in state.filter_log if r[0] == 80]
    assert [r[3] for r in last] == [int(state.kept_traj[r[1]]) for r in last]  # the kept column is the new D
    alive = torch.bincount(torch.arange(4).repeat_interleave(30)[state.kept_rows], minlength=4) > 0
    assert torch.equal(state.kept_traj, alive)  # a trajectory stays while any of its samples does
    state, status, evaluated, _, _ = train_with(iterations=100, filter_every=20, naive_spl=True, spl_threshold=100.0)
    assert status == "stopped: naive SPL dropped every sample" and state.iteration == 20
    assert not state.kept_traj.any() and evaluated == [0, 20]


def test_naive_spl_median_rule_halves_d_at_the_first_pass_then_keeps_its_threshold(monkeypatch):
    """--spl-rule median: the threshold is the median per-sample loss over D at the first pass (so about half of
    the samples go), computed with the EMA policy of that moment, and fixed from then on (saved in the state)."""
    seen = []
    real = smile.naive_spl_filter
    monkeypatch.setattr(smile, "naive_spl_filter", lambda *a: seen.append(a[-1]) or real(*a))
    obs, act, traj_id = tiny_problem()
    args = smile.Args(batch_size=16, hidden=16, eval_every=10**6, iterations=70, filter_every=20, naive_spl=True,
                      spl_rule="median")
    torch.manual_seed(0)
    state = smile.TrainState(args, OBS_DIM, ACT_DIM, 4, len(obs), torch.device("cpu"))
    assert state.spl_threshold is None
    snapshot = {}
    real_update = smile.update_policy

    def update(st, o, a, *rest):
        loss = real_update(st, o, a, *rest)
        if st.iteration == 19:  # the EMA policy the first pass (after iteration 20's EMA step) uses
            snapshot["policy"] = copy.deepcopy(st.ema_policy)
        return loss
    monkeypatch.setattr(smile, "update_policy", update)
    smile.train(args, state, obs, act, traj_id)
    assert len(seen) == 3 and seen[0] == seen[1] == seen[2] == state.spl_threshold  # fixed after the first pass
    first = [r for r in state.filter_log if r[0] == 20]
    assert len(first) == 4
    with torch.no_grad():
        loss = (snapshot["policy"](obs) - act).pow(2).mean(-1)
    assert state.spl_threshold == pytest.approx(float(loss.median()), rel=1e-5)
    fixed = smile.TrainState(smile.Args(naive_spl=True, spl_threshold=0.3), OBS_DIM, ACT_DIM, 4, 120, torch.device("cpu"))
    assert fixed.spl_threshold == 0.3


@pytest.mark.parametrize("which", ["policy", "denoiser"])
def test_train_stops_as_diverged_on_either_non_finite_loss(monkeypatch, which):
    real = getattr(smile, f"update_{which}")

    def nan_at_5(state, o, a, *rest):
        loss = real(state, o, a, *rest)
        return loss * float("nan") if state.iteration == 5 else loss
    monkeypatch.setattr(smile, f"update_{which}", nan_at_5)
    lines = []
    state, status, *_ = train_with(iterations=20, filtering=False, log=lines.append)
    assert status == "diverged" and state.iteration == 5
    assert len(lines) == 1 and lines[0].startswith("diverged at iteration 5")


def test_update_steps_use_the_configured_loss_and_weight():
    """update_denoiser computes Eq. 8 with args.denoiser_loss and update_policy Eq. 10 with args.posterior_weight,
    on t and eps drawn from state.gen (recomputed here from the same generator state)."""
    obs, act, _ = tiny_problem()
    obs, act = obs[:16], act[:16]
    for kw in ({"denoiser_loss": "l2"}, {"posterior_weight": True}):
        args = smile.Args(batch_size=16, hidden=16, **kw)
        state = smile.TrainState(args, OBS_DIM, ACT_DIM, 4, 120, torch.device("cpu"))
        g = state.gen.get_state()
        den = copy.deepcopy(state.denoiser)
        d_loss = smile.update_denoiser(state, obs, act, args.denoiser_passes, args.denoiser_loss)
        gen = torch.Generator().set_state(g)
        t, eps = smile.draw_t_eps(10 * 16, ACT_DIM, 10, gen, "cpu")
        expected = smile.denoiser_loss(den, obs.repeat(10, 1), act.repeat(10, 1), t, eps, state.sigmas, args.denoiser_loss)
        assert d_loss.item() == pytest.approx(expected.item(), rel=1e-5)
        pol, den = copy.deepcopy(state.policy), copy.deepcopy(state.denoiser)
        p_loss = smile.update_policy(state, obs, act, args.posterior_weight, args.policy_target)
        t, eps = smile.draw_t_eps(16, ACT_DIM, 10, gen, "cpu")
        expected = smile.policy_loss(pol, den, obs, act, t, eps, state.betas, state.sigmas, args.posterior_weight)
        assert p_loss.item() == pytest.approx(expected.item(), rel=1e-5)


def test_the_loop_passes_the_configuration_to_each_step(monkeypatch):
    """train() hands each step the flags it reads: the passes and loss of Eq. 8, the weight and target of Eq. 10, the
    threshold, minimum and sigma_0 candidate of Alg. 2, and the naive-reverse acting policy to evaluation and filter."""
    seen = {}

    def spy(name):
        real = getattr(smile, name)

        def call(*a):
            seen.setdefault(name, a)
            return real(*a)
        monkeypatch.setattr(smile, name, call)
    for name in ("update_denoiser", "update_policy", "self_motivated_filter"):
        spy(name)
    kw = dict(denoiser_passes=3, denoiser_loss="l2", posterior_weight=True, policy_target="action", filter_threshold=2,
              min_trajectories=1, t0_candidate=False, naive_reverse=True)
    acting = []
    obs, act, traj_id = tiny_problem()
    args = smile.Args(batch_size=16, hidden=16, eval_every=10, iterations=20, filter_every=10, **kw)
    state = smile.TrainState(args, OBS_DIM, ACT_DIM, 4, len(obs), torch.device("cpu"))
    smile.train(args, state, obs, act, traj_id, smile.Hooks(evaluate=lambda st, f: acting.append(f) or np.zeros(1)))
    assert seen["update_denoiser"][3:] == (3, "l2") and seen["update_policy"][3:] == (True, "action")
    assert seen["self_motivated_filter"][7:] == (2, 1, False, None)
    reverse = seen["self_motivated_filter"][1]
    assert reverse is not state.ema_policy and all(f is reverse for f in acting) and len(acting) == 3
    state.gen_reverse.manual_seed(0)
    expected = smile.reverse_sample(state.ema_denoiser, obs[:5], state.betas, state.sigmas, torch.Generator().manual_seed(0))
    torch.testing.assert_close(reverse(obs[:5]), expected)


def test_acting_policy_is_the_ema_policy_or_naive_reverse():
    obs = torch.randn(8, OBS_DIM)
    args = smile.Args(hidden=16)
    state = smile.TrainState(args, OBS_DIM, ACT_DIM, 4, 120, torch.device("cpu"))
    assert smile.acting_policy(state) is state.ema_policy
    act_fn = smile.acting_policy(state, naive_reverse=True)
    state.gen_reverse.manual_seed(3)
    got = act_fn(obs)
    expected = smile.reverse_sample(state.ema_denoiser, obs, state.betas, state.sigmas, torch.Generator().manual_seed(3))
    torch.testing.assert_close(got, expected)


def test_reverse_sample_is_the_exact_t_step_posterior_mean_chain():
    """For the ideal eps_theta of N(m(s), v I) every step is linear: a_{t-1} = m + g_t (a_t - m), so T steps from
    the a_T the sampler draws give m + (prod g_t)(a_T - m) exactly; T - 1 steps are 2.7% off."""
    betas, sigmas = schedule()
    v = S0**2
    g = (sigmas[:-1] ** 2 + betas[1:] ** 2 * v / (v + sigmas[1:] ** 2)) / sigmas[1:] ** 2
    obs = torch.rand(1000, OBS_DIM, generator=torch.Generator().manual_seed(8)) * 4 - 2
    den = GaussianIdeal(sigmas, v)
    den.act_dim = ACT_DIM
    act = smile.reverse_sample(den, obs, betas, sigmas, torch.Generator().manual_seed(0))
    a_T = sigmas[-1] * torch.randn(1000, ACT_DIM, generator=torch.Generator().manual_seed(0))
    m = clean_policy(obs)
    torch.testing.assert_close(act, m + torch.prod(g) * (a_T - m), rtol=1e-4, atol=1e-5)


def test_naive_spl_keeps_a_trajectory_while_one_of_its_samples_remains(monkeypatch):
    keep_one = torch.zeros(120, dtype=torch.bool)
    keep_one[7] = True  # one sample of trajectory 0
    monkeypatch.setattr(smile, "naive_spl_filter", lambda pol, obs, act, kept, thr: keep_one.clone())
    state, status, *_ = train_with(iterations=30, filter_every=10, naive_spl=True)
    assert status == "finished" and state.kept_traj.tolist() == [True, False, False, False]
    assert int(state.kept_rows.sum()) == 1


def test_filter_log_records_each_pass_decision(monkeypatch):
    """filter.csv's rows: (iteration, trajectory, t(tau), kept, applied) for the trajectories in D before the pass;
    kept is the new D when applied, and everything stays (applied 0) on the pass that stops filtering."""
    decisions = iter([(torch.tensor([3, 0, 5, 1]), torch.tensor([True, False, True, False]), False, torch.full((4,), 9.0)),
                      (torch.tensor([0, 9, 0, 9]), torch.tensor([True, False, True, False]), True, torch.full((4,), 9.0))])
    monkeypatch.setattr(smile, "self_motivated_filter", lambda *a, **kw: next(decisions))
    state, *_ = train_with(iterations=30, filter_every=10)
    assert state.filter_log == [[10, 0, 3, 1, 1], [10, 1, 0, 0, 1], [10, 2, 5, 1, 1], [10, 3, 1, 0, 1],
                                [20, 0, 0, 1, 0], [20, 2, 0, 1, 0]]
    assert not state.filter_active


def test_activation_flag_changes_only_the_block_activation():
    torch.manual_seed(0)
    gelu = smile.Denoiser(4, 2, 10, hidden=16)
    tanh = smile.Denoiser(4, 2, 10, hidden=16, activation="tanh")
    tanh.load_state_dict(gelu.state_dict())  # the same weights: the activation has none
    obs, act, t = torch.randn(8, 4), torch.randn(8, 2), torch.randint(1, 11, (8,))
    assert isinstance(tanh.act, torch.nn.Tanh) and isinstance(gelu.act, torch.nn.GELU)
    h = torch.cat([obs, act], -1) + gelu.time_proj[0](gelu.time_mlp(gelu.t_sinusoid))[t]
    h = gelu.linears[0](h)  # the first block's pre-activation, the same in both
    expected = tanh.linears[1](tanh.norms[1](torch.tanh(h) + tanh.time_proj[1](tanh.time_mlp(tanh.t_sinusoid))[t]))
    expected = tanh.linears[2](tanh.norms[2](torch.tanh(expected) + tanh.time_proj[2](tanh.time_mlp(tanh.t_sinusoid))[t]))
    torch.testing.assert_close(tanh(obs, act, t), expected)
    assert not torch.allclose(gelu(obs, act, t), tanh(obs, act, t))


# ---------------------------------------------------------------------------------------------
# Which copy of each network every step reads (a swapped copy fails here)
# ---------------------------------------------------------------------------------------------
def two_copies_apart():
    """A TrainState whose EMA copies differ from the live networks (trained 60 iterations with the EMA frozen at its
    first copy), on tiny_problem."""
    obs, act, traj_id = tiny_problem()
    args = smile.Args(batch_size=16, hidden=16, eval_every=10**6, iterations=60, ema_start=0, ema_decay=0.999999,
                      filtering=False)
    torch.manual_seed(0)
    state = smile.TrainState(args, OBS_DIM, ACT_DIM, 4, len(obs), torch.device("cpu"))
    smile.train(args, state, obs, act, traj_id)
    for live, ema in ((state.policy, state.ema_policy), (state.denoiser, state.ema_denoiser)):
        assert any(not torch.equal(p, q) for p, q in zip(live.parameters(), ema.parameters()))
    return args, state, obs, act, traj_id


def test_the_policys_target_reads_the_live_denoiser():
    """Eq. 10's hat a_0 comes from the live eps_theta (the one Eq. 8 trains), not its EMA copy."""
    args, state, obs, act, _ = two_copies_apart()
    o, a = obs[:16], act[:16]
    gen_state = state.gen.get_state()
    t, eps = smile.draw_t_eps(16, ACT_DIM, args.T, torch.Generator().set_state(gen_state), "cpu")
    want = {name: float(smile.policy_loss(state.policy, den, o, a, t, eps, state.betas, state.sigmas))
            for name, den in (("live", state.denoiser), ("ema", state.ema_denoiser))}
    assert want["live"] != pytest.approx(want["ema"], rel=1e-6)
    got = float(smile.update_policy(state, o, a))
    assert got == pytest.approx(want["live"], rel=1e-6)


def test_the_filter_reads_the_ema_denoiser_and_the_ema_policy(monkeypatch):
    """Alg. 2 scores D with the EMA eps_theta and the acting (EMA) pi_phi: t(tau) as self_motivated_filter computes it
    with those, and not with the live networks."""
    args, state, obs, act, traj_id = two_copies_apart()
    seen = []
    real = smile.self_motivated_filter
    monkeypatch.setattr(smile, "self_motivated_filter", lambda den, pol, *a, **kw: seen.append((den, pol)) or real(den, pol, *a, **kw))
    smile.self_motivated_step(state, smile.acting_policy(state), obs, act, traj_id, args)
    assert len(seen) == 1 and seen[0][0] is state.ema_denoiser and seen[0][1] is state.ema_policy
    with torch.no_grad():  # and the copies matter: the live ones would give other Q values
        q = lambda den, pol: smile.conditioned_q(den, obs, act, pol(obs), state.sigmas)  # noqa: E731
        assert not torch.allclose(q(state.ema_denoiser, state.ema_policy), q(state.denoiser, state.policy))


def test_evaluation_and_naive_reverse_act_with_the_ema_copies():
    """The evaluated policy is the EMA pi_phi; naive reverse denoises with the EMA eps_theta."""
    args, state, obs, *_ = two_copies_apart()
    assert smile.acting_policy(state) is state.ema_policy
    reverse = smile.acting_policy(state, naive_reverse=True)
    state.gen_reverse.manual_seed(5)
    got = reverse(obs[:8])
    for den, same in ((state.ema_denoiser, True), (state.denoiser, False)):
        want = smile.reverse_sample(den, obs[:8], state.betas, state.sigmas, torch.Generator().manual_seed(5))
        assert torch.allclose(got, want) == same
