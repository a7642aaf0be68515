"""Why the self-motivated filter keeps or drops a demonstration: Alg. 2's own numbers at every pass, by group.

    python -m reproduction.filter_probe --env HalfCheetah-v4 --dataset data/HalfCheetah-v4/checkpoints.npz --iterations 25000
    python -m reproduction.filter_probe --env Reacher-v4 --iterations 62500      # the noise grid, by noise level

It replays `python smile.py` with the same flags in this process (same seed, hence the same numbers; `--compare-to
RUN` checks every pass's t(tau) against that run's filter.csv), without the evaluations, and at each filter pass
takes apart the score of every trajectory still in D (the EMA models the pass used):
  Q curve         (1/|tau|) sum_i Q_t'(a_i | a^pi, s_i) for t' = 0..T (Eq. 13); t(tau) is its argmax (Sec. 3.3)
  policy gap      mean ||a - a^pi(s)||^2, the t' = 0 term: how far the demonstration lies from the policy
  gain            Q_t(tau) - Q_0: how much closer eps_theta's one-shot estimate from a^pi lands than a^pi itself
  toward          mean cos(a_hat_0(a^pi, T) - a^pi, a - a^pi): does eps_theta move the policy's action toward
                  the demonstrated one (1) or away (-1)
and once, from the data alone, where each trajectory lies among the others:
  own region      the share of a state's 10 nearest states (standardised observations, other trajectories only)
                  that come from the trajectory's own group: 1 = a part of the state space the group has to itself
  action spread   the mean squared distance from the action to those neighbours' actions: how different the
                  actions are that the data hold around the state (what eps_theta must learn there)
Groups are the data set's checkpoints (traj_checkpoint), else its noise levels (traj_noise). Writes
results/filter_probe/<name>.json and .md, and figures/filter_probe/<name>.png. Nothing here changes SMILE."""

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

K_NEIGHBOURS, STATES_PER_TRAJ = 10, 50


def groups_of(data: dict) -> tuple:
    """(group of each trajectory, what the groups are): checkpoints where the data set has them, else noise levels."""
    ck = data.get("traj_checkpoint")
    if ck is not None and np.all(np.isfinite(np.asarray(ck, float))):
        return np.asarray(ck, float), "checkpoint"
    noise = data.get("traj_noise")
    if noise is not None and np.all(np.isfinite(np.asarray(noise, float))):
        return np.asarray(noise, float), "noise level"
    raise SystemExit("the data set labels its trajectories with neither traj_checkpoint nor traj_noise: nothing to group by")


def neighbourhood(obs: np.ndarray, act: np.ndarray, lengths: np.ndarray, group: np.ndarray, seed: int = 0) -> dict:
    """Own region and action spread per trajectory (the means over STATES_PER_TRAJ of its states, drawn at random)."""
    traj = np.repeat(np.arange(len(lengths)), lengths)
    o = torch.as_tensor((obs - obs.mean(0)) / (obs.std(0) + 1e-3))
    a, tr = torch.as_tensor(act), torch.as_tensor(traj)
    rng = np.random.default_rng(seed)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    own, spread = np.zeros(len(lengths)), np.zeros(len(lengths))
    for k in range(len(lengths)):
        rows = starts[k] + rng.choice(lengths[k], min(STATES_PER_TRAJ, lengths[k]), replace=False)
        d = torch.cdist(o[rows], o)  # (m, N)
        d[:, tr == k] = float("inf")  # other trajectories only
        nn_idx = d.topk(K_NEIGHBOURS, largest=False).indices  # (m, K)
        own[k] = float((torch.as_tensor(group)[tr[nn_idx]] == group[k]).double().mean())
        spread[k] = float((a[nn_idx] - a[rows, None]).pow(2).sum(-1).mean())
    return {"own_region": own, "action_spread": spread}


def take_apart(state, obs_all, act_all, traj_id, before: list, args) -> dict:
    """The pass's score of every trajectory in `before` (D at the pass), from the EMA models the pass used."""
    with torch.no_grad():
        rows = state.kept_traj.new_zeros(len(state.kept_traj))
        rows[before] = True
        rows = rows[traj_id]
        obs, act, tid = obs_all[rows], act_all[rows], traj_id[rows]
        act_pi = smile.acting_policy(state, args.naive_reverse)(obs)  # a^pi(s), as Alg. 2 uses it
        Q = smile.conditioned_q(state.ema_denoiser, obs, act, act_pi, state.sigmas)  # Eq. 13, (n, T+1)
        n_traj = len(state.kept_traj)
        t_tau = smile.predicted_steps(Q, tid, n_traj, args.t0_candidate)  # Sec. 3.3
        count = torch.bincount(tid, minlength=n_traj).clamp(min=1)
        Q_traj = torch.zeros(n_traj, Q.shape[1]).index_add_(0, tid, Q) / count[:, None]
        T = torch.full((len(obs),), args.T, dtype=torch.long)
        shift = smile.one_shot_estimate(state.ema_denoiser, obs, act_pi, T, state.sigmas) - act_pi
        toward = torch.nn.functional.cosine_similarity(shift, act - act_pi, dim=-1)
        above = (Q.argmax(1) > args.filter_threshold).double()  # each sample's own argmax, against the threshold
        per = lambda x: (torch.zeros(n_traj, dtype=torch.float64).index_add_(0, tid, x.double()) / count).numpy()  # noqa: E731
    gain = Q_traj.gather(1, t_tau[:, None]).squeeze(1) - Q_traj[:, 0]
    return {k: [round(float(v), 5) for v in np.asarray(x)[before]] for k, x in {
        "t_tau": t_tau.numpy(), "policy_gap": -Q_traj[:, 0].numpy(), "gain": gain.numpy(),
        "toward": per(toward), "samples_above": per(above)}.items()} | {
        "traj_index": before, "Q_curve": Q_traj[before].numpy().round(5).tolist()}


def replay(args, until: int) -> tuple:
    """Train SMILE as smile.py would up to `until` iterations and take every filter pass apart on the way."""
    from tqdm import tqdm

    _, data, _, state, (obs_all, act_all, traj_id) = prepare(args)
    passes, bar = [], tqdm(total=until, desc=f"replaying SMILE on {args.env}", unit="it", mininterval=2)

    def save(state):  # called after the filter pass of an evaluated iteration: the pass's models are unchanged
        new = [row for row in state.filter_log if row[0] == state.iteration]
        if new and (not passes or passes[-1]["iteration"] != state.iteration):
            p = take_apart(state, obs_all, act_all, traj_id, [row[1] for row in new], args)
            if p["t_tau"] != [float(row[2]) for row in new]:
                raise RuntimeError(f"pass {state.iteration}: the probe's t(tau) differ from the filter's own")
            passes.append({"iteration": state.iteration, "kept": [row[3] for row in new], **p})

    args.eval_every = args.filter_every  # save() runs after each pass; the evaluation itself is off (NaN)
    args.iterations = until
    smile.train(args, state, obs_all, act_all, traj_id, smile.Hooks(save=save, tick=lambda: bar.update(1)))
    bar.close()
    return data, passes


def compare(passes: list, run: Path) -> int:
    """How many (pass, trajectory) rows agree with RUN/filter.csv; exits if one does not."""
    import csv

    with open(run / "filter.csv") as f:
        logged = {(int(r["iteration"]), int(r["traj_index"])): int(r["predicted_t"]) for r in csv.DictReader(f)}
    n = 0
    for p in passes:
        for k, t in zip(p["traj_index"], p["t_tau"]):
            if (p["iteration"], k) in logged:
                if logged[p["iteration"], k] != int(t):
                    raise SystemExit(f"{run}: pass {p['iteration']}, trajectory {k}: filter.csv says "
                                     f"{logged[p['iteration'], k]}, the replay {int(t)}: not the same run")
                n += 1
    return n


def correlations(passes: list, traj: dict) -> list:
    """Per pass, Spearman's rho over the trajectories in D between t(tau) and each candidate explanation."""
    out = []
    for p in passes:
        idx, t = p["traj_index"], p["t_tau"]
        row = {"iteration": p["iteration"], "n": len(idx)}
        for name, x in [("return", traj["return"][idx]), ("own_region", traj["own_region"][idx]),
                        ("action_spread", traj["action_spread"][idx]), ("policy_gap", p["policy_gap"])]:
            rho = sstats.spearmanr(t, x) if len(set(t)) > 1 else None
            row[name] = float(rho.statistic) if rho else float("nan")
            row[f"{name}_p"] = float(rho.pvalue) if rho else float("nan")
        out.append(row)
    return out


def by_group(passes: list, traj: dict, group: np.ndarray) -> list:
    """Per group (weakest first): its mean return, where it lies, and at each pass its share of trajectories kept,
    mean t(tau), policy gap and toward."""
    rows = []
    for g in sorted(set(group), key=lambda g: traj["return"][group == g].mean()):
        members = set(np.flatnonzero(group == g).tolist())
        row = {"group": g, "trajectories": len(members), "return": float(traj["return"][group == g].mean()),
               "own_region": float(traj["own_region"][group == g].mean()),
               "action_spread": float(traj["action_spread"][group == g].mean()), "passes": []}
        for p in passes:
            at = [i for i, k in enumerate(p["traj_index"]) if k in members]
            mean = lambda key: float(np.mean([p[key][i] for i in at])) if at else None  # noqa: E731
            row["passes"].append({"iteration": p["iteration"], "in_D": len(at),
                                  "kept": int(sum(p["kept"][i] for i in at)), "t_tau": mean("t_tau"),
                                  "policy_gap": mean("policy_gap"), "toward": mean("toward"),
                                  "Q_curve": (np.mean([p["Q_curve"][i] for i in at], 0) - np.mean(
                                      [p["Q_curve"][i][0] for i in at])).round(5).tolist() if at else None})
        rows.append(row)
    return rows


def critical_pass(groups: list) -> int:
    """The first pass that drops a trajectory of the best group (else the last pass): where the filter goes wrong."""
    best = groups[-1]["passes"]
    return next((i for i, p in enumerate(best) if p["kept"] < p["in_D"]), len(best) - 1)


def inverted_pass(correlations: list) -> int:
    """The pass where t(tau) ranks the trajectories most against their return (lowest Spearman rho)."""
    rho = [r["return"] if np.isfinite(r["return"]) else np.inf for r in correlations]
    return int(np.argmin(rho))


def pass_table(result: dict, i: int, why: str) -> list:
    kind = result["grouped_by"]
    lines = ["", f"## At pass {result['passes'][i]['iteration']} ({why})", "",
             f"| {kind} | in D | kept | mean t(tau) | policy gap | toward | Q_t' - Q_0, t' = 0..T |",
             "|---|---|---|---|---|---|---|"]
    for row in result["groups"]:
        p = row["passes"][i]
        if p["in_D"]:
            lines.append(f"| {row['group']:g} | {p['in_D']} | {p['kept']} | {p['t_tau']:.2f} | {p['policy_gap']:.4f} | "
                         f"{p['toward']:+.2f} | " + " ".join(f"{q:+.3f}" for q in p["Q_curve"]) + " |")
    return lines


def write_report(result: dict, out_md: Path):
    g, c, v = result["groups"], result["critical_pass"], result["inverted_pass"]
    kind = result["grouped_by"]
    passes = [p["iteration"] for p in result["passes"]]
    lines = [f"# Filter probe: {result['command']}", "",
             f"seed {result['seed']}, commit {result['git_commit']}, data {result['dataset']} "
             f"(SHA-256 {result['dataset_sha256'][:12]}...), {len(passes)} passes to iteration "
             f"{result['iterations']}" + (f"; t(tau) checked against {result['compared_to']}: {result['rows_compared']} "
                                          f"rows equal" if result.get("compared_to") else ""), "",
             "policy gap: mean ||a - a^pi(s)||^2; toward: mean cosine between eps_theta's one-shot correction of a^pi "
             "(t' = T) and a - a^pi; own region and action spread: see `python -m reproduction.filter_probe --help`.",
             "", f"## Per {kind} (weakest first): trajectories kept after each pass", "",
             f"| {kind} | return | own region | action spread | " + " | ".join(map(str, passes)) + " |",
             "|---|---|---|---|" + "---|" * len(passes)]
    for row in g:
        lines.append(f"| {row['group']:g} | {row['return']:.1f} | {row['own_region']:.2f} | {row['action_spread']:.3f} | "
                     + " | ".join(f"{p['kept']}/{p['in_D']}" for p in row["passes"]) + " |")
    lines += ["", f"## Mean t(tau) per {kind} at each pass (threshold {result['threshold']}: dropped at or below)", "",
              f"| {kind} | " + " | ".join(map(str, passes)) + " |", "|---|" + "---|" * len(passes)]
    for row in g:
        lines.append(f"| {row['group']:g} | " + " | ".join("" if p["t_tau"] is None else f"{p['t_tau']:.2f}"
                                                           for p in row["passes"]) + " |")
    best = g[-1]["passes"][c]
    lines += pass_table(result, v, "where t(tau) ranks the trajectories most against their return")
    lines += pass_table(result, c, f"the first that drops a trajectory of the best {kind}" if best["kept"] < best["in_D"]
                        else f"the last; no pass dropped a trajectory of the best {kind}")
    lines += ["", "## Spearman's rho of t(tau) with each candidate over the trajectories in D (its p-value)", "",
              "| pass | n | return | own region | action spread | policy gap |", "|---|---|---|---|---|---|"]
    for r in result["correlations"]:
        lines.append(f"| {r['iteration']} | {r['n']} | " + " | ".join(
            f"{r[k]:+.2f} ({r[k + '_p']:.2g})" for k in ("return", "own_region", "action_spread", "policy_gap")) + " |")
    out_md.write_text("\n".join(lines) + "\n")


def plot(result: dict, path: Path):
    """Share kept per group and pass; mean t(tau) per group over the passes; the Q curves and where eps_theta points
    at the pass that ranks most against return."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g, v, kind = result["groups"], result["inverted_pass"], result["grouped_by"]
    its = [p["iteration"] for p in result["passes"]]
    colour = lambda i: plt.get_cmap("coolwarm")(i / max(1, len(g) - 1))  # noqa: E731  weakest blue, best red
    fig, ax = plt.subplots(1, 4, figsize=(19, 4.2))
    share = np.array([[p["kept"] / row["trajectories"] for p in row["passes"]] for row in g])
    im = ax[0].imshow(share, aspect="auto", cmap="viridis", vmin=0, vmax=1, origin="lower")
    ax[0].set_yticks(range(len(g)), [f"{row['return']:.0f}" for row in g])
    ax[0].set_xticks(range(len(its)), [f"{i / 1000:g}k" for i in its], rotation=90)
    ax[0].set(xlabel="filter pass (iteration)", ylabel=f"{kind} (mean return)", title="share of its trajectories kept")
    fig.colorbar(im, ax=ax[0])
    for i, row in enumerate(g):
        ax[1].plot(its, [p["t_tau"] if p["t_tau"] is not None else np.nan for p in row["passes"]], ".-",
                   color=colour(i), label=f"{row['return']:.0f}")
        q = row["passes"][v]["Q_curve"]
        if q is not None:
            ax[2].plot(range(len(q)), q, color=colour(i))
    ax[1].axhline(result["threshold"], color="k", ls=":", lw=1)
    ax[1].set_xticks(its, [f"{i / 1000:g}k" for i in its], rotation=90)
    ax[1].set(xlabel="filter pass (iteration)", ylabel="mean t(tau) of the kept", title=f"t(tau) by {kind} (dropped at the line)")
    ax[1].legend(fontsize=6, title="return", title_fontsize=7)
    ax[2].axvline(result["threshold"], color="k", ls=":", lw=1)
    ax[2].set(xlabel="t'", ylabel="mean Q_t' - Q_0 (Eq. 13)", title=f"Q curves at pass {its[v]}")
    p = result["passes"][v]
    ret = np.asarray(result["trajectories"]["return"])[p["traj_index"]]
    kept = np.asarray(p["kept"], bool)
    for mask, marker, label in [(kept, "o", "kept"), (~kept, "x", "dropped")]:
        sc = ax[3].scatter(np.asarray(p["toward"])[mask], np.asarray(p["policy_gap"])[mask], c=ret[mask], cmap="coolwarm",
                           vmin=ret.min(), vmax=ret.max(), marker=marker, s=18, label=label)
    ax[3].set(xlabel="toward: cos(eps_theta's correction of a^pi, a - a^pi)", ylabel="policy gap ||a - a^pi||^2",
              title=f"where eps_theta points, pass {its[v]}")
    ax[3].legend(fontsize=7)
    fig.colorbar(sc, ax=ax[3], label="trajectory return")
    fig.suptitle(result["command"], fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def render(path: Path, root: Path = ROOT):
    """Rewrite a probe's .md and figure from its .json (after a change of the report, without replaying)."""
    result = json.loads(path.read_text())
    traj = {k: np.asarray(v, float) for k, v in result["trajectories"].items()}
    result["correlations"] = correlations(result["passes"], traj)
    result["inverted_pass"] = inverted_pass(result["correlations"])
    record.write_text(path, smile.strict_json(result) + "\n")
    write_report(result, path.with_suffix(".md"))
    plot(result, root / "figures" / "filter_probe" / f"{path.stem}.png")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog="Any other flag goes to smile.py's "
                                 "own parser (e.g. --seed, --env, --dataset, --iterations).")
    ap.add_argument("--compare-to", type=Path, help="a run folder made with the same flags: check t(tau) against its filter.csv")
    ap.add_argument("--name", help="file name under results/filter_probe/ (default: <env>_<data set>_seed<k>)")
    ap.add_argument("--render", type=Path, help="only rewrite this probe .json's report and figure, then exit")
    ap.add_argument("--root", type=Path, default=ROOT, help="write results/ and figures/ under this folder (default: "
                    "the repository)")
    a, rest = ap.parse_known_args(argv)
    if a.render:
        return render(a.render, a.root)
    args, until, commit = probe_args(ap, rest)
    data, passes = replay(args, until)
    if not passes:
        ap.error(f"no filter pass before iteration {until} (one every --filter-every {args.filter_every})")
    group, kind = groups_of(data)
    where = neighbourhood(data["observations"], data["actions"], data["traj_lengths"], group, args.seed)
    traj = {"return": np.asarray(data["traj_returns"], float), **where}
    result = {"command": " ".join(["python -m reproduction.filter_probe"] + record.recorded_argv(rest)),
              "seed": args.seed, "git_commit": commit, "dataset": record.repo_path(args.dataset),
              "dataset_sha256": record.dataset_sha256(args.dataset), "iterations": until, "grouped_by": kind,
              "threshold": args.filter_threshold, "trajectories": {k: np.round(v, 5).tolist() for k, v in traj.items()},
              "group_of_trajectory": group.tolist(), "passes": passes}
    if a.compare_to:
        result["compared_to"], result["rows_compared"] = record.repo_path(a.compare_to), compare(passes, a.compare_to)
    result["groups"] = by_group(passes, traj, group)
    result["critical_pass"] = critical_pass(result["groups"])
    result["correlations"] = correlations(passes, traj)
    result["inverted_pass"] = inverted_pass(result["correlations"])
    name = a.name or f"{args.env}_{Path(str(args.dataset)).stem}_seed{args.seed}"
    out = a.root / "results" / "filter_probe"
    out.mkdir(parents=True, exist_ok=True)
    record.write_text(out / f"{name}.json", smile.strict_json(result) + "\n")
    write_report(result, out / f"{name}.md")
    plot(result, a.root / "figures" / "filter_probe" / f"{name}.png")
    print(f"wrote {record.repo_path(out / name)}.json and .md, and {record.repo_path(a.root / 'figures' / 'filter_probe' / name)}.png",
          file=sys.stderr)
    return result


if __name__ == "__main__":
    main()
