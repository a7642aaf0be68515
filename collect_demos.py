"""Experts and noisy demonstrations for SMILE.

"Good Better Best: Self-Motivated Imitation Learning for noisy Demonstrations"
(ICLR 2024 submission, arXiv 2310.15815), Sec. 4.1 "Datasets" and Appendix
"Results on the experiment setup of checkpoints" / "less proportion of expert data".

    python collect_demos.py --env HalfCheetah-v4                     # data/HalfCheetah-v4/noise.npz
    python collect_demos.py --env HalfCheetah-v4 --setup checkpoints # data/.../checkpoints.npz
    python collect_demos.py --env Hopper-v4 --expert-fraction 0.05   # data/.../noise_expert0.05.npz
    python collect_demos.py --env Hopper-v4 --train-expert --steps 300000
    python collect_demos.py --env Hopper-v4 --ship-checkpoint 500000  # a checkpoint of that run as the expert
    python collect_demos.py --env Hopper-v4 --to-minari smile/hopper-noise-v0  # data/.../noise.npz as a Minari data set

Noise model (Sec. 4.1, the authors' SAC_collect.py): for each noise level sigma in
{0, .05, .1, .2, .3, .4, .6, .7, .8, .9, 1.0} we record 10 trajectories of at most 1000 steps with
    a = pi_E(s) + sigma * z,   z ~ N(0, I),
where pi_E is the deterministic SB3 SAC expert.
NOTE: like the authors, the noisy action is executed *and* stored unclipped; MuJoCo clamps it to
the actuator's ctrlrange inside the simulator. Methods that need actions inside the box clip
them themselves (smile.py does not need to).

File format (.npz, read by smile.py and the baselines; the names are fixed):
    observations (N, obs_dim) float32, actions (N, act_dim) float32, rewards (N,) float32,
    terminals (N,) bool, timeouts (N,) bool,
    traj_lengths (M,) int64, traj_returns (M,) float64, traj_noise (M,) float64 (NaN: no level),
    traj_checkpoint (M,) int64 (only with --setup checkpoints), env_id (str), expert_return (float).
Trajectories are stored contiguously, in the order of traj_lengths.

Experts live in experts/<env>/: expert.pt (the SB3 SAC actor, saved with `Actor.save`, loaded with
`Actor.load`), checkpoints/actor_<steps>.pt and card.json. Storing the actor alone keeps the six
experts small; the full SAC model and replay buffer for resuming go to experts/<env>/_train/
(ignored by git).

Seeds: demonstration episodes use env seeds 10_000 + seed * 1000 + k (k = trajectory index);
smile.py evaluates with seeds from 100_000 on, so demonstrations and evaluation never share starts.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import smile
from plumbing import record
from plumbing.record import ROOT as HERE
from smile import ENVS, arg

NOISE_LEVELS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.6, 0.7, 0.8, 0.9, 1.0)  # the authors' list
DEMO_SEED_BASE = 10_000


# ---------------------------------------------------------------------------------------------
# Arguments (smile.py's flag builder: one flag per field)
# ---------------------------------------------------------------------------------------------
@dataclass
class Args:
    env: str = arg("HalfCheetah-v4", f"task id, one of {', '.join(ENVS)}, their -v5 versions (an expert carried over "
                   "with --carry-over-from, or trained), or another MuJoCo id")
    setup: str = arg("noise", "'noise': Gaussian noise levels (Sec. 4.1); 'checkpoints': SAC checkpoints (Fig. 6)",
                     choices=("noise", "checkpoints"))
    expert_fraction: float | None = arg(None, "share of noise-0 trajectories, in (0, 1) (Fig. 7 uses 0.05 and 0.14; "
                                        "default: 10 per level, 9.1%)")
    n_per_level: int = arg(10, "trajectories per noise level or per checkpoint (Sec. 4.1: ten)", ">=1")
    levels: tuple = arg(NOISE_LEVELS, "noise std levels")
    max_steps: int = arg(1000, "maximum trajectory length (the authors' max_length; capped by the task's limit)", ">=1")
    seed: int = arg(0, "seed for the noise and the episodes' starts", "seed")
    out: str | None = arg(None, "output .npz (default data/<env>/<setup>.npz)")
    force: bool = arg(False, "overwrite an existing output")
    expert_dir: str = arg(str(HERE / "experts"), "folder holding <env>/expert.pt")
    train_expert: bool = arg(False, "train the SB3 SAC expert from scratch (resumes if interrupted)")
    backend: str = arg("sb3", "SAC for --train-expert: 'sb3' (PyTorch) or 'sbx' (JAX, optional `pip install sbx-rl`, "
                       "about 2x faster)", choices=("sb3", "sbx"))
    steps: int = arg(300_000, "SAC environment steps for --train-expert", ">=1")
    learning_starts: int = arg(100, "SAC steps of uniform random actions before learning (SB3's default 100; rl-zoo "
                               "uses 10000 on MuJoCo)", ">=0")
    n_checkpoints: int = arg(10, "checkpoints saved by --train-expert; --setup checkpoints draws this many, evenly "
                             "spread over the training", ">=1")
    checkpoint_steps: tuple = arg((), "--setup checkpoints: exactly these checkpoints (training steps), in place of "
                                  "--n-checkpoints spread evenly; e.g. a D4RL-style medium-expert set: one medium "
                                  "checkpoint and the expert's, --n-per-level trajectories each")
    eval_episodes: int = arg(10, "episodes of evaluate_policy for the expert card", ">=1")
    import_run: str | None = arg(None, "folder of SB3 SAC zips (sac_<steps>_steps.zip) to ship as this env's expert "
                                 "(actor only)")
    ship_checkpoint: int | None = arg(None, "ship checkpoint STEP of the --train-expert run in --expert-dir as the "
                                      "expert (later checkpoints move to checkpoints_after_expert/)")
    import_sb3: str | None = arg(None, "one SB3 SAC model (.zip of SB3 1.x or 2.x, e.g. the authors' experts) to ship "
                                 "as this env's expert; only its policy.pth is read (its pickled gym spaces never are)")
    carry_over_from: str | None = arg(None, "use this task version's expert (e.g. HalfCheetah-v4) for --env (e.g. "
                                      "HalfCheetah-v5) when the spaces match; its return on --env goes into the card")
    to_minari: str | None = arg(None, "write the data set as a Minari data set (e.g. smile/hopper-noise-v0) in the "
                                "local store (MINARI_DATASETS_PATH, else ~/.minari/datasets)")
    from_npz: str | None = arg(None, "the .npz that --to-minari writes (default data/<env>/<setup>.npz)")

    def __post_init__(self):
        smile.check_ranges(self)
        self.levels = tuple(self.levels)
        if self.expert_fraction is not None and not 0.0 < self.expert_fraction < 1.0:
            raise ValueError("--expert-fraction must lie strictly between 0 and 1")
        if bad := [v for v in self.levels if not (math.isfinite(v) and v >= 0)]:  # before any rollout
            raise ValueError(f"--levels are noise stds, finite and >= 0 (got {', '.join(map(str, bad))})")
        if self.out is not None and not self.out.endswith(".npz"):
            raise ValueError(f"--out {self.out}: a data set is an .npz file (pass --out {self.out}.npz)")


def parse_args(argv=None) -> Args:
    return smile.parse_args(argv, Args, __doc__.split("\n\n")[0], groups={"paper": "the experts and the data sets"})


# ---------------------------------------------------------------------------------------------
# Environment and expert
# ---------------------------------------------------------------------------------------------
def expert_path(args: Args) -> Path:
    """experts/<env>/expert.pt, or the actor a carried-over expert's card points to (a -v5 task's -v4 expert)."""
    card = Path(args.expert_dir) / args.env / "card.json"
    carried = read_card(card).get("expert_from")
    if carried is not None and not (isinstance(carried, str) and re.fullmatch(r"[\w.\-]+/expert\.pt", carried)
                                    and ".." not in carried):  # the expert is unpickled: only the expert folder's own
        raise SystemExit(f"error: {card}: expert_from must name <task>/expert.pt in {args.expert_dir}, not {carried!r}")
    return Path(args.expert_dir) / carried if carried else Path(args.expert_dir) / args.env / "expert.pt"


def carry_over(args: Args) -> None:
    """Use the expert of another version of the task (--carry-over-from HalfCheetah-v4 for --env HalfCheetah-v5) when
    the spaces match: its return measured on --env goes into experts/<env>/card.json, which points to its weights
    (no copy). Whether it is good enough there is the card's measured return: compare it with the source's."""
    source = Path(args.expert_dir) / args.carry_over_from / "expert.pt"
    env = smile.make_env(args.env)
    actor = load_actor(source, env)  # refuses other spaces
    mean, std = evaluate_actor(actor, args.env, args.eval_episodes)
    src_mean, src_std = evaluate_actor(actor, args.carry_over_from, args.eval_episodes)
    out_dir = Path(args.expert_dir) / args.env
    out_dir.mkdir(parents=True, exist_ok=True)
    card = {"env_id": args.env, "expert_from": f"{args.carry_over_from}/expert.pt", "eval_return_mean": round(mean, 2),
            "eval_return_std": round(std, 2), "eval_episodes": args.eval_episodes,
            "eval": "evaluate_policy(deterministic=True) on a Monitor env, reset seed 2026",
            "source_return_now": {"env": args.carry_over_from, "mean": round(src_mean, 2), "std": round(src_std, 2)},
            **library_versions(),
            "made_by": f"python collect_demos.py --env {args.env} --carry-over-from {args.carry_over_from}"}
    (out_dir / "card.json").write_text(json.dumps(card, indent=1) + "\n")
    print(f"{args.env}: the {args.carry_over_from} expert returns {mean:.1f} +- {std:.1f} here ({src_mean:.1f} +- "
          f"{src_std:.1f} on {args.carry_over_from}); wrote {record.repo_path(out_dir / 'card.json')}")


def read_card(path: Path) -> dict:
    """An expert's card.json ({} where there is none); a damaged one is one line."""
    if not path.exists():
        return {}
    try:
        card = json.loads(smile.read_regular(path, follow=True))
    except ValueError as e:
        raise SystemExit(f"error: {path} is not a readable card ({str(e).splitlines()[0][:120]}): restore it "
                         f"(git checkout {path}) or make the expert again") from None
    if not isinstance(card, dict):
        raise SystemExit(f"error: {path} holds {type(card).__name__}, not an expert's card: restore it (git checkout {path})")
    return card


def load_actor(path: Path, env):
    """Load an SB3 SAC actor (`Actor.load`), after its zip's CRC-32s (a flipped byte would change a weight silently),
    and check that it matches the env's spaces."""
    from stable_baselines3.sac.policies import Actor

    if not path.exists():
        raise SystemExit(f"error: no expert at {path}. Train one with:\n"
                         f"    python collect_demos.py --env {env.spec.id} --train-expert")
    try:
        smile.check_zip(smile.read_regular(path, follow=True), str(path))
        actor = Actor.load(str(path), device="cpu")
    except (ValueError, RuntimeError, EOFError, KeyError) as e:
        raise SystemExit(f"error: {str(e).splitlines()[0][:200]}: restore it (git checkout {path}) or train the expert "
                         f"again (--train-expert)") from None
    if (actor.observation_space.shape != env.observation_space.shape
            or actor.action_space.shape != env.action_space.shape):
        raise SystemExit(f"error: expert {path} has spaces obs{actor.observation_space.shape}/"
                         f"act{actor.action_space.shape}, but {env.spec.id} has obs"
                         f"{env.observation_space.shape}/act{env.action_space.shape}")
    return actor


def library_versions() -> dict:
    import gymnasium
    import mujoco
    import stable_baselines3
    import torch

    versions = {"stable_baselines3": stable_baselines3.__version__, "gymnasium": gymnasium.__version__,
                "mujoco": mujoco.__version__, "torch": torch.__version__, "numpy": np.__version__}
    for name in ("sbx", "jax"):  # the optional --backend sbx, when it was used
        if name in sys.modules:
            versions[name] = getattr(sys.modules[name], "__version__", "unknown")
    return versions


def evaluate_actor(actor, env_id: str, n_episodes: int, seed: int = 2026, max_steps: int | None = None):
    """Mean and std of the deterministic return with SB3's evaluate_policy on a Monitor-wrapped env."""
    import gymnasium as gym
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    env = gym.make(env_id, max_episode_steps=max_steps) if max_steps else gym.make(env_id)
    env = Monitor(env)
    env.reset(seed=seed)
    mean, std = evaluate_policy(actor, env, n_eval_episodes=n_episodes, deterministic=True)
    env.close()
    return float(mean), float(std)


def sb3_actor(env, state_dict=None):
    """An SB3 SAC `Actor` (MlpPolicy defaults: 256-256 ReLU, tanh-squashed Gaussian) for env's spaces."""
    from stable_baselines3.sac.policies import SACPolicy

    actor = SACPolicy(env.observation_space, env.action_space, lr_schedule=lambda _: 3e-4).actor
    if state_dict is not None:
        actor.load_state_dict(state_dict)
    return actor.eval()


def sbx_to_sb3_actor(model, env):
    """The actor of an sbx (JAX) SAC as an SB3 `Actor`: the same network (Dense_0-1 hidden, Dense_2 the
    mean, Dense_3 the log-std; flax kernels are (in, out), torch weights (out, in)), so the shipped
    experts load with requirements.txt alone. Deterministic actions are tanh(mean) in both."""
    import torch

    p = model.policy.actor_state.params["params"]
    names = ["latent_pi.0", "latent_pi.2", "mu", "log_std"]
    sd = {}
    for i, name in enumerate(names):
        sd[f"{name}.weight"] = torch.as_tensor(np.asarray(p[f"Dense_{i}"]["kernel"]).T.copy())
        sd[f"{name}.bias"] = torch.as_tensor(np.asarray(p[f"Dense_{i}"]["bias"]).copy())
    return sb3_actor(env, sd)


def train_expert(args: Args) -> None:
    """SAC with SB3 defaults (MlpPolicy 256-256, lr 3e-4, batch 256, buffer 1e6, tau 0.005, gamma 0.99,
    automatic entropy), as the authors' experts had; checkpoints every steps/n_checkpoints; resumable.
    --backend sbx runs the same algorithm and defaults in JAX (sbx-rl); its actor is shipped in SB3 format."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import Logger
    from tqdm import tqdm

    torch.set_num_threads(1)  # one process per core beats one process with two threads here
    if args.backend == "sbx":
        os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
        try:
            from sbx import SAC
        except ImportError:
            raise SystemExit("error: --backend sbx needs the optional package sbx-rl: pip install sbx-rl") from None
        export = lambda model: sbx_to_sb3_actor(model, smile.make_env(args.env))  # noqa: E731  (the task's own spaces)
    else:
        from stable_baselines3 import SAC

        export = lambda model: model.actor  # noqa: E731
    out_dir = Path(args.expert_dir) / args.env
    ckpt_dir, train_dir = out_dir / "checkpoints", out_dir / "_train"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    train_dir.mkdir(parents=True, exist_ok=True)
    every = max(1, args.steps // args.n_checkpoints)
    state_file = train_dir / "state.json"
    resume = (train_dir / "model.zip").exists() and state_file.exists()
    state = json.loads(state_file.read_text()) if resume else {"wall_s": 0.0, "obs_float32": True}
    # The replay buffer stores observations as float32 (the networks see float32 anyway): a 1M-transition
    # Humanoid buffer is then 3 GB, not 6. Runs begun before this option resume with the task's float64.
    env = smile.make_env(args.env)
    if state.get("obs_float32", False):
        import gymnasium as gym

        env = gym.wrappers.DtypeObservation(env, np.float32)
    if resume:
        if state.get("backend", "sb3") != args.backend:
            raise SystemExit(f"error: {train_dir} holds a --backend {state.get('backend', 'sb3')} run; "
                             f"resume it with that backend or remove the folder")
        if state["target_steps"] != args.steps:
            print(f"note: resuming a run that targeted {state['target_steps']} steps; now {args.steps}")
        model = SAC.load(train_dir / "model.zip", env=env, device="cpu")
        model.load_replay_buffer(train_dir / "replay_buffer.pkl")
        print(f"resuming {args.env} SAC from {model.num_timesteps} steps")
    else:
        model = SAC("MlpPolicy", env, seed=args.seed, learning_starts=args.learning_starts, device="cpu", verbose=0)
        state["learning_starts"] = args.learning_starts
    model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's own would leave an empty tmp/SB3-<time> folder
    state.update(target_steps=args.steps, seed=state.get("seed", args.seed), backend=args.backend)
    t_start, wall_before = time.time(), state["wall_s"]

    class Checkpoints(BaseCallback):
        def _on_training_start(self):
            self.bar = tqdm(total=args.steps, initial=self.model.num_timesteps, desc=f"SAC {args.env}",
                            unit="step", smoothing=0.05, mininterval=5)

        def _on_step(self):
            self.bar.update(1)
            n = self.model.num_timesteps
            if n % every == 0:
                record.atomic_write(ckpt_dir / f"actor_{n}.pt", lambda p: export(self.model).save(str(p)))
                record.atomic_write(train_dir / "model.zip", lambda p: self.model.save(p))
                record.atomic_write(train_dir / "replay_buffer.pkl", lambda p: self.model.save_replay_buffer(p))
                state["wall_s"] = wall_before + time.time() - t_start
                record.atomic_write(state_file, lambda p: p.write_text(json.dumps(state)))
                ep = [e["r"] for e in self.model.ep_info_buffer][-5:]
                self.bar.write(f"checkpoint {n}: recent training return {np.mean(ep) if ep else float('nan'):.0f}")
            return True

        def _on_training_end(self):
            self.bar.close()

    remaining = args.steps - model.num_timesteps
    if remaining > 0:
        model.learn(remaining, callback=Checkpoints(), reset_num_timesteps=False)
    wall = wall_before + time.time() - t_start
    actor = export(model)
    mean, std = evaluate_actor(actor, args.env, args.eval_episodes)
    print(f"{args.env} expert after {model.num_timesteps} steps: {mean:.1f} +- {std:.1f} "
          f"({args.eval_episodes} deterministic episodes)")
    actor.save(str(out_dir / "expert.pt"))
    state["steps_done"] = int(model.num_timesteps)
    record.atomic_write(state_file, lambda p: p.write_text(json.dumps(state)))
    made_by, algorithm = recipe(args.env, state)
    write_card(out_dir, args.env, steps=int(model.num_timesteps), seed=state["seed"], wall_s=wall,
               mean=mean, std=std, episodes=args.eval_episodes, source=made_by, algorithm=algorithm)


def recipe(env_id: str, state: dict) -> tuple[str, str]:
    """The command that remakes a --train-expert run, and its algorithm, from the run's state.json."""
    backend, seed = state.get("backend", "sb3"), state.get("seed", Args.seed)
    ls = state.get("learning_starts", Args.learning_starts)
    flags = " --backend sbx" if backend == "sbx" else ""
    flags += f" --seed {seed}" if seed != Args.seed else ""
    flags += f" --learning-starts {ls}" if ls != Args.learning_starts else ""
    algorithm = (("sbx SAC (JAX), MlpPolicy, SB3 defaults" if backend == "sbx" else "SB3 SAC, MlpPolicy, SB3 defaults")
                 + (f" but learning_starts {ls}" if ls != Args.learning_starts else "")
                 + ("; actor exported to SB3 format" if backend == "sbx" else ""))
    return f"python collect_demos.py --env {env_id} --train-expert{flags} --steps {state['target_steps']}", algorithm


def ship_checkpoint(args: Args) -> None:
    """Ship checkpoint STEP of a --train-expert run as the expert (SAC on Hopper peaks and then falls: the final
    model need not be the best). The later checkpoints move to checkpoints_after_expert/, so that the checkpoint
    setup draws from the expert's own training, up to it."""
    out_dir = Path(args.expert_dir) / args.env
    ckpt_dir, step = out_dir / "checkpoints", args.ship_checkpoint
    state_file = out_dir / "_train" / "state.json"
    if not state_file.exists():
        raise SystemExit(f"error: {state_file} is missing: --ship-checkpoint ships a checkpoint of a --train-expert run")
    have = sorted(int(p.stem.split("_")[1]) for p in ckpt_dir.glob("actor_*.pt"))
    if step not in have:
        raise SystemExit(f"error: no checkpoint {step} in {ckpt_dir}; there are: {', '.join(map(str, have)) or 'none'}")
    env = smile.make_env(args.env)
    actor = load_actor(ckpt_dir / f"actor_{step}.pt", env)
    later = [s for s in have if s > step]
    if later:
        (out_dir / "checkpoints_after_expert").mkdir(exist_ok=True)
        for s in later:
            os.replace(ckpt_dir / f"actor_{s}.pt", out_dir / "checkpoints_after_expert" / f"actor_{s}.pt")
    shutil.copyfile(ckpt_dir / f"actor_{step}.pt", out_dir / "expert.pt")
    mean, std = evaluate_actor(actor, args.env, args.eval_episodes)
    print(f"{args.env} expert = checkpoint {step}: {mean:.1f} +- {std:.1f} ({args.eval_episodes} deterministic episodes)")
    state = json.loads(state_file.read_text())
    made_by, algorithm = recipe(args.env, state)
    trained = max([step, *later, state.get("steps_done", 0)])
    write_card(out_dir, args.env, steps=step, seed=state.get("seed"), wall_s=state.get("wall_s", 0.0), mean=mean,
               std=std, episodes=args.eval_episodes, algorithm=algorithm,
               source=f"{made_by} && python collect_demos.py --env {args.env} --ship-checkpoint {step}",
               note=f"checkpoint {step} of a run trained to {trained} steps (wall_s covers the whole run); its "
                    f"{len(later)} later checkpoints are in checkpoints_after_expert/")


def import_run(args: Args) -> None:
    """Ship an existing SB3 SAC run (full .zip checkpoints) as actor-only files plus a fresh card."""
    import torch
    from stable_baselines3 import SAC

    torch.set_num_threads(1)
    env = smile.make_env(args.env)
    zips = sorted(Path(args.import_run).glob("sac_*_steps.zip"), key=lambda p: int(p.stem.split("_")[1]))
    if not zips:
        raise SystemExit(f"error: no sac_<steps>_steps.zip in {args.import_run}")
    out_dir = Path(args.expert_dir) / args.env
    (out_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    returns = {}  # each checkpoint's return, for the card: a mixture of these is a data set of real policies
    for z in zips:
        model = SAC.load(z, device="cpu")
        if model.observation_space.shape != env.observation_space.shape:
            raise SystemExit(f"error: {z} does not match {args.env}'s observation space")
        model.actor.save(str(out_dir / "checkpoints" / f"actor_{z.stem.split('_')[1]}.pt"))
        mean, std = evaluate_actor(model.actor, args.env, args.eval_episodes)  # the last one's is the expert's
        returns[int(z.stem.split("_")[1])] = round(mean, 1)
    model.actor.save(str(out_dir / "expert.pt"))
    old = read_card(Path(args.import_run) / "card.json")
    print(f"{args.env} expert (imported, {model.num_timesteps} steps): {mean:.1f} +- {std:.1f}")
    write_card(out_dir, args.env, steps=int(model.num_timesteps), seed=old.get("seed"), wall_s=old.get("wall_s", 0.0),
               mean=mean, std=std, episodes=args.eval_episodes,
               source=f"python collect_demos.py --env {args.env} --import-run <SB3 SAC run made with "
                      f"SB3 defaults, seed {old.get('seed')}, on a 2-core machine>",
               note="imported from an SB3-defaults SAC run; wall_s unknown (0)", checkpoint_returns=returns)


def sb3_policy_state(path: Path) -> tuple[dict, str]:
    """The policy state dict of an SB3 SAC model file and the SB3 version that wrote it. An SB3 .zip is read
    member by member: policy.pth (a plain tensor dict, loaded with weights_only) and the version string;
    its 'data' member (cloudpickled gym spaces of whatever gym the file was made with) is never loaded."""
    import io
    import zipfile

    import torch

    if not path.exists():
        raise SystemExit(f"error: no file {path}")
    try:
        if zipfile.is_zipfile(path) and "policy.pth" in zipfile.ZipFile(path).namelist():
            with zipfile.ZipFile(path) as z:
                state = torch.load(io.BytesIO(z.read("policy.pth")), map_location="cpu", weights_only=True)
                names = z.namelist()
                version = z.read("_stable_baselines3_version").decode().strip() if "_stable_baselines3_version" in names else "?"
        else:  # a bare torch.save of the policy's state dict
            state, version = torch.load(path, map_location="cpu", weights_only=True), "?"
    except Exception as e:  # noqa: BLE001 - any unreadable file gets one line
        raise SystemExit(f"error: cannot read {path} as an SB3 model or policy state dict ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict) or not any(k.startswith("actor.") for k in state):
        raise SystemExit(f"error: {path} holds no SAC actor (no 'actor.*' weights); is it an SB3 SAC model?")
    return state, version


def import_sb3(args: Args) -> None:
    """Ship one SB3 SAC model (SB3 1.x or 2.x) as experts/<env>/expert.pt (the SB3 2.x Actor format), checked
    against the task's spaces and evaluated for the card."""
    import torch
    from stable_baselines3.sac.policies import SACPolicy

    torch.set_num_threads(1)
    env = smile.make_env(args.env)
    path = Path(args.import_sb3)
    state, version = sb3_policy_state(path)
    actor_sd = {k.removeprefix("actor."): v for k, v in state.items() if k.startswith("actor.")}
    hidden = [actor_sd[k].shape[0] for k in sorted((k for k in actor_sd if k.startswith("latent_pi.") and k.endswith(".weight")),
                                                   key=lambda k: int(k.split(".")[1]))]
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    got = (actor_sd["latent_pi.0.weight"].shape[1], actor_sd["mu.weight"].shape[0])
    if got != (obs_dim, act_dim):
        raise SystemExit(f"error: {path} is a policy for obs {got[0]} / act {got[1]} dimensions, but {args.env} has "
                         f"obs {obs_dim} / act {act_dim}")
    actor = SACPolicy(env.observation_space, env.action_space, lr_schedule=lambda _: 3e-4, net_arch=hidden).actor
    missing, unexpected = actor.load_state_dict(actor_sd, strict=False)
    if missing or unexpected:
        raise SystemExit(f"error: {path}: the actor's weights do not fit SB3's SAC actor (missing {missing}, "
                         f"unexpected {unexpected}); gSDE policies are not supported")
    out_dir = Path(args.expert_dir) / args.env
    if (out_dir / "expert.pt").exists() and not args.force:
        raise SystemExit(f"error: {out_dir / 'expert.pt'} exists; pass --force to replace it, or --expert-dir DIR "
                         f"to keep the imported expert apart (then collect with the same --expert-dir)")
    mean, std = evaluate_actor(actor.eval(), args.env, args.eval_episodes)
    print(f"{args.env} expert (imported from {path.name}, SB3 {version}, net {hidden}): {mean:.1f} +- {std:.1f} "
          f"({args.eval_episodes} deterministic episodes)")
    (out_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    for old in (out_dir / "checkpoints").glob("actor_*.pt"):  # another expert's checkpoints
        old.unlink()
    actor.save(str(out_dir / "expert.pt"))
    write_card(out_dir, args.env, steps=None, seed=None, wall_s=0.0, mean=mean, std=std, episodes=args.eval_episodes,
               source=f"python collect_demos.py --env {args.env} --import-sb3 {path.name}",
               note=f"imported from {path.name} (written by SB3 {version}); training steps and seed unknown",
               algorithm=f"SB3 SAC, MlpPolicy {hidden} (imported)")


def write_card(out_dir: Path, env_id, steps, seed, wall_s, mean, std, episodes, source, note=None, algorithm=None,
               checkpoint_returns=None):
    ckpts = sorted((out_dir / "checkpoints").glob("actor_*.pt"), key=lambda p: int(p.stem.split("_")[1]))
    card = {"env_id": env_id, "algorithm": algorithm or "SB3 SAC, MlpPolicy, SB3 defaults", "steps_trained": steps,
            "seed": seed, "wall_s": round(wall_s, 1), "eval_return_mean": round(mean, 2),
            "eval_return_std": round(std, 2), "eval_episodes": episodes,
            "eval": "evaluate_policy(deterministic=True) on a Monitor env, reset seed 2026",
            "torch_threads": 1, **library_versions(), "made_by": source,
            "checkpoints": [int(p.stem.split("_")[1]) for p in ckpts]}
    if checkpoint_returns:
        card["checkpoint_returns"] = {str(k): v for k, v in checkpoint_returns.items()}
    if note:
        card["note"] = note
    (out_dir / "card.json").write_text(json.dumps(card, indent=1) + "\n")


# ---------------------------------------------------------------------------------------------
# Demonstrations
# ---------------------------------------------------------------------------------------------
def level_counts(args: Args) -> list[int]:
    """Trajectories per level. With --expert-fraction F the noisy levels keep n_per_level each and
    the noise-0 count is n0 = round(F * n_noisy / (1 - F)), so n0 / (n0 + n_noisy) is as close to F
    as whole trajectories allow (F=0.05 -> 5/105, F=0.14 -> 16/116 with the default levels)."""
    counts = [args.n_per_level] * len(args.levels)
    if args.expert_fraction is not None:
        if 0.0 not in args.levels:
            raise SystemExit("error: --expert-fraction needs the noise level 0 in --levels")
        n_noisy = args.n_per_level * (len(args.levels) - 1)
        counts[args.levels.index(0.0)] = max(1, round(args.expert_fraction * n_noisy / (1 - args.expert_fraction)))
    return counts


def spread(ckpts: list, n: int) -> list:
    """At most n of the checkpoints, evenly spread over the training: for k = n..1 the one nearest to k/n of the
    last one's step count, each taken once (a run resumed to more steps keeps its earlier, denser checkpoints)."""
    steps = np.array([int(p.stem.split("_")[1]) for p in ckpts])
    if len(ckpts) <= n:
        return ckpts
    chosen = set()
    for k in range(n, 0, -1):  # from the last one down, each target takes the nearest checkpoint not yet taken
        chosen.add(next(int(i) for i in np.argsort(np.abs(steps - steps[-1] * k / n), kind="stable")
                        if int(i) not in chosen))
    return [ckpts[i] for i in sorted(chosen)]


def rollout_batch(env_id, actors, noise_std, seeds, max_steps, rng):
    """Run one episode per entry in lockstep: a = actor(s) + noise_std * z (executed and stored).
    The actor is evaluated batched over all running episodes that share it."""
    import gymnasium as gym


    n = len(seeds)
    envs = [gym.make(env_id, max_episode_steps=smile.episode_limit(env_id, max_steps)) for _ in range(n)]
    obs = np.stack([e.reset(seed=int(s))[0] for e, s in zip(envs, seeds)])
    for e, s in zip(envs, seeds):
        e.action_space.seed(int(s))
    act_dim = envs[0].action_space.shape[0]
    trajs = [dict(obs=[], act=[], rew=[], term=False, trunc=False) for _ in range(n)]
    alive = np.ones(n, dtype=bool)
    noise_std = np.asarray(noise_std, dtype=np.float64)
    while alive.any():
        idx = np.flatnonzero(alive)
        act = np.zeros((n, act_dim))
        for actor in set(actors[i] for i in idx):  # batched forward per distinct actor
            sel = [i for i in idx if actors[i] is actor]
            act[sel] = actor.predict(obs[sel], deterministic=True)[0]
        z = rng.standard_normal((n, act_dim))  # drawn for all, so the noise does not depend on timing
        act = act + noise_std[:, None] * z  # a = pi_E(s) + sigma * z
        for i in idx:
            o2, r, term, trunc, _ = envs[i].step(act[i].astype(np.float32))
            t = trajs[i]
            t["obs"].append(obs[i].copy()); t["act"].append(act[i].copy()); t["rew"].append(r)
            obs[i] = o2
            if term or trunc:
                alive[i] = False
                t["term"], t["trunc"] = bool(term), bool(trunc and not term)
    for e in envs:
        e.close()
    return trajs


def collect(args: Args) -> Path:
    """Write the data set of the chosen setup to an .npz (via a temporary file and rename)."""
    import torch

    torch.set_num_threads(1)
    env = smile.make_env(args.env)
    name = args.setup if args.expert_fraction is None else f"{args.setup}_expert{args.expert_fraction:g}"
    out = Path(args.out) if args.out else Path("data") / args.env / f"{name}.npz"  # under the working directory, as smile.py reads it
    if out.is_dir():  # refused now, not after the rollouts
        raise SystemExit(f"error: --out {out} is a folder; a data set is an .npz file (e.g. --out {out / 'd.npz'})")
    if out.exists() and not args.force:
        raise SystemExit(f"error: {out} exists; pass --force to overwrite it or --out for another path")
    try:  # fail now, not after the rollouts
        out.parent.mkdir(parents=True, exist_ok=True)
        probe = out.with_name(f"{out.name}.tmp-{os.getpid()}.npz")
        probe.touch()
        probe.unlink()
    except OSError as e:
        raise SystemExit(f"error: cannot write {out} ({e.strerror or e})") from None
    expert = load_actor(expert_path(args), env)
    card_file = Path(args.expert_dir) / args.env / "card.json"  # a carried-over expert: its return on this task
    expert_return = read_card(card_file).get("eval_return_mean", float("nan"))

    if args.setup == "noise":
        counts = level_counts(args)
        noise = np.repeat(np.asarray(args.levels, dtype=np.float64), counts)  # ordered by level
        actors = [expert] * len(noise)
        ckpt_label = None
    else:
        if args.expert_fraction is not None:
            raise SystemExit("error: --expert-fraction applies to --setup noise only")
        ckpts = sorted((expert_path(args).parent / "checkpoints").glob("actor_*.pt"), key=lambda p: int(p.stem.split("_")[1]))
        if args.checkpoint_steps:
            have = {int(p.stem.split("_")[1]): p for p in ckpts}
            if missing := [f"{s:g}" for s in args.checkpoint_steps if s not in have]:
                raise SystemExit(f"error: --checkpoint-steps {', '.join(missing)}: not in "
                                 f"{record.repo_path(expert_path(args).parent / 'checkpoints')} (there are: {', '.join(map(str, have))})")
            ckpts = [have[s] for s in sorted(set(args.checkpoint_steps))]
        else:
            ckpts = spread(ckpts, args.n_checkpoints)
        if not ckpts:
            raise SystemExit(f"error: no checkpoints in {expert_path(args).parent / 'checkpoints'}")
        loaded = [load_actor(p, env) for p in ckpts]
        actors = [a for a in loaded for _ in range(args.n_per_level)]
        ckpt_label = np.repeat([int(p.stem.split("_")[1]) for p in ckpts], args.n_per_level)
        noise = np.zeros(len(actors))  # the checkpoints act deterministically
    seeds = DEMO_SEED_BASE + args.seed * 1000 + np.arange(len(actors))
    rng = np.random.default_rng(args.seed)
    t0 = time.time()
    trajs = rollout_batch(args.env, actors, noise, seeds, args.max_steps, rng)

    lengths = np.array([len(t["rew"]) for t in trajs], dtype=np.int64)
    data = dict(
        observations=np.concatenate([np.asarray(t["obs"], np.float32) for t in trajs]),
        actions=np.concatenate([np.asarray(t["act"], np.float32) for t in trajs]),
        rewards=np.concatenate([np.asarray(t["rew"], np.float32) for t in trajs]),
        terminals=np.concatenate([np.eye(1, n, n - 1, dtype=bool)[0] & t["term"] for t, n in zip(trajs, lengths)]),
        timeouts=np.concatenate([np.eye(1, n, n - 1, dtype=bool)[0] & t["trunc"] for t, n in zip(trajs, lengths)]),
        traj_lengths=lengths,
        traj_returns=np.array([np.sum(np.asarray(t["rew"], np.float32), dtype=np.float64) for t in trajs]),
        traj_noise=noise if ckpt_label is None else np.full(len(trajs), np.nan),
        env_id=np.array(args.env),
        expert_return=np.array(float(expert_return)),
    )
    if ckpt_label is not None:
        data["traj_checkpoint"] = ckpt_label.astype(np.int64)
    out.parent.mkdir(parents=True, exist_ok=True)
    record.atomic_write(out, lambda p: np.savez_compressed(p, **data))  # a failed write (a full disk) leaves no file
    groups = noise if ckpt_label is None else ckpt_label
    print(f"wrote {record.repo_path(out)}: {len(lengths)} trajectories, {lengths.sum()} transitions in {time.time() - t0:.0f}s")
    for g in np.unique(groups):
        m = groups == g
        label = f"noise {g:.2f}" if ckpt_label is None else f"checkpoint {int(g)}"
        print(f"  {label}: {m.sum()} trajectories, return {data['traj_returns'][m].mean():9.1f} "
              f"+- {data['traj_returns'][m].std():7.1f}")
    return out


def to_minari(args: Args) -> None:
    """An .npz data set as a Minari data set in the local store, for sharing in the ecosystem's format. Minari keeps
    T+1 observations an episode (the state after the last step); the .npz keeps the T that were acted on, so the
    last is stored twice (every reader that trains on (s, a) pairs, ours included, drops it). The trajectories'
    labels (noise level, checkpoint, return) go in every step's infos, so ILEED and COIL can use them."""
    import minari
    from minari.data_collector import EpisodeBuffer


    src = Path(args.from_npz or Path("data") / args.env / f"{args.setup}.npz")
    if not src.exists():
        raise SystemExit(f"error: no data set at {record.repo_path(src)} (make it first: python collect_demos.py --env {args.env})")
    with np.load(src) as f:
        data = {k: f[k] for k in f.files}
    ends = np.cumsum(data["traj_lengths"])
    buffers = []
    for k, (a, b) in enumerate(zip(ends - data["traj_lengths"], ends)):
        obs = data["observations"][a:b]
        buffers.append(EpisodeBuffer(
            id=k, observations=np.concatenate([obs, obs[-1:]]), actions=data["actions"][a:b],
            rewards=data["rewards"][a:b].tolist(), terminations=data["terminals"][a:b].tolist(),
            truncations=data["timeouts"][a:b].tolist(),
            infos={key: np.full(b - a + 1, data[key][k]) for key in record.LABELS if key in data}))
    env_id = str(data["env_id"]) if "env_id" in data else args.env
    try:
        minari.create_dataset_from_buffers(
            args.to_minari, buffers, env=env_id, algorithm_name="collect_demos.py",
            description=f"{record.repo_path(src)} of the SMILE reference implementation: {len(buffers)} trajectories "
                        f"(labels in the step infos: {', '.join(k for k in record.LABELS if k in data)}); each episode's last "
                        f"observation is stored twice (the .npz keeps no state after the last step)")
    except ValueError as e:  # a malformed id, or one the store already holds
        raise SystemExit(f"error: --to-minari {args.to_minari}: {e}")
    print(f"wrote Minari data set {args.to_minari} ({len(buffers)} episodes) from {record.repo_path(src)}; train on it with: "
          f"python smile.py --dataset minari:{args.to_minari}")


def main(argv=None):
    """One command; an OSError (a full disk, a folder where a file goes, no permission) or MemoryError is one line."""
    args = parse_args(argv)
    try:
        run(args)
    except OSError as e:
        raise SystemExit(f"error: {e.strerror or e} ({e.filename or args.out or args.expert_dir})") from None
    except MemoryError:
        raise SystemExit("error: out of memory") from None


def run(args: Args):
    if args.import_sb3:
        import_sb3(args)
    elif args.import_run:
        import_run(args)
    elif args.ship_checkpoint is not None:
        ship_checkpoint(args)
    elif args.to_minari:
        to_minari(args)
    elif args.carry_over_from:
        carry_over(args)
    elif args.train_expert:
        train_expert(args)
    else:
        collect(args)


if __name__ == "__main__":
    main()
