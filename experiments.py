"""The runs behind reproduce.ipynb: one plan per profile, launched through the user-facing CLIs.

    python experiments.py --profile quick --list      # the plan and what is done
    python experiments.py --profile quick --jobs 2    # make the data sets, launch every missing run
    python experiments.py --profile quick --aggregate # (re)write results/quick/ from finished runs

A run is a command line of smile.py or baselines.py with its own --out folder under
runs/<profile>/. A run whose summary.json says "finished" is never redone, so a profile can be
completed over several sittings; an interrupted run is started again from scratch. Finished runs
are reduced to small JSON files under results/<profile>/runs/ (summarize_runs.summarize: command,
seed, commit, learning curve, filter log); the notebook draws every figure from those, so a fresh
clone renders the committed quick profile without the raw runs.

Profiles (the issue's names):
  smoke  one task, one seed, tiny budgets and tiny data sets (CI runs it; a few minutes)
  quick  our reduced budgets for 2 CPU cores (see QUICK below and the README for what and why)
  paper  six tasks, five seeds, 2e7 samples / 1e6 env steps, every method on every setup
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent
TASKS = ["Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "Ant-v4", "Humanoid-v4", "Reacher-v4"]  # paper's order
SMILE_VARIANTS = {"smile": [], "smile_no_filter": ["--no-filter"], "naive_spl": ["--naive-spl"],
                  "naive_reverse": ["--naive-reverse"]}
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
    baseline_budget: list  # flags added to every offline baselines.py run
    online_budget: list  # flags added to every online baselines.py run
    fraction_online_budget: list  # online flags for Fig. 7 (RIL-Co)
    data_flags: list  # flags added to every collect_demos.py call
    data_dir: str | None  # None: the default data/<env>/; else a folder of this profile's own data sets
    task_seeds: dict | None = None  # env -> its seeds for Fig. 2 / Tab. 2 where fewer than `seeds`
    reverse_seeds: list | None = None  # seeds of the naive reverse runs (default: `seeds`)


SMOKE_EVAL = ["--eval-episodes", "2", "--max-episode-steps", "30"]
PROFILES = {
    "smoke": Profile(
        tasks=["HalfCheetah-v4"], seeds=[0], offline=["smile", "smile_no_filter", "naive_spl", "bc", "ileed", "coil"],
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
        data_flags=["--n-per-level", "1", "--max-steps", "40"], data_dir="runs/smoke/data"),
    # QUICK: about 3.5 hours of one core. Offline methods at 2e6 samples (a tenth of the paper's budget; SMILE
    # reaches its expert on HalfCheetah by 1.6e6): seeds 0 and 1 on HalfCheetah and Hopper (the two strong
    # experts), seed 0 elsewhere; the online baselines only on HalfCheetah at their full 1e6 steps (20 min each);
    # Fig. 3 / Tab. 1 from full-budget seed-0 SMILE runs.
    "quick": Profile(
        tasks=TASKS, seeds=[0, 1], offline=["smile", "smile_no_filter", "naive_spl", "bc", "ileed", "coil"],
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
    "paper": Profile(
        tasks=TASKS, seeds=[0, 1, 2, 3, 4], offline=["smile", "smile_no_filter", "naive_spl", "bc", "ileed", "coil"],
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
        s = self.out / "summary.json"
        # "finished", "finished: COIL's pool is empty", "stopped: empty data set (naive SPL)"; not "interrupted"
        return s.exists() and json.loads(s.read_text()).get("status", "").startswith(("finished", "stopped"))


def dataset_path(profile: str, env: str, setup: str = "noise", fraction: float | None = None) -> Path:
    p = PROFILES[profile]
    name = setup if fraction is None else f"{setup}_expert{fraction:g}"
    base = ROOT / p.data_dir if p.data_dir else ROOT / "data"
    return base / env / f"{name}.npz"


def dataset_command(profile: str, env: str, setup: str = "noise", fraction: float | None = None) -> list:
    cmd = [sys.executable, "collect_demos.py", "--env", env, "--setup", setup, *PROFILES[profile].data_flags,
           "--out", str(dataset_path(profile, env, setup, fraction))]
    return cmd + (["--expert-fraction", f"{fraction:g}"] if fraction is not None else [])


def make_run(profile: str, group: str, env: str, method: str, seed: int, dataset: Path, online_budget=None) -> Run:
    p = PROFILES[profile]
    out = ROOT / "runs" / profile / group / env / method / f"seed{seed}"
    common = ["--env", env, "--seed", str(seed), "--dataset", str(dataset), "--out", str(out)]
    if group == "long" and profile != "smoke":  # the default (paper) budget, the user's plain command
        budget_smile, budget_base, budget_online = [], [], []
    else:
        budget_smile, budget_base = p.smile_budget, p.baseline_budget
        budget_online = p.online_budget if online_budget is None else online_budget
    if method in SMILE_VARIANTS:
        argv = [sys.executable, "smile.py", *common, *SMILE_VARIANTS[method], *budget_smile]
    else:
        argv = [sys.executable, "baselines.py", "--algo", method, *common,
                *(budget_online if method in ONLINE else budget_base)]
    return Run(group, env, method, seed, str(dataset), argv, out)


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
        for env in p.reverse_tasks if seed in (p.reverse_seeds or p.seeds) else []:
            runs.append(make_run(profile, "reverse", env, "naive_reverse", seed, dataset_path(profile, env)))
        for env in p.ckpt_tasks:
            runs += [make_run(profile, "checkpoints", env, m, seed, dataset_path(profile, env, "checkpoints"))
                     for m in p.ckpt_methods]
        for f in FRACTIONS:
            if profile != "paper" and seed != p.seeds[0]:  # Fig. 7: one seed in smoke and quick
                continue
            for env in p.fraction_tasks:
                runs += [make_run(profile, f"fraction{f:g}", env, m, seed, dataset_path(profile, env, "noise", f),
                                  online_budget=p.fraction_online_budget) for m in p.fraction_methods]
    runs += [make_run(profile, "long", env, m, 0, dataset_path(profile, env)) for env, m in p.long_runs]
    return runs


def datasets(profile: str) -> list[tuple[Path, list]]:
    """(path, collect_demos command) for every data set the plan reads, each once."""
    seen = {}
    for r in plan(profile):
        if r.dataset in seen:
            continue
        env, stem = Path(r.dataset).parent.name, Path(r.dataset).stem
        setup = "checkpoints" if stem == "checkpoints" else "noise"
        fraction = float(stem.split("_expert")[1]) if "_expert" in stem else None
        seen[r.dataset] = (Path(r.dataset), dataset_command(profile, env, setup, fraction))
    return list(seen.values())


# ---------------------------------------------------------------------------------------------
# Launching (subprocesses of the CLIs; a lock file keeps two launchers off the same run)
# ---------------------------------------------------------------------------------------------
def _lock(path: Path) -> bool:
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        try:
            pid = int(path.read_text() or 0)
            os.kill(pid, 0)  # the other launcher is alive: leave the run to it
            return False
        except (ValueError, ProcessLookupError):  # stale lock of a launcher that died
            path.unlink(missing_ok=True)
            return _lock(path)
    os.write(fd, str(os.getpid()).encode())
    os.close(fd)
    return True


def launch(run: Run, log_dir: Path) -> str:
    """Run one command to its end; 'done' if it finished, 'skipped' if another launcher has it."""
    lock = run.out.parent / f".{run.out.name}.lock"
    if run.finished():
        return "done"
    if not _lock(lock):
        return "skipped"
    try:
        log = log_dir / (run.name.replace("/", "_") + ".log")
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "w") as f:
            rc = subprocess.run(run.argv, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT).returncode
        if rc != 0 or not run.finished():
            return f"FAILED (exit {rc}), see {log.relative_to(ROOT)}"
        return "done"
    finally:
        lock.unlink(missing_ok=True)


def run_profile(profile: str, jobs: int = 1, only: str | None = None) -> dict:
    """Make the missing data sets, then every missing run, `jobs` at a time. Returns {run name: status}."""
    res = results_dir(profile) / "runs"
    runs = [r for r in plan(profile) if only is None or only in r.name]
    todo = [r for r in runs if not r.finished() and not (res / f"{r.name}.json").exists()]  # never redo a run
    needed = {r.dataset for r in todo}
    for path, cmd in datasets(profile):
        if str(path) in needed and not path.exists():
            print("making", path.relative_to(ROOT), flush=True)
            r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            if r.returncode != 0:
                print(f"  could not make it: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}")
    print(f"{profile}: {len(runs) - len(todo)} of {len(runs)} runs finished, {len(todo)} to go", flush=True)
    status, log_dir, t0 = {}, ROOT / "runs" / profile / "logs", time.time()

    def one(r):
        if not Path(r.dataset).exists():
            return r, "FAILED: no data set " + str(Path(r.dataset).relative_to(ROOT))
        return r, launch(r, log_dir)

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        for k, (r, s) in enumerate(pool.map(one, todo), 1):
            status[r.name] = s
            print(f"[{k}/{len(todo)} {(time.time() - t0) / 60:.1f} min] {r.name}: {s}", flush=True)
    return status


# ---------------------------------------------------------------------------------------------
# Aggregates under results/<profile>/ (small, committed for the quick profile)
# ---------------------------------------------------------------------------------------------
def results_dir(profile: str) -> Path:
    return ROOT / "results" / profile if profile != "smoke" else ROOT / "runs" / "smoke" / "results"


def figures_dir(profile: str) -> Path:
    return {"quick": ROOT / "figures", "paper": ROOT / "figures" / "paper"}.get(profile, ROOT / "runs" / "smoke" / "figures")


def aggregate(profile: str) -> dict:
    """results/<profile>/runs/<group>/<env>/<method>_seed<k>.json for every finished run (kept if the raw run
    is gone), results/<profile>/fig5_conditioned_q.json and bench_decisions_<env>.json."""
    from summarize_runs import summarize

    res, done = results_dir(profile), 0
    for r in plan(profile):
        target = res / "runs" / f"{r.name}.json"
        if r.finished():
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(json.dumps(summarize(r.out), separators=(",", ":")) + "\n")
        done += target.exists()
    p = PROFILES[profile]
    fig5_run = make_run(profile, "main", p.fig5_task, "smile", p.seeds[0], dataset_path(profile, p.fig5_task))
    if fig5_run.finished():
        (res / "fig5_conditioned_q.json").write_text(json.dumps(conditioned_q_curves(fig5_run.out), indent=1) + "\n")
    for env in p.reverse_tasks:
        r = make_run(profile, "main", env, "smile", p.seeds[0], dataset_path(profile, env))
        out = res / f"bench_decisions_{env}.json"
        if r.finished() and not out.exists():
            decisions = "50" if profile == "smoke" else "1000"
            subprocess.run([sys.executable, "bench_decisions.py", "--run", str(r.out), "--out", str(out),
                            "--decisions", decisions], cwd=ROOT, check=True, capture_output=True)
    print(f"{profile}: {done} of {len(plan(profile))} runs aggregated under {res.relative_to(ROOT)}")
    return {"aggregated": done, "planned": len(plan(profile))}


def conditioned_q_curves(run_dir: Path, steps=(3, 5, 7), seed: int = 0) -> dict:
    """App. Fig. 5: mean Q_{t'}(pi^0 | pi^k) and Q_{t'}(pi^k | pi^0) over t' = 0..T on the run's data set.
    The demonstrations are pi^0 (as in the paper); pi^k is them diffused by k steps, a_k = a_0 + sigma_k eps."""
    import numpy as np
    import torch

    import plumbing
    import smile

    args, den, _ = smile.load_run(run_dir)
    data = np.load(args.dataset)
    obs, act_0 = torch.as_tensor(data["observations"]), torch.as_tensor(data["actions"])
    _, sigmas = smile.diffusion_schedule(args)
    gen = torch.Generator().manual_seed(seed)
    out = {"run": str(Path(run_dir).relative_to(ROOT)) if Path(run_dir).is_relative_to(ROOT) else str(run_dir),
           "env": args.env, "T": args.T, "n_pairs": len(obs), "git_commit": plumbing.git_commit(), "seed": seed,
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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", choices=list(PROFILES), default="quick")
    ap.add_argument("--jobs", type=int, default=1, help="runs at a time (one per core)")
    ap.add_argument("--only", default=None, help="only runs whose name contains this, e.g. main/Hopper-v4")
    ap.add_argument("--list", action="store_true", help="print the plan with each run's state and exit")
    ap.add_argument("--aggregate", action="store_true", help="only (re)write results/<profile>/ from finished runs")
    a = ap.parse_args(argv)
    if a.jobs < 1:
        ap.error("--jobs must be positive")
    if a.list:
        for r in plan(a.profile):
            state = "finished" if r.finished() else ("running" if (r.out.parent / f".{r.out.name}.lock").exists()
                                                     else "missing")
            print(f"{state:9s} {r.name:55s} {' '.join(r.argv[1:])}")
        return
    if not a.aggregate:
        status = run_profile(a.profile, a.jobs, a.only)
        failed = {k: v for k, v in status.items() if v.startswith("FAILED")}
        for k, v in failed.items():
            print("failed:", k, v)
    aggregate(a.profile)


if __name__ == "__main__":
    main()
