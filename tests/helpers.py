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


class PointGoalEnv(gym.Env):
    """
    A numpy-only goal-based point mass: the position moves by ``step_size * action``, the goal is
    drawn uniformly in ``[-goal_range, goal_range]^2``, the sparse reward is ``-1`` until the position
    is within ``distance_threshold`` of the goal. Episodes are truncated after ``episode_length`` steps.

    ``goal_shape`` and ``extra_keys`` make malformed variants for the bad-input tests.
    """

    def __init__(
        self,
        episode_length: int = 20,
        step_size: float = 0.15,
        goal_range: float = 0.6,
        distance_threshold: float = 0.1,
        goal_shape: tuple[int, int] = (2, 2),
        extra_keys: tuple[str, ...] = (),
        drop_keys: tuple[str, ...] = (),
    ) -> None:
        super().__init__()
        box = lambda n: spaces.Box(-5.0, 5.0, (n,), np.float32)  # noqa: E731
        obs_spaces = {"observation": box(2), "achieved_goal": box(goal_shape[0]), "desired_goal": box(goal_shape[1])}
        obs_spaces.update({key: box(1) for key in extra_keys})
        for key in drop_keys:
            del obs_spaces[key]
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.episode_length = episode_length
        self.step_size = step_size
        self.goal_range = goal_range
        self.distance_threshold = distance_threshold
        self.n_compute_reward_calls = 0
        self.compute_reward_batch_sizes: list[int] = []
        self._pos = np.zeros(2, np.float32)
        self._goal = np.zeros(2, np.float32)
        self._t = 0

    def _obs(self) -> dict[str, np.ndarray]:
        return {"observation": self._pos.copy(), "achieved_goal": self._pos.copy(), "desired_goal": self._goal.copy()}

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any) -> np.ndarray:
        self.n_compute_reward_calls += 1
        self.compute_reward_batch_sizes.append(int(np.asarray(achieved_goal).reshape(-1, 2).shape[0]))
        distance = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
        return -(distance > self.distance_threshold).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._pos = np.zeros(2, np.float32)
        self._goal = self.np_random.uniform(-self.goal_range, self.goal_range, 2).astype(np.float32)
        self._t = 0
        return self._obs(), {"is_success": 0.0}

    def step(self, action):
        self._t += 1
        self._pos = np.clip(self._pos + self.step_size * np.clip(action, -1.0, 1.0), -5.0, 5.0).astype(np.float32)
        obs = self._obs()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}))
        self.n_compute_reward_calls -= 1  # only the planner's and the buffer's calls are counted
        self.compute_reward_batch_sizes.pop()
        info = {"is_success": float(reward == 0.0)}
        return obs, reward, False, self._t >= self.episode_length, info
