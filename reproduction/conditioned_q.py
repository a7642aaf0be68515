"""App. Fig. 5: the conditioned Q-function (Eq. 13) of a trained eps_theta, against Prop. 3.3 and 3.4.

    python -m reproduction.conditioned_q --env Hopper-v4 --seed 3 --at 15625 156250   # results/fig5/
    python -m reproduction.conditioned_q --env Hopper-v4 --seed 3 --at 15625 --final-from runs/main5/main/Hopper-v4/smile/seed3
    python -m reproduction.conditioned_q --by-noise-level runs/main5/main/Hopper-v4/smile/seed3     # pi^0 per noise level

The launcher calls conditioned_q_curves on a finished run. The command line replays a SMILE run (any smile.py flag;
the same numbers as the command line, see reproduction/replay.py) and takes the curves of its EMA eps_theta at
each iteration of --at: 15625 and 156250 are the models of 2e6 and 2e7 samples, from one replay. With --final-from,
the last model is the finished run's own model.pt (the replay's numbers are the run's, tested), so the replay stops
at the earlier --at iterations: a tenth of the time for the 2e6 model.

NOTE: the run must be the same command (every smile.py flag but --out, on a data set of the same SHA-256)."""

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

import smile
from plumbing.below import provenance
from plumbing import record
from reproduction.replay import load_run, prepare
from plumbing.record import ROOT
from plumbing.record import read_demonstrations

STEPS = (3, 5, 7)  # the k of pi^k in the paper's Fig. 5


def curves(denoiser, obs, act_0, sigmas, steps=STEPS, seed: int = 0) -> dict:
    """Mean Q_{t'}(pi^0 | pi^k) and Q_{t'}(pi^k | pi^0) over t' = 0..T. The demonstrations are pi^0 (as in the
    paper); pi^k is them diffused by k steps, a_k = a_0 + sigma_k eps."""
    gen, out = torch.Generator().manual_seed(seed), {}
    with torch.no_grad():
        for k in steps:
            act_k = smile.q_sample(act_0, sigmas[k], torch.randn(act_0.shape, generator=gen))
            # Prop. 3.3: data a_0 ~ pi^0, argument a~ ~ pi^k: argmax_t' should be k
            out[f"pi0|pi{k}"] = smile.conditioned_q(denoiser, obs, act_0, act_k, sigmas).mean(0).tolist()
            # Prop. 3.4: data a_k ~ pi^k, argument a~ ~ pi^0 (the cleaner one): argmax_t' should be 0
            out[f"pi{k}|pi0"] = smile.conditioned_q(denoiser, obs, act_k, act_0, sigmas).mean(0).tolist()
    return out


def argmaxes(c: dict) -> dict:
    """{name: (argmax t', the t' the proposition wants)}: Prop. 3.3 wants k for pi0|pik, Prop. 3.4 wants 0."""
    return {n: (max(range(len(q)), key=q.__getitem__), int(n.split("|")[1][2:]) if n.startswith("pi0|") else 0)
            for n, q in c.items()}


def conditioned_q_curves(run_dir: Path, steps=STEPS, seed: int = 0, noise_level: float | None = None) -> dict:
    """App. Fig. 5 from a finished run's model.pt, on the run's data set (`noise_level`: pi^0 is only the
    demonstrations of that noise level, in a data set with noise labels)."""
    args, den, _ = load_run(run_dir)
    data = read_demonstrations(args.dataset)  # an .npz, minari:<id> or a D4RL .hdf5
    obs, act_0 = torch.as_tensor(data["observations"]), torch.as_tensor(data["actions"])
    if noise_level is not None:
        rows = torch.as_tensor(np.repeat(data["traj_noise"], data["traj_lengths"]) == noise_level)
        obs, act_0 = obs[rows], act_0[rows]
    _, sigmas = smile.diffusion_schedule(args.T, args.beta_start, args.beta_end, args.authors_betas)
    return {"run": str(Path(run_dir).relative_to(ROOT)) if Path(run_dir).is_relative_to(ROOT) else str(run_dir),
            "env": args.env, "T": args.T, "n_pairs": len(obs), "git_commit": provenance.git_commit(), "seed": seed,
            "curves": curves(den, obs, act_0, sigmas, steps, seed)}


def by_noise_level(run_dir: Path) -> dict:
    """Fig. 5's argmaxes of a finished run's model.pt with pi^0 one noise level's demonstrations at a time, and how
    many of each level's trajectories the filter kept at its last pass (filter.csv): where Prop. 3.3 fails on the
    whole data set, does it hold on the part the filter kept, the part eps_theta was last trained on?"""
    import csv

    args = load_run(run_dir)[0]
    data = read_demonstrations(args.dataset)
    noise = np.asarray(data["traj_noise"], float)
    with open(Path(run_dir) / "filter.csv") as f:
        rows = list(csv.DictReader(f))
    last = max((int(r["iteration"]) for r in rows), default=None)
    kept = [noise[int(r["traj_index"])] for r in rows if int(r["iteration"]) == last and r["kept"] == "1"]
    return {f"{lv:g}": {"trajectories": int((noise == lv).sum()), "kept_at_end": int(sum(k == lv for k in kept)),
                        "argmax": {n: list(v) for n, v in argmaxes(
                            conditioned_q_curves(run_dir, noise_level=lv)["curves"]).items()}}
            for lv in sorted(set(noise.tolist()))}


def replay_curves(args, at: list) -> dict:
    """{iteration: curves} of the EMA eps_theta of a replayed run at each iteration of `at` (the last ends it)."""
    from tqdm import tqdm


    _, data, _, state, (obs_all, act_all, traj_id) = prepare(args)
    obs, act_0 = torch.as_tensor(data["observations"]), torch.as_tensor(data["actions"])
    out, bar = {}, tqdm(total=max(at), desc=f"replaying SMILE on {args.env}", unit="it", mininterval=2)

    def save(state):  # every iteration (eval_every 1 below); the curves where asked
        if state.iteration in at and state.iteration not in out:
            out[state.iteration] = curves(state.ema_denoiser, obs, act_0, state.sigmas)

    args.eval_every, args.iterations = 1, max(at)  # no evaluation is run (NaN): the numbers stay the run's
    smile.train(args, state, obs_all, act_all, traj_id, smile.Hooks(save=save, tick=lambda: bar.update(1)))
    bar.close()
    return out


SAME_RUN_IGNORES = {"out", "force", "device", "threads", "tensorboard", "dataset"}  # the data set: by its SHA-256


def same_run(run_args, args) -> list:
    """The smile.py flags on which a run's recorded arguments differ from these (its data set by SHA-256)."""
    from dataclasses import fields


    ignored = SAME_RUN_IGNORES | ({"env"} if args.env is None else set())  # no --env: the data set's, compared below
    names = [f.name for f in fields(smile.Args) if f.name not in ignored]
    return [n for n in names if getattr(run_args, n) != getattr(args, n)] + (
        ["dataset"] if record.dataset_sha256(run_args.dataset) != record.dataset_sha256(args.dataset) else [])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog="Any other flag goes to smile.py's parser.")
    ap.add_argument("--at", type=int, nargs="+", default=[15625, 156250], help="iterations whose eps_theta to take "
                    "(default: 2e6 and 2e7 samples at the batch of 128)")
    ap.add_argument("--root", type=Path, default=ROOT, help="write results/fig5/ under this folder")
    ap.add_argument("--final-from", type=Path, default=None, metavar="RUN",
                    help="a finished smile.py run of the same command: its model.pt is the last model, and the replay "
                         "stops at the --at iterations before the run's end")
    ap.add_argument("--by-noise-level", type=Path, default=None, metavar="RUN",
                    help="only the argmaxes of a finished run's model.pt, one noise level of its data set at a time "
                         "(results/fig5/by_noise_level/<env>_seed<k>.json)")
    a, rest = ap.parse_known_args(argv)
    if a.by_noise_level is not None:
        try:
            run_args = load_run(a.by_noise_level)[0]
            levels = by_noise_level(a.by_noise_level)
        except (OSError, ValueError, KeyError) as e:
            ap.error(f"--by-noise-level {a.by_noise_level}: {e}")

        result = {"command": f"python -m reproduction.conditioned_q --by-noise-level {record.repo_path(a.by_noise_level)}",
                  "env": run_args.env, "seed": run_args.seed, "git_commit": provenance.git_commit(),
                  "run_git_commit": record.read_json(a.by_noise_level / "summary.json").get("git_commit"),
                  "dataset": record.repo_path(run_args.dataset), "dataset_sha256": record.dataset_sha256(run_args.dataset),
                  "levels": levels}
        out = a.root / "results" / "fig5" / "by_noise_level" / f"{run_args.env}_seed{run_args.seed}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        record.write_text(out, smile.strict_json(result) + "\n")
        for lv, x in levels.items():
            print(f"noise {lv}: kept {x['kept_at_end']} of {x['trajectories']}; " + ", ".join(
                f"{n} argmax {k} (want {w})" for n, (k, w) in x["argmax"].items() if n.startswith("pi0|")), file=sys.stderr)
        print(f"wrote {record.repo_path(out)}", file=sys.stderr)
        return result
    if min(a.at) < 1:
        ap.error("--at takes positive iterations")
    args = smile.parse_args(rest)
    commit = provenance.git_commit()  # the code that runs, taken before the long part
    final, at, source = None, sorted(set(a.at)), {}
    if a.final_from is not None:
        try:
            run_args = load_run(a.final_from)[0]
        except (OSError, ValueError) as e:
            ap.error(f"--final-from {a.final_from}: {e}")
        if differ := same_run(run_args, args):
            ap.error(f"--final-from {a.final_from} is another run: its {', '.join(differ)} differ from this command's")
        end = int(record.read_json(a.final_from / "summary.json")["iterations"])
        final = (end, conditioned_q_curves(a.final_from)["curves"])
        at = [it for it in at if it < end]
    by_iteration = replay_curves(args, at) if at else {}
    source = {it: "replay" for it in by_iteration}
    if final is not None:
        by_iteration[final[0]], source[final[0]] = final[1], f"the run's model.pt ({record.repo_path(a.final_from)})"
    result = {"command": " ".join(["python -m reproduction.conditioned_q"] + record.recorded_argv(rest)
                                  + ["--at", *map(str, sorted(set(a.at)))]
                                  + (["--final-from", record.repo_path(a.final_from)] if final else [])),
              "env": args.env, "seed": args.seed, "T": args.T, "git_commit": commit,
              "dataset": record.repo_path(args.dataset), "models": [
                  {"iteration": it, "samples": it * args.batch_size, "from": source[it], "curves": c,
                   "argmax": {n: list(v) for n, v in argmaxes(c).items()}} for it, c in sorted(by_iteration.items())]}

    result["dataset_sha256"] = record.dataset_sha256(args.dataset)
    out = a.root / "results" / "fig5" / f"{args.env}_seed{args.seed}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    record.write_text(out, smile.strict_json(result) + "\n")
    for m in result["models"]:
        print(f"{m['samples']:.0e} samples: " + ", ".join(f"{n} argmax {k} (want {w})" for n, (k, w) in m["argmax"].items()),
              file=sys.stderr)
    print(f"wrote {record.repo_path(out)}", file=sys.stderr)
    return result


if __name__ == "__main__":
    main()
