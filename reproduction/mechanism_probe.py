"""Why the self-motivated filter ranks real policies against their quality: the four hypotheses of the mixture study
(results/mixtures/PREREGISTRATION.md), measured at every filter pass of a replayed SMILE run.

    python -m reproduction.mechanism_probe --env HalfCheetah-v4 --dataset data/HalfCheetah-v4/checkpoints.npz --iterations 25000
    python -m reproduction.mechanism_probe --judge          # the pre-registered verdicts over every probe written

At each pass (the EMA models the pass used, D as the paper's filter leaves it), per trajectory tau in D:
  t_tau         the paper's t(tau): the argmax of the mean Q curve (Sec. 3.3)
  t_cont        the same curve's peak between the integer steps (a parabola through the argmax and its neighbours)
  resolved      (1/|tau|) sum_i [Q_t(tau) - Q_runner-up] over its standard error (batch means of 25 steps): is the
                argmax more than noise? (a) resolution
  decide_z      the filter's own decision, best Q at t' <= threshold minus best Q at t' > threshold, over its
                standard error: > 0 drops tau (Alg. 2), and |decide_z| < 2 is a decision the data do not make
  dist_bc       mean ||a - a_BC(s)||^2 to a BC policy trained on all of the data: (b) distance, not direction
  saturation    share of tau's action entries with |a| > 0.99 (data alone): (c) saturation
  fit           eps_theta's Eq. 8 loss on tau's samples (fixed draws): (d) how hard tau is to fit
Returns and checkpoint ids only score the probe; nothing here changes SMILE. Writes results/mixtures/probe/<name>.json."""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from scipy import stats as sstats

import smile
from plumbing import record
from plumbing.record import ROOT
from reproduction.replay import prepare, probe_args

BLOCK, Z = 25, 2.0  # batch means over 25 consecutive steps; |z| >= 2 counts as decided
BC_ITERATIONS, BC_BATCH = 5000, 256
OUT = ROOT / "results" / "mixtures"


def block_se(x: torch.Tensor, tid: torch.Tensor, n_traj: int) -> tuple:
    """Per trajectory: the mean of x over its samples and the standard error of that mean by batch means (blocks of
    BLOCK consecutive samples; the samples of a trajectory are consecutive rows). (n_traj,), (n_traj,)."""
    mean, se = torch.full((n_traj,), float("nan"), dtype=torch.float64), torch.full((n_traj,), float("nan"),
                                                                                     dtype=torch.float64)
    for k in torch.unique(tid).tolist():
        v = x[tid == k].double()
        nb = len(v) // BLOCK
        means = v[: nb * BLOCK].reshape(nb, BLOCK).mean(1) if nb >= 2 else v
        mean[k], se[k] = v.mean(), means.std() / np.sqrt(len(means))
    return mean, se


def continuous_peak(Q_traj: torch.Tensor) -> torch.Tensor:
    """The peak of each mean Q curve between integer steps: the vertex of the parabola through the argmax and its
    two neighbours (the argmax itself at either end)."""
    k = Q_traj.argmax(1)
    inner = (k > 0) & (k < Q_traj.shape[1] - 1)
    kk = k.clamp(1, Q_traj.shape[1] - 2)
    left, mid, right = (Q_traj.gather(1, (kk + d)[:, None]).squeeze(1) for d in (-1, 0, 1))
    curv = left - 2 * mid + right
    shift = torch.where(curv < 0, 0.5 * (left - right) / curv.where(curv < 0, torch.ones_like(curv)), 0.0)
    return k.double() + torch.where(inner, shift.clamp(-0.5, 0.5), 0.0).double()


def train_bc(obs, act, seed: int) -> torch.nn.Module:
    """A BC policy on all of the data (smile.Policy, MSE), with its own generator: SMILE's draws are not touched."""
    with torch.random.fork_rng():
        torch.manual_seed(seed + 1)
        bc = smile.Policy(obs.shape[1], act.shape[1], 128, (obs.mean(0), obs.std(0) + 1e-3))
    opt, gen = torch.optim.Adam(bc.parameters(), lr=1e-3), torch.Generator().manual_seed(seed + 1)
    for _ in range(BC_ITERATIONS):
        idx = torch.randint(len(obs), (BC_BATCH,), generator=gen)
        loss = (bc(obs[idx]) - act[idx]).pow(2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return bc.requires_grad_(False)


def take_apart(state, obs_all, act_all, traj_id, before: list, args, bc) -> dict:
    """The mechanism measures of every trajectory in `before` (D at the pass)."""
    with torch.no_grad():
        rows = torch.zeros(len(state.kept_traj), dtype=torch.bool)
        rows[before] = True
        rows = rows[traj_id]
        obs, act, tid, n_traj = obs_all[rows], act_all[rows], traj_id[rows], len(state.kept_traj)
        act_pi = smile.acting_policy(state, args.naive_reverse)(obs)
        Q = smile.conditioned_q(state.ema_denoiser, obs, act, act_pi, state.sigmas)  # Eq. 13, (n, T+1)
        t_tau = smile.predicted_steps(Q, tid, n_traj, args.t0_candidate)
        count = torch.bincount(tid, minlength=n_traj).clamp(min=1)[:, None]
        Q_traj = torch.zeros(n_traj, Q.shape[1]).index_add_(0, tid, Q) / count
        runner_up = Q_traj.scatter(1, t_tau[:, None], -float("inf")).argmax(1)
        gap = Q.gather(1, t_tau[tid][:, None]).squeeze(1) - Q.gather(1, runner_up[tid][:, None]).squeeze(1)
        gap_mean, gap_se = block_se(gap, tid, n_traj)
        thr = args.filter_threshold
        low, high = Q_traj[:, : thr + 1].argmax(1), Q_traj[:, thr + 1:].argmax(1) + thr + 1
        decide = Q.gather(1, low[tid][:, None]).squeeze(1) - Q.gather(1, high[tid][:, None]).squeeze(1)
        dec_mean, dec_se = block_se(decide, tid, n_traj)
        gen = torch.Generator().manual_seed(args.seed + 7)
        t, eps = smile.draw_t_eps(len(obs), act.shape[1], args.T, gen, obs.device)
        act_t = smile.q_sample(act, state.sigmas[t, None], eps)
        fit = (eps - state.ema_denoiser(obs, act_t, t)).abs().mean(-1)
        per = lambda x: (torch.zeros(n_traj, dtype=torch.float64).index_add_(0, tid, x.double()) / count[:, 0]).numpy()  # noqa: E731
    out = {"t_tau": t_tau.numpy(), "t_cont": continuous_peak(Q_traj).numpy(),
           "resolved": (gap_mean / gap_se.clamp(min=1e-12)).numpy(), "decide_z": (dec_mean / dec_se.clamp(min=1e-12)).numpy(),
           "dist_bc": per((act - bc(obs)).pow(2).sum(-1)), "fit": per(fit), "policy_gap": -Q_traj[:, 0].numpy()}
    return {k: [round(float(v), 5) for v in np.asarray(x)[before]] for k, x in out.items()} | {"traj_index": before}


def replay(args, until: int) -> tuple:
    """Train SMILE as smile.py would up to `until` iterations and take every filter pass apart on the way."""
    from tqdm import tqdm

    _, data, _, state, (obs_all, act_all, traj_id) = prepare(args)
    bc = train_bc(obs_all, act_all, args.seed)
    passes, bar = [], tqdm(total=until, desc=f"probing SMILE's filter on {args.env}", unit="it", mininterval=5)

    def save(state):  # after the filter pass of an evaluated iteration: the pass's models are unchanged
        new = [row for row in state.filter_log if row[0] == state.iteration]
        if new and (not passes or passes[-1]["iteration"] != state.iteration):
            p = take_apart(state, obs_all, act_all, traj_id, [row[1] for row in new], args, bc)
            if p["t_tau"] != [float(row[2]) for row in new]:
                raise RuntimeError(f"pass {state.iteration}: the probe's t(tau) differ from the filter's own")
            passes.append({"iteration": state.iteration, "kept": [row[3] for row in new], **p})

    args.eval_every, args.iterations = args.filter_every, until
    smile.train(args, state, obs_all, act_all, traj_id, smile.Hooks(save=save, tick=lambda: bar.update(1)))
    bar.close()
    return data, passes


def saturation(data: dict) -> np.ndarray:
    ends = np.cumsum(data["traj_lengths"])
    sat = np.abs(np.asarray(data["actions"])) > 0.99
    return np.array([sat[e - n:e].mean() for e, n in zip(ends, data["traj_lengths"])])


# --- The pre-registered verdicts -------------------------------------------------------------------
def rho(x, y) -> float:
    x, y = np.asarray(x, float), np.asarray(y, float)
    return float(sstats.spearmanr(x, y).statistic) if len(set(x)) > 1 and len(set(y)) > 1 else float("nan")


def per_pass(probe: dict) -> list:
    """Per pass: the numbers the hypotheses are judged on (results/mixtures/PREREGISTRATION.md)."""
    ret, sat, ck = (np.asarray(probe["trajectories"][k], float) for k in ("return", "saturation", "checkpoint"))
    best = ck == ck.max()
    rows = []
    for p in probe["passes"]:
        i = np.asarray(p["traj_index"])
        t, dz = np.asarray(p["t_tau"]), np.asarray(p["decide_z"])
        drop_paper, drop_guard = dz > 0, dz >= Z
        below = ret[i] < np.median(ret[i])
        rows.append({
            "iteration": p["iteration"], "n": len(i),
            "tie_share": float(np.mean(t == np.bincount(t.astype(int)).argmax())),
            "unresolved_share": float(np.mean(np.asarray(p["resolved"]) < Z)),
            "undecided_share": float(np.mean(np.abs(dz) < Z)),
            "rho_t_return": rho(t, ret[i]), "rho_tcont_return": rho(p["t_cont"], ret[i]),
            "rho_t_distbc": rho(t, p["dist_bc"]), "rho_t_saturation": rho(t, sat[i]),
            "rho_saturation_return": rho(sat[i], ret[i]), "rho_t_fit": rho(t, p["fit"]),
            **{f"{name}_drops": int(d.sum()) for name, d in (("paper", drop_paper), ("guard", drop_guard))},
            **{f"{name}_drops_below_median": int((d & below).sum()) for name, d in (("paper", drop_paper), ("guard", drop_guard))},
            **{f"{name}_drops_best": int((d & best[i]).sum()) for name, d in (("paper", drop_paper), ("guard", drop_guard))},
            "paper_drops_undecided": int((drop_paper & (np.abs(dz) < Z)).sum()),
        })
    return rows


def most(values, test) -> bool:
    """A prediction holds on a probe when it holds at more than half of its passes with a defined value."""
    v = [x for x in values if np.isfinite(x)]
    return bool(v) and sum(map(test, v)) > len(v) / 2


def late_pooled(rows: list, num: str, den: str, start: int = 10000) -> float:
    """sum(num) / sum(den) over the passes from `start` on (NaN where den sums to 0)."""
    n, d = (sum(r[k] for r in rows if r["iteration"] >= start) for k in (num, den))
    return n / d if d else float("nan")


def judge(probes: list) -> dict:
    """The pre-registered predictions on each probe (results/mixtures/PREREGISTRATION.md). A prediction on a share of
    the late drops is not applicable (None) where the paper's rule drops nothing late."""
    out = {}
    for probe in probes:
        rows = per_pass(probe)
        col = lambda k: [r[k] for r in rows]  # noqa: E731
        undecided = late_pooled(rows, "paper_drops_undecided", "paper_drops")
        out[probe["name"]] = {
            "a": {"most late drops are undecided": None if np.isnan(undecided) else bool(undecided > 0.5),
                  "the guard keeps the best and halves the late drops": bool(
                      sum(r["guard_drops_best"] for r in rows) == 0
                      and 2 * sum(r["guard_drops"] for r in rows if r["iteration"] >= 10000)
                      <= sum(r["paper_drops"] for r in rows if r["iteration"] >= 10000)),
                  "a finer t(tau) does not rank by return": most(col("rho_tcont_return"), lambda x: x < 0.3)},
            "b": {"t falls with the distance to BC": most(col("rho_t_distbc"), lambda x: x <= -0.3),
                  "more than with return": most([abs(d) - abs(r) for d, r in zip(col("rho_t_distbc"),
                                                                                 col("rho_t_return"))], lambda x: x > 0)},
            "c": {"better checkpoints saturate more": most(col("rho_saturation_return"), lambda x: x >= 0.3),
                  "t falls with saturation": most(col("rho_t_saturation"), lambda x: x <= -0.3)},
            "d": {"t falls with the fit loss": most(col("rho_t_fit"), lambda x: x <= -0.3)},
            "late_drops_undecided": undecided, "rows": rows}
    return out


def hypothesis_verdict(verdicts: dict, h: str, names: list) -> str:
    """Holds when every applicable prediction holds on every probe; does not hold when one fails."""
    cells = [v for n in names for v in verdicts[n][h].values() if v is not None]
    return "holds" if cells and all(cells) else "does not hold"


def write_judgement(verdicts: dict, path: Path):
    names = sorted(verdicts)
    lines = ["# Mixture study: the mechanism probe's verdicts", "",
             "Rendered by `python -m reproduction.mechanism_probe --judge` from results/mixtures/probe/*.json, by the "
             "rule and predictions of [PREREGISTRATION.md](PREREGISTRATION.md): a per-pass prediction holds on a probe "
             "when it holds at more than half of the probe's passes; a prediction on the late drops (passes from 10000 "
             "on, pooled) is n/a where the paper's rule drops nothing late; a hypothesis holds when every applicable "
             "prediction holds on every probe.", "",
             "| hypothesis | prediction | " + " | ".join(names) + " | verdict |", "|---|---|" + "---|" * (len(names) + 1)]
    for h in "abcd":
        for j, pred in enumerate(verdicts[names[0]][h]):
            cells = ["n/a" if verdicts[n][h][pred] is None else "holds" if verdicts[n][h][pred] else "fails"
                     for n in names]
            lines.append(f"| {h if j == 0 else ''} | {pred} | " + " | ".join(cells) + " | "
                         + (hypothesis_verdict(verdicts, h, names) if j == 0 else "") + " |")
    lines += ["", "Share of the paper's late drops (passes from 10000 on) whose decision lies within its own noise "
              "(|decide_z| < 2): " + ", ".join(f"{n} {verdicts[n]['late_drops_undecided']:.2f}" for n in names) + ".",
              "", "Per pass (Spearman's rho over the trajectories in D; shares of D; drops by the paper's rule, "
              "decide_z > 0, and by the confidence guard, decide_z >= 2):", ""]
    keys = ["iteration", "n", "tie_share", "unresolved_share", "undecided_share", "rho_t_return", "rho_tcont_return",
            "rho_t_distbc", "rho_t_saturation", "rho_saturation_return", "rho_t_fit", "paper_drops",
            "paper_drops_undecided", "paper_drops_below_median", "paper_drops_best", "guard_drops",
            "guard_drops_below_median", "guard_drops_best"]
    for n in names:
        lines += [f"### {n}", "", "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
        for r in verdicts[n]["rows"]:
            lines.append("| " + " | ".join(f"{r[k]:+.2f}" if k.startswith("rho") else f"{r[k]:.2f}" if "share" in k
                                           else str(r[k]) for k in keys) + " |")
        lines.append("")
    record.write_text(path, "\n".join(lines))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog="Any other flag goes to smile.py's "
                                 "own parser (e.g. --seed, --env, --dataset, --iterations).")
    ap.add_argument("--name", help="file name under results/mixtures/probe/ (default: <env>_<data set>_seed<k>)")
    ap.add_argument("--judge", action="store_true", help="write results/mixtures/mechanism.md from the probes written")
    ap.add_argument("--root", type=Path, default=ROOT, help="results/ under this folder (default: the repository)")
    a, rest = ap.parse_known_args(argv)
    out = a.root / "results" / "mixtures"
    if a.judge:
        probes = [json.loads(p.read_text()) | {"name": p.stem} for p in sorted((out / "probe").glob("*.json"))]
        if not probes:
            ap.error(f"no probe in {record.repo_path(out / 'probe')}: run one first")
        verdicts = judge(probes)
        write_judgement(verdicts, out / "mechanism.md")
        print(f"wrote {record.repo_path(out / 'mechanism.md')} from {len(probes)} probe(s)", file=sys.stderr)
        return verdicts
    args, until, commit = probe_args(ap, rest)
    data, passes = replay(args, until)
    if not passes:
        ap.error(f"no filter pass before iteration {until} (one every --filter-every {args.filter_every})")
    if "traj_checkpoint" not in data:
        ap.error("the probe scores the filter against checkpoints: the data set has no traj_checkpoint")
    result = {"command": " ".join(["python -m reproduction.mechanism_probe"] + record.recorded_argv(rest)),
              "seed": args.seed, "git_commit": commit, "dataset": record.repo_path(args.dataset),
              "dataset_sha256": record.dataset_sha256(args.dataset), "iterations": until,
              "threshold": args.filter_threshold,
              "trajectories": {"return": np.round(np.asarray(data["traj_returns"], float), 3).tolist(),
                               "checkpoint": np.asarray(data["traj_checkpoint"]).tolist(),
                               "saturation": np.round(saturation(data), 5).tolist()},
              "passes": passes}
    name = a.name or f"{args.env}_{Path(str(args.dataset)).stem}_seed{args.seed}"
    (out / "probe").mkdir(parents=True, exist_ok=True)
    record.write_text(out / "probe" / f"{name}.json", smile.strict_json(result) + "\n")
    print(f"wrote {record.repo_path(out / 'probe' / name)}.json", file=sys.stderr)
    return result


if __name__ == "__main__":
    main()
