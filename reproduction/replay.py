"""SMILE set up in this process exactly as `python smile.py` sets it up, for the probes that look inside a run
(filter_probe, holdout, conditioned_q --replay). smile.train() on the returned state then draws the same numbers as
the command line with the same flags: the evaluations the probes leave out use their own generator. Also the
readers of a run folder and of a data set that the probes, the benchmarks and the tests share (smile.py itself
needs neither)."""

from dataclasses import fields
from pathlib import Path

import torch

import smile
from plumbing import record
from plumbing.below import provenance
from smile import seed_everything


def prepare(args, select=None) -> tuple:
    """(env, data, training data, TrainState, (obs_all, act_all, traj_id)) in smile.main's order: data set and
    task, threads, seed, then the tensors and the state. `select(data)` may narrow the data set to the part to train
    on (the held-out probe)."""
    env, data = smile.open_data(args, extra=record.LABELS)
    torch.set_num_threads(args.threads)
    seed_everything(args.seed)  # before anything is built: the same initial weights as the command line
    train = select(data) if select else data
    tensors = smile.as_tensors(train, torch.device("cpu"))
    obs_all, act_all, _ = tensors
    obs_stats = (obs_all.mean(0), obs_all.std(0) + 1e-3) if args.normalize_obs else None
    state = smile.TrainState(args, obs_all.shape[1], act_all.shape[1], len(train["traj_lengths"]), len(obs_all),
                             torch.device("cpu"), obs_stats)
    return env, data, train, state, tensors


def probe_args(ap, rest) -> tuple:
    """(args, iterations, commit) of a probe that replays the self-motivated filter: smile.py's flags, the filter on,
    the code's commit taken before the long part."""
    args = smile.parse_args(rest)
    if not args.filtering or args.naive_spl:
        ap.error("the probe takes apart the self-motivated filter: drop --no-filter / --naive-spl")
    return args, args.iterations, provenance.git_commit()


def load_dataset(source, env, extra=(), allow_env_mismatch=False, strict=False) -> dict:
    """A data set read and checked against env's spaces, as the baselines check it (for code that has its env)."""
    data = record.read_demonstrations(source)
    data_env = smile.recorded_env(data, source)
    smile.check_task(data_env, env.spec.id, source, allow_env_mismatch)
    checked = {**dict.fromkeys(extra), **smile.check_demonstrations(data, env, source, data_env)}
    return record.doubtful_data(checked, env, source, data_env, allow_env_mismatch, strict)


def load_run(run_dir, device="cpu", allow_unfinished: bool = False) -> tuple:
    """(args, eps_theta, pi_phi) from a run's model.pt (the EMA weights) on `device`; no code in the file runs.
    Refused (ValueError): a run whose summary.json does not say it ended well (unless allow_unfinished: NaN weights
    if diverged, or an earlier evaluation's), and a model.pt that is not a regular file, fails its zip's CRC-32s or
    holds more than weights."""
    summary = record.read_json(Path(run_dir) / "summary.json")
    status = summary.get("status") if isinstance(summary, dict) else None
    status = status if isinstance(status, str) else "no readable summary.json"
    if not (allow_unfinished or status.startswith(("finished", "stopped"))):
        raise ValueError(f"{run_dir}: the run's status is {status!r}, not finished; load_run(..., allow_unfinished=True) "
                         f"loads its last saved weights anyway")
    w = smile.load_torch(smile.read_regular(Path(run_dir) / "model.pt"), f"{run_dir}/model.pt")
    names = {f.name for f in fields(smile.Args)}
    args = smile.Args(**{k: v for k, v in ((record.RENAMED.get(k, k), v) for k, v in w["args"].items())
                         if k in names and k != "device"})  # flags a newer version dropped are ignored
    args.normalize_obs = "obs_mean" in w["policy"]  # from the weights: runs saved before the flag existed are raw
    stats = (torch.zeros(w["obs_dim"]), torch.ones(w["obs_dim"])) if args.normalize_obs else None  # overwritten below
    denoiser = smile.Denoiser(w["obs_dim"], w["act_dim"], args.T, args.hidden, stats, args.activation)
    policy = smile.Policy(w["obs_dim"], w["act_dim"], args.hidden, stats)
    denoiser.load_state_dict(w["denoiser"])
    policy.load_state_dict(w["policy"])
    return args, denoiser.to(device), policy.to(device)
