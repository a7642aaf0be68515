"""The runs behind reproduce.ipynb: one plan per profile, launched through the user-facing CLIs.

    python -m reproduction.experiments --profile quick --list      # the plan and what is done
    python -m reproduction.experiments --profile quick --jobs 2    # make the data sets, launch every missing run
    python -m reproduction.experiments --profile quick --aggregate # (re)write results/quick/ from finished runs

A run is a command line of smile.py or `python -m baselines` with its own --out folder under
runs/<profile>/. The launcher dispatches the runs as Ray tasks, one CPU each (`--jobs N` on this
machine; `--address` joins a Ray cluster). A run whose summary.json says "finished" is never redone,
so a profile can be completed over several sittings; an unfinished one (interrupted, killed, or with a
file that does not parse) is launched again and resumes from its last save, and a run whose process
dies is retried once. The launcher exits 1 if a run failed, and prints its log tail. Finished runs
are reduced to small JSON files under results/<profile>/runs/ (summarize_runs.summarize: command,
seed, commit, learning curve, filter log); the notebook draws every figure from those, so a fresh
clone renders the committed quick profile without the raw runs.

Profiles:
  smoke     one task, one seed, tiny budgets and tiny data sets (CI runs it; a few minutes)
  quick     a tenth of the budget, one or two seeds, for 2 CPU cores (see QUICK below and docs/reproducing.md)
  main3     the main claims at the full budget, 3 seeds, six tasks; the rest at reduced budgets (MAIN3 below)
  ablation  SMILE with one of BC's choices at a time, vs BC, 3 seeds at 2e6 samples (why SMILE trails BC early)
  online5e6 GAIL and RIL-Co on HalfCheetah at 5e6 env steps, 3 seeds (where their 1e6 numbers are heading)
  main5     the verdicts at the paper's 5 seeds and equal budgets, six tasks, the checkpoint setup and Fig. 7 (MAIN5)
  shortfall SMILE with one choice changed on Humanoid, Ant and Reacher, 3 seeds at 2e7; stage 2 for an arm that passes
  mixtures  the mixture study: SMILE's confidence guard on mixtures of real policies and on the noise sets, 5 seeds
  custom    your own demonstrations (--source ENV=DATASET): SMILE, w/o filtering and BC, 3 seeds
  paper     six tasks, five seeds, 2e7 samples / 1e6 env steps, every method on every setup (a Ray cluster:
            python -m reproduction.experiments --profile paper --address auto)
`--help` lists them as the code has them (PROFILES); a test checks that this list names each.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import smile
from plumbing.below import provenance
from plumbing import record
from baselines import methods
from reproduction import stats
from reproduction.conditioned_q import conditioned_q_curves
from reproduction.summarize_runs import labels_of, same_labels, summarize

from plumbing.record import ROOT  # noqa: E402  (the repository)
TASKS = ["Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "Ant-v4", "Humanoid-v4", "Reacher-v4"]  # paper's order
SMILE_VARIANTS = {"smile": [], "smile_no_filter": ["--no-filter"], "naive_spl": ["--naive-spl"],
                  "naive_spl_median": ["--naive-spl", "--spl-rule", "median"],  # ours: the median loss at the 1st pass
                  "naive_reverse": ["--naive-reverse"],
                  "smile_confident": ["--filter-confidence", "2"]}  # the mixture study's remedy (results/mixtures)
# The SMILE-vs-BC ablation (why SMILE trails BC early on): SMILE with one of BC's choices at a time
SMILE_ABLATIONS = {"smile_normalize_obs": ["--normalize-obs"], "smile_trained_denoiser": ["--no-freeze-denoiser"],
                   "smile_action_target": ["--policy-target", "action"], "smile_batch256": ["--batch-size", "256"],
                   "smile_no_ema": ["--ema-decay", "0", "--ema-every", "1"]}
# Why SMILE falls short on Ant, Humanoid and Reacher: one choice changed per arm (docs/reproducing.md, the rule
# fixed before the runs)
SHORTFALL_ARMS = {"smile_hidden256": ["--hidden", "256"], "smile_batch256_full": ["--batch-size", "256"],
                  "smile_tanh": ["--activation", "tanh"], "smile_passes5": ["--denoiser-passes", "5"]}
# The mixture study's data sets of real policies beyond Fig. 6's (results/mixtures/PREREGISTRATION.md): the stem of
# data/<env>/<stem>.npz -> collect_demos.py's flags, and the folder of the experts it is drawn from
MIXTURES = {"independent_sac": (["--setup", "checkpoints", "--expert-dir", "experts/independent_sac"], "experts/independent_sac"),
            "medium_expert": (["--setup", "checkpoints", "--checkpoint-steps", "150000", "500000", "--n-per-level", "20"],
                              "experts")}
BASELINES = ["bc", "gail", "rilco", "ileed", "coil"]
ONLINE = {"gail", "rilco"}


@dataclass
class Profile:
    """What each figure needs: tasks x seeds x methods per setup, and the budget flags of each CLI."""
    tasks: list  # Fig. 2 and Tab. 2 (data/<env>/noise.npz)
    seeds: list
    offline: list  # methods run on every task and seed
    online: list  # GAIL / RIL-Co ...
    online_tasks: list  # ... on these tasks, seed online_seeds
    online_seeds: list
    reverse_tasks: list  # Fig. 4: naive reverse (learning curve) and bench_decisions.py
    ckpt_tasks: list  # Fig. 6: checkpoint demonstrations
    ckpt_methods: list
    fraction_tasks: list  # Fig. 7: 5% and 14% expert data
    fraction_methods: list
    long_runs: list  # (env, method): default-budget seed-0 runs for Fig. 3 and Tab. 1
    fig5_task: str  # Fig. 5: conditioned Q of the seed-0 SMILE run of this task
    smile_budget: list  # flags added to every smile.py run
    baseline_budget: list  # flags added to every offline baseline run
    online_budget: list  # flags added to every online baseline run
    fraction_online_budget: list  # online flags for Fig. 7 (RIL-Co)
    data_flags: list  # flags added to every collect_demos.py call
    data_dir: str | None  # None: the default data/<env>/; else a folder of this profile's own data sets
    task_seeds: dict | None = None  # env -> its seeds for Fig. 2 / Tab. 2 where fewer than `seeds`
    reverse_seeds: list | None = None  # seeds of the naive reverse runs (default: `seeds`)
    fraction_seeds: list | None = None  # seeds of the Fig. 7 runs (default: `seeds`; one in smoke and quick)
    ablation_tasks: list = field(default_factory=list)  # the SMILE-vs-BC ablation: (env, setup) ...
    ablation_methods: list = field(default_factory=list)  # ... x these methods (SMILE_ABLATIONS, smile, bc) x seeds
    ablation_long: list = field(default_factory=list)  # (env, setup, method): seed 0 at the default budget (2e7)
    reduced: dict = field(default_factory=dict)  # method or group prefix -> budget flags of its offline runs
    adopt: str | None = None  # a profile whose aggregates of the same runs count as this one's (see adopt())
    sources: dict = field(default_factory=dict)  # env -> your own data set (minari:<id>, .hdf5, .npz) for the main group
    stage2_tasks: list = field(default_factory=list)  # shortfall: where an arm that passed stage 1 (and SMILE) also
    # runs, `seeds` each; which arms passed, shortfall.judge_arms reads from the landed aggregates
    table2: dict = field(default_factory=dict)  # env -> methods run in group "table2" on a second draw of its noise
    # data set (data/table2/<env>/noise.npz), `seeds` each: Tab. 2 and Fig. 4 compare these runs among themselves only
    spl: dict = field(default_factory=dict)  # Tab. 2 by the paper's protocol, group "spl": env -> the draw on which
    # naive SPL (fixed rule) runs until its D is empty or the default budget, `seeds` each, task by task: "" the main
    # draw (SMILE's main runs are its comparison) or "table2" the second draw (SMILE runs beside it there)
    ckpt_online: list = field(default_factory=list)  # online baselines in the checkpoint setup (Fig. 6), `seeds` each
    mixtures: list = field(default_factory=list)  # groups "mix_<stem>[_<draw>]": (env, data set stem, draw, methods),
    # `seeds` each, set by set: the stem is checkpoints, noise or one of MIXTURES, the draw "" or "table2" (dataset_path)


SMOKE_EVAL = ["--eval-episodes", "2", "--max-episode-steps", "30"]
# main3's online runs (3e5 env steps) are evaluated every 6e4 steps: at the default 3.2e5 they would be evaluated
# only before training and at the end, so their second-half score would be one evaluation of 10 episodes
MAIN3_ONLINE = ["--env-steps", "300000", "--eval-every-samples", "60000"]

PROFILES = {
    "smoke": Profile(
        tasks=["HalfCheetah-v4"], seeds=[0], offline=["smile", "smile_no_filter", "naive_spl", "naive_spl_median", "bc", "ileed", "coil"],
        online=["gail", "rilco"], online_tasks=["HalfCheetah-v4"], online_seeds=[0],
        reverse_tasks=["HalfCheetah-v4"], ckpt_tasks=["HalfCheetah-v4"], ckpt_methods=["smile", "bc"],
        fraction_tasks=["HalfCheetah-v4"], fraction_methods=["smile", "rilco"], long_runs=[("HalfCheetah-v4", "smile")],
        fig5_task="HalfCheetah-v4",
        smile_budget=["--iterations", "60", "--eval-every", "20", "--filter-every", "20", "--min-trajectories", "3",
                      *SMOKE_EVAL],
        baseline_budget=["--num-samples", "7680", "--eval-every-samples", "2560", "--coil-pretrain", "10",
                         "--coil-updates-per-stage", "10", *SMOKE_EVAL],
        online_budget=["--env-steps", "1024", "--n-steps", "256", "--eval-every-samples", "512", *SMOKE_EVAL],
        fraction_online_budget=["--env-steps", "1024", "--n-steps", "256", "--eval-every-samples", "512", *SMOKE_EVAL],
        data_flags=["--n-per-level", "1", "--max-steps", "40"], data_dir="runs/smoke/data",
        ablation_tasks=[("HalfCheetah-v4", "noise")], ablation_methods=["smile", *SMILE_ABLATIONS, "bc"],
        spl={"HalfCheetah-v4": ""}, ckpt_online=["rilco"]),
    # QUICK: about 3.5 hours of one core. Offline methods at 2e6 samples (a tenth of the paper's budget; SMILE
    # reaches its expert on HalfCheetah by 1.6e6): seeds 0 and 1 on HalfCheetah and Hopper (the two strong
    # experts), seed 0 elsewhere; the online baselines only on HalfCheetah at their full 1e6 steps (20 min each);
    # Fig. 3 / Tab. 1 from full-budget seed-0 SMILE runs.
    "quick": Profile(
        tasks=TASKS, seeds=[0, 1], offline=["smile", "smile_no_filter", "naive_spl", "naive_spl_median", "bc", "ileed", "coil"],
        online=["gail", "rilco"], online_tasks=[], online_seeds=[],  # GAIL, RIL-Co: the long runs below
        reverse_tasks=["HalfCheetah-v4", "Hopper-v4"], ckpt_tasks=["Hopper-v4"],
        ckpt_methods=["smile", "smile_no_filter", "bc", "ileed", "coil"],
        fraction_tasks=["HalfCheetah-v4"], fraction_methods=["smile", "rilco"],
        long_runs=[("HalfCheetah-v4", m) for m in ["smile", "smile_no_filter", "bc", "ileed", "coil", "gail", "rilco"]]
        + [("Hopper-v4", "smile"), ("Walker2d-v4", "smile")],
        fig5_task="Hopper-v4",
        smile_budget=["--num-samples", "2e6"], baseline_budget=["--num-samples", "2e6"], online_budget=[],
        fraction_online_budget=["--env-steps", "300000"], data_flags=[], data_dir=None,
        task_seeds={"Walker2d-v4": [0], "Ant-v4": [0], "Humanoid-v4": [0], "Reacher-v4": [0]}, reverse_seeds=[0]),
    # ABLATION: SMILE vs BC at 2e6 samples, 3 seeds, one of BC's choices switched on at a time
    "ablation": Profile(
        tasks=[], seeds=[0, 1, 2], offline=[], online=[], online_tasks=[], online_seeds=[], reverse_tasks=[],
        ckpt_tasks=[], ckpt_methods=[], fraction_tasks=[], fraction_methods=[], long_runs=[], fig5_task="HalfCheetah-v4",
        smile_budget=["--num-samples", "2e6"], baseline_budget=["--num-samples", "2e6"], online_budget=[],
        fraction_online_budget=[], data_flags=[], data_dir=None,
        ablation_tasks=[("HalfCheetah-v4", "noise"), ("Walker2d-v4", "noise"), ("Hopper-v4", "checkpoints")],
        ablation_methods=["smile", *SMILE_ABLATIONS, "bc"],
        ablation_long=[("HalfCheetah-v4", "noise", "smile"), ("HalfCheetah-v4", "noise", "smile_normalize_obs")]),
    # MAIN3: the paper's main claims at the full budget on this machine, 3 seeds; the rest reduced where
    # the full budget does not fit (docs/reproducing.md: about 42 core-hours by measured run times)
    "main3": Profile(
        tasks=TASKS, seeds=[0, 1, 2], offline=["smile", "smile_no_filter", "naive_spl", "naive_spl_median", "bc", "ileed",
                                              "coil"],
        online=["gail", "rilco"], online_tasks=TASKS, online_seeds=[0, 1, 2],
        reverse_tasks=["HalfCheetah-v4", "Hopper-v4"], ckpt_tasks=["Hopper-v4", "HalfCheetah-v4"],
        ckpt_methods=["smile", "smile_no_filter", "bc", "ileed", "coil"],
        fraction_tasks=["HalfCheetah-v4", "Walker2d-v4"], fraction_methods=["smile", "rilco"], long_runs=[],
        fig5_task="Hopper-v4", smile_budget=[], baseline_budget=[], online_budget=MAIN3_ONLINE,
        fraction_online_budget=MAIN3_ONLINE, data_flags=[], data_dir=None,
        reduced={m: ["--num-samples", "2e6"] for m in ("naive_spl", "reverse", "checkpoints", "fraction")}),
    # ONLINE5E6: GAIL and RIL-Co on HalfCheetah at 5e6 env steps (5x their default), to show where the
    # 1e6 numbers are heading; about 1.7 core-hours a run, resumable
    "online5e6": Profile(
        tasks=["HalfCheetah-v4"], seeds=[0, 1, 2], offline=[], online=["gail", "rilco"],
        online_tasks=["HalfCheetah-v4"], online_seeds=[0, 1, 2], reverse_tasks=[], ckpt_tasks=[], ckpt_methods=[],
        fraction_tasks=[], fraction_methods=[], long_runs=[], fig5_task="HalfCheetah-v4", smile_budget=[],
        baseline_budget=[], online_budget=["--env-steps", "5000000"], fraction_online_budget=[], data_flags=[],
        data_dir=None),
    # MAIN5: the verdicts at the paper's 5 seeds and equal budgets (results/main5/claims.md): SMILE, w/o filtering,
    # BC, ILEED, COIL and naive SPL (median rule) at 2e7 samples on six tasks, the checkpoint setup (mixtures of
    # real SAC policies, no added noise) at 2e7 on Hopper, HalfCheetah and Walker2d, GAIL and RIL-Co at their
    # default 1e6 env steps; Fig. 7 (5% and 14% expert data, SMILE at 2e7 against RIL-Co at 1e6, for "beats and is
    # more stable than RIL-Co", and against BC and w/o filtering at 2e7, where near-expert data are scarce so that
    # "SMILE beats BC" can fail) on HalfCheetah and Walker2d at 3 seeds, launched last. A task's runs all read one
    # draw of its data set, with its SHA-256: main3's clean runs at the same commands are adopted where main5 made none
    # on another draw (see adopt(), other_draw()); `--estimate` gives the core-hours. Naive SPL with a fixed rule (ours: 0.01)
    # ran first at 2e6 samples, SMILE scored against it at the same samples (its curve cut there); group "spl"
    # runs it as the paper states Tab. 2, until its D is empty or 2e7 samples. On HalfCheetah, Walker2d and Humanoid,
    # whose main draw was made on another kind of CPU, Tab. 2 and Fig. 4 run on a second draw ("table2" at 2e6,
    # "spl" at 2e7), SMILE beside naive SPL, so that each comparison reads one draw. Fig. 4 (naive reverse at 2e6) on
    # Hopper and (table2) HalfCheetah. GAIL and RIL-Co also run in the checkpoint setup (Fig. 6)
    "main5": Profile(
        tasks=TASKS, seeds=[0, 1, 2, 3, 4],
        offline=["smile", "smile_no_filter", "naive_spl_median", "naive_spl", "bc", "ileed", "coil"],
        online=["gail", "rilco"], online_tasks=TASKS, online_seeds=[0, 1, 2, 3, 4], reverse_tasks=["Hopper-v4"],
        ckpt_tasks=["Hopper-v4", "HalfCheetah-v4", "Walker2d-v4"],
        ckpt_methods=["smile", "smile_no_filter", "bc", "ileed", "coil"],
        fraction_tasks=["HalfCheetah-v4", "Walker2d-v4"], fraction_methods=["smile", "rilco", "bc", "smile_no_filter"],
        fraction_seeds=[0, 1, 2], long_runs=[], fig5_task="Hopper-v4", smile_budget=[], baseline_budget=[], online_budget=[],
        fraction_online_budget=[], data_flags=[], data_dir=None, adopt="main3",
        reduced={k: ["--num-samples", "2e6"] for k in ("naive_spl", "reverse", "table2")},
        table2={"HalfCheetah-v4": ["smile", "naive_spl", "naive_reverse"], "Walker2d-v4": ["smile", "naive_spl"],
                "Humanoid-v4": ["smile", "naive_spl"]},
        spl={"Hopper-v4": "", "Reacher-v4": "", "HalfCheetah-v4": "table2", "Walker2d-v4": "table2", "Ant-v4": "",
             "Humanoid-v4": "table2"}, ckpt_online=["gail", "rilco"]),
    # SHORTFALL: SMILE with one choice changed, on the three tasks where it falls short, 3 seeds at 2e7 samples;
    # the defaults' runs are main5's seeds 0-2 (adopted once they land). Stage 2 (the other three tasks) only for an
    # arm that passes stage 1
    "shortfall": Profile(
        tasks=["Humanoid-v4", "Ant-v4", "Reacher-v4"], seeds=[0, 1, 2], offline=["smile", *SHORTFALL_ARMS], online=[],
        online_tasks=[], online_seeds=[], reverse_tasks=[], ckpt_tasks=[], ckpt_methods=[], fraction_tasks=[],
        fraction_methods=[], long_runs=[], fig5_task="Humanoid-v4", smile_budget=[], baseline_budget=[], online_budget=[],
        fraction_online_budget=[], data_flags=[], data_dir=None, adopt="main5",
        stage2_tasks=["Hopper-v4", "Walker2d-v4", "HalfCheetah-v4"]),
    # MIXTURES: the mixture study (results/mixtures/PREREGISTRATION.md): SMILE with its confidence guard at 2e7
    # samples, 5 seeds, on Fig. 6's checkpoint sets (main5's rows are the comparisons there), on two new mixtures of
    # real policies (every comparison runs beside it) and on the noise sets (against SMILE on the same draw: main5's
    # main runs on Hopper, its spl runs on the second draw of HalfCheetah and Walker2d)
    "mixtures": Profile(
        tasks=[], seeds=[0, 1, 2, 3, 4], offline=[], online=[], online_tasks=[], online_seeds=[], reverse_tasks=[],
        ckpt_tasks=[], ckpt_methods=[], fraction_tasks=[], fraction_methods=[], long_runs=[], fig5_task="",
        smile_budget=[], baseline_budget=[], online_budget=[], fraction_online_budget=[], data_flags=[], data_dir=None,
        mixtures=[("HalfCheetah-v4", "checkpoints", "", ["smile_confident"]),
                  ("Hopper-v4", "checkpoints", "", ["smile_confident"]),
                  ("Walker2d-v4", "checkpoints", "", ["smile_confident"]),
                  ("Hopper-v4", "noise", "", ["smile_confident"]),
                  ("HalfCheetah-v4", "noise", "table2", ["smile_confident"]),
                  ("Walker2d-v4", "noise", "table2", ["smile_confident"]),
                  ("HalfCheetah-v4", "independent_sac", "", ["smile_confident", "smile", "smile_no_filter", "bc", "ileed"]),
                  ("Hopper-v4", "medium_expert", "", ["smile_confident", "smile", "smile_no_filter", "bc", "ileed"])]),
    # CUSTOM: your own demonstrations, `--source ENV=minari:<id>` (or a D4RL .hdf5 / an .npz), one per task:
    # SMILE, SMILE w/o filtering and BC, 3 seeds, at the default budget
    "custom": Profile(
        tasks=[], seeds=[0, 1, 2], offline=["smile", "smile_no_filter", "bc"], online=[], online_tasks=[],
        online_seeds=[], reverse_tasks=[], ckpt_tasks=[], ckpt_methods=[], fraction_tasks=[], fraction_methods=[],
        long_runs=[], fig5_task="", smile_budget=[], baseline_budget=[], online_budget=[], fraction_online_budget=[],
        data_flags=[], data_dir=None),
    "paper": Profile(
        tasks=TASKS, seeds=[0, 1, 2, 3, 4], offline=["smile", "smile_no_filter", "naive_spl", "naive_spl_median", "bc", "ileed", "coil"],
        online=["gail", "rilco"], online_tasks=TASKS, online_seeds=[0, 1, 2, 3, 4],
        reverse_tasks=TASKS, ckpt_tasks=TASKS, ckpt_methods=["smile", "smile_no_filter", "bc", "gail", "rilco",
                                                             "ileed", "coil"],
        fraction_tasks=["HalfCheetah-v4", "Walker2d-v4"], fraction_methods=["smile", "rilco"],
        long_runs=[], fig5_task="Hopper-v4",
        smile_budget=[], baseline_budget=[], online_budget=[], fraction_online_budget=[], data_flags=[], data_dir=None),
}
FRACTIONS = [0.05, 0.14]  # App. "less proportion of expert data" (Fig. 7)


@dataclass
class Run:
    group: str  # main | reverse | checkpoints | fraction0.05 | fraction0.14 | long
    env: str
    method: str
    seed: int
    dataset: str
    argv: list = field(default_factory=list)  # the full command
    out: Path = None

    @property
    def name(self):
        return f"{self.group}/{self.env}/{self.method}_seed{self.seed}"

    def finished(self) -> bool:
        return run_state(self.out) == "finished"


def external(source) -> bool:
    """A data set the user brings (a Minari id, a D4RL .hdf5, or an .npz given with --source), not collect_demos'."""
    return str(source).startswith("minari:") or Path(str(source)).suffix in (".hdf5", ".h5")


def dataset_path(profile: str, env: str, setup: str = "noise", fraction: float | None = None, draw: str = "") -> Path:
    """The data set a run reads; draw="table2": a second file made by the same command (the Tab. 2 group's own draw)."""
    p = PROFILES[profile]
    if setup == "noise" and fraction is None and env in p.sources and not draw:
        return p.sources[env]  # --source: the user's own, used as given
    name = setup if fraction is None else f"{setup}_expert{fraction:g}"
    base = ROOT / p.data_dir if p.data_dir else ROOT / "data"
    return (base / draw if draw else base) / env / f"{name}.npz"


def dataset_command(profile: str, env: str, setup: str = "noise", fraction: float | None = None,
                    out: Path | None = None) -> list:
    cmd = [sys.executable, "collect_demos.py", "--env", env, "--setup", setup, *PROFILES[profile].data_flags,
           "--out", str(out or dataset_path(profile, env, setup, fraction))]
    return cmd + (["--expert-fraction", f"{fraction:g}"] if fraction is not None else [])


def make_run(profile: str, group: str, env: str, method: str, seed: int, dataset: Path, online_budget=None) -> Run:
    p = PROFILES[profile]
    out = ROOT / "runs" / profile / group / env / method / f"seed{seed}"
    common = ["--env", env, "--seed", str(seed), "--dataset", str(dataset), "--out", str(out)]
    if group in ("long", "ablation_long") and profile != "smoke":  # the default (paper) budget, the user's plain command
        budget_smile, budget_base, budget_online = [], [], []
    else:
        budget_smile, budget_base = p.smile_budget, p.baseline_budget
        budget_online = p.online_budget if online_budget is None else online_budget
        for key, flags in p.reduced.items() if group != "spl" else ():  # a reduced budget for this method or group
            if method == key or group.startswith(key):
                budget_smile = budget_base = flags
    arms = {**SMILE_VARIANTS, **SMILE_ABLATIONS, **SHORTFALL_ARMS}
    if method in arms:
        # the ablation's arms switch one of BC's choices on at a time, on top of the paper's raw observations
        raw = ["--no-normalize-obs"] if group.startswith("ablation") else []
        argv = [sys.executable, "smile.py", *common, *raw, *arms[method], *budget_smile]
    else:
        argv = [sys.executable, "-m", "baselines", "--algo", method, *common,
                *(budget_online if method in ONLINE else budget_base)]
    return Run(group, env, method, seed, str(dataset), argv, out)


def use_source(env: str, source: str) -> None:
    """--source ENV=DATASET: the custom profile trains on this data set for ENV (a file path becomes absolute)."""
    p = PROFILES["custom"]
    p.sources[env] = source if source.startswith("minari:") else str(Path(source).resolve())
    p.tasks = sorted(p.sources)
    p.fig5_task = p.tasks[0]


def plan(profile: str) -> list[Run]:
    """Every run of the profile, in the order they are launched (seed 0 of everything first)."""
    p, runs = PROFILES[profile], []
    for seed in p.seeds:
        for env in p.tasks:
            if seed not in (p.task_seeds or {}).get(env, p.seeds):
                continue
            runs += [make_run(profile, "main", env, m, seed, dataset_path(profile, env)) for m in p.offline]
            if env in p.online_tasks and seed in p.online_seeds:
                runs += [make_run(profile, "main", env, m, seed, dataset_path(profile, env)) for m in p.online]
        for env, methods_ in p.table2.items():
            runs += [make_run(profile, "table2", env, m, seed, dataset_path(profile, env, draw="table2")) for m in methods_]
        for env in p.reverse_tasks if seed in (p.reverse_seeds or p.seeds) else []:
            runs.append(make_run(profile, "reverse", env, "naive_reverse", seed, dataset_path(profile, env)))
        for env in p.ckpt_tasks:
            runs += [make_run(profile, "checkpoints", env, m, seed, dataset_path(profile, env, "checkpoints"))
                     for m in p.ckpt_methods + p.ckpt_online]
        for f in FRACTIONS:
            if profile in ("smoke", "quick") and seed != p.seeds[0]:  # Fig. 7: one seed in smoke and quick
                continue
            if p.fraction_seeds is not None and seed not in p.fraction_seeds:
                continue
            for env in p.fraction_tasks:
                runs += [make_run(profile, f"fraction{f:g}", env, m, seed, dataset_path(profile, env, "noise", f),
                                  online_budget=p.fraction_online_budget) for m in p.fraction_methods]
    for env, draw in p.spl.items():  # task by task, so that a task's five seeds land together
        runs += [make_run(profile, "spl", env, m, seed, dataset_path(profile, env, draw=draw))
                 for seed in p.seeds for m in ["naive_spl"] + ["smile"] * bool(draw)]
    for env, stem, draw, methods_ in p.mixtures:  # set by set, so that a set's five seeds land together
        group = f"mix_{stem}" + (f"_{draw}" if draw else "")  # one group per data set: a task has several
        runs += [make_run(profile, group, env, m, seed, dataset_path(profile, env, stem, draw=draw))
                 for seed in p.seeds for m in methods_]
    runs += [make_run(profile, "long", env, m, 0, dataset_path(profile, env)) for env, m in p.long_runs]
    for seed in p.seeds if p.ablation_tasks else []:
        runs += [make_run(profile, f"ablation_{setup}", env, m, seed, dataset_path(profile, env, setup))
                 for env, setup in p.ablation_tasks for m in p.ablation_methods]
    runs += [make_run(profile, "ablation_long", env, m, 0, dataset_path(profile, env, setup))
             for env, setup, m in p.ablation_long]
    if p.stage2_tasks:  # the shortfall ablation's stage 2: only for the arms that passed stage 1 (docs/reproducing.md)
        judged = judge_arms(results_dir(profile) / "runs" / "main")
        failed = {arm for arm, j in judged.items() if j["stage 1"] == "fails"}
        runs = [r for r in runs if r.method not in failed or aggregated(profile, r)]  # a failed arm makes no more runs
        passed = [arm for arm, j in judged.items() if j["stage 1"] == "passes"]
        runs += [make_run(profile, "main", env, m, seed, dataset_path(profile, env))
                 for seed in p.seeds for env in p.stage2_tasks for m in (["smile", *passed] if passed else [])]
    return runs


def datasets(profile: str) -> list[tuple[Path, list]]:
    """(path, collect_demos command) for every data set the plan reads, each once."""
    seen = {}
    for r in plan(profile):
        if r.dataset in seen or external(r.dataset) or r.dataset in map(str, PROFILES[profile].sources.values()):
            continue  # the user's own data set: nothing to make
        env, stem = Path(r.dataset).parent.name, Path(r.dataset).stem
        if stem in MIXTURES:
            seen[r.dataset] = (Path(r.dataset), [sys.executable, "collect_demos.py", "--env", env, *MIXTURES[stem][0],
                                                 "--out", str(r.dataset)])
            continue
        setup = "checkpoints" if stem == "checkpoints" else "noise"
        fraction = float(stem.split("_expert")[1]) if stem.startswith("noise_expert") else None
        seen[r.dataset] = (Path(r.dataset), dataset_command(profile, env, setup, fraction, Path(r.dataset)))
    return list(seen.values())


# ---------------------------------------------------------------------------------------------
# The shortfall ablation's two-stage rule (reproduction/shortfall.py reports it; plan() adds stage 2 from it)
# ---------------------------------------------------------------------------------------------
def load_runs(root: Path, env: str, method: str) -> list:
    """The aggregates of one method's seeds on one task under a profile's main/ folder."""
    return [json.loads(f.read_text()) for f in sorted((root / env).glob(f"{method}_seed*.json"))]


ARM_RULE = {"stage 1": PROFILES["shortfall"].tasks, "stage 2": PROFILES["shortfall"].stage2_tasks}
PAPER_STATES = {"smile_batch256_full": "the batch of 128 (App.)", "smile_passes5": "10 denoiser passes (App., Alg. 1)"}


def stage_outcome(verdicts: dict, stage: str) -> str:
    """"passes", "fails" or "waiting" for one stage from {task: verdict, or None while its runs have not landed}.
    "fails" as soon as the landed verdicts rule a pass out, "passes" as soon as they make it certain."""
    tasks = ARM_RULE[stage]
    v = [verdicts.get(e) for e in tasks]
    decided = [x for x in v if x is not None and not x.startswith("inconclusive (")]  # fewer than 3 seeds: not yet
    if stage == "stage 1":
        holds, against, open_ = decided.count("holds"), decided.count("does not hold"), len(tasks) - len(decided)
        if against or holds + open_ < 2:
            return "fails"
        return "passes" if holds >= 2 and not open_ else "waiting"
    if any(x not in ("holds", "level") for x in decided):
        return "fails"
    return "passes" if len(decided) == len(tasks) else "waiting"


def judge_arms(root=None, arms=None) -> dict:
    """Per arm: its verdict against SMILE with the defaults on every task with runs of both, each stage's outcome,
    and the decision."""
    root, out = root or results_dir("shortfall") / "runs" / "main", {}
    for arm in arms or SHORTFALL_ARMS:
        tasks = {}
        for env in ARM_RULE["stage 1"] + ARM_RULE["stage 2"]:
            a, b = load_runs(root, env, arm), load_runs(root, env, "smile")
            if a and b:
                tasks[env] = stats.beats(a, b, env)  # "n": the seeds of each
        verdicts = {e: t["verdict"] for e, t in tasks.items()}
        s1 = stage_outcome(verdicts, "stage 1")
        s2 = stage_outcome(verdicts, "stage 2") if s1 == "passes" else "not run" if s1 == "fails" else "waiting"
        if s1 == "fails" or s2 == "fails":
            decision = "stays a flag"
        elif s2 == "passes":
            decision = (f"stays a flag: the paper states {PAPER_STATES[arm]} (finding reported)" if arm in PAPER_STATES
                        else "becomes a default")
        elif s1 == "passes":
            decision = (f"stage 2: {arm} on {', '.join(ARM_RULE['stage 2'])}, seeds 0-2 "
                        f"(python -m reproduction.experiments --profile shortfall)")
        else:
            decision = "waiting for runs"
        out[arm] = {"tasks": tasks, "stage 1": s1, "stage 2": s2, "decision": decision}
    return out


# ---------------------------------------------------------------------------------------------
# Launching: every missing run is a Ray task (one CPU each) that runs the CLI's command line
# ---------------------------------------------------------------------------------------------
def run_state(out: Path) -> str:
    """What a run folder's summary.json says: 'finished' (also "finished: COIL's pool is empty" and "stopped: ...",
    the normal ends), 'diverged' (a rerun is refused: the run failed), or 'unfinished' (no summary, "interrupted",
    "running", or a file that does not parse: such a run is launched, and resumes from its last save), or
    'unreadable' (a summary whose status is not a string: launched the same way)."""
    try:
        summary = json.loads(smile.read_regular(Path(out) / "summary.json"))  # never waits on a pipe
    except (OSError, ValueError):
        return "unfinished"
    status = summary.get("status") if isinstance(summary, dict) else None
    if not isinstance(status, str):  # a summary of another shape: launched, the run resumes from its state.pt
        return "unreadable"
    if status.startswith(("finished", "stopped")):
        return "finished"
    return "diverged" if status == "diverged" else "unfinished"


def aggregated(profile: str, run: Run) -> bool:
    """The run's reduced JSON under results/<profile>/runs/ is there and parses (the raw run may be gone)."""
    try:
        return isinstance(json.loads((results_dir(profile) / "runs" / f"{run.name}.json").read_text()), dict)
    except (OSError, ValueError):
        return False


def data_changed(run: Run) -> bool:
    """The run folder's config.json records another data set than the file at run.dataset now (remade from a new
    expert): its results no longer belong to that data set, and the run is redone with --force."""
    try:
        made_on = json.loads(smile.read_regular(run.out / "config.json"))["dataset_sha256"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    if str(run.dataset).startswith("minari:"):

        return made_on != record.dataset_sha256(run.dataset)
    return Path(run.dataset).exists() and made_on != sha256_of(run.dataset)


def cli_of(argv: list) -> tuple:
    """(the module whose parse_args reads a run's command, the command's flags): smile (python smile.py ...), the
    baselines (python -m baselines ...), or (None, []) for another command."""
    if len(argv) > 1 and Path(argv[1]).name == "smile.py":
        return smile, argv[2:]
    if argv[1:3] == ["-m", "baselines"]:
        return methods, argv[3:]
    return None, []


def command_changed(run: Run) -> bool:
    """The run folder's config.json records other arguments than the plan's command gives now (a profile's budget or
    flags were changed after the run was made): it is not the planned run, so it is redone with --force, never mixed
    in. Compared: every argument the config records, resolved by the CLI's own parser (so a default that changed
    since counts, a flag spelled out at its default does not); not those that leave the computation alone (--out,
    --device, --threads, --force), nor the data set, which data_changed compares by its hash."""
    from dataclasses import asdict


    cli, flags = cli_of(run.argv)
    if cli is None:
        return False
    try:
        made = json.loads(smile.read_regular(run.out / "config.json"))
    except (OSError, ValueError):
        return False
    if not isinstance(made, dict):
        return False
    want = asdict(cli.parse_args(flags))
    skip = smile.RunFolder.IGNORED | {"dataset", "strict", "allow_env_mismatch"}
    return any(k in made and json.dumps(made[k]) != json.dumps(v) for k, v in want.items() if k not in skip)


def outdated(run: Run) -> bool:
    """The run folder holds a run of an older data set or of another command than the plan's: redo it with --force."""
    return data_changed(run) or command_changed(run)


def from_old_expert(profile: str, run: Run) -> bool:
    """The run's aggregate under results/<profile>/runs/ records another expert return than the shipped card's."""
    try:
        made_from = json.loads((results_dir(profile) / "runs" / f"{run.name}.json").read_text())["expert_return"]
    except (OSError, ValueError, KeyError, TypeError):
        return False  # no aggregate
    return replaced_expert(run.env, made_from, run.dataset)


def up_to_date(profile: str, run: Run) -> bool:
    """Done, and on the data sets of the shipped experts: a finished folder on the data set there now, or (no
    finished folder) an aggregate made from the shipped expert. Everything else is (re)run."""
    if run_state(run.out) == "finished":
        return not outdated(run)
    return aggregated(profile, run) and not from_old_expert(profile, run)


@functools.lru_cache(maxsize=None)
def _sha256(path: str, mtime_ns: int) -> str:

    return provenance.file_sha256(path)


def sha256_of(path) -> str:
    """The file's sha256, hashed once per version of the file (many runs share one data set)."""
    return _sha256(str(path), os.stat(path).st_mtime_ns)


def log_tail(log: Path, lines: int = 15) -> str:
    try:
        return "\n".join(log.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


def replaced_expert(env: str, made_from, dataset=None) -> bool:
    """An expert return recorded by a data set or a run is not the shipped card's: that expert was replaced. The card
    is experts/<env>/card.json, or that of the folder a MIXTURES data set is drawn from."""
    expert_dir = MIXTURES.get(Path(str(dataset)).stem, (None, "experts"))[1] if dataset else "experts"
    try:
        now = json.loads((ROOT / expert_dir / env / "card.json").read_text())["eval_return_mean"]
    except (OSError, KeyError, ValueError):
        return False  # no card to compare with (a custom expert dir)
    return made_from is not None and not np.isclose(float(made_from), now, rtol=0, atol=0.01)


def stale(path: Path) -> bool:
    """A data set is stale when the expert card it recorded (expert_return) is not the shipped card's."""
    try:
        made_from = np.load(path)["expert_return"]
    except (OSError, KeyError, ValueError):
        return False  # a file smile.py will report
    return replaced_expert(path.parent.name, made_from, path)


def make_datasets(profile: str, runs: list) -> None:
    """collect_demos.py for every data set a run of `runs` reads and that is missing (here, before dispatch)."""
    needed = {r.dataset for r in runs}
    for path, cmd in datasets(profile):
        if str(path) in needed and path.exists() and stale(path):
            raise SystemExit(f"error: {path.relative_to(ROOT)} was made from an older expert than "
                             f"experts/{path.parent.name}/ (its expert_return differs from the card's): remake it with\n"
                             f"  {' '.join(['python', *cmd[1:]])} --force\n"
                             f"and rerun the runs that read it, so that no result mixes old and new experts")
        if str(path) in needed and not path.exists():
            print("making", path.relative_to(ROOT), flush=True)
            r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            if r.returncode != 0:
                print(f"  could not make it: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}")


def command_words(command: str) -> list:
    """A recorded command as words, without its --out folder (and the baselines' old `baselines.py` spelling)."""
    words = command.split()
    if "--out" in words:
        k = words.index("--out")
        words = words[:k] + words[k + 2:]
    return [w for x in words for w in (["-m", "baselines"] if x == "baselines.py" else [x])]


def as_recorded(path) -> str:
    """A data set's path as a run's config records it: relative to the repository."""
    try:
        return str(Path(path).relative_to(ROOT))
    except ValueError:
        return str(path)


def draws(profile: str) -> dict:
    """{data set as the commands name it: the SHA-256s its aggregates under results/<profile>/runs/ record}. Runs
    of one profile that read one data set must all have read the same draw of it: collect_demos.py remakes a data
    set byte for byte on machines of one kind of CPU, and as another draw on another kind (results/REPORT.md)."""
    seen = {}
    for f in (results_dir(profile) / "runs").rglob("*.json"):
        try:
            agg = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(agg, dict) and agg.get("dataset") and agg.get("dataset_sha256"):
            seen.setdefault(agg["dataset"], set()).add(agg["dataset_sha256"])
    return seen


def other_draw(profile: str, run: Run, known: dict | None = None) -> str | None:
    """The SHA-256 this profile's runs of run.dataset were made on, when the file here is another draw of it (made
    on another kind of CPU): the run then waits for a machine that makes the profile's draw. None when the file
    here is that draw, is missing, is the user's own (--source), or no run of the profile has read it yet."""
    if external(run.dataset) or not Path(run.dataset).exists():
        return None
    recorded = (draws(profile) if known is None else known).get(as_recorded(run.dataset), set())
    if not recorded or sha256_of(run.dataset) in recorded:
        return None
    return sorted(recorded)[0]


def adopt(profile: str) -> int:
    """Copy into results/<profile>/runs/ the aggregates of PROFILES[profile].adopt (shortfall: main5) that are the
    same run: the same name (group, task, method, seed), the same command but its --out, made on a clean tree from
    start to end, from the shipped expert. Each keeps its own command, commit and curve, and gains "adopted_from".
    A run of this profile that already has a folder or an aggregate is left alone. Returns how many were adopted.
    The data set must be the same too: its file must be here, with exactly the per-trajectory returns and labels
    the aggregate recorded. Data sets remade on another kind of machine from the same expert and code have other
    returns (results/REPORT.md), and a run is adopted only where the profile's own runs of that data set (if any)
    were made on this draw too (other_draw), so that one profile's runs of a task never mix draws. An aggregate
    made before runs recorded their data set's SHA-256 (main3's) gets the file's, "dataset_sha256_by" labels.
    main5 adopts main3's clean runs at the same command (SMILE, w/o filtering, BC, ILEED and COIL at 2e7 on the
    tasks where main5 had made no run on another draw): today's code remakes them to the last digit on main3's draw
    (Reacher, SMILE, seed 0: every evaluation to 1.6e6 samples, 2026-12-20).
    NOTE: the same method and flags, not always the same bits: main3's runs were made over several commits, and
    one redone here (Hopper, w/o filtering, seed 0, first made on a dirty tree) ended at 3286 against 3297."""

    source = PROFILES[profile].adopt
    if source is None:
        return 0
    n, labels, known = 0, {}, draws(profile)
    for r in plan(profile):
        mine, theirs = results_dir(profile) / "runs" / f"{r.name}.json", results_dir(source) / "runs" / f"{r.name}.json"
        if mine.exists() or not theirs.exists() or run_state(r.out) != "unfinished" or (r.out / "config.json").exists():
            continue
        agg = json.loads(theirs.read_text())
        commits = [agg.get("git_commit", "-dirty"), agg["summary"].get("git_commit", "-dirty")]
        if (any(c.endswith("-dirty") for c in commits) or replaced_expert(r.env, agg.get("expert_return"))
                or command_words(agg["command"]) != command_words(" ".join(["python"] + record.recorded_argv(r.argv[1:])))):
            continue
        if not Path(r.dataset).exists():
            continue  # cannot tell whether it is the same data set
        if r.dataset not in labels:
            labels[r.dataset] = labels_of(record.read_demonstrations(r.dataset))
        if not same_labels(agg, labels[r.dataset]) or other_draw(profile, r, known):
            continue  # another draw of the data set, or not the one this profile's runs of it were made on
        sha = sha256_of(r.dataset)
        if agg.get("dataset_sha256", sha) != sha:
            continue
        if "dataset_sha256" not in agg:
            agg["dataset_sha256"] = sha
            agg["dataset_sha256_by"] = "labels: the file's per-trajectory returns and labels equal the ones recorded here"
        known.setdefault(as_recorded(r.dataset), set()).add(sha)
        agg["adopted_from"] = f"results/{source}/runs/{r.name}.json"
        mine.parent.mkdir(parents=True, exist_ok=True)
        record.write_text(mine, json.dumps(agg, separators=(",", ":")) + "\n")
        n += 1
    return n


def run_profile(profile: str, jobs: int = 1, only: str | None = None, address: str | None = None,
                gpus_per_run: float = 0.0, runs: list | None = None) -> dict:
    """Make the missing data sets, then run every unfinished run of the plan as a Ray task: `ray.init` on this
    machine with `jobs` CPUs, or join the cluster at `address`. A run whose process dies with the run still
    unfinished (a signal: killed, out of memory; or its Ray worker was lost twice) is retried once, and the retry
    resumes from its last save; a run that exits with an error (1, or 2 for a refused folder or flag) is not.
    Returns {run name: "done" | "FAILED ... with its log tail"}."""
    import ray
    from tqdm import tqdm

    if profile not in PROFILES or not (isinstance(jobs, int) and jobs >= 1):  # the notebook's papermill parameters
        raise SystemExit(f"run_profile: profile {profile!r} (one of {', '.join(PROFILES)}) and jobs {jobs!r} (a whole "
                         f"number, at least 1)")

    adopt(profile)
    runs = [r for r in (plan(profile) if runs is None else runs) if only is None or only in r.name]
    todo = [r for r in runs if not up_to_date(profile, r)]  # never redo a run, unless its expert was replaced
    status = {r.name: "already running elsewhere (a live process holds its folder)" for r in todo
              if record.folder_in_use(r.out)}
    todo = [r for r in todo if r.name not in status]  # another process writes its folder: never run it twice
    make_datasets(profile, todo)
    known, waiting = draws(profile), {}
    for r in todo:  # this machine remakes the data set as another draw than the profile's runs of it read
        if sha := other_draw(profile, r, known):
            waiting[r.name] = (f"waits: {Path(r.dataset).relative_to(ROOT)} here is another draw than the one "
                               f"{profile}'s runs of it read ({sha[:12]}...; a machine of another kind of CPU makes it)")
    todo = [r for r in todo if r.name not in waiting]
    print(f"{profile}: {len(runs) - len(todo) - len(status) - len(waiting)} of {len(runs)} runs finished, "
          f"{len(status)} running elsewhere, {len(waiting)} waiting for another machine's draw, {len(todo)} to go",
          flush=True)
    for name, line in waiting.items():
        print(f"{name}: {line}", flush=True)
    status.update(waiting)
    for name, line in status.items():
        print(f"{name}: {line}", flush=True)
    if not todo:
        return status
    if address:
        ray.init(address=address, log_to_driver=False)
    else:  # Ray nices its workers to 15, which starves a run next to any other job on the machine; and it SIGKILLs a
        # dead worker's children, where a run stopped by a forced cancel must get SIGTERM (die_with_worker) and say so
        os.environ.setdefault("RAY_worker_niceness", "0")
        os.environ.setdefault("RAY_kill_child_processes_on_worker_exit", "0")
        ray.init(num_cpus=jobs, num_gpus=None if gpus_per_run else 0, include_dashboard=False, log_to_driver=False,
                 object_store_memory=100 * 2**20)

    def execute(argv, cwd, log):  # in a Ray worker; a nested function, so Ray ships it by value
        """Run the CLI, its output appended to the run's log; returns (exit code, the last lines it printed, read
        back from where this attempt's output starts). The CLI writes to the log itself, not through a pipe to this
        worker: if the worker dies (a forced cancel), the CLI still has somewhere to write while it stops."""
        import ctypes
        import os
        import signal
        import subprocess
        import time

        def die_with_worker():  # Linux: the CLI gets SIGTERM if this worker dies, so no run outlives its launcher;
            # in a session of its own, Ray's SIGKILL of the dead worker's process group does not cut its stop short
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        with open(log, "a") as f:
            f.write(f"$ {' '.join(argv)}\n")
            f.flush()
            start = f.tell()
            proc = subprocess.Popen(argv, cwd=cwd, stdout=f, stderr=subprocess.STDOUT, preexec_fn=die_with_worker,
                                    start_new_session=True)
            try:
                while proc.poll() is None:
                    time.sleep(0.2)  # ray.cancel's KeyboardInterrupt is raised here, between two looks
            except BaseException:  # ray.cancel: stop the CLI this task started, by its handle
                proc.terminate()
                proc.wait()
                raise
        with open(log, "rb") as f:
            f.seek(max(start, os.path.getsize(log) - 65536))
            lines = f.read().decode(errors="replace").splitlines()
        return proc.returncode, "\n".join(line.split("\r")[-1] for line in lines[-15:])

    task = ray.remote(num_cpus=1, num_gpus=gpus_per_run, max_retries=1)(execute)  # max_retries: the worker died
    log_dir, tries, pending = ROOT / "runs" / profile / "logs", {}, {}

    def submit(r):
        log = log_dir / (r.name.replace("/", "_") + ".log")
        log.parent.mkdir(parents=True, exist_ok=True)
        if not (str(r.dataset).startswith("minari:") or Path(r.dataset).exists()):
            return False
        tries[r.name] = tries.get(r.name, 0) + 1
        argv = [*r.argv, "--force"] if outdated(r) else r.argv  # its folder holds a run of old data or flags: redo
        pending[task.remote(argv, str(ROOT), str(log))] = (r, log)
        return True

    bar = tqdm(total=len(todo), desc=f"{profile} runs", unit="run", smoothing=0)
    import signal

    stop = []  # Ctrl-C, SIGTERM: noted here, acted on between two waits (raised inside ray.wait it would be lost)
    handlers = {s: signal.signal(s, lambda signum, frame: stop.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for r in todo:
            if not submit(r):
                status[r.name] = "FAILED: no data set " + str(Path(r.dataset).relative_to(ROOT))
                bar.update(1)
        while pending and not stop:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)  # back to Python each second: signals
            if not ready:
                continue
            ref = ready[0]
            r, log = pending.pop(ref)
            try:
                rc, tail = ray.get(ref)
            except ray.exceptions.RayError as e:  # the worker died twice
                rc, tail = type(e).__name__, log_tail(log)
            state, died = run_state(r.out), not isinstance(rc, int) or rc < 0 or rc in (137, 143)  # a signal, or Ray
            if state in ("unfinished", "unreadable") and died and tries[r.name] < 2:
                bar.write(f"{r.name}: ended unfinished (exit {rc}); retrying once, from its last save")
                submit(r)
                continue
            if state == "finished":
                status[r.name] = "done"
            elif rc == 2 and record.folder_in_use(r.out):  # another process took the folder after the check above
                status[r.name] = "already running elsewhere (a live process holds its folder)"
            else:
                status[r.name] = f"FAILED ({state}, exit {rc}); {log.relative_to(ROOT)} ends with:\n{tail}"
            if state == "finished":
                try:  # results/<profile>/runs/: ready to commit as each run lands
                    aggregate_run(profile, r)
                except Exception as e:  # noqa: BLE001  never let one aggregate stop the runs in flight; but it failed
                    status[r.name] = (f"FAILED (finished, but not aggregated: {type(e).__name__}: {e}; fix the run "
                                      f"folder, then --aggregate retries)")
            bar.update(1)
            bar.write(f"{r.name}: {status[r.name].splitlines()[0]}")
        if stop:
            started = sum(record.folder_in_use(r.out) for r, _ in pending.values())  # the rest wait in Ray's queue
            held = stop_runs(pending)
            bar.close()
            print(f"interrupted ({signal.Signals(stop[0]).name}): {started - len(held)} run(s) in flight stopped "
                  f"at their last save (status 'interrupted'), {len(pending) - started} not started; rerun the same "
                  f"command to resume them"
                  + "".join(f"; {r.name} still holds its folder" for r in held), file=sys.stderr)
            raise SystemExit(128 + stop[0])
    finally:
        bar.close()
        ray.shutdown()
        for s, h in handlers.items():
            signal.signal(s, h)
    return status


def stop_runs(pending: dict, timeout: float = 120.0, grace: float = 15.0) -> list:
    """Stop the runs in flight through their Ray tasks, never by a PID read from a file: ray.cancel interrupts each
    task, which sends SIGTERM to the CLI it started through its Popen handle (execute); the CLI writes its
    "interrupted" summary and exits 143. A task still holding its folder after `grace` seconds (a cancel that did
    not reach it: seen on a loaded machine) is cancelled with force, which kills its worker, and the CLI gets
    SIGTERM from its parent's death (die_with_worker) and ends the same way. Then wait until every folder is let go.
    On a cluster the same calls reach the task on its node. Returns the runs that still hold their folder."""
    import time

    import ray

    for ref in pending:
        ray.cancel(ref)
    start = time.time()
    while time.time() < start + grace and any(record.folder_in_use(r.out) for r, _ in pending.values()):
        time.sleep(0.1)
    for ref, (r, _) in pending.items():
        if record.folder_in_use(r.out):
            ray.cancel(ref, force=True)
    held = [r for r, _ in pending.values()]
    while time.time() < start + timeout and held:
        time.sleep(0.1)
        held = [r for r in held if record.folder_in_use(r.out)]
    return held


# ---------------------------------------------------------------------------------------------
# Aggregates under results/<profile>/ (small, committed for the quick profile)
# ---------------------------------------------------------------------------------------------
def results_dir(profile: str) -> Path:
    return ROOT / "results" / profile if profile != "smoke" else ROOT / "runs" / "smoke" / "results"


def figures_dir(profile: str) -> Path:
    """figures/ for the quick profile (the README's figures), figures/<profile>/ for the other real ones."""
    if profile == "smoke":
        return ROOT / "runs" / "smoke" / "figures"
    return ROOT / "figures" if profile == "quick" else ROOT / "figures" / profile


def aggregate_run(profile: str, r: Run) -> bool:
    """Write results/<profile>/runs/<name>.json for one finished run (the launcher calls it as each run ends, so
    an interrupted profile keeps every aggregate it made). Returns whether the aggregate exists."""
    target = results_dir(profile) / "runs" / f"{r.name}.json"
    if r.finished() and data_changed(r):
        print(f"not aggregated, {r.name} ran on an older {Path(r.dataset).relative_to(ROOT)}: rerun it")
    elif r.finished() and command_changed(r):
        print(f"not aggregated, {r.name} ran with other arguments than the plan's now: rerun it")
    elif r.finished():
        try:
            reduced = summarize(r.out)
        except (OSError, ValueError, KeyError) as e:  # a damaged run file: the run counts as unfinished
            print(f"not aggregated, a file of {r.name} does not parse: {e}")
            return target.exists()
        target.parent.mkdir(parents=True, exist_ok=True)
        record.write_text(target, json.dumps(reduced, separators=(",", ":")) + "\n")  # atomic: a kill leaves no half file
    return target.exists()


def aggregate(profile: str) -> dict:
    """results/<profile>/runs/<group>/<env>/<method>_seed<k>.json for every finished run (kept if the raw run
    is gone), results/<profile>/fig5_conditioned_q.json and bench_decisions_<env>.json."""
    res, done = results_dir(profile), 0
    adopt(profile)
    for r in plan(profile):
        done += aggregate_run(profile, r)
    p = PROFILES[profile]
    fig5_run = make_run(profile, "main", p.fig5_task, "smile", p.seeds[0], dataset_path(profile, p.fig5_task))
    if fig5_run.finished():
        (res / "fig5_conditioned_q.json").write_text(json.dumps(conditioned_q_curves(fig5_run.out), indent=1) + "\n")
    fig4 = [make_run(profile, "main", env, "smile", p.seeds[0], dataset_path(profile, env)) for env in p.reverse_tasks]
    fig4 += [make_run(profile, "table2", env, "smile", p.seeds[0], dataset_path(profile, env, draw="table2"))
             for env, methods_ in p.table2.items() if "naive_reverse" in methods_]
    for r in fig4:  # Fig. 4's timing: the decisions of SMILE's trained seed-0 run, by pi_phi and by naive reverse
        env = r.env
        out = res / f"bench_decisions_{env}.json"
        if r.finished() and (not out.exists() or (r.out / "model.pt").stat().st_mtime > out.stat().st_mtime):
            decisions = "50" if profile == "smoke" else "1000"
            subprocess.run([sys.executable, "-m", "reproduction.bench_decisions", "--run", str(r.out), "--out", str(out),
                            "--decisions", decisions], cwd=ROOT, check=True, capture_output=True)
    print(f"{profile}: {done} of {len(plan(profile))} runs aggregated under {res.relative_to(ROOT)}")
    return {"aggregated": done, "planned": len(plan(profile))}


def budget_of(run: Run) -> float:
    """Samples (offline) or environment steps (GAIL, RIL-Co) the run's command asks for (the CLIs' defaults else)."""
    a = run.argv
    if "--env-steps" in a:
        return float(a[a.index("--env-steps") + 1])
    if "--num-samples" in a:
        return float(a[a.index("--num-samples") + 1])
    if "--iterations" in a:
        return float(a[a.index("--iterations") + 1]) * 128
    return 1e6 if run.method in ONLINE else 2e7


def estimate(profile: str, measured: str = "main3", only: str | None = None) -> dict:
    """Core-hours of the profile's unfinished runs, from the wall time per sample of the runs measured in
    results/<measured>/runs/ (main3: full budgets, this machine, one core per run, two runs at a time): the median
    over the same method and task, else over the method on every task, else SMILE's (a SMILE variant) or BC's (a
    baseline). The median, because a few of main3's runs shared the cores with a third process and took three
    times as long. An upper bound where a run stops early (COIL, naive SPL's median rule)."""
    rate, by_method = {}, {}
    for f in (results_dir(measured) / "runs").glob("*/*/*.json"):
        try:
            s = json.loads(f.read_text())["summary"]
        except (OSError, ValueError, KeyError):
            continue
        if s.get("samples") and s.get("wall_s"):
            method = f.stem.rsplit("_seed", 1)[0]
            rate.setdefault((method, f.parent.name), []).append(s["wall_s"] / s["samples"])
            by_method.setdefault(method, []).append(s["wall_s"] / s["samples"])
    hours, per_method = 0.0, {}
    for r in plan(profile):
        if up_to_date(profile, r) or only and only not in r.name:
            continue
        base = r.method if r.method in by_method else (
            "naive_spl" if r.method.startswith("naive_spl") else "smile" if r.method.startswith("smile") else "bc")
        x = rate.get((base, r.env)) or by_method.get(base) or [float("nan")]
        h = float(np.median(x)) * budget_of(r) / 3600
        hours += h
        per_method[r.method] = per_method.get(r.method, 0.0) + h
    return {"core_hours": hours, "per_method": per_method, "measured_on": f"results/{measured}/runs"}


def notebook_settings(environ=None) -> tuple:
    """reproduce.ipynb's (PROFILE, JOBS, LAUNCH) from SMILE_PROFILE, SMILE_JOBS and SMILE_LAUNCH, checked as main()
    checks --profile and --jobs: a bad value ends the cell with one line naming the variable (SystemExit)."""
    env = os.environ if environ is None else environ
    profile, jobs, launch = (env.get(k, d) for k, d in (("SMILE_PROFILE", "quick"), ("SMILE_JOBS", "2"),
                                                         ("SMILE_LAUNCH", "1")))
    if profile not in PROFILES:
        raise SystemExit(f"SMILE_PROFILE={profile!r} is not a profile: use one of {', '.join(PROFILES)}")
    if not (jobs.strip().isdigit() and int(jobs) >= 1):
        raise SystemExit(f"SMILE_JOBS={jobs!r} must be a whole number of runs at a time, at least 1")
    if launch not in ("0", "1"):
        raise SystemExit(f"SMILE_LAUNCH={launch!r} must be 1 (launch the missing runs) or 0 (only draw what is there)")
    if profile == "custom" and launch == "1":
        raise SystemExit("SMILE_PROFILE=custom launches with the launcher's --source (python -m reproduction.experiments"
                         " --profile custom --source ENV=DATASET); then draw it here with SMILE_LAUNCH=0")
    return profile, int(jobs), launch == "1"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", choices=list(PROFILES), default="quick")
    ap.add_argument("--jobs", type=int, default=1, help="CPUs of the local Ray instance: runs at a time, one per core")
    ap.add_argument("--address", default=None, help="join this Ray cluster (e.g. auto, or ray://host:10001) instead; "
                    "the workers need the repository at the same path (a shared file system)")
    ap.add_argument("--gpus-per-run", type=float, default=0.0, help="GPUs each run asks Ray for (the CLIs' --device "
                    "auto then uses it)")
    ap.add_argument("--source", action="append", default=[], metavar="ENV=DATASET",
                    help="profile custom: train on your own data set for ENV (minari:<id>, a D4RL .hdf5 or an .npz); "
                         "repeat for more tasks")
    ap.add_argument("--only", default=None, help="only runs whose name contains this, e.g. main/Hopper-v4")
    ap.add_argument("--list", action="store_true", help="print the plan with each run's state and exit")
    ap.add_argument("--aggregate", action="store_true", help="only (re)write results/<profile>/ from finished runs")
    ap.add_argument("--estimate", action="store_true", help="print the core-hours of the unfinished runs and exit")
    ap.add_argument("--measured", default="main3", help="--estimate: the profile whose run times give the rates (main3: "
                    "full-budget runs, two at a time on this 2-core machine)")
    a = ap.parse_args(argv)
    if a.jobs < 1 or a.gpus_per_run < 0:
        ap.error("--jobs must be positive and --gpus-per-run not negative")
    if a.source and a.profile != "custom" or a.profile == "custom" and not a.source:
        ap.error("--source goes with --profile custom, which needs at least one")
    for item in a.source:
        env, _, source = item.partition("=")
        if not env or not source:
            ap.error(f"--source {item!r}: expected ENV=DATASET, e.g. HalfCheetah-v5=minari:mujoco/halfcheetah/medium-v0")
        use_source(env, source)
    if a.estimate or a.list:
        adopt(a.profile)
    if a.estimate:
        e = estimate(a.profile, a.measured, a.only)
        for m, h in sorted(e["per_method"].items(), key=lambda kv: -kv[1]):
            print(f"{m:24s} {h:6.1f} core-hours")
        which = f" matching {a.only!r}" if a.only else ""
        print(f"{a.profile}: {e['core_hours']:.1f} core-hours of unfinished runs{which} (rates measured in "
              f"{e['measured_on']})")
        return 0
    if a.list:

        known = draws(a.profile)
        for r in plan(a.profile):
            if a.only and a.only not in r.name:
                continue
            state = run_state(r.out)
            if (state == "finished" and data_changed(r)) or (state != "finished" and from_old_expert(a.profile, r)):
                state = "old expert"
            elif command_changed(r):
                state = "other args"  # its folder ran other arguments than the plan's now: launching redoes it
            elif state != "finished" and aggregated(a.profile, r):
                state = "aggregated"
            elif state != "finished" and other_draw(a.profile, r, known):
                state = "other draw"  # this machine makes another draw of its data set: it runs on another kind
            if state != "finished" and record.folder_in_use(r.out):
                state = "running"  # a live process holds its folder
            cmd = record.recorded_argv(r.argv[1:])  # as the runs record it
            print(f"{state:10s} {r.name:55s} python {shlex.join(cmd)}")  # pasted into a shell, runs what it says
        return 0
    failed = {}
    if not a.aggregate:
        status = run_profile(a.profile, a.jobs, a.only, a.address, a.gpus_per_run)
        failed = {k: v for k, v in status.items() if v.startswith("FAILED")}
        for k, v in failed.items():
            print("failed:", k, v)
    aggregate(a.profile)
    return 1 if failed else 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except OSError as e:  # a full disk, no permission, a folder where a file goes: one line
        sys.exit(f"error: {e.strerror or e} ({e.filename or 'the launcher'})")
