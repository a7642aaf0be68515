"""App. Fig. 5: the conditioned Q-function (Eq. 13) of a trained eps_theta, against Prop. 3.3 and 3.4."""

from pathlib import Path

import torch

import smile
from plumbing import ROOT, rundir
from plumbing.demos import read_demonstrations


def conditioned_q_curves(run_dir: Path, steps=(3, 5, 7), seed: int = 0) -> dict:
    """App. Fig. 5: mean Q_{t'}(pi^0 | pi^k) and Q_{t'}(pi^k | pi^0) over t' = 0..T on the run's data set.
    The demonstrations are pi^0 (as in the paper); pi^k is them diffused by k steps, a_k = a_0 + sigma_k eps."""
    args, den, _ = smile.load_run(run_dir)
    data = read_demonstrations(args.dataset)  # an .npz, minari:<id> or a D4RL .hdf5
    obs, act_0 = torch.as_tensor(data["observations"]), torch.as_tensor(data["actions"])
    _, sigmas = smile.diffusion_schedule(args.T, args.beta_start, args.beta_end, args.authors_betas)
    gen = torch.Generator().manual_seed(seed)
    out = {"run": str(Path(run_dir).relative_to(ROOT)) if Path(run_dir).is_relative_to(ROOT) else str(run_dir),
           "env": args.env, "T": args.T, "n_pairs": len(obs), "git_commit": rundir.git_commit(), "seed": seed,
           "curves": {}}
    with torch.no_grad():
        for k in steps:
            act_k = smile.q_sample(act_0, sigmas[k], torch.randn(act_0.shape, generator=gen))
            # Prop. 3.3: data a_0 ~ pi^0, argument a~ ~ pi^k: argmax_t' should be k
            q = smile.conditioned_q(den, obs, act_0, act_k, sigmas).mean(0)
            out["curves"][f"pi0|pi{k}"] = q.tolist()
            # Prop. 3.4: data a_k ~ pi^k, argument a~ ~ pi^0 (the cleaner one): argmax_t' should be 0
            q = smile.conditioned_q(den, obs, act_k, act_0, sigmas).mean(0)
            out["curves"][f"pi{k}|pi0"] = q.tolist()
    return out
