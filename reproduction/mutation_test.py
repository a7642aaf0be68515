"""Mutation testing of smile.py's method with mutmut 3 (not part of CI; about 40 minutes of one core).

    pip install mutmut==3.8.1
    python -m reproduction.mutation_test            # mutate the method functions, run test_smile.py on each mutant
    python -m reproduction.mutation_test --report   # only summarise the last run

mutmut (configured in setup.cfg) makes every small change it knows to each function below (an
operator, a constant, a comparison, an argument) and runs the fast unit tests (test_smile.py) that
reach the function; a mutant is "killed" when a test fails. Survivors are listed for review: each is
either equivalent (the same numbers, e.g. a changed error message) or a missing test. Writes
results/mutation_smile.json with the command and commit."""

import argparse
import collections
import json
import re
import subprocess
from pathlib import Path

from plumbing.below import provenance
from plumbing.record import ROOT

METHOD = ["x_diffusion_schedule", "x_q_sample", "x_draw_t_eps", "x_denoiser_loss", "x_one_shot_estimate",
          "x_posterior_mean", "x_policy_loss", "x_conditioned_q", "x_predicted_steps", "x_self_motivated_filter",
          "x_naive_spl_filter", "x_reverse_sample", "x_ema_step", "xǁDenoiserǁforward", "x_update_denoiser",
          "x_update_policy", "x_acting_policy", "x_train",
          # the loop's steps that were inside train() before it was split: the same code, counted as before
          "x_samples_of_d", "x_update_emas", "x_self_motivated_step", "x_naive_spl_step", "x_record_evaluation",
          "x_decision_z"]  # the mixture remedy's test of a decision against a tie (--filter-confidence)
# the networks' and the training state's construction and the small steps beside them, mutated since; counted apart
# ("counts_state") so that "counts" stays comparable with the earlier records
STATE = ["xǁPolicyǁ__init__", "xǁPolicyǁforward", "xǁDenoiserǁ__init__", "x_add_obs_stats", "x_standardise",
         "x_spl_loss", "x_step_if_finite", "xǁTrainStateǁ__init__", "xǁTrainStateǁstate_dict",
         "xǁTrainStateǁload_state_dict"]


def results() -> dict:
    out = subprocess.run(["mutmut", "results", "--all", "true"], capture_output=True, text=True, cwd=ROOT).stdout
    status = {}
    for line in out.splitlines():
        m = re.match(r"\s*(smile\.\S+)__mutmut_(\d+): (.+)", line)
        if m and any(m.group(1) == f"smile.{f}" for f in METHOD + STATE):
            status[f"{m.group(1)}__mutmut_{m.group(2)}"] = m.group(3).strip()
    return status


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--report", action="store_true", help="only summarise the last run")
    a = p.parse_args()
    commit = provenance.git_commit()  # the code mutmut copies now
    if not a.report:
        subprocess.run(["mutmut", "run", "--max-children", "1", *[f"smile.{f}__mutmut_*" for f in METHOD + STATE]],
                       cwd=ROOT, check=False)  # one mutant at a time: the other core stays free
    status = results()
    by_function = collections.defaultdict(collections.Counter)
    for name, s in status.items():
        by_function[name.split("__mutmut_")[0].removeprefix("smile.")][s] += 1

    def total(group):
        return dict(sum((by_function[f] for f in group), collections.Counter()))
    for f in METHOD + STATE:
        print(f"{f:32s} " + "  ".join(f"{k} {v}" for k, v in sorted(by_function[f].items())))
    print("total (METHOD):", total(METHOD), " STATE:", total(STATE))
    survivors = sorted(k for k, s in status.items() if s == "survived")
    out = {"command": "python -m reproduction.mutation_test", "git_commit": commit, "tests": "test_smile.py",
           "counts": total(METHOD), "counts_state": total(STATE),
           "by_function": {k: dict(v) for k, v in by_function.items()}, "survived": survivors}
    Path(ROOT / "results" / "mutation_smile.json").write_text(json.dumps(out, indent=1) + "\n")
    print(f"{len(survivors)} survivors: `mutmut show NAME` prints each diff")
