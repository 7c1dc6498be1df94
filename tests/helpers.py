"""Helpers shared by the tests: tiny DVPMC settings and a configurable toy environment."""

import copy
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

#: Tiny settings that keep an integration run to a few seconds.
TINY_KWARGS: dict[str, Any] = {
    "horizon": 3,
    "population_size": 32,
    "n_elites": 4,
    "n_iterations": 2,
    "learning_starts": 50,
    "batch_size": 32,
    "model_batch_size": 32,
    "model_gradient_steps": 20,
    "model_train_freq": 50,
    "policy_kwargs": {
        "dynamics_net_arch": [32, 32],
        "value_net_arch": [32, 32],
        "reward_net_arch": [32, 32],
        "termination_net_arch": [16],
    },
}


def tiny_kwargs(**overrides: Any) -> dict[str, Any]:
    """A fresh copy of :data:`TINY_KWARGS` with some entries replaced."""
    kwargs = copy.deepcopy(TINY_KWARGS)
    kwargs.update(overrides)
    return kwargs


class ToyEnv(gym.Env):
    """
    A small continuous env whose spaces, rewards and observations can be chosen freely.

    The observation is a point that moves by the action; episodes last ``episode_length`` steps
    and end by termination. ``nan_reward_at`` / ``nan_obs_at`` inject a NaN at that step.
    """

    def __init__(
        self,
        observation_space: spaces.Space | None = None,
        action_space: spaces.Space | None = None,
        episode_length: int = 20,
        nan_reward_at: int | None = None,
        nan_obs_at: int | None = None,
    ) -> None:
        super().__init__()
        self.observation_space = observation_space or spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.action_space = action_space or spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.episode_length = episode_length
        self.nan_reward_at = nan_reward_at
        self.nan_obs_at = nan_obs_at
        self._t = 0
        self._total = 0

    def _obs(self) -> Any:
        return self.observation_space.sample()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.observation_space.seed(seed)
        self._t = 0
        return self._obs(), {}

    def step(self, action):
        self._t += 1
        self._total += 1
        obs = self._obs()
        reward = 0.0
        if self.nan_reward_at is not None and self._total == self.nan_reward_at:
            reward = float("nan")
        if self.nan_obs_at is not None and self._total == self.nan_obs_at:
            obs = np.full(self.observation_space.shape, np.nan, dtype=np.float32)
        return obs, reward, self._t >= self.episode_length, False, {}
