"""Tasks and evaluation: gymnasium environments, and deterministic episodes in parallel with SB3's evaluate_policy."""

from __future__ import annotations

import sys
import warnings

import numpy as np

from plumbing.flags import ENVS, fail

EVAL_SEED = 100_000  # evaluation episodes start here; demonstrations use 10_000+ (collect_demos.py)


_told = set()  # the notes quiet_task_warnings has printed in this process


def quiet_task_warnings():
    """Two warnings that every gym.make of a -v4 task prints, made one plain line each per process:
    gymnasium's DeprecationWarning that -v4 is out of date (the paper's tables use -v4), and MuJoCo 4's
    compiler warning on HalfCheetah's XML ('settotalmass' is deprecated), which it prints at every model
    compile, so once per evaluation env. The model it compiles is the one the task has always had."""
    import mujoco

    warnings.filterwarnings("ignore", message=r".*The environment \S+-v4 is out of date", category=DeprecationWarning)

    def mujoco_warning(message: str):
        if message not in _told:
            _told.add(message)
            print(f"note: MuJoCo: {message.split(':')[0]} (harmless here: it concerns how the task's XML is "
                  "written, the compiled model is the task's own; shown once)", file=sys.stderr)
    mujoco.set_mju_user_warning(mujoco_warning)


def note_task_version(env_id: str):
    """One line for a -v4 id: the paper's tables use -v4, which gymnasium calls out of date."""
    if env_id.endswith("-v4") and env_id not in _told:
        _told.add(env_id)
        print(f"note: {env_id} is the task version of the paper's tables (gymnasium would suggest -v5)", file=sys.stderr)


def make_env(env_id: str, **kwargs):
    import gymnasium as gym

    quiet_task_warnings()
    note_task_version(env_id)
    try:
        env = gym.make(env_id, **kwargs)
    except (gym.error.Error, ImportError, ModuleNotFoundError) as e:
        fail(f"unknown environment {env_id!r} ({str(e).splitlines()[0]}); try one of {', '.join(ENVS)}", 2)
    box = gym.spaces.Box
    if not (isinstance(env.observation_space, box) and isinstance(env.action_space, box)
            and len(env.observation_space.shape) == 1 and len(env.action_space.shape) == 1):
        fail(f"--env {env_id} has observations {env.observation_space} and actions {env.action_space}; these methods "
             f"need flat continuous (Box) spaces, as the MuJoCo tasks have: try one of {', '.join(ENVS)}", 2)
    return env


def episode_limit(env_id: str, max_steps: int) -> int:
    """The task's own time limit (Reacher: 50), capped at max_steps (1000)."""
    import gymnasium as gym

    limit = gym.spec(env_id).max_episode_steps
    return min(limit, max_steps) if limit else max_steps


class Actor:
    """SB3 PolicyPredictor around a torch function obs -> action, batched over envs."""

    def __init__(self, act_fn, action_space, device):
        self.act_fn, self.low, self.high, self.device = act_fn, action_space.low, action_space.high, device

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        import torch

        with torch.no_grad():
            obs = torch.as_tensor(np.asarray(observation), dtype=torch.float32, device=self.device)
            act = self.act_fn(obs.reshape(-1, obs.shape[-1])).cpu().numpy()
        # NOTE: clipping to the box equals what MuJoCo's ctrlrange does to the unclipped action.
        return np.clip(act, self.low, self.high).reshape(*np.shape(observation)[:-1], -1), None


def make_eval_env(env_id: str, episodes: int, max_episode_steps: int):
    from stable_baselines3.common.env_util import make_vec_env

    quiet_task_warnings()
    steps = episode_limit(env_id, max_episode_steps)
    return make_vec_env(env_id, n_envs=episodes, env_kwargs={"max_episode_steps": steps})


def evaluate(actor: Actor, vec_env, seed: int = EVAL_SEED) -> np.ndarray:
    """Returns of one deterministic episode per env; every evaluation sees the same start states."""
    from stable_baselines3.common.evaluation import evaluate_policy

    vec_env.seed(seed)
    returns, _ = evaluate_policy(actor, vec_env, n_eval_episodes=vec_env.num_envs, deterministic=True,
                                 return_episode_rewards=True)
    return np.asarray(returns)
