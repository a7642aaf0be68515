"""reproduction/stats.py: the scores, intervals and verdicts behind claims.md, on runs whose answer is known."""

import numpy as np
import pytest

from reproduction import stats


def fake_run(returns, samples_per_eval=100, expert=1000.0):
    """A run aggregate with one evaluation per entry of `returns`, at 0, 100, 200, ... samples."""
    return {"progress": [{"samples": k * samples_per_eval, "return_mean": r} for k, r in enumerate(returns)],
            "expert_return": expert}


@pytest.fixture(autouse=True)
def random_policy_at_zero(monkeypatch):
    monkeypatch.setattr(stats, "random_return", lambda env: 0.0)


def test_run_score_is_the_mean_of_the_second_half():
    # samples 0..400: the evaluations at >= 200 samples count
    assert stats.run_score(fake_run([0, 10, 20, 30, 100])) == pytest.approx(50.0)
    assert stats.run_score(fake_run([5])) == 5.0


def test_normalised_puts_random_at_0_and_the_expert_at_1(monkeypatch):
    monkeypatch.setattr(stats, "random_return", lambda env: -100.0)
    np.testing.assert_allclose(stats.normalised([-100.0, 900.0, 400.0], "X", expert=900.0), [0.0, 1.0, 0.5])


def test_verdict_needs_three_seeds_and_an_interval_clear_of_the_threshold():
    assert stats.verdict(0.96, 0.99, 0.95, 5) == "holds"
    assert stats.verdict(0.5, 0.9, 0.95, 5) == "does not hold"
    assert stats.verdict(0.9, 1.0, 0.95, 5) == "inconclusive"
    assert stats.verdict(0.96, 0.99, 0.95, 2).startswith("inconclusive (2 seeds")


def test_reaches_expert_on_known_runs():
    rng = np.random.default_rng(0)
    at_expert = [fake_run(1000 + rng.normal(0, 5, 6)) for _ in range(5)]
    half = [fake_run(500 + rng.normal(0, 5, 6)) for _ in range(5)]
    spread = [fake_run(np.full(6, r)) for r in (600, 1000, 1300, 800, 1200)]
    assert stats.reaches_expert(at_expert, "X")["verdict"] == "holds"
    res = stats.reaches_expert(half, "X")
    assert res["verdict"] == "does not hold" and res["normalised_mean"] == pytest.approx(0.5, abs=0.01)
    assert res["ci"][0] < 0.5 < res["ci"][1]
    assert stats.reaches_expert(spread, "X")["verdict"] == "inconclusive"
    assert stats.reaches_expert(at_expert[:2], "X")["verdict"].startswith("inconclusive (2 seeds")


def test_beats_uses_the_probability_of_improvement():
    rng = np.random.default_rng(1)
    good = [fake_run(900 + rng.normal(0, 10, 4)) for _ in range(5)]
    bad = [fake_run(400 + rng.normal(0, 10, 4)) for _ in range(5)]
    res = stats.beats(good, bad, "X")
    assert res["verdict"] == "holds" and res["p"] == pytest.approx(1.0)
    assert stats.beats(bad, good, "X")["verdict"] == "does not hold"
    same = [fake_run(700 + rng.normal(0, 50, 4)) for _ in range(5)]
    other = [fake_run(700 + rng.normal(0, 50, 4)) for _ in range(5)]
    assert stats.beats(same, other, "X")["verdict"] == "inconclusive"


def test_aggregate_intervals_bracket_the_iqm_and_mean():
    rng = np.random.default_rng(2)
    x = rng.normal(0.8, 0.1, (10, 3))
    res = stats.aggregate_intervals({"a": x})["a"]
    point, lo, hi = res["mean"]
    assert point == pytest.approx(x.mean()) and lo < point < hi and hi - lo < 0.2
    point, lo, hi = res["iqm"]
    assert lo < point < hi and res["n"] == 10


def test_intervals_are_the_same_on_every_call_and_leave_numpys_rng_alone():
    """rliable draws its bootstrap indices from numpy's global RNG; stats.py seeds it per call, so an interval
    does not depend on what ran before it, and restores it afterwards."""
    x, y = np.array([[0.50], [0.60], [0.55]]), np.array([[0.52], [0.58], [0.57]])
    first = stats.improvement(x, y)
    np.random.seed(123)
    np.random.rand(1000)  # anything that moves the global RNG
    state = np.random.get_state()[1].copy()
    assert stats.improvement(x, y) == first
    assert (np.random.get_state()[1] == state).all()
    scores = {"a": np.random.RandomState(1).rand(3, 2)}
    assert stats.aggregate_intervals(scores) == stats.aggregate_intervals(scores)
