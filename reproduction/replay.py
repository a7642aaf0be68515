"""SMILE set up in this process exactly as `python smile.py` sets it up, for the probes that look inside a run
(filter_probe, holdout, conditioned_q --replay). smile.train() on the returned state then draws the same numbers as
the command line with the same flags: the evaluations the probes leave out use their own generator."""

import torch

import smile
from smile import seed_everything

def prepare(args, select=None) -> tuple:
    """(env, data, training data, TrainState, (obs_all, act_all, traj_id)) in smile.main's order: data set and
    task, threads, seed, then the tensors and the state. `select(data)` may narrow the data set to the part to train
    on (the held-out probe)."""
    env, data = smile.open_data(args, extra=smile.LABELS)
    torch.set_num_threads(args.threads)
    seed_everything(args.seed)  # before anything is built: the same initial weights as the command line
    train = select(data) if select else data
    tensors = smile.as_tensors(train, torch.device("cpu"))
    obs_all, act_all, _ = tensors
    obs_stats = (obs_all.mean(0), obs_all.std(0) + 1e-3) if args.normalize_obs else None
    state = smile.TrainState(args, obs_all.shape[1], act_all.shape[1], len(train["traj_lengths"]), len(obs_all),
                             torch.device("cpu"), obs_stats)
    return env, data, train, state, tensors
