"""Does SMILE overfit its demonstrations? Its losses on held-out trajectories over training, beside its return.

    python -m reproduction.holdout --env Reacher-v4 --num-samples 4e6        # any smile.py flag goes through
    python -m reproduction.holdout --env Reacher-v4 --num-samples 1e7 --no-filter   # SMILE w/o filtering

Holds out every --holdout-every-th trajectory of each noise level (or checkpoint; default every 5th: a fifth of the
data, every level kept in both parts), trains SMILE with smile.py's flags on the rest in this process (smile.train,
the same loop), and at every evaluation measures on both parts, with draws of t and eps fixed for the whole run:
  denoiser loss   Eq. 8 (the run's --denoiser-loss) on the trajectories' own actions: held out, every training row,
                  and the training rows of the trajectories still in D (what eps_theta is trained on)
  policy error    ||pi_phi(s) - a||^2 / |A| against the actions of the noise-0 (best) trajectories: how close the
                  policy comes to the expert on states it was, and was not, trained on
and the policy's return (the run's evaluation). A held-out loss that turns up while the training loss goes down is
overfitting; `early_stop` gives the return at the evaluation with the lowest held-out denoiser loss (a stopping rule
that needs no return), against the last one. Writes results/holdout/<name>.{json,md} and figures/holdout/<name>.png.
The training set is 80% of the data: the numbers are this probe's, not the main runs'."""

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

import smile
from plumbing.below import provenance
from plumbing import record
from plumbing.record import ROOT
from reproduction import stats
from reproduction.replay import prepare

PROBE_ROWS, PROBE_SEED = 20_000, 12345  # rows per part scored at each evaluation; their t and eps


def split(group: np.ndarray, every: int) -> np.ndarray:
    """Held-out trajectories: every `every`-th of each group, from its second on (so a group of one trains)."""
    held = np.zeros(len(group), bool)
    for g in np.unique(group):
        idx = np.flatnonzero(group == g)
        held[idx[1::every]] = True
    return held


def rows_of(lengths: np.ndarray, trajs: np.ndarray) -> np.ndarray:
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    return np.concatenate([np.arange(starts[k], starts[k] + lengths[k]) for k in trajs])


def subset(data: dict, trajs: np.ndarray) -> dict:
    """The data set of these trajectories only, in load_dataset's format."""
    rows = rows_of(data["traj_lengths"], trajs)
    out = {k: data[k][rows] for k in ("observations", "actions", "rewards", "terminals", "timeouts")}
    return out | {"traj_lengths": data["traj_lengths"][trajs],
                  **{k: np.asarray(data[k])[trajs] for k in ("traj_returns", "traj_noise") if data.get(k) is not None}}


class Scorer:
    """Eq. 8 and the policy error on a fixed sample of rows, with fixed t and eps."""

    def __init__(self, part: dict, best: np.ndarray, args, T: int, in_d: bool = False):
        gen = torch.Generator().manual_seed(PROBE_SEED)
        obs, act, traj = smile.as_tensors(part, "cpu")
        pick = torch.randperm(len(obs), generator=gen)[:PROBE_ROWS]
        self.obs, self.act, self.traj, self.in_d = obs[pick], act[pick], traj[pick], in_d
        self.t, self.eps = smile.draw_t_eps(len(pick), act.shape[1], T, gen, "cpu")
        best_rows = torch.as_tensor(rows_of(part["traj_lengths"], np.flatnonzero(best)))
        self.best_obs, self.best_act = obs[best_rows], act[best_rows]
        self.kind = args.denoiser_loss

    def __call__(self, state) -> dict:
        with torch.no_grad():
            d = smile.denoiser_loss(state.ema_denoiser, self.obs, self.act, self.t, self.eps, state.sigmas, self.kind)
            p = (state.ema_policy(self.best_obs) - self.best_act).pow(2).mean() if len(self.best_obs) else torch.tensor(float("nan"))
            out = {"denoiser_loss": float(d), "policy_error": float(p)}
            if self.in_d:  # the training part: also on the rows of the trajectories still in D (what eps_theta trains on)
                m = state.kept_traj[self.traj]
                out["denoiser_loss_in_D"] = float(smile.denoiser_loss(state.ema_denoiser, self.obs[m], self.act[m], self.t[m],
                                                                     self.eps[m], state.sigmas, self.kind))
        return out


def run(args, every: int) -> dict:
    from tqdm import tqdm

    held = {}

    def select(data):  # the training part; the held-out one is kept for the scorers
        ck, noise = data.get("traj_checkpoint"), data.get("traj_noise")
        labelled = noise is not None and np.all(np.isfinite(np.asarray(noise, float)))
        group = np.asarray(ck if ck is not None else noise if labelled else np.zeros(len(data["traj_lengths"])), float)
        mask = split(group, every)
        if mask.all() or not mask.any():
            raise SystemExit(f"--holdout-every {every} leaves no trajectory on one side of the split")
        # the best trajectories: noise 0, else the best checkpoint's, else every one
        best = (np.asarray(noise) == 0 if labelled else group == group.max() if ck is not None
                else np.ones(len(group), bool))
        held.update(mask=mask, best=best, part=subset(data, np.flatnonzero(mask)))
        return subset(data, np.flatnonzero(~mask))

    env, data, train_part, state, (obs_all, act_all, traj_id) = prepare(args, select)
    held_part, best = held["part"], held["best"]
    held = held["mask"]
    scorers = {"train": Scorer(train_part, best[~held], args, args.T, in_d=True),
               "held_out": Scorer(held_part, best[held], args, args.T)}
    eval_envs = smile.make_eval_envs(args.env, args.eval_episodes, args.max_episode_steps)
    bar, curve = tqdm(total=args.iterations, desc=f"SMILE on {args.env}, {held.sum()} trajectories held out",
                      unit="it", mininterval=2), []

    def evaluate(state, policy):
        returns = smile.evaluate(policy, eval_envs, "cpu")
        curve.append({"iteration": state.iteration, "samples": state.iteration * args.batch_size,
                      "return_mean": float(returns.mean()), "return_std": float(returns.std()),
                      "n_trajectories": int(state.kept_traj.sum()),
                      **{f"{part}_{k}": v for part, s in scorers.items() for k, v in s(state).items()}})
        bar.set_postfix(ret=f"{returns.mean():.1f}", held=f"{curve[-1]['held_out_denoiser_loss']:.4f}", refresh=False)
        return returns

    smile.train(args, state, obs_all, act_all, traj_id, smile.Hooks(evaluate=evaluate, tick=lambda: bar.update(1)))
    bar.close()
    for env in eval_envs:
        env.close()
    trained = [c for c in curve if c["iteration"] > 0]
    stop = min(trained, key=lambda c: c["held_out_denoiser_loss"])
    return {"held_out_trajectories": np.flatnonzero(held).tolist(), "curve": curve,
            "early_stop": {"iteration": stop["iteration"], "return_mean": stop["return_mean"],
                           "last_return_mean": curve[-1]["return_mean"],
                           "best_return_mean": max(c["return_mean"] for c in trained)}}


def report(result: dict, md: Path, png: Path):
    c, e = result["curve"], result["early_stop"]
    lines = [f"# Held-out losses: {result['command']}", "",
             f"seed {result['seed']}, commit {result['git_commit']}, data {result['dataset']} (SHA-256 "
             f"{result['dataset_sha256'][:12]}...), {len(result['held_out_trajectories'])} trajectories held out", "",
             f"Stopping at the lowest held-out denoiser loss (iteration {e['iteration']}): return {e['return_mean']:.1f}; "
             f"at the end: {e['last_return_mean']:.1f}; best evaluation: {e['best_return_mean']:.1f}.", "",
             "denoiser loss on D: on the training rows of the trajectories the filter still keeps (what eps_theta trains "
             "on); train: on every training row.", "",
             "| iteration | return | trajectories | denoiser loss on D / train / held out | policy error to the best, train / held out |",
             "|---|---|---|---|---|"]
    for r in c:
        in_d = r.get("train_denoiser_loss_in_D", float("nan"))
        lines.append(f"| {r['iteration']} | {r['return_mean']:.1f} +- {r['return_std']:.1f} | {r['n_trajectories']} | "
                     f"{in_d:.4f} / {r['train_denoiser_loss']:.4f} / {r['held_out_denoiser_loss']:.4f} | "
                     f"{r['train_policy_error']:.4f} / {r['held_out_policy_error']:.4f} |")
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.array([r["samples"] for r in c]) / 1e6
    fig, ax = plt.subplots(1, 3, figsize=(14, 3.8))
    ax[0].plot(x, [r["return_mean"] for r in c], "k.-")
    ax[0].axvline(e["iteration"] * c[-1]["samples"] / max(1, c[-1]["iteration"]) / 1e6, color="g", ls=":",
                  label="lowest held-out loss")
    ax[0].set(xlabel="samples (1e6)", ylabel="return", title="evaluation")
    ax[0].legend(fontsize=7)
    for a, key, title in [(ax[1], "denoiser_loss", "eps_theta loss (Eq. 8)"),
                          (ax[2], "policy_error", "pi_phi error to the best trajectories")]:
        if key == "denoiser_loss" and "train_denoiser_loss_in_D" in c[0]:
            a.plot(x[1:], [r["train_denoiser_loss_in_D"] for r in c][1:], label="on D (kept)")
        a.plot(x[1:], [r[f"train_{key}"] for r in c][1:], label="train")
        a.plot(x[1:], [r[f"held_out_{key}"] for r in c][1:], label="held out")
        a.set(xlabel="samples (1e6)", title=title)
        a.legend(fontsize=7)
    fig.suptitle(result["command"], fontsize=8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


def early_stop_verdict(paths: list) -> dict:
    """Over seeds: "stopping at the lowest held-out loss beats running to the end", by the claims rule on the
    normalised returns at the stop and at the end (stats.welch_interval, difference_verdict)."""
    runs = [record.read_json(Path(p)) for p in paths]
    env = {r["command"].split("--env ")[1].split()[0] for r in runs}
    if len(env) != 1:
        raise SystemExit(f"the probes are of several tasks: {sorted(env)}")
    env = env.pop()
    ref = stats.expert_reference(env)  # the scale's 1: the probes train on the shipped expert's data sets
    stop = stats.normalised([r["early_stop"]["return_mean"] for r in runs], env, ref)
    end = stats.normalised([r["early_stop"]["last_return_mean"] for r in runs], env, ref)
    d, lo, hi = stats.welch_interval(stop, end)
    return {"env": env, "seeds": [r["seed"] for r in runs], "stop_iterations": [r["early_stop"].get("iteration")
                                                                                for r in runs],
            "stop": stop.round(3).tolist(), "end": end.round(3).tolist(), "d": d, "ci": (lo, hi),
            "p": stats.permutation_p(stop, end), "verdict": stats.difference_verdict(lo, hi, len(runs)),
            "probes": [record.repo_path(p) for p in paths], "commands": [r["command"] for r in runs],
            "commits": [r["git_commit"] for r in runs], "dataset_sha256": sorted({r.get("dataset_sha256") for r in runs
                                                                                 if r.get("dataset_sha256")})}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog="Any other flag goes to smile.py's parser.")
    ap.add_argument("--holdout-every", type=int, default=5, help="hold out every k-th trajectory of each level (k >= 2)")
    ap.add_argument("--name", help="file name under results/holdout/ (default: <env>_<data set>_<variant>_seed<k>)")
    ap.add_argument("--root", type=Path, default=ROOT, help="write results/ and figures/ under this folder")
    ap.add_argument("--verdict", nargs="+", type=Path, metavar="JSON", help="only decide, over these probes' seeds, "
                    "whether stopping at the lowest held-out loss beats the end (the claims rule); writes "
                    "results/holdout/<env>_early_stop_verdict.json, then exits")
    a, rest = ap.parse_known_args(argv)
    if a.verdict:
        v = early_stop_verdict(a.verdict)
        v = {"command": " ".join(["python -m reproduction.holdout --verdict", *v["probes"]]),
             "git_commit": provenance.git_commit(), **v}
        out = a.root / "results" / "holdout" / f"{v['env']}_early_stop_verdict.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        record.write_text(out, smile.strict_json(v) + "\n")
        print(f"{v['env']}, seeds {v['seeds']}: normalised return at the stop {v['stop']} vs at the end {v['end']}; "
              f"d = {v['d']:+.3f} [{v['ci'][0]:.3f}, {v['ci'][1]:.3f}]: stopping early {v['verdict']}; wrote "
              f"{record.repo_path(out)}")
        return v
    if a.holdout_every < 2:
        ap.error("--holdout-every must be at least 2")
    args = smile.parse_args(rest)
    commit = provenance.git_commit()  # the code that runs, taken before the long part
    probed = run(args, a.holdout_every)  # first: a bad data set is one line from load_dataset
    result = {"command": " ".join(["python -m reproduction.holdout"] + record.recorded_argv(
                  (["--holdout-every", str(a.holdout_every)] if a.holdout_every != 5 else []) + rest)),
              "seed": args.seed, "git_commit": commit, "dataset": record.repo_path(args.dataset),
              "dataset_sha256": record.dataset_sha256(args.dataset), **probed}
    name = a.name or f"{args.env}_{Path(str(args.dataset)).stem}_{args.variant}_seed{args.seed}"
    md, png = a.root / "results" / "holdout" / f"{name}.md", a.root / "figures" / "holdout" / f"{name}.png"
    md.parent.mkdir(parents=True, exist_ok=True)
    record.write_text(md.with_suffix(".json"), smile.strict_json(result) + "\n")
    report(result, md, png)
    print(f"wrote {record.repo_path(md.with_suffix(''))}.json and .md, and {record.repo_path(png)}", file=sys.stderr)
    return result


if __name__ == "__main__":
    main()
