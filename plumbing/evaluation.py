"""Tasks and evaluation: gymnasium environments, and deterministic episodes in parallel with SB3's evaluate_policy."""

from __future__ import annotations

import numpy as np

from plumbing.flags import ENVS, fail

EVAL_SEED = 100_000  # evaluation episodes start here; demonstrations use 10_000+ (collect_demos.py)


def make_env(env_id: str, **kwargs):
    import gymnasium as gym

    try:
        return gym.make(env_id, **kwargs)
    except (gym.error.Error, ImportError, ModuleNotFoundError) as e:
        fail(f"unknown environment {env_id!r} ({str(e).splitlines()[0]}); try one of {', '.join(ENVS)}", 2)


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

    steps = episode_limit(env_id, max_episode_steps)
    return make_vec_env(env_id, n_envs=episodes, env_kwargs={"max_episode_steps": steps})


def evaluate(actor: Actor, vec_env, seed: int = EVAL_SEED) -> np.ndarray:
    """Returns of one deterministic episode per env; every evaluation sees the same start states."""
    from stable_baselines3.common.evaluation import evaluate_policy

    vec_env.seed(seed)
    returns, _ = evaluate_policy(actor, vec_env, n_eval_episodes=vec_env.num_envs, deterministic=True,
                                 return_episode_rewards=True)
    return np.asarray(returns)
