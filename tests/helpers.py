"""
Helpers shared by the tests: tiny settings of both algorithms, the configurations of the contract
suite (``tests/test_contract.py``), toy environments, and small checks and readers.
"""

import copy
import csv
import pathlib
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor

from sb3_dvpmc import DVPMC, MPCMFRL

# ------------------------------------------------------------------------------ tiny settings

#: Tiny DVPMC settings that keep an integration run to a few seconds.
DVPMC_TINY_KWARGS: dict[str, Any] = {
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

#: Tiny MPCMFRL settings: a learn() call of a few hundred steps takes well under a second.
MPCMFRL_TINY_KWARGS: dict[str, Any] = {
    "horizon": 2,
    "n_samples": 16,
    "n_elites": 4,
    "model_gradient_steps": 10,
    "model_batch_size": 32,
    "dynamics_net_arch": [32, 32],
    "reward_net_arch": [32, 32],
    "policy_kwargs": {"net_arch": [32, 32]},
    "n_steps": 64,
    "batch_size": 32,
}


def tiny_dvpmc_kwargs(**overrides: Any) -> dict[str, Any]:
    """A fresh copy of :data:`DVPMC_TINY_KWARGS` with some entries replaced."""
    kwargs = copy.deepcopy(DVPMC_TINY_KWARGS)
    kwargs.update(overrides)
    return kwargs


def tiny_mpcmfrl_kwargs(**overrides: Any) -> dict[str, Any]:
    """A fresh copy of :data:`MPCMFRL_TINY_KWARGS` with some entries replaced."""
    kwargs = copy.deepcopy(MPCMFRL_TINY_KWARGS)
    kwargs.update(overrides)
    return kwargs


# ---------------------------------------------------------------- contract configurations

#: Tiny ensemble: two members, two particles per action sequence.
TINY_ENSEMBLE = {"dynamics_model": "ensemble", "ensemble_kwargs": {"n_members": 2, "n_particles": 2}}


@dataclass
class AlgoConfig:
    """
    One algorithm configuration of the contract suite: the class, its tiny settings, and what the
    contract needs to know about it.
    """

    #: Test id, e.g. ``"dvpmc-ensemble"``.
    name: str
    algo: type[DVPMC] | type[MPCMFRL]
    kwargs: dict[str, Any]
    #: The keyword naming the planner (``planner=`` for DVPMC, ``sampler=`` for MPCMFRL).
    planner_key: str
    #: One valid new value of every acting setting that ``set_acting`` accepts, in an order that
    #: can be applied one after the other.
    acting: dict[str, Any]
    #: ``learn(n)`` runs whole rollouts of this many steps per env (1: exactly ``n`` steps).
    rollout_steps: int = 1
    #: Whether ``predict`` keeps a planner memory (a warm start) that travels in its ``state``.
    planner_memory: bool = True
    #: Steps of the shared trained model: a few hundred, whole rollouts.
    learn_steps: int = 192
    ensemble: bool = field(init=False)

    def __post_init__(self) -> None:
        self.ensemble = self.kwargs.get("dynamics_model") == "ensemble"

    def settings(self, **overrides: Any) -> dict[str, Any]:
        """A fresh copy of the configuration's keyword arguments with some entries replaced."""
        kwargs = copy.deepcopy(self.kwargs)
        kwargs.update(overrides)
        return kwargs

    def make(self, env: Any = None, seed: int = 0, **overrides: Any) -> BaseAlgorithm:
        """The configuration on ``env`` (default: Pendulum-v1), with a fixed seed."""
        return self.algo("MlpPolicy", pendulum() if env is None else env, seed=seed, **self.settings(**overrides))


_DVPMC_ACTING = {
    "horizon": 2,
    "population_size": 16,
    "n_elites": 2,
    "n_iterations": 1,
    "planner": "mppi",
    "planner_kwargs": {"smoothing": 0.2},  # a setting of CEM, MPPI and iCEM alike
}
_MPCMFRL_ACTING = {
    "horizon": 2,
    "n_samples": 8,
    "n_elites": 2,
    "selection": "greedy",
    "terminal_value": False,
    "sampler": "cem",
    "planner_kwargs": {"n_iterations": 2},  # only planner samplers take planner settings
    "lookahead": False,
}

#: Every algorithm configuration the contract suite runs: both algorithms, deterministic model and ensemble.
CONTRACT_CONFIGS: list[AlgoConfig] = [
    AlgoConfig("dvpmc", DVPMC, tiny_dvpmc_kwargs(), "planner", _DVPMC_ACTING),
    AlgoConfig("dvpmc-ensemble", DVPMC, tiny_dvpmc_kwargs(**TINY_ENSEMBLE), "planner", _DVPMC_ACTING),
    AlgoConfig(
        "mpcmfrl",
        MPCMFRL,
        tiny_mpcmfrl_kwargs(base_algo="trpo", horizon=3),
        "sampler",
        _MPCMFRL_ACTING,
        rollout_steps=64,
        planner_memory=False,  # the policy-guided lookahead starts afresh at every call
    ),
    AlgoConfig(
        "mpcmfrl-ensemble",
        MPCMFRL,
        tiny_mpcmfrl_kwargs(base_algo="trpo", horizon=3, **TINY_ENSEMBLE),
        "sampler",
        _MPCMFRL_ACTING,
        rollout_steps=64,
        planner_memory=False,
    ),
]


# ---------------------------------------------------------------------------- environments


def pendulum(max_episode_steps: int | None = None) -> gym.Env:
    """Pendulum-v1 (3-D observations, one action in [-2, 2], episodes end by truncation only)."""
    return gym.make("Pendulum-v1", max_episode_steps=max_episode_steps)


def short_eval_env(env_id: str = "InvertedPendulum-v5", max_episode_steps: int = 50) -> Monitor:
    """A monitored evaluation env with short episodes."""
    return Monitor(gym.make(env_id, max_episode_steps=max_episode_steps))


class StepCounter(gym.Wrapper):
    """Counts the ``reset`` and ``step`` calls of the env it wraps."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.n_resets = 0
        self.n_steps = 0

    def reset(self, **kwargs: Any) -> Any:
        self.n_resets += 1
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> Any:
        self.n_steps += 1
        return self.env.step(action)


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


# --------------------------------------------------------------------------- checks, readers


def check_actions(actions: np.ndarray, space: spaces.Box, shape: tuple[int, ...]) -> None:
    """``actions`` have ``shape``, are finite and lie inside the bounds of ``space``."""
    assert actions.shape == shape
    assert np.all(np.isfinite(actions))
    assert np.all(actions >= space.low - 1e-6) and np.all(actions <= space.high + 1e-6)


def sample_observations(env: gym.Env, n: int, seed: int = 0) -> np.ndarray:
    """``n`` observations of true states (resets of the env with different seeds)."""
    return np.stack([env.reset(seed=seed + i)[0] for i in range(n)]).astype(np.float32)


def state_dicts_equal(a: th.nn.Module, b: th.nn.Module) -> bool:
    """Whether two modules hold the same tensors under the same names."""
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(th.equal(sa[key], sb[key]) for key in sa)


def read_progress(folder: pathlib.Path) -> list[dict[str, str]]:
    """The rows of the ``progress.csv`` an SB3 csv logger wrote into ``folder``."""
    with open(folder / "progress.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def logged_values(rows: list[dict[str, str]], key: str) -> list[float]:
    """The values logged under ``key`` in the rows of :func:`read_progress` (empty cells skipped)."""
    return [float(row[key]) for row in rows if row.get(key) not in (None, "")]


class CountingCallback(BaseCallback):
    """Counts ``on_step`` calls and records whether training started and ended."""

    def __init__(self) -> None:
        super().__init__()
        self.n_steps = 0
        self.started = self.ended = False

    def _on_training_start(self) -> None:
        self.started = True

    def _on_step(self) -> bool:
        self.n_steps += 1
        return True

    def _on_training_end(self) -> None:
        self.ended = True


def record_inference_mode(monkeypatch: Any, policy: th.nn.Module) -> list[bool]:
    """Wrap ``policy.plan`` so that every call appends whether it ran in inference mode to the returned list."""
    modes: list[bool] = []
    plan = policy.plan

    def recording_plan(*args: Any, **kwargs: Any) -> Any:
        modes.append(th.is_inference_mode_enabled())
        return plan(*args, **kwargs)

    monkeypatch.setattr(policy, "plan", recording_plan)
    return modes
