"""reproduction/stats.py: the scores, intervals and verdicts behind claims.md, on runs whose answer is known."""

import json

import numpy as np
import pytest

from reproduction import stats
from plumbing.below import provenance


def fake_run(returns, samples_per_eval=100, expert=1000.0, variant="smile"):
    """A run aggregate with one evaluation per entry of `returns`, at 0, 100, 200, ... samples."""
    budget = (len(returns) - 1) * samples_per_eval
    flag = "--env-steps" if variant in ("gail", "rilco") else "--num-samples"
    return {"progress": [{"samples": k * samples_per_eval, "return_mean": r} for k, r in enumerate(returns)],
            "expert_return": expert, "command": f"python smile.py --env X {flag} {budget}",
            "summary": {"variant": variant, "samples": budget}}


@pytest.fixture(autouse=True)
def random_policy_at_zero(monkeypatch):
    monkeypatch.setattr(stats, "random_return", lambda env: 0.0)
    monkeypatch.setattr(stats, "expert_reference", lambda env: None)  # the runs' recorded expert (1000)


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
    # "naive SPL fails" (Tab. 2) is the mirror: falling short of the expert holds at half of it, not at it
    assert stats.falls_short(half, "X")["verdict"] == "holds" and stats.falls_short(half, "X")["ci"] == res["ci"]
    assert stats.falls_short(at_expert, "X")["verdict"] == "does not hold"
    assert stats.falls_short(spread, "X")["verdict"] == "inconclusive"
    assert stats.falls_short(half[:2], "X")["verdict"].startswith("inconclusive (2 seeds")


def test_beats_compares_the_difference_against_the_margin():
    rng = np.random.default_rng(1)
    good = [fake_run(900 + rng.normal(0, 10, 4)) for _ in range(5)]
    bad = [fake_run(400 + rng.normal(0, 10, 4)) for _ in range(5)]
    res = stats.beats(good, bad, "X")
    assert res["verdict"] == "holds" and res["d"] == pytest.approx(0.5, abs=0.02) and res["ci"][0] > stats.MARGIN
    assert res["p"] == pytest.approx(2 / 252)  # exact: only the true split and its mirror are as extreme
    assert stats.beats(bad, good, "X")["verdict"] == "does not hold"
    # 0.5% apart with a tight spread: a real but negligible difference is "level", not "holds"
    close_a = [fake_run(np.full(4, 905.0 + k)) for k in range(5)]
    close_b = [fake_run(np.full(4, 900.0 + k)) for k in range(5)]
    res = stats.beats(close_a, close_b, "X")
    assert res["ci"][0] > 0 and res["verdict"] == "level"
    same = [fake_run(700 + rng.normal(0, 50, 4)) for _ in range(5)]
    other = [fake_run(700 + rng.normal(0, 50, 4)) for _ in range(5)]
    assert stats.beats(same, other, "X")["verdict"] == "inconclusive"
    assert stats.beats(good[:2], bad[:2], "X")["verdict"].startswith("inconclusive (2 seeds")


def test_difference_verdict_cases():
    m = stats.MARGIN
    assert stats.difference_verdict(m + 0.001, 0.5, 5) == "holds"
    assert stats.difference_verdict(-0.5, -m - 0.001, 5) == "does not hold"
    assert stats.difference_verdict(-m, m, 5) == "level"
    assert stats.difference_verdict(0.0, m + 0.001, 5) == "inconclusive"
    assert stats.difference_verdict(m - 0.001, 0.5, 5) == "inconclusive"


def test_welch_interval_and_t_interval_match_scipy():
    from scipy import stats as sps

    a, b = np.array([0.91, 0.95, 0.97, 0.90]), np.array([0.80, 0.88, 0.83])
    d, lo, hi = stats.welch_interval(a, b)
    ci = sps.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert d == pytest.approx(a.mean() - b.mean()) and (lo, hi) == pytest.approx((ci.low, ci.high))
    mean, lo, hi = stats.t_interval(a)
    ci = sps.ttest_1samp(a, 0).confidence_interval(0.95)
    assert mean == pytest.approx(a.mean()) and (lo, hi) == pytest.approx((ci.low, ci.high))
    assert stats.welch_interval([1.0, 1.0, 1.0], [0.5, 0.5, 0.5]) == (0.5, 0.5, 0.5)  # no spread: the point
    # many comparisons at once (error_rates' simulation): row k is the comparison of a[k] with b[k]
    rows_a = np.array([[0.91, 0.95, 0.97], [1.0, 1.0, 1.0], [0.2, 0.5, 0.4]])
    rows_b = np.array([[0.80, 0.88, 0.83], [0.5, 0.5, 0.5], [0.6, 0.3, 0.9]])
    d, lo, hi = stats.welch_interval(rows_a, rows_b)
    for k in range(3):
        assert (d[k], lo[k], hi[k]) == stats.welch_interval(rows_a[k], rows_b[k])


def test_permutation_p_is_exact():
    assert stats.permutation_p([1, 2, 3], [4, 5, 6]) == pytest.approx(2 / 20)  # the floor at 3 vs 3 seeds
    assert stats.permutation_p([1, 2, 3, 4, 5], [6, 7, 8, 9, 10]) == pytest.approx(2 / 252)
    assert stats.permutation_p([1, 2, 3], [1, 2, 3]) == 1.0
    assert np.isnan(stats.permutation_p([1.0], [2.0]))  # one seed a side: no test (the smoke profile)
    # [0, 1, 5] vs [2, 3, 4]: d = (2S - 15) / 3 for a split whose first group sums to S, observed |d| = 1, so the
    # splits with S <= 6 or S >= 9 count: 7 + 7 of the 20 three-element subsets of {0..5}
    assert stats.permutation_p([0, 1, 5], [2, 3, 4]) == pytest.approx(14 / 20)


def test_holm_adjusts_step_down():
    np.testing.assert_allclose(stats.holm([0.01, 0.04, 0.03, np.nan, 0.2]), [0.04, 0.09, 0.09, np.nan, 0.2])
    np.testing.assert_allclose(stats.holm([0.5, 0.6]), [1.0, 1.0])


@pytest.mark.parametrize("n_seeds", [3, 5])
@pytest.mark.parametrize("spread", [0.01, 0.05, 0.3])
def test_rule_calls_identical_methods_different_at_most_5_percent_of_the_time(n_seeds, spread):
    rates = stats.error_rates(n_seeds, sims=2000, spread=spread)
    assert rates["false_holds"] <= 0.05 and rates["false_does_not_hold"] <= 0.05
    assert rates["false_holds"] + rates["false_does_not_hold"] <= 0.05  # 95%: 2.5% each way at most, margin aside


def test_rule_finds_a_real_difference():
    rng = np.random.default_rng(3)
    hits = sum(stats.difference_verdict(*stats.welch_interval(rng.normal(0.9, 0.01, 5), rng.normal(0.8, 0.01, 5))[1:], 5)
               == "holds" for _ in range(200))
    assert hits == 200


def test_unequal_budgets_are_cut_or_not_comparable():
    # SMILE ran 4x longer than naive SPL: its curve is cut at naive SPL's budget (its late 1000s do not count)
    smile = [fake_run([0, 500, 500, 500, 500, 1000, 1000, 1000, 1000], samples_per_eval=100) for _ in range(3)]
    spl = [fake_run([0, 480, 500], samples_per_eval=100, variant="naive_spl") for _ in range(3)]
    res = stats.beats(smile, spl, "X")
    assert res["budget"].startswith("2e+02 samples") and res["mean_a"] == pytest.approx(0.5)
    gail = [fake_run([0, 100, 200], samples_per_eval=100_000, variant="gail") for _ in range(3)]  # 2e5 env steps
    assert stats.beats(smile, gail, "X")["verdict"] == "not comparable"
    gail_full = [fake_run([0, 100, 200], samples_per_eval=500_000, variant="gail") for _ in range(3)]  # 1e6
    assert stats.beats(smile, gail_full, "X")["verdict"] != "not comparable"
    # COIL ends by its own rule at 200 of its 800 samples: SMILE is scored at the samples COIL ran, over COIL's window
    coil = [fake_run([0, 300, 400], variant="coil") for _ in range(3)]
    for r in coil:
        r["command"] = "python -m baselines --algo coil --num-samples 800"
    res = stats.beats(smile, coil, "X")
    assert res["budget"] == "2e+02 samples (the first method's curve cut where the other's ended)"
    assert res["mean_a"] == pytest.approx(0.5) and res["mean_b"] == pytest.approx(0.35)
    # seed by seed: each SMILE seed at the samples naive SPL's run of that seed ran (its D emptied at 200, 400, 800)
    spl = [fake_run([0, 100, 200, 300, 400, 500, 600, 700, 800], variant="naive_spl") for _ in range(3)]
    for seed, (r, stop) in enumerate(zip(spl, (200, 400, 800))):
        r.update(seed=seed, progress=r["progress"][:stop // 100 + 1], command="python smile.py --num-samples 800")
        r["summary"]["samples"] = stop
    for seed, r in enumerate(smile):
        r["seed"] = seed
    res = stats.beats(smile, spl, "X")
    assert res["budget"] == "2e+02-8e+02 samples (the first method's curve cut where the other's ended)"
    assert res["mean_a"] == pytest.approx(np.mean([0.5, 0.5, 0.9]))  # windows [100, 200], [200, 400], [400, 800]
    assert stats.matched(smile, spl[:1])[2]["window_end"] == 200  # a seed without its rival: the rivals' median
    assert stats.budget_of({"command": "python -m baselines --algo gail", "summary": {"variant": "gail"}}) == ("env steps", 1e6)
    assert stats.budget_of({"command": "python smile.py --iterations 10", "summary": {}}) == ("samples", 1280)


def test_over_tasks_is_mixed_when_a_task_reverses():
    rng = np.random.default_rng(4)
    a = {e: rng.normal(0.9, 0.005, 5) for e in "ABCD"}
    b = {e: rng.normal(0.8, 0.005, 5) for e in "ABCD"}
    res = stats.beats_over_tasks(a, b)
    assert res["verdict"] == "holds" and res["wins"] == (4, 0) and res["ci"][0] > stats.MARGIN
    b["D"] = rng.normal(0.99, 0.005, 5)  # B wins one task outright
    res = stats.beats_over_tasks(a, b)
    assert res["per_task"]["D"] == "does not hold" and res["verdict"] == "mixed"


def test_over_tasks_takes_every_seed_of_each_task():
    a = {"A": np.array([0.9, 0.9, 0.9, 0.9, 0.9]), "B": np.array([0.5, 0.5, 0.5])}  # B has fewer seeds, as Humanoid
    b = {"A": np.array([0.8, 0.8, 0.8, 0.8, 0.2]), "B": np.array([0.4, 0.4, 0.4, 0.4])}
    res = stats.beats_over_tasks(a, b)
    assert res["d"] == pytest.approx(((0.9 - 0.68) + (0.5 - 0.4)) / 2)  # b's fifth seed on A (0.2) counts
    assert res["per_task"]["A"] == stats.difference_verdict(*stats.welch_interval(a["A"], b["A"])[1:], 5)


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
    scores = {"a": np.random.RandomState(1).rand(3, 2), "b": np.random.RandomState(2).rand(3, 2)}
    first = stats.aggregate_intervals(scores)
    np.random.seed(123)
    np.random.rand(1000)  # anything that moves the global RNG
    state = np.random.get_state()[1].copy()
    assert stats.aggregate_intervals(scores) == first
    assert (np.random.get_state()[1] == state).all()


def test_the_scale_is_the_experts_30_episode_reference_when_the_data_came_from_it(tmp_path, monkeypatch):
    """Runs whose data set records the shipped expert's card return are scored against that expert's cached
    30-episode reference; runs of another expert's data keep the return their data set records."""
    import json

    monkeypatch.undo()
    monkeypatch.setattr(stats, "random_return", lambda env: 0.0)
    cache = tmp_path / "expert_returns.json"
    cache.write_text(json.dumps({"Ant-v4": {"mean": 4000.0}}))
    monkeypatch.setattr(stats, "EXPERT_RETURNS", cache)
    card = json.loads((stats.ROOT / "experts" / "Ant-v4" / "card.json").read_text())["eval_return_mean"]
    runs = [fake_run([0, 3000, 3000], expert=card) for _ in range(3)]
    assert stats.reference_of(runs, "Ant-v4") == 4000.0
    assert stats.reaches_expert(runs, "Ant-v4")["normalised_mean"] == pytest.approx(0.75)
    other = [fake_run([0, 3000, 3000], expert=3500.0) for _ in range(3)]  # data made from another expert
    assert stats.reference_of(other, "Ant-v4") == 3500.0


def test_the_committed_references_come_from_a_clean_commit_and_the_shipped_experts():
    """results/expert_returns.json and random_returns.json are the 1 and 0 of every score: each entry records its
    command, a commit without uncommitted changes, and (experts) the SHA-256 of the expert file shipped now."""
    import json

    experts, randoms = (json.loads((stats.ROOT / "results" / f).read_text()) for f in ("expert_returns.json", "random_returns.json"))
    for cache in (experts, randoms):
        for env, ref in cache.items():
            assert ref["command"].startswith("python -m reproduction.stats") and env in ref["command"]
            assert len(ref["git_commit"]) == 40, (env, ref["git_commit"])  # a '-dirty' suffix makes it longer
    for env, ref in experts.items():
        assert ref["episodes"] == stats.reference_episodes(env) and ref["expert_sha256"] == provenance.file_sha256(
            stats.ROOT / ref["expert"]), env


def test_fig5_argmax_claims_within_one_step():
    assert stats.argmax_within([5, 5, 5, 5, 5], 4, 6)["verdict"] == "holds"  # every seed at k: a point interval
    assert stats.argmax_within([4, 5, 6, 5, 5], 4, 6)["verdict"] == "holds"
    assert stats.argmax_within([2, 2, 3, 2, 2], 4, 6)["verdict"] == "does not hold"  # Prop. 3.3 missed by two steps
    assert stats.argmax_within([0, 0, 0], 0, 1)["verdict"] == "holds"  # Prop. 3.4
    assert stats.argmax_within([1, 4, 6], 4, 6)["verdict"] == "inconclusive"  # wide: neither inside nor outside
    assert stats.argmax_within([5, 5], 4, 6)["verdict"].startswith("inconclusive (2 seeds")


def test_steadier_compares_the_spread_over_the_second_half():
    # the same mean, but RIL-Co swings by +-300 between evaluations where SMILE holds still: SMILE is steadier
    calm = [fake_run([0, 500, 800, 800, 800, 800 + k]) for k in range(5)]
    swings = [fake_run([0, 400, 500, 1100, 500, 1100 - k], samples_per_eval=250_000, variant="rilco") for k in range(5)]
    res = stats.steadier(calm, swings, "X")
    assert res["verdict"] == "holds" and res["spread_a"] < 0.01 and res["spread_b"] == pytest.approx(np.std([1.1, 0.5, 1.1]), abs=0.002)
    assert stats.steadier(swings, calm, "X")["verdict"] == "does not hold"
    assert stats.second_half_spread(swings[0], "X", 1000.0) == pytest.approx(np.std([1.1, 0.5, 1.1]))  # from 625k on
    short = [fake_run([0, 400, 500, 1100], samples_per_eval=100_000, variant="rilco") for _ in range(3)]  # 3e5 env steps
    assert stats.steadier(calm, short, "X")["verdict"] == "not comparable"


def test_readme_claims_table_is_the_notebooks_headline_table():
    """The README's headline claims table is the one the notebook writes from claims.md's rows
    (results/<profile>/headline.md, the profile the README links), line for line."""
    import re

    readme = (stats.ROOT / "README.md").read_text()
    linked = re.findall(r"\(results/(\w+)/headline\.md\)", readme)
    assert linked, "the README links no results/<profile>/headline.md"
    text = (stats.ROOT / "results" / linked[0] / "headline.md").read_text()
    table = [line for line in text.splitlines() if line.startswith("|")]
    assert len(table) > 2 and table[0].startswith("| claim | budget |")
    at = readme.splitlines().index(table[0])
    assert readme.splitlines()[at:at + len(table)] == table


def filter_log_run(predicted, kept, returns_at_passes, noise=(0, 0, 0.5, 0.5, 1, 1)):
    """A SMILE aggregate on 6 demonstrations (returns 1000 to 50, noise std 0 to 1) with a filter pass at every
    evaluation after the first: predicted[k] and kept[k] over the demonstrations still in D at pass k."""
    left, passes = list(range(6)), []
    for k, (t, keep) in enumerate(zip(predicted, kept)):
        passes.append({"iteration": 2500 * (k + 1), "traj_index": list(left), "predicted_t": t, "kept": keep,
                       "applied": 1})
        left = [i for i, x in zip(left, keep) if x]
    run = fake_run([0.0] + list(returns_at_passes))
    for k, p in enumerate(run["progress"]):
        p["iteration"] = 2500 * k
    return {**run, "traj_returns": [1000, 950, 600, 550, 100, 50], "traj_noise": list(noise), "filter_passes": passes}


def test_fig3_and_table1_claims_from_the_filter_log():
    # the policy at 40%, 75% and 100% of the expert at the three passes: Table 1's rows are all three passes
    good = filter_log_run(predicted=[[6, 5, 4, 3, 2, 1], [6, 5, 4, 3, 2, 1], [3, 3, 1, 1]],
                          kept=[[1] * 6, [1, 1, 1, 1, 0, 0], [1, 1, 0, 0]], returns_at_passes=[400, 750, 1000])
    assert [p["iteration"] for p in stats.table1_passes(good, "X")] == [2500, 5000, 7500]
    assert stats.noise_separation(good) == 1.0  # every dropped demo (std 0.5, 1) is noisier than the kept (std 0)
    tied = 2 / np.sqrt(5)  # Spearman of 3, 3, 1, 1 against four falling returns
    assert stats.steps_rank_correlation(good, "X") == pytest.approx((1 + 1 + tied) / 3)  # t(tau) ranks by return
    assert stats.steps_shrink(good, "X") == pytest.approx(4.5 - 2.0)  # over demos 0-3: 6, 5, 4, 3 then 3, 3, 1, 1
    # the filter of Reacher's kind: it drops the cleanest and keeps the noisiest, and t(tau) ranks them backwards
    bad = filter_log_run(predicted=[[1, 2, 3, 4, 5, 6], [1, 2, 3, 4, 5, 6], [1, 1, 3, 3]],
                         kept=[[1] * 6, [0, 0, 1, 1, 1, 1], [0, 0, 1, 1]], returns_at_passes=[450, 750, 1000])
    assert stats.noise_separation(bad) == 0.0
    assert stats.clean_kept(good) == 1.0 and stats.clean_kept(bad) == 0.0  # Reacher's kind ends without a clean demo
    assert stats.steps_rank_correlation(bad, "X") == pytest.approx(-(1 + 1 + tied) / 3)
    half = filter_log_run(predicted=[[1, 1, 1, 1, 1, 1]], kept=[[1, 0, 1, 0, 1, 0]], returns_at_passes=[450])
    assert stats.noise_separation(half) == 0.5  # one of each level dropped: the noise plays no part
    assert np.isnan(stats.steps_rank_correlation(half, "X"))  # every t(tau) equal: no ranking
    flat_then_ranked = filter_log_run(predicted=[[2] * 6, [6, 5, 4, 3, 2, 1]], kept=[[1] * 6] * 2,
                                      returns_at_passes=[450, 750])
    assert stats.steps_rank_correlation(flat_then_ranked, "X") == pytest.approx(1.0)  # the flat pass has no say
    assert np.isnan(stats.steps_shrink(half, "X"))  # one Table 1 pass: nothing to compare
    assert np.isnan(stats.noise_separation({**good, "traj_noise": [None] * 6}))  # no noise labels
    slow = filter_log_run(predicted=[[6, 5, 4, 3, 2, 1]], kept=[[1] * 6], returns_at_passes=[300])
    assert stats.table1_passes(slow, "X") == []  # the policy never reached 40%: no Table 1 row
    # over seeds: the t interval against the threshold, seeds without a value left out
    assert stats.per_seed_claim([1.0, 1.0, 1.0, float("nan")], 0.5) == {"n": 3, "mean": 1.0, "ci": (1.0, 1.0),
                                                                       "detectable": 0.0, "verdict": "holds"}
    assert stats.per_seed_claim([0.0, 0.1, 0.05], 0.5)["verdict"] == "does not hold"
    assert stats.per_seed_claim([0.2, 0.9, 0.6], 0.5)["verdict"] == "inconclusive"
    assert stats.per_seed_claim([1.0, 1.0], 0.5)["verdict"].startswith("inconclusive (2 seeds")
    assert stats.per_seed_claim([float("nan")], 0.5)["n"] == 0


def test_filter_stop_rules_fire_at_the_first_pass_that_meets_them():
    """reproduction.shortfall: each stop rule reads only the filter's log, fires once, at the first pass that meets
    it, and is judged by the claims rule on the returns at the stop and at the end."""
    from reproduction import shortfall

    def run(drift):
        passes = [([5, 5, 4, 4, 3, 1], [1, 1, 1, 1, 1, 0]),  # one dropped: no rule fires; median kept t(tau) 4
                  ([4, 4, 3, 3, 2], [1] * 5),                 # nothing dropped
                  ([3, 3, 2, 1, 1], [1, 1, 1, 0, 0]),         # 3 of the first 6 left: half gone
                  ([2, 2, 2], [1] * 3), ([2, 2, 2], [1] * 3), ([2, 2, 2], [1] * 3)]  # median 2; 3 passes drop none
        returns = [0, 500, 900, 800, 700, 600, 500, 400, 300]
        return {**fake_run([r + drift for r in returns]),
                "progress": [{"iteration": 2500 * k, "samples": 320000 * k, "return_mean": r + drift}
                             for k, r in enumerate(returns)],
                "filter_passes": [{"iteration": 2500 * (i + 1), "predicted_t": t, "kept": k}
                                  for i, (t, k) in enumerate(passes)]}
    fires = {name: shortfall.filter_stop(run(0), rule) for name, rule in shortfall.STOP_RULES.items()}
    assert {name: x["iteration"] for name, x in fires.items()} == {
        "a pass drops nothing": 5000, "three passes in a row drop nothing": 15000,
        "the kept trajectories' median t(tau) is at most 2": 10000, "half the trajectories are gone": 7500}
    assert fires["a pass drops nothing"]["return_at_stop"] == 900 and fires["a pass drops nothing"]["return_at_end"] == 300
    unfiltered = {**run(0), "filter_passes": []}  # w/o filtering, or a rule that never fires: the run's end
    assert shortfall.filter_stop(unfiltered, shortfall.STOP_RULES["a pass drops nothing"]) == {
        "iteration": None, "return_at_stop": 300, "return_at_end": 300}
    v = shortfall.stop_verdicts([run(0), run(10), run(-15)], "X")
    assert v["a pass drops nothing"]["verdict"] == "holds" and v["a pass drops nothing"]["d"] == pytest.approx(0.6)
    assert v["three passes in a row drop nothing"]["iterations"] == [15000] * 3
    assert v["three passes in a row drop nothing"]["d"] == pytest.approx(0.2)  # 500 against 300 of the expert's 1000
    assert shortfall.stop_verdicts([run(0), run(10)], "X")["a pass drops nothing"]["verdict"].startswith("inconclusive")


def test_shortfall_arms_are_judged_by_the_two_stage_rule_as_soon_as_the_landed_runs_decide_it(tmp_path, monkeypatch):
    """reproduction.shortfall --arms: stage 1 passes with "holds" on two of Humanoid, Ant, Reacher and "does not
    hold" on none; stage 2 needs "level" or "holds" on each of the other three; an arm is "waiting" while runs to
    come could change the outcome, a failed arm makes no more runs, and a value the paper states stays a flag even
    when the arm passes both."""
    from reproduction import shortfall

    s1 = lambda h, a, r: shortfall.stage_outcome({"Humanoid-v4": h, "Ant-v4": a, "Reacher-v4": r}, "stage 1")  # noqa: E731
    assert s1("holds", "holds", "inconclusive") == "passes"
    assert s1("holds", "holds", "does not hold") == "fails"  # one task against it is enough
    assert s1("holds", "level", "inconclusive") == "fails"  # one "holds" at most
    assert s1("does not hold", None, None) == "fails"  # decided before the other tasks land
    assert s1("holds", "holds", None) == "waiting"  # Reacher could still say "does not hold"
    assert s1("holds", "inconclusive (2 seeds < 3)", None) == "waiting"  # two seeds decide nothing yet
    s2 = lambda *v: shortfall.stage_outcome(dict(zip(shortfall.ARM_RULE["stage 2"], v)), "stage 2")  # noqa: E731
    assert s2("level", "holds", "level") == "passes"
    assert s2("level", "inconclusive", None) == "fails"  # inconclusive is not "level or better"
    assert s2("level", None, "holds") == "waiting"

    from reproduction import experiments as ex

    root = tmp_path / "runs" / "main"
    monkeypatch.setattr(ex, "results_dir", lambda profile: tmp_path)
    monkeypatch.setattr(ex, "ROOT", tmp_path)

    def land(env, method, scores):
        (root / env).mkdir(parents=True, exist_ok=True)
        for k, x in enumerate(scores):  # second-half score x of the 1000 expert
            (root / env / f"{method}_seed{k}.json").write_text(json.dumps(fake_run([0, x, x])))

    stage2 = lambda: {(r.env, r.method) for r in ex.plan("shortfall") if r.env in shortfall.ARM_RULE["stage 2"]}  # noqa: E731
    assert stage2() == set()  # no arm has passed stage 1: the plan has the three tasks only
    base = [500, 501, 499]
    land("Reacher-v4", "smile", base)
    land("Reacher-v4", "smile_hidden256", [x - 100 for x in base])  # fails on Reacher, before Ant and Humanoid land
    hidden = {r.env for r in ex.plan("shortfall") if r.method == "smile_hidden256"}
    assert hidden == {"Reacher-v4"}  # its landed runs stay in the plan, the runs it would still need are dropped
    (root / "Reacher-v4" / "smile_hidden256_seed2.json").unlink()
    assert {r.env for r in ex.plan("shortfall") if r.method == "smile_hidden256"} == set(shortfall.ARM_RULE["stage 1"])
    for env in shortfall.ARM_RULE["stage 1"]:
        land(env, "smile", base)
        land(env, "smile_tanh", [x + (100 if env != "Reacher-v4" else 0) for x in base])  # holds twice, level once
        land(env, "smile_passes5", [x + 100 for x in base])
        land(env, "smile_batch256_full", [x + (100 if env != "Ant-v4" else -100) for x in base])  # Ant against it
    j = shortfall.judge_arms(root, arms=["smile_tanh", "smile_passes5", "smile_batch256_full", "smile_hidden256"])
    assert j["smile_tanh"]["tasks"]["Humanoid-v4"]["d"] == pytest.approx(0.1)
    assert [j[a]["stage 1"] for a in j] == ["passes", "passes", "fails", "waiting"]
    assert j["smile_tanh"]["decision"].startswith("stage 2: smile_tanh on Hopper-v4")
    assert j["smile_batch256_full"]["decision"] == "stays a flag" and j["smile_batch256_full"]["stage 2"] == "not run"
    assert j["smile_hidden256"]["decision"] == "waiting for runs"
    # the launcher now plans stage 2 for the two arms that passed, and SMILE with the defaults beside them
    assert stage2() == {(e, m) for e in shortfall.ARM_RULE["stage 2"] for m in ("smile", "smile_tanh", "smile_passes5")}
    for env in shortfall.ARM_RULE["stage 2"]:
        land(env, "smile", base)
        for arm in ("smile_tanh", "smile_passes5"):
            land(env, arm, base)  # level on the other three tasks
    j = shortfall.judge_arms(root, arms=["smile_tanh", "smile_passes5"])
    assert j["smile_tanh"]["stage 2"] == "passes" and j["smile_tanh"]["decision"] == "becomes a default"
    assert j["smile_passes5"]["decision"].startswith("stays a flag: the paper states 10 denoiser passes")
    table = shortfall.arms_markdown(j)
    assert "holds: d = +0.100" in table and "level: d = +0.000" in table


def test_ratio_interval_without_the_references_error_is_the_t_interval():
    x = np.array([900.0, 950.0, 1010.0, 980.0, 940.0])
    mean, lo, hi, se, df = stats.ratio_interval(x, "X", 1000.0)
    assert (mean, lo, hi) == pytest.approx(stats.t_interval(x / 1000.0)) and df == 4
    wide = stats.ratio_interval(x, "X", 1000.0, expert_se=50.0, expert_n=30)
    assert wide[0] == mean and wide[1] < lo and wide[2] > hi  # the reference's error only widens it


def test_reaches_expert_carries_the_references_error_at_its_nominal_rate():
    """A method truly at 0.95 of an expert whose 30-episode reference has a standard error of 0.055 of the scale
    (Ant's): ignoring that error calls "holds" or "does not hold" about a quarter of the time each way; carried
    by the ratio interval, at most 5% each way."""
    rng, sims, m = np.random.default_rng(1), 1000, 30
    false = {"with": [0, 0], "without": [0, 0]}
    for _ in range(sims):
        episodes = rng.normal(1000.0, 300.0, m)
        x = rng.normal(950.0, 30.0, 5)
        for key, se in (("with", episodes.std(ddof=1) / np.sqrt(m)), ("without", 0.0)):
            _, lo, hi, _, _ = stats.ratio_interval(x, "X", episodes.mean(), se, m)
            v = stats.verdict(lo, hi, 1 - stats.TOLERANCE, 5)
            false[key][0] += v == "holds"
            false[key][1] += v == "does not hold"
    assert max(false["with"]) / sims <= 0.05
    assert min(false["without"]) / sims >= 0.15


def test_reaches_expert_reads_the_references_spread(tmp_path, monkeypatch):
    cache = tmp_path / "expert_returns.json"
    cache.write_text(json.dumps({"Ant-v4": {"mean": 4000.0, "std": 1300.0, "episodes": 30}}))
    monkeypatch.setattr(stats, "EXPERT_RETURNS", cache)
    monkeypatch.setattr(stats, "reference_of", lambda runs, env: 4000.0)
    runs = [fake_run([0, r, r]) for r in (3790, 3800, 3810, 3805, 3795)]
    c = stats.reaches_expert(runs, "Ant-v4")
    assert c["expert_se"] == pytest.approx(1300 / np.sqrt(30) / 4000) and c["expert_episodes"] == 30
    assert c["ci"][0] < 0.9 and c["ci"][1] > 1.0 and c["verdict"] == "inconclusive"  # the seeds alone: [0.949, 0.951]


@pytest.mark.parametrize("n", [3, 5])
def test_detectable_is_the_difference_called_holds_with_80_percent_power(n):
    rng, sims, sd = np.random.default_rng(2), 4000, 0.05
    d80 = stats.detectable(sd * np.sqrt(2 / n), 2 * n - 2, stats.MARGIN)  # the cell's spreads, known exactly
    rate = lambda d: np.mean(stats.welch_interval(rng.normal(0.8 + d, sd, (sims, n)),  # noqa: E731
                                                  rng.normal(0.8, sd, (sims, n)))[1] > stats.MARGIN)
    assert 0.70 <= rate(d80) <= 0.88
    assert rate(d80 / 2) < 0.4
    one = stats.detectable(sd / np.sqrt(n), n - 1)  # one-sample: the distance above the threshold
    lows = np.array([stats.t_interval(x)[1] for x in rng.normal(0.95 + one, sd, (sims, n))])
    assert 0.72 <= np.mean(lows > 0.95) <= 0.88
    assert stats.detectable(0.0, 4, 0.02) == 0.02 and stats.detectable(np.inf, 4) == np.inf


def test_near_random_is_decided_against_a_quarter_of_the_scale():
    low = [fake_run([0, r, r]) for r in (90, 100, 110, 95, 105)]
    mid = [fake_run([0, r, r]) for r in (200, 300, 250, 280, 220)]
    high = [fake_run([0, r, r]) for r in (700, 720, 710, 690, 705)]
    assert [stats.near_random(x, "X")["verdict"] for x in (low, mid, high)] == ["holds", "inconclusive", "does not hold"]
    assert stats.near_random(low[:2], "X")["verdict"].startswith("inconclusive (2 seeds")


@pytest.mark.parametrize("observed, side", [(0.2, "below"), (0.2, "above"), (0.95, "below"), (0.95, "above")])
def test_the_power_column_of_a_one_method_row_takes_the_references_error_at_the_threshold(observed, side):
    """An Ant-like reference (30 episodes, std a third of its mean: s.e. about 0.06 of the scale) and 5 seeds of
    spread 0.05: a true mean at 0.95 - below (or + above), the distances detectable_ratio gives from a cell observed
    at `observed`, is called "does not reach" (or "reaches") about 80% of the time, with the reference re-estimated
    from its own 30 episodes in each simulation. Taking the reference's error at the observed mean (0.2, far from
    the threshold) instead gives a distance that is decided far less often."""
    rng, sims, E, sd, n = np.random.default_rng(3), 3000, 4000.0, 0.05, 5
    z = np.array([-2.0, -1.0, 0.0, 1.0, 2.0])
    cell = E * (observed + sd * z / z.std(ddof=1))
    se_E = 1300.0 / np.sqrt(30)
    below, above = stats.detectable_ratio(cell, "X", E, se_E, 30, 0.95)
    dist = below if side == "below" else above

    def rate(distance):
        truth = 0.95 - distance if side == "below" else 0.95 + distance
        hits = 0
        for _ in range(sims):
            episodes = rng.normal(E, 1300.0, 30)
            x = E * (truth + sd * rng.standard_normal(n))
            _, lo, hi, _, _ = stats.ratio_interval(x, "X", episodes.mean(), episodes.std(ddof=1) / np.sqrt(30), 30)
            hits += (hi < 0.95) if side == "below" else (lo > 0.95)
        return hits / sims
    assert 0.74 <= rate(dist) <= 0.87, (observed, side, dist)
    if observed == 0.2:  # the reference's error taken at the observed mean: far less than 80%
        _, _, _, se, df = stats.ratio_interval(cell, "X", E, se_E, 30)
        assert rate(stats.detectable(se, df)) < 0.5


def test_steadier_compares_equal_numbers_of_evaluations_and_says_when_b_is_near_random():
    """32 evaluations of A against 4 of B: A's spread is taken over 4 of its own, at B's fractions of the budget,
    so a standard deviation of few points (which runs low) is not set against one of many. Two runs of equal small
    spreads are level only within half that spread; a B that never learned is flagged."""
    rng = np.random.default_rng(0)
    many = [fake_run([0, *(800 + 15 * rng.standard_normal(63))], samples_per_eval=2e7 / 63) for _ in range(5)]
    few = [fake_run([0, *(800 + 15 * rng.standard_normal(6))], samples_per_eval=1e6 / 6, variant="rilco")
           for _ in range(5)]
    res = stats.steadier(many, few, "X")
    assert len(stats.second_half(many[0])) == 32 and len(stats.second_half(few[0])) == 4 and res["points"] == 4
    assert res["margin"] == pytest.approx(0.5 * min(res["spread_a"], res["spread_b"])) and res["margin"] < stats.MARGIN
    assert not res["b_near_random"] and res["fractions"] == pytest.approx([3 / 6, 4 / 6, 5 / 6, 1])
    half = [r / 1000 for r in stats.second_half(many[0])]
    assert stats.second_half_spread(many[0], "X", 1000.0, [0.5, 0.75, 1]) == pytest.approx(np.std([half[0], half[15], half[31]]))  # 47/63 nearest 0.75
    dead = [fake_run([0, *(50 + 15 * rng.standard_normal(6))], samples_per_eval=1e6 / 6, variant="rilco") for _ in range(5)]
    assert stats.steadier(many, dead, "X")["b_near_random"]


def test_steadier_matches_the_fractions_of_each_budget_and_counts_the_neighbouring_choices():
    """B is evaluated at 0.64, 0.96 and 1.00 of its budget (RIL-Co's 640k, 960k and 1,001,472 steps); A, evaluated
    every 1/32, is steady at exactly those points and swings between them. At matched fractions A's spread is 0 and
    A is steadier; spreading A's three points evenly by index (0.5, 0.75, 1.0, the former rule) would have taken its
    swings. Moving A's points to their neighbours changes the verdict at most of those choices: the row says so."""
    rng = np.random.default_rng(1)
    grid = np.arange(65) / 64  # A: evaluations at k/64 of 2e7 samples

    def calm_at_b(noise):
        r = np.where(np.isin(np.round(grid, 4), [0.6406, 0.9531, 1.0]), 900.0, 900 + 300 * (-1) ** np.arange(65))
        return fake_run(list(r + noise * rng.standard_normal(65)), samples_per_eval=2e7 / 64)

    a = [calm_at_b(1.0) for _ in range(5)]
    b = [{**fake_run([0, 0, 0], variant="rilco"), "progress": [{"samples": s, "return_mean": 900 + 40 * rng.standard_normal()}
          for s in (0, 320000, 640000, 960000, 1001472)], "command": "python -m baselines --algo rilco"} for _ in range(5)]
    res = stats.steadier(a, b, "X")
    assert res["fractions"] == pytest.approx([0.639, 0.959, 1.0], abs=1e-3) and res["spread_a"] < 0.002
    assert res["verdict"] == "holds"
    assert sum(res["sensitivity"].values()) == 17  # 3 x 3 x 2 choices (the last point has no neighbour after it) - 1
    assert res["sensitivity"].get("does not hold", 0) > 8 and "does not hold at" in stats.sensitivity_note(res)
    lumpy = [{**r, "progress": r["progress"][:40] + r["progress"][-1:]} for r in a]  # 0.96 and 1.00: one nearest
    assert stats.matched_points(lumpy[0], res["fractions"]) == [7, 8, 8] and stats.steadier(lumpy, b, "X")["points"] == 3
    same = stats.steadier(a, a, "X")  # as often evaluated (32 points): no neighbouring choice, and no 3^32 loop
    assert same["points"] == 33 and same["sensitivity"] == {} and same["verdict"] == "level"
    evenly = [stats.second_half(r) for r in a]  # the former rule: the first, middle and last of the second half
    assert np.mean([np.std(np.array(x)[[0, 16, 32]] / 1000) for x in evenly]) > 0.1


def test_over_tasks_keeps_the_per_task_rules_false_holds_at_six_tasks():
    """Six tasks drawn from a population whose mean effect is exactly the margin (each task's true difference
    scattered around it by 0.05), 5 seeds each, seed spreads like main5's cells (0.005 to 0.15 of the scale): the
    over-tasks "holds" (interval above +MARGIN) comes out about 2.5% of the time, the per-task rule's rate in one
    direction (a bootstrap over the six tasks ran near 5%)."""
    rng, sims = np.random.default_rng(5), 1500
    spreads = np.array([0.005, 0.01, 0.02, 0.05, 0.1, 0.15])
    holds = 0
    for _ in range(sims):
        true_d = stats.MARGIN + rng.normal(0, 0.05, 6)
        a = {k: rng.normal(0.8 + true_d[k], s, 5) for k, s in enumerate(spreads)}
        b = {k: rng.normal(0.8, s, 5) for k, s in enumerate(spreads)}
        holds += stats.beats_over_tasks(a, b)["ci"][0] > stats.MARGIN
    assert holds / sims <= 0.035, holds / sims


@pytest.mark.parametrize("episodes, most", [(100, 0.05), (30, None)])
def test_a_falls_mixture_reference_over_100_episodes_keeps_does_not_reach_at_5_percent(episodes, most):
    """An expert like Ant's that falls in one episode in ten (4700 +- 100, falls at 1300 +- 500): a method truly at
    0.95 of its mean, 5 seeds, with the reference re-estimated from its own episodes each time. Over 100 episodes the
    ratio interval calls it "does not reach" at most 5% of the time; over 30 (the other tasks' reference) it does
    more often, which is why Ant's reference has 100 (stats.REFERENCE_EPISODES_OF)."""
    rng, sims = np.random.default_rng(0), 3000
    E = 0.9 * 4700 + 0.1 * 1300
    wrong = 0
    for _ in range(sims):
        fall = rng.random(episodes) < 0.1
        ep = np.where(fall, rng.normal(1300, 500, episodes), rng.normal(4700, 100, episodes))
        x = E * (0.95 + 0.05 * rng.standard_normal(5))
        _, lo, hi, _, _ = stats.ratio_interval(x, "X", ep.mean(), ep.std(ddof=1) / np.sqrt(episodes), episodes)
        wrong += hi < 0.95
    if most is not None:
        assert wrong / sims <= most, wrong / sims
    else:
        assert wrong / sims > 0.05, wrong / sims
    assert stats.reference_episodes("Ant-v4") == 100 and stats.reference_episodes("Hopper-v4") == 30


def test_a_curve_cut_at_the_other_runs_samples_is_scored_over_the_same_window():
    """SMILE evaluated every 320k samples, cut at naive SPL's 2e6: its last evaluation is at 1.92e6, but its second
    half starts at 1e6, as naive SPL's does, not at 0.96e6."""
    smile_run = fake_run([0, *range(1, 63)], samples_per_eval=320_000)  # 0 .. 1.98e7
    cut = stats.cut_at(smile_run, 2e6)
    assert cut["progress"][-1]["samples"] == 1_920_000
    assert stats.run_score(cut) == pytest.approx(np.mean([4, 5, 6]))  # 1.28e6, 1.6e6, 1.92e6; not 0.96e6's 3


def test_fig5_argmax_rows_have_a_power_entry():
    # seeds that agree decide any shift (a point interval); spread seeds need the one-sample t's distance
    assert stats.argmax_within([3, 3, 3, 3, 3], 2, 4)["detectable"] == 0.0
    c = stats.argmax_within([3, 4, 5, 4, 5], 3, 5)
    assert c["detectable"] == pytest.approx(stats.detectable(np.std([3, 4, 5, 4, 5], ddof=1) / np.sqrt(5), 4))
