"""Statistics behind the reproduction's verdicts: normalised scores, intervals, permutation tests, claims.

Every verdict in results/<profile>/claims.md comes from here. The rule, fixed before the 5-seed runs:

    score of a run     the primary metric, fixed in advance: the mean evaluation return over the second half of
                       the run (the evaluations at or after half its samples), normalised per task:
                       (score - random) / (expert - random), 0 = uniform random policy, 1 = the shipped expert's
                       mean return over 30 episodes (Ant: 100) on the evaluation's start states (expert_reference)
    "A beats B"        per task, on the difference of the mean normalised scores d = mean(A) - mean(B) and its 95%
                       Welch t interval: "holds" when the interval lies above +MARGIN, "level" when it lies within
                       [-MARGIN, +MARGIN], "does not hold" when it lies below -MARGIN (B beats A by the same rule),
                       else "inconclusive". MARGIN = 0.02 of the expert-random gap: the difference a reader of the
                       paper's curves could not see, and about the seed-to-seed spread of a converged task here.
    "reaches the expert"  the 95% interval of the mean normalised score against 1 - TOLERANCE, carrying the
                       reference's own standard error (ratio_interval: the delta method on the ratio); Tab. 2's
                       "falls short" is its mirror, "near random" the same interval against NEAR_RANDOM
    power              beside each interval, the smallest true effect its cell decides with 80% power at its seeds
                       and spreads (detectable: the noncentral t); for one method against a threshold, below and
                       above it, the reference's error taken at threshold -+ that distance (detectable_ratio)
    stability          "A is more stable than B": the spreads of the second-half evaluations, each run's over the
                       evaluations at the same fractions of its budget (steadier), "level" within half the smaller
                       spread, a B near random said in the row, and the verdicts of neighbouring choices of the
                       matched evaluations where they differ
    p-values           an exact two-sided permutation test of d = 0 (every split of the pooled seeds) beside each
                       interval, and Holm's step-down correction over every p-value of one claims table
    over tasks         d averaged over tasks, tasks taken as a sample: the t interval over the per-task differences;
                       the per-task verdicts are listed, and any task that reverses the aggregate's direction makes
                       it "mixed"
    budgets            a row compares runs at equal budgets only: offline runs at the samples both ran (the
                       longer run's curve is cut there, and scored over the same window; where one ended by its own
                       rule, COIL's pool or naive SPL's D, seed by seed at its samples: naive SPL against SMILE at
                       the same iterations, as the paper does), the online baselines at their full default of 1e6
                       environment steps; anything else is "not comparable"
    seeds              fewer than MIN_SEEDS per method: inconclusive whatever the numbers
    Fig. 5's argmaxes  per seed, argmax_t' of the conditioned Q curve; Prop. 3.3 (= k) and 3.4 (= 0) hold when the t
                       interval of the mean over seeds lies within one step of the wanted t' (argmax_within)
    Fig. 3, Table 1    from each SMILE run's filter log, one number per seed, its t interval against a threshold:
                       the filter drops noisier demonstrations than it keeps (noise_separation, against 0.5); the
                       predicted steps t(tau) grow with the demonstration's return (their rank correlation at the
                       Table 1 passes, against 0); they shrink as the policy improves (steps_shrink, against 0)

Why Welch t and not rliable's percentile bootstrap: the former rule (the bootstrap interval of P(A > B) against
0.5, no margin) called two identical methods different about 20% of the time at 3 seeds (11% "holds", 9% "does
not hold", simulated); a percentile bootstrap over 3 values is far narrower than the uncertainty. The t interval
keeps each direction's false verdict at or below 2.5% (error_rates, tested at 3 and 5 seeds). rliable still gives
the IQM and mean intervals of the aggregate figure.

    python -m reproduction.stats                     # the random policies' returns, results/random_returns.json (cached)
    python -m reproduction.stats --reference         # and the experts' references (Ant 100 episodes), results/expert_returns.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import warnings

import numpy as np

import collect_demos
import smile
from plumbing.below import provenance
from plumbing import record
from plumbing.record import ROOT  # noqa: E402  (the repository)
RANDOM_RETURNS = ROOT / "results" / "random_returns.json"
EXPERT_RETURNS = ROOT / "results" / "expert_returns.json"
REFERENCE_EPISODES = 30  # the expert's reference: 30 episodes, the runs' 10 evaluation start states and 20 more
# Ant's expert falls in about one episode in ten: its reference is a mixture, and over 30 episodes the ratio interval
# calls a method truly at 0.95 "does not reach" about 7% of the time; over 100, at most 5% (a test simulates it)
REFERENCE_EPISODES_OF = {"Ant-v4": 100}
TOLERANCE = 0.05  # "reaches the expert": within 5% of the expert's normalised score
MARGIN = 0.02  # "A beats B" needs a difference of more than 2% of the expert-random gap; within it: "level"
MIN_SEEDS = 3  # fewer seeds decide nothing
ALPHA = 0.05  # Holm's family-wise level
OFFLINE_BUDGET, ONLINE_BUDGET = 2e7, 1e6  # the paper's budgets: samples (offline), environment steps (GAIL, RIL-Co)
ONLINE = ("gail", "rilco")
REPS = 2000  # bootstrap resamples
CONFIDENCE = 0.95
warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)  # arch 7, via rliable


# === Scores =========================================================================================
def run_score(agg: dict) -> float:
    """Mean evaluation return over the second half of a run (evaluations at or after half its final samples, or half
    the samples its curve was cut at: cut_at)."""
    progress = agg["progress"]
    half = agg.get("window_end", progress[-1]["samples"]) / 2
    return float(np.mean([p["return_mean"] for p in progress if p["samples"] >= half]))


def random_return(env: str, episodes: int = 10, seed: int = 0) -> float:
    """Mean return of the uniform random policy over `episodes` episodes (computed once, cached with provenance
    in results/random_returns.json)."""
    cache = json.loads(RANDOM_RETURNS.read_text()) if RANDOM_RETURNS.exists() else {}
    if env not in cache:
        import gymnasium as gym
        import torch

        space, gen = gym.make(env).action_space, torch.Generator().manual_seed(seed)
        low, high = torch.as_tensor(space.low), torch.as_tensor(space.high)
        uniform = lambda obs: low + (high - low) * torch.rand(len(obs), len(low), generator=gen)  # noqa: E731
        envs = smile.make_eval_envs(env, episodes, 1000)
        returns = smile.evaluate(uniform, envs, "cpu")  # the evaluation's start states
        for e in envs:
            e.close()
        cache[env] = {"mean": float(np.mean(returns)), "std": float(np.std(returns)), "episodes": episodes,
                      "seed": seed, "command": f"python -m reproduction.stats --env {env}", "git_commit": provenance.git_commit()}
        RANDOM_RETURNS.parent.mkdir(parents=True, exist_ok=True)
        record.write_text(RANDOM_RETURNS, json.dumps(cache, indent=1, sort_keys=True) + "\n")
    return cache[env]["mean"]


def reference_episodes(env: str) -> int:
    return REFERENCE_EPISODES_OF.get(env, REFERENCE_EPISODES)


def expert_reference(env: str, episodes: int | None = None) -> float | None:
    """The shipped expert's mean return over `episodes` deterministic episodes on the evaluation's start states
    (seeds EVAL_SEED, EVAL_SEED + 1, ...: the runs' 10 and more), computed once and cached with provenance in
    results/expert_returns.json; None where no expert is shipped. The data set's expert_return (10 episodes on
    other start states) moves too much to be the 1 of the scale: Ant's is 4655 on its card, about 4170 here."""
    cache = json.loads(EXPERT_RETURNS.read_text()) if EXPERT_RETURNS.exists() else {}
    episodes = episodes or reference_episodes(env)
    if env not in cache or cache[env].get("episodes", episodes) != episodes:  # another count: made again
        import gymnasium as gym
        import torch

        path = collect_demos.expert_path(collect_demos.parse_args(["--env", env]))
        if not path.exists():
            return None
        actor = collect_demos.load_actor(path, gym.make(env))
        envs = smile.make_eval_envs(env, episodes, 1000)
        predict = lambda obs: torch.as_tensor(actor.predict(obs.numpy(), deterministic=True)[0])  # noqa: E731
        returns = smile.evaluate(predict, envs, "cpu")  # SB3's Actor.predict: deterministic, in the action space
        for e in envs:
            e.close()
        cache[env] = {"mean": float(np.mean(returns)), "std": float(np.std(returns)), "episodes": episodes,
                      "min": float(np.min(returns)), "expert": str(path.relative_to(ROOT)),
                      "expert_sha256": provenance.file_sha256(path),
                      "command": f"python -m reproduction.stats --reference {env}", "git_commit": provenance.git_commit()}
        EXPERT_RETURNS.parent.mkdir(parents=True, exist_ok=True)
        record.write_text(EXPERT_RETURNS, json.dumps(cache, indent=1, sort_keys=True) + "\n")
    return cache[env]["mean"]


def reference_of(runs: list, env: str) -> float:
    """The 1 of the normalised scale for these runs: the expert's reference (30 episodes, Ant 100) when the runs' data
    set was made from that expert (its card's return), else the return the data set records."""
    recorded = runs[0]["expert_return"]
    card = ROOT / "experts" / env / "card.json"
    same = card.exists() and np.isclose(json.loads(card.read_text())["eval_return_mean"], recorded, atol=0.01)
    return (expert_reference(env) if same else None) or recorded


def reference_error(runs: list, env: str) -> tuple:
    """(standard error, episodes) of the 1 of the scale for these runs: the reference's std / sqrt(its episodes, 30 or
    Ant's 100) from results/expert_returns.json when the scale is the reference (reference_of), else (0.0, None): a data set's
    recorded return has no spread on record, and is taken as exact."""
    cache = json.loads(EXPERT_RETURNS.read_text()) if EXPERT_RETURNS.exists() else {}
    ref = cache.get(env)
    if not ref or "std" not in ref or not np.isclose(reference_of(runs, env), ref["mean"], rtol=0, atol=1e-9):
        return 0.0, None
    return float(ref["std"]) / np.sqrt(ref["episodes"]), int(ref["episodes"])


def normalised(score, env: str, expert: float):
    r = random_return(env)
    return (np.asarray(score, float) - r) / (expert - r)


# === Intervals (rliable) ============================================================================
def bootstrap(scores: dict, fn):
    """rliable's stratified bootstrap, the same on every call: its StratifiedBootstrap draws the run indices from
    numpy's global RNG (np.random.choice), not from the random_state it is given, so that RNG is seeded here and
    restored after."""
    from rliable import library as rly

    saved = np.random.get_state()
    np.random.seed(0)
    try:
        return rly.get_interval_estimates(scores, fn, reps=REPS, confidence_interval_size=CONFIDENCE,
                                          random_state=np.random.RandomState(0))
    finally:
        np.random.set_state(saved)


def aggregate_intervals(scores: dict) -> dict:
    """{method: (n_runs, n_tasks) normalised scores} -> {method: {"iqm": (point, lo, hi), "mean": (...), "n": n_runs}},
    stratified bootstrap over runs within each task."""
    from rliable import metrics

    fn = lambda x: np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])  # noqa: E731
    point, ci = bootstrap(scores, fn)
    return {m: {"iqm": (point[m][0], *ci[m][:, 0]), "mean": (point[m][1], *ci[m][:, 1]), "n": scores[m].shape[0]}
            for m in scores}


# === Verdicts ========================================================================================
def verdict(lo: float, hi: float, threshold: float, n_seeds: int) -> str:
    """One-sided claims ("reaches the expert"): holds if the interval lies above the threshold, does not hold if
    below, inconclusive otherwise."""
    if n_seeds < MIN_SEEDS:
        return f"inconclusive ({n_seeds} seed{'s' if n_seeds != 1 else ''} < {MIN_SEEDS})"
    return "holds" if lo > threshold else "does not hold" if hi < threshold else "inconclusive"


def difference_verdict(lo: float, hi: float, n_seeds: int, margin: float = MARGIN) -> str:
    """"A beats B" from the interval of d = A - B: holds above +margin, level within +-margin, does not hold below
    -margin, else inconclusive."""
    if n_seeds < MIN_SEEDS:
        return f"inconclusive ({n_seeds} seed{'s' if n_seeds != 1 else ''} < {MIN_SEEDS})"
    if lo > margin:
        return "holds"
    if hi < -margin:
        return "does not hold"
    return "level" if -margin <= lo and hi <= margin else "inconclusive"


def t_interval(x, confidence: float = CONFIDENCE) -> tuple:
    """(mean, lo, hi): the one-sample t interval of the mean of x (scipy)."""
    from scipy import stats as sps

    x = np.asarray(x, float)
    if len(x) < 2 or x.std() == 0:
        return float(x.mean()), float(x.mean() if len(x) > 1 else -np.inf), float(x.mean() if len(x) > 1 else np.inf)
    with warnings.catch_warnings():  # seeds that agree to many digits: scipy warns, the interval is still right
        warnings.filterwarnings("ignore", "Precision loss", RuntimeWarning)
        ci = sps.ttest_1samp(x, 0.0).confidence_interval(confidence)
    return float(x.mean()), float(ci.low), float(ci.high)


def welch_interval(a, b, confidence: float = CONFIDENCE) -> tuple:
    """(d, lo, hi): d = mean(a) - mean(b) with its Welch t interval (unequal variances, Satterthwaite's df; scipy).
    a and b may hold many comparisons, one per row, the seeds along the last axis; d, lo and hi are then arrays."""
    from scipy import stats as sps

    a, b = np.asarray(a, float), np.asarray(b, float)
    d = a.mean(-1) - b.mean(-1)
    flat = (a.std(-1) == 0) & (b.std(-1) == 0)  # no spread at all: the interval is the point
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        # seeds that agree to many digits: scipy warns, the interval is still right; rows without spread: nan, unused
        warnings.filterwarnings("ignore", "Precision loss", RuntimeWarning)
        ci = sps.ttest_ind(a, b, axis=-1, equal_var=False).confidence_interval(confidence)
    lo, hi = np.where(flat, d, ci.low), np.where(flat, d, ci.high)
    return (float(d), float(lo), float(hi)) if d.ndim == 0 else (d, lo, hi)


def ratio_interval(scores, env: str, expert: float, expert_se: float = 0.0, expert_n: int | None = None,
                   confidence: float = CONFIDENCE) -> tuple:
    """(mean, lo, hi, se, df) of the mean normalised score y = (mean(x) - random) / (E - random) when the 1 of the
    scale, E, is itself a mean over expert_n episodes with standard error expert_se: the delta method's variance
    var(x)/n/(E - r)^2 + (y * expert_se / (E - r))^2, with Welch-Satterthwaite's degrees of freedom. With
    expert_se = 0 it is the one-sample t interval of the normalised scores (t_interval)."""
    from scipy import stats as sps

    x = normalised(scores, env, expert)
    n, mean, gap = len(x), float(x.mean()), expert - random_return(env)
    if n < 2:
        return mean, -np.inf, np.inf, np.inf, 0.0
    v_runs, v_ref = x.var(ddof=1) / n, (mean * expert_se / gap) ** 2
    if v_runs + v_ref == 0:
        return mean, mean, mean, 0.0, float(n - 1)
    df = (v_runs + v_ref) ** 2 / (v_runs ** 2 / (n - 1) + (v_ref ** 2 / (expert_n - 1) if v_ref else 0.0))
    se = float(np.sqrt(v_runs + v_ref))
    half = float(sps.t.ppf((1 + confidence) / 2, df)) * se
    return mean, mean - half, mean + half, se, float(df)


POWER = 0.8  # the power column: the smallest effect a cell calls "holds" (or "does not hold") this often


def detectable(se: float, df: float, margin: float = 0.0, power: float = POWER, confidence: float = CONFIDENCE) -> float:
    """The smallest true distance from the threshold (margin + delta * se) at which a t interval with this standard
    error and these degrees of freedom clears the margin with probability `power`: delta is the noncentrality of
    the noncentral t (scipy's nct) whose upper tail beyond the interval's t quantile is `power`. The cell's own
    spreads give se; an effect smaller than this is one the cell would mostly call inconclusive."""
    from scipy import optimize
    from scipy import stats as sps

    if not np.isfinite(se) or df < 1:
        return float("inf")
    if se == 0:
        return float(margin)
    crit = float(sps.t.ppf((1 + confidence) / 2, df))
    delta = optimize.brentq(lambda nc: sps.nct.sf(crit, df, nc) - power, 0.0, 100.0)
    return float(margin + delta * se)


def detectable_ratio(scores, env: str, expert: float, expert_se: float, expert_n: int | None, threshold: float,
                     power: float = POWER, confidence: float = CONFIDENCE) -> tuple:
    """(below, above): the smallest distances from `threshold` at which ratio_interval's cell decides with `power`,
    for a true mean below it and above it. The reference's share of the error grows with the mean, so it is taken
    where the power is computed, at threshold - below and threshold + above (a fixed point), not at the observed
    mean; the seeds' spread is the cell's own. Without a reference error both are detectable(se, n - 1)."""
    x = normalised(scores, env, expert)
    n = len(x)
    if n < 2:
        return float("inf"), float("inf")
    v_runs, s_ref = x.var(ddof=1) / n, expert_se / (expert - random_return(env))
    out = []
    for sign in (-1.0, 1.0):
        dist = detectable(np.sqrt(v_runs), n - 1, power=power, confidence=confidence)
        for _ in range(100):
            v_ref = ((threshold + sign * dist) * s_ref) ** 2
            if v_runs + v_ref == 0:  # seeds that agree exactly and an exact reference: any distance is decided
                break
            df = (v_runs + v_ref) ** 2 / (v_runs ** 2 / (n - 1) + (v_ref ** 2 / (expert_n - 1) if v_ref else 0.0))
            new = detectable(float(np.sqrt(v_runs + v_ref)), float(df), power=power, confidence=confidence)
            if abs(new - dist) < 1e-7:
                break
            dist = new
        out.append(float(dist))
    return out[0], out[1]


def welch_se(a, b) -> tuple:
    """(se, df) of mean(a) - mean(b) from the two samples' spreads (Welch, Satterthwaite's df)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if min(len(a), len(b)) < 2:
        return float("inf"), 0.0
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    if va + vb == 0:
        return 0.0, float(len(a) + len(b) - 2)
    return float(np.sqrt(va + vb)), float((va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1)))


def permutation_p(a, b) -> float:
    """Exact two-sided permutation p-value of mean(a) - mean(b) = 0 over every split of the pooled values (scipy's
    permutation_test; 3 vs 3 seeds: 20 splits, so p >= 0.1; 5 vs 5: 252, p >= 0.008)."""
    from scipy import stats as sps

    if min(len(a), len(b)) < 2:  # scipy needs two values a side; such rows decide nothing anyway (MIN_SEEDS)
        return float("nan")
    res = sps.permutation_test((np.asarray(a, float), np.asarray(b, float)), lambda x, y: np.mean(x) - np.mean(y),
                               permutation_type="independent", n_resamples=np.inf, alternative="two-sided")
    return float(res.pvalue)


def holm(pvalues) -> np.ndarray:
    """Holm's step-down adjusted p-values (family-wise error over all of them); NaN entries are left out.
    Hand-written (six lines): scipy has no Holm, and statsmodels' multipletests is a large dependency for it."""
    p = np.asarray(pvalues, float)
    out, ok = np.full(len(p), np.nan), np.flatnonzero(~np.isnan(p))
    order = ok[np.argsort(p[ok])]
    adjusted = np.minimum(1.0, np.maximum.accumulate((len(order) - np.arange(len(order))) * p[order]))
    out[order] = adjusted
    return out


def budget_of(agg: dict) -> tuple:
    """(unit, amount) a run was given: environment steps for GAIL and RIL-Co, samples (updates x batch) else, from
    its command's flags or the CLI's default. A run may end by its own rule before it (COIL's empty pool, naive
    SPL's empty data set): ran_to gives the samples it trained for."""
    words = agg.get("command", "").split()
    flag = lambda name: float(words[words.index(name) + 1]) if name in words else None  # noqa: E731
    online = agg["summary"].get("variant") in ONLINE
    if online:
        return "env steps", flag("--env-steps") or ONLINE_BUDGET
    if flag("--iterations"):
        return "samples", flag("--iterations") * (flag("--batch-size") or 128)
    return "samples", flag("--num-samples") or OFFLINE_BUDGET


def ran_to(agg: dict) -> float:
    """The samples an offline run trained for: its budget, or fewer where it ended by its own rule."""
    given = budget_of(agg)[1]
    return min(given, float(agg["summary"].get("samples") or given))


def cut_at(agg: dict, samples: float) -> dict:
    """The run as it stood at `samples`: its curve up to there (naive SPL against SMILE at the same iterations), and
    its second half taken from samples / 2, the window of the run it is compared with (whose last evaluation is at
    samples), not from half of its own last evaluation before the cut."""
    return {**agg, "progress": [p for p in agg["progress"] if p["samples"] <= samples], "window_end": samples}


def matched(runs: list, rivals: list) -> list:
    """`runs`, each cut at the samples its rival ran where the rival ran fewer: the rival of the same seed, else the
    rivals' median (two methods are compared at the samples both ran, over the same window)."""
    ran = [ran_to(r) for r in rivals]
    by_seed, median = dict(zip((r.get("seed") for r in rivals), ran)), float(np.median(ran))
    out = []
    for r in runs:
        cut = by_seed.get(r.get("seed"), median)
        out.append(cut_at(r, cut) if cut < 0.99 * ran_to(r) else r)
    return out


def comparable(runs_a: list, runs_b: list) -> tuple:
    """(runs_a, runs_b, budget text) at the samples both ran, or (None, None, reason) when they cannot be compared:
    an online run below its full default. Offline runs of different lengths (a shorter budget, or a run that ended
    by its own rule: COIL, naive SPL) are compared at the shorter one's samples, seed by seed (matched)."""
    ba, bb = {budget_of(r) for r in runs_a}, {budget_of(r) for r in runs_b}
    if len(ba) > 1 or len(bb) > 1:
        return None, None, "seeds of one method ran different budgets"
    (ua, xa), (ub, xb) = ba.pop(), bb.pop()
    for unit, amount in ((ua, xa), (ub, xb)):
        if unit == "env steps" and amount < ONLINE_BUDGET * 0.99:
            return None, None, f"online baseline at {amount:.1g} env steps, below its default {ONLINE_BUDGET:.0e}"
    fmt = lambda u, x: f"{x:.1g} {u}"  # noqa: E731
    if ua != ub:
        return runs_a, runs_b, f"{fmt(ua, xa)} vs {fmt(ub, xb)}"
    if ua == "env steps":
        return runs_a, runs_b, fmt(ua, xa)
    cut_a, cut_b = matched(runs_a, runs_b), matched(runs_b, runs_a)
    if not any("window_end" in agg for agg in cut_a + cut_b):
        return runs_a, runs_b, fmt(ua, xa)
    which = "first" if any("window_end" in agg for agg in cut_a) else "second"
    cut = [agg.get("window_end", ran_to(agg)) for agg in (cut_a if which == "first" else cut_b)]  # the samples compared
    span = f"{min(cut):.2g}" if min(cut) == max(cut) else f"{min(cut):.2g}-{max(cut):.2g}"
    return cut_a, cut_b, f"{span} samples (the {which} method's curve cut where the other's ended)"


def reaches_expert(runs: list, env: str) -> dict:
    """Claim "SMILE reaches the expert" on one task from its runs' aggregates: the interval of the mean normalised
    score carries the seeds' spread and the reference's own standard error (ratio_interval); "detectable" is the
    smallest distance from 1 - TOLERANCE the cell decides with 80% power."""
    return one_method(runs, env, 1 - TOLERANCE)


def one_method(runs: list, env: str, threshold: float) -> dict:
    """One method's mean normalised score against a threshold (ratio_interval), with the power column at that
    threshold on both sides (detectable_ratio: "detectable" is the larger, "detectable_sides" both)."""
    expert, scores = reference_of(runs, env), [run_score(r) for r in runs]
    expert_se, expert_n = reference_error(runs, env)
    mean, lo, hi, se, df = ratio_interval(scores, env, expert, expert_se, expert_n)
    sides = detectable_ratio(scores, env, expert, expert_se, expert_n, threshold)
    return {"n": len(runs), "normalised_mean": mean, "ci": (lo, hi), "raw_mean": float(np.mean(scores)),
            "expert": expert, "expert_se": expert_se / (expert - random_return(env)), "expert_episodes": expert_n,
            "detectable": max(sides), "detectable_sides": sides, "verdict": verdict(lo, hi, threshold, len(runs))}


def falls_short(runs: list, env: str) -> dict:
    """Claim "naive SPL fails" (Tab. 2) as the paper states it: the method falls short of the expert. The mirror of
    reaches_expert: holds when the 95% t interval of the mean normalised score lies below 1 - TOLERANCE, does not
    hold when it lies above."""
    c = reaches_expert(runs, env)
    return {**c, "verdict": {"holds": "does not hold", "does not hold": "holds"}.get(c["verdict"], c["verdict"])}


NEAR_RANDOM = 0.25  # Tab. 2's collapse: the paper's naive SPL scores 0.08 or less of its SMILE on five tasks


def near_random(runs: list, env: str) -> dict:
    """Claim "naive SPL collapses to near random" (Tab. 2's numbers): holds when the interval of the mean normalised
    score (reaches_expert's, with the reference's error) lies below NEAR_RANDOM, does not hold when above."""
    c = one_method(runs, env, NEAR_RANDOM)
    v = {"holds": "does not hold", "does not hold": "holds"}.get(c["verdict"], c["verdict"])
    return {**c, "verdict": v}


# === Fig. 3 and Table 1: what the filter does, from each run's filter log =============================
TABLE1_LEVELS = (0.4, 0.7, 0.9, 1.0)  # Table 1's rows: the policy at 41%, 72%, 91%, 103% of SMILE's final return


def noise_separation(agg: dict) -> float:
    """Fig. 3 for one run: the probability that a demonstration the filter had dropped by the end of the run is
    noisier than one it kept (ties count half: the area under the ROC curve of the noise std, dropped against
    kept). 1: every dropped demonstration is noisier than every kept one; 0.5: the filter ignores the noise.
    NaN when nothing was dropped or the data set has no noise labels."""
    noise = np.array([np.nan if x is None else x for x in agg.get("traj_noise", [])], float)
    passes = [p for p in agg.get("filter_passes", []) if p["applied"]]
    if not passes or not np.isfinite(noise).all():
        return float("nan")
    kept = np.zeros(len(noise), bool)
    kept[[i for i, k in zip(passes[-1]["traj_index"], passes[-1]["kept"]) if k]] = True
    if kept.all() or not kept.any():
        return float("nan")
    drop, keep = noise[~kept][:, None], noise[kept][None, :]
    return float((drop > keep).mean() + 0.5 * (drop == keep).mean())


def clean_kept(agg: dict) -> float:
    """Fig. 3's other half for one run: the share of the noise-free demonstrations (noise std 0) still in D at the
    end of the run (1 when no pass was applied). NaN without noise labels or without a noise-free demonstration."""
    noise = np.array([np.nan if x is None else x for x in agg.get("traj_noise", [])], float)
    if not len(noise) or not np.isfinite(noise).all() or not (noise == 0).any():
        return float("nan")
    passes = [p for p in agg.get("filter_passes", []) if p["applied"]]
    if not passes:
        return 1.0
    kept = {i for i, k in zip(passes[-1]["traj_index"], passes[-1]["kept"]) if k}
    return float(np.mean([i in kept for i in np.flatnonzero(noise == 0)]))


def table1_passes(agg: dict, env: str) -> list:
    """Table 1's rows for one run: the first filter pass at whose evaluation the policy's normalised return
    reaches each of TABLE1_LEVELS (distinct passes, in order; a level never reached has no row)."""
    expert = reference_of([agg], env)
    at = {int(p["iteration"]): float(normalised(p["return_mean"], env, expert)) for p in agg["progress"]}
    passes = [p for p in agg.get("filter_passes", []) if p["predicted_t"] and p["predicted_t"][0] is not None]
    rows = [next((p for p in passes if at.get(int(p["iteration"]), -np.inf) >= f), None) for f in TABLE1_LEVELS]
    return list({id(p): p for p in rows if p is not None}.values())


def steps_rank_correlation(agg: dict, env: str) -> float:
    """Table 1, "the predicted steps grow with the demonstration's return", for one run: Spearman's rank
    correlation of t(tau) with the return over the demonstrations still in D, averaged over the Table 1 passes
    (a pass where every t(tau) is equal has none). NaN without such a pass."""
    from scipy import stats as sps

    ret = np.array(agg["traj_returns"], float)
    rhos = [sps.spearmanr(p["predicted_t"], ret[p["traj_index"]]).statistic for p in table1_passes(agg, env)
            if len(set(p["predicted_t"])) > 1]
    return float(np.mean(rhos)) if rhos else float("nan")


def steps_shrink(agg: dict, env: str) -> float:
    """Table 1, "the predicted steps shrink as the policy improves", for one run: the mean t(tau) at the first
    Table 1 pass minus at the last, over the demonstrations in D at both (positive: they shrink). NaN with fewer
    than two Table 1 passes."""
    rows = table1_passes(agg, env)
    if len(rows) < 2:
        return float("nan")
    first, last = (dict(zip(p["traj_index"], p["predicted_t"])) for p in (rows[0], rows[-1]))
    both = [i for i in first if i in last]
    return float(np.mean([first[i] for i in both]) - np.mean([last[i] for i in both]))


def per_seed_claim(values, threshold: float) -> dict:
    """A claim decided on one number per seed (NaN seeds left out): its t interval against the threshold."""
    x = np.array([v for v in values if np.isfinite(v)], float)
    if not len(x):
        return {"n": 0, "mean": float("nan"), "ci": (float("nan"),) * 2, "detectable": float("inf"),
                "verdict": verdict(0, 0, threshold, 0)}
    mean, lo, hi = t_interval(x)
    se = float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("inf")
    return {"n": len(x), "mean": mean, "ci": (lo, hi), "detectable": detectable(se, len(x) - 1),
            "verdict": verdict(lo, hi, threshold, len(x))}


def second_half(agg: dict) -> list:
    """The mean evaluation returns of a run's second half (the evaluations run_score averages)."""
    end = agg.get("window_end", agg["progress"][-1]["samples"])
    return [p["return_mean"] for p in agg["progress"] if p["samples"] >= end / 2]


SENSITIVITY_POINTS = 6  # steadier's neighbouring choices: 3^6 = 729 at most


def second_half_fractions(agg: dict) -> np.ndarray:
    """Where a run's second-half evaluations sit, as fractions of its end (its last samples, or its cut)."""
    end = agg.get("window_end", agg["progress"][-1]["samples"])
    return np.array([p["samples"] / end for p in agg["progress"] if p["samples"] >= end / 2])


def matched_points(agg: dict, fractions, shifts=None) -> list:
    """The indices into second_half(agg) of the evaluations nearest `fractions` of the run's end; `shifts` moves
    each one by that many evaluations (a neighbouring choice), or None where a shift leaves the second half or
    makes two points one."""
    at = second_half_fractions(agg)
    picks = [int(np.argmin(np.abs(at - f))) for f in fractions]
    if shifts is None:
        return picks
    picks = [i + s for i, s in zip(picks, shifts)]
    return picks if all(0 <= i < len(at) for i in picks) and len(set(picks)) == len(picks) else None


def second_half_spread(agg: dict, env: str, expert: float, fractions=None, shifts=None) -> float:
    """Fig. 7's stability of one run: the standard deviation of its normalised mean evaluation returns over the
    second half of the run; with `fractions`, of the evaluations at those fractions of the run's end (matched_points),
    so that two runs evaluated at different rates are compared at the same points of their budgets."""
    x = second_half(agg)
    if fractions is not None:
        x = [x[i] for i in matched_points(agg, fractions, shifts)]
    return float(np.std(normalised(x, env, expert)))


def steadier(runs_a: list, runs_b: list, env: str) -> dict:
    """Claim "A is more stable than B" (Fig. 7): d = mean spread of B - mean spread of A over seeds (second_half_spread),
    each run's spread over the evaluations at the same fractions of its budget: those of the run with the fewest
    second-half evaluations (a standard deviation of 3 points runs low against one of 32), every other run's nearest
    to them; with the rule of beats and its budgets. "Level" needs the interval within +-(half the smaller mean
    spread), when that is below MARGIN: a margin larger than both spreads would call any two runs level.
    "b_near_random" marks a B whose mean score is below NEAR_RANDOM: being steadier than a method that did not learn
    says little. "sensitivity": the verdicts when each matched evaluation of the more often evaluated runs moves to
    a neighbour (one before or after, every combination), {verdict: how many of those choices give it}; empty
    where no run is evaluated more often, or at more than SENSITIVITY_POINTS points (3^points choices)."""
    runs_a, runs_b, budget = comparable(runs_a, runs_b)
    if runs_a is None:
        return {"n": (0, 0), "d": float("nan"), "ci": (float("nan"),) * 2, "p": float("nan"), "spread_a": float("nan"),
                "spread_b": float("nan"), "budget": budget, "points": 0, "fractions": [], "margin": float("nan"),
                "b_near_random": False, "detectable": float("nan"), "verdict": "not comparable", "sensitivity": {}}
    expert = reference_of(runs_a, env)
    fractions = [float(f) for f in second_half_fractions(min((*runs_a, *runs_b), key=lambda r: len(second_half(r))))]
    points = len(fractions)

    def judged(shifts=None):
        moved = lambda r: shifts if len(second_half(r)) > points else None  # noqa: E731  (the sparsest stay put)
        xa = np.array([second_half_spread(r, env, expert, fractions, moved(r)) for r in runs_a])
        xb = np.array([second_half_spread(r, env, expert, fractions, moved(r)) for r in runs_b])
        margin = min(MARGIN, 0.5 * min(xa.mean(), xb.mean()))
        d, lo, hi = welch_interval(xb, xa)
        return xa, xb, margin, (d, lo, hi), difference_verdict(lo, hi, min(len(runs_a), len(runs_b)), margin)

    xa, xb, margin, (d, lo, hi), verdict_ = judged()
    sensitivity, denser = {}, [r for r in (*runs_a, *runs_b) if len(second_half(r)) > points]
    for shifts in itertools.product((-1, 0, 1), repeat=points) if denser and points <= SENSITIVITY_POINTS else ():
        if any(shifts) and all(matched_points(r, fractions, shifts) is not None for r in denser):
            v = judged(list(shifts))[-1]
            sensitivity[v] = sensitivity.get(v, 0) + 1
    b_score = float(np.mean(normalised([run_score(r) for r in runs_b], env, expert)))
    return {"n": (len(runs_a), len(runs_b)), "d": d, "ci": (lo, hi), "p": permutation_p(xb, xa),
            "spread_a": float(xa.mean()), "spread_b": float(xb.mean()), "budget": budget, "points": points,
            "fractions": fractions, "margin": margin, "b_near_random": b_score < NEAR_RANDOM,
            "detectable": detectable(*welch_se(xb, xa), margin), "verdict": verdict_, "sensitivity": sensitivity}


def sensitivity_note(c: dict) -> str:
    """Where a stability verdict depends on which evaluations are matched: how many neighbouring choices say else."""
    others = sum(c.get("sensitivity", {}).values())
    differ = {v: k for v, k in c.get("sensitivity", {}).items() if v != c["verdict"]}
    return "; ".join(f"{v} at {k} of {others} neighbouring choices" for v, k in sorted(differ.items()))


def argmax_within(argmaxes, lo: float, hi: float) -> dict:
    """Fig. 5's claims from one argmax t' per seed: "Prop. 3.3, argmax_t' Q(pi^0 | pi^k) = k" is decided as "within
    [k - 1, k + 1]", Prop. 3.4's "= 0" as "within [0, 1]" (one step: t' is an integer and the schedule's steps are
    small). Holds when the 95% t interval of the mean argmax lies inside [lo, hi], does not hold when it lies wholly
    outside, else inconclusive. Seeds that all agree give a point interval."""
    mean, a, b = t_interval(argmaxes)
    n = len(argmaxes)
    if n < MIN_SEEDS:
        v = f"inconclusive ({n} seed{'s' if n != 1 else ''} < {MIN_SEEDS})"
    else:
        v = "holds" if lo <= a and b <= hi else "does not hold" if b < lo or a > hi else "inconclusive"
    se = float(np.std(argmaxes, ddof=1) / np.sqrt(n)) if n > 1 else float("inf")
    return {"n": n, "mean": mean, "ci": (a, b), "verdict": v, "detectable": detectable(se, n - 1)}  # steps past a bound


def pair_scores(runs_a: list, runs_b: list, env: str) -> tuple:
    """(A's normalised scores, B's, budget text) on one task at the samples both ran (comparable); (None, None,
    reason) where they cannot be compared."""
    runs_a, runs_b, budget = comparable(runs_a, runs_b) if "summary" in runs_a[0] else (runs_a, runs_b, "")
    if runs_a is None:
        return None, None, budget
    expert = reference_of(runs_a, env)
    return (normalised([run_score(r) for r in runs_a], env, expert),
            normalised([run_score(r) for r in runs_b], env, expert), budget)


def beats(runs_a: list, runs_b: list, env: str) -> dict:
    """Claim "A beats B" on one task: the difference of the mean normalised second-half scores at equal budgets."""
    xa, xb, budget = pair_scores(runs_a, runs_b, env)
    if xa is None:
        return {"n": (0, 0), "d": float("nan"), "ci": (float("nan"),) * 2, "p": float("nan"), "mean_a": float("nan"),
                "mean_b": float("nan"), "budget": budget, "detectable": float("nan"), "verdict": "not comparable"}
    d, lo, hi = welch_interval(xa, xb)
    n = min(len(xa), len(xb))
    return {"n": (len(xa), len(xb)), "d": d, "ci": (lo, hi), "p": permutation_p(xa, xb),
            "mean_a": float(xa.mean()), "mean_b": float(xb.mean()), "budget": budget,
            "detectable": detectable(*welch_se(xa, xb), MARGIN), "verdict": difference_verdict(lo, hi, n)}


def beats_over_tasks(scores_a: dict, scores_b: dict) -> dict:
    """"A beats B over tasks": {task: normalised scores of A's seeds} and the same for B. The population is tasks
    like these: d is the mean over tasks of the per-task differences, its interval the t interval over those
    differences (n_tasks - 1 degrees of freedom), which carries both the seeds' noise and how much tasks differ;
    with six tasks it keeps the per-task rule's 2.5% false "holds" per direction (a test simulates it), where a
    bootstrap over six tasks ran near 5%. Per-task verdicts are listed; a task whose verdict goes the other way than
    the aggregate's makes the claim "mixed"."""
    tasks = sorted(scores_a)
    per_task = {e: difference_verdict(*welch_interval(scores_a[e], scores_b[e])[1:],
                                      min(len(scores_a[e]), len(scores_b[e]))) for e in tasks}
    diffs = np.array([np.mean(scores_a[e]) - np.mean(scores_b[e]) for e in tasks])
    d, lo, hi = t_interval(diffs)
    n = min(min(len(scores_a[e]), len(scores_b[e])) for e in tasks)
    overall = difference_verdict(lo, hi, n)
    wins = sum(v == "holds" for v in per_task.values()), sum(v == "does not hold" for v in per_task.values())
    if (overall == "holds" and wins[1]) or (overall == "does not hold" and wins[0]) or (wins[0] and wins[1]):
        overall = "mixed"
    se = float(diffs.std(ddof=1) / np.sqrt(len(tasks))) if len(tasks) > 1 else float("inf")
    return {"d": d, "ci": (lo, hi), "per_task": per_task, "wins": wins, "n_tasks": len(tasks), "verdict": overall,
            "detectable": detectable(se, len(tasks) - 1, MARGIN)}


def error_rates(n_seeds: int, sims: int = 4000, spread: float = 0.05, seed: int = 0) -> dict:
    """How often the rule calls two identical methods different: both methods' seeds are drawn from one normal
    distribution (std `spread` of the expert-random gap; the rule's worst case is a spread much wider than MARGIN).
    Returns the shares of false "holds" and false "does not hold"."""
    rng = np.random.default_rng(seed)
    a, b = rng.normal(0.8, spread, (sims, 2, n_seeds)).transpose(1, 0, 2)  # the draws of sims pairs (a, b) in turn
    verdicts = [difference_verdict(lo, hi, n_seeds) for lo, hi in zip(*welch_interval(a, b)[1:])]
    holds, against = verdicts.count("holds"), verdicts.count("does not hold")
    return {"n_seeds": n_seeds, "sims": sims, "spread": spread,
            "false_holds": holds / sims, "false_does_not_hold": against / sims}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", nargs="+", default=["Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "Ant-v4", "Humanoid-v4",
                                                 "Reacher-v4"])
    ap.add_argument("--reference", nargs="*", default=None, help="also the experts' references (Ant: 100 episodes) of these "
                    "tasks (all of --env when given without a task)")
    a = ap.parse_args(argv)
    for env in a.env:
        print(f"{env}: random policy {random_return(env):.1f}")
    for env in (a.env if a.reference == [] else a.reference or []):
        print(f"{env}: expert reference {expert_reference(env):.1f} over {reference_episodes(env)} episodes")


if __name__ == "__main__":
    main()
