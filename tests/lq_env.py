"""A tiny linear-quadratic environment whose true dynamics and reward are known in closed form."""

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces


class LQEnv(gym.Env):
    """
    Discrete-time linear system with a quadratic cost (a damped double integrator).

    ``x' = A x + B u`` with ``u`` clipped to ``[-1, 1]``, reward ``-(x'^T Q x' + u^T R u)`` on the
    reached state ``x'``; the start state is uniform in ``[-1, 1]^2``, episodes are truncated
    after ``episode_length`` steps and never terminate. The same dynamics and reward are
    available as torch functions, :meth:`torch_dynamics` and :meth:`torch_reward`.

    :param episode_length: Steps per episode (ended by truncation).
    """

    A = np.array([[1.0, 0.2], [0.0, 1.0]], dtype=np.float32)
    B = np.array([[0.0], [0.2]], dtype=np.float32)
    Q = np.eye(2, dtype=np.float32)
    R = np.array([[0.1]], dtype=np.float32)

    def __init__(self, episode_length: int = 30) -> None:
        super().__init__()
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.episode_length = episode_length
        self._state = np.zeros(2, np.float32)
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = self.np_random.uniform(-1.0, 1.0, size=2).astype(np.float32)
        self._t = 0
        return self._state.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        u = np.clip(np.asarray(action, dtype=np.float32).reshape(1), -1.0, 1.0)
        self._state = (self.A @ self._state + self.B @ u).astype(np.float32)
        reward = -float(self._state @ self.Q @ self._state + u @ self.R @ u)
        self._t += 1
        return self._state.copy(), reward, False, self._t >= self.episode_length, {}

    # Known model: torch functions on batches of raw observations and env-unit actions.
    @classmethod
    def torch_dynamics(cls, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        a, b = th.as_tensor(cls.A), th.as_tensor(cls.B)
        return obs @ a.T + th.clamp(action, -1.0, 1.0) @ b.T

    @classmethod
    def torch_reward(cls, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        q, r = th.as_tensor(cls.Q), th.as_tensor(cls.R)
        u = th.clamp(action, -1.0, 1.0)
        return -((next_obs @ q) * next_obs).sum(-1) - ((u @ r) * u).sum(-1)
