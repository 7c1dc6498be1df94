"""Goal-based (sparse-reward) tasks: SB3's ``HerReplayBuffer`` and gymnasium-robotics style envs.

Antonyshyn & Givigi, "Deep Model-Based Reinforcement Learning for Predictive Control of Robotic
Systems with Dense and Sparse Rewards" (J Intell Robot Syst 2024), Algorithm 1 lines 23-29: when the
flag g is set (sparse, goal-based reward), every stored transition is also relabelled with goals it
actually achieved. SB3's ``HerReplayBuffer`` does the
relabelling (at sampling time, rewards from the env's ``compute_reward``); this module holds what the
planner needs on top of it:

* the flag g itself, detected from the observation space and the buffer class (:func:`is_goal_based`),
  with clear errors for envs that cannot be goal-based (:func:`check_goal_env`);
* one flat layout of the Dict observation, ``[observation, achieved_goal, desired_goal]``
  (:func:`flatten_goal_obs`): the predictive model moves the first two parts and holds the desired goal
  fixed, the value model reads all three, V(s, g);
* the env's own reward on imagined achieved goals, for a whole batch of samples in one call
  (:class:`GoalReward`).
"""

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

#: Keys of a goal-based observation, in the order of the flat layout.
GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")


def is_goal_based(observation_space: spaces.Space, replay_buffer_class: Any) -> bool:
    """The paper's flag g (Algorithm 1 line 1): Dict observations stored in a ``HerReplayBuffer``."""
    return (
        isinstance(observation_space, spaces.Dict)
        and isinstance(replay_buffer_class, type)
        and issubclass(replay_buffer_class, HerReplayBuffer)
    )


def check_goal_spaces(observation_space: spaces.Dict) -> None:
    """
    Raise a ``ValueError`` naming the problem unless ``observation_space`` is a goal-based Dict space:
    exactly the keys :data:`GOAL_KEYS`, each a flat ``Box``, with goals of one shape.
    """
    keys = set(observation_space.spaces)
    missing = [key for key in GOAL_KEYS if key not in keys]
    extra = sorted(keys - set(GOAL_KEYS))
    if missing or extra:
        problems = []
        if missing:
            problems.append(f"missing keys {missing}")
        if extra:
            problems.append(f"unsupported extra keys {extra}")
        raise ValueError(
            f"DVPMC with HerReplayBuffer needs a goal-based Dict observation space with exactly the keys "
            f"{list(GOAL_KEYS)}; got keys {sorted(keys)}: {'; '.join(problems)}."
        )
    for key in GOAL_KEYS:
        space = observation_space.spaces[key]
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"DVPMC needs observation_space[{key!r}] to be a flat (1-D) gymnasium.spaces.Box; got {space}.")
    achieved, desired = observation_space.spaces["achieved_goal"].shape, observation_space.spaces["desired_goal"].shape
    if achieved != desired:
        raise ValueError(
            f"DVPMC needs goals of one shape: observation_space['achieved_goal'] has shape {achieved} but "
            f"observation_space['desired_goal'] has shape {desired}; compute_reward compares them elementwise."
        )


def check_goal_env(env: gym.Env | VecEnv) -> None:
    """Raise a ``ValueError`` unless the env has the ``compute_reward`` that HER and the planner call."""
    try:
        if isinstance(env, VecEnv):
            method = env.get_attr("compute_reward", indices=[0])[0]
        else:
            method = env.get_wrapper_attr("compute_reward")
    except AttributeError:
        method = None
    if not callable(method):
        raise ValueError(
            "DVPMC with HerReplayBuffer needs an env with a method compute_reward(achieved_goal, desired_goal, info) "
            "(as gymnasium-robotics goal envs have): HER relabels rewards with it and the planner scores "
            f"imagined goals with it; the env {env} has no compute_reward."
        )


def goal_dims(observation_space: spaces.Dict) -> tuple[int, int]:
    """Sizes of the observation and of the goal in the flat layout."""
    obs_shape, goal_shape = observation_space.spaces["observation"].shape, observation_space.spaces["desired_goal"].shape
    assert obs_shape is not None and goal_shape is not None
    return int(np.prod(obs_shape)), int(np.prod(goal_shape))


def flatten_goal_obs(obs: dict[str, Any]) -> Any:
    """
    ``[observation, achieved_goal, desired_goal]`` concatenated on the last axis (torch or numpy),
    as float32.
    """
    parts = [obs[key] for key in GOAL_KEYS]
    if isinstance(parts[0], th.Tensor):
        return th.cat([part.float().reshape(part.shape[0], -1) for part in parts], dim=-1)
    return np.concatenate([np.asarray(part, dtype=np.float32).reshape(len(part), -1) for part in parts], axis=-1)


class GoalReward:
    """
    The env's reward of reaching imagined achieved goals: ``compute_reward(next_achieved_goal,
    desired_goal, infos)`` as SB3's ``HerReplayBuffer`` calls it, through the VecEnv's
    ``env_method(..., indices=[0])``, once for the whole batch (all samples of all envs).

    With a ``VecNormalize`` the planner works on normalised observations: the goals are unnormalised
    before the call and the rewards normalised after it, exactly as the buffer's samples are, so the
    planner's rewards are on the scale the value model is trained on.

    :param env: The training VecEnv (its first env's ``compute_reward`` is used).
    :param vec_normalize: The ``VecNormalize`` wrapper of ``env``, if any.
    :param obs_dim: Size of the ``observation`` part of the flat layout.
    :param goal_dim: Size of each goal.
    """

    def __init__(self, env: VecEnv, vec_normalize: VecNormalize | None, obs_dim: int, goal_dim: int) -> None:
        self.env = env
        self.vec_normalize = vec_normalize
        self.obs_dim = obs_dim
        self.goal_dim = goal_dim

    def _raw_goal(self, goal: np.ndarray, key: str) -> np.ndarray:
        normalizer = self.vec_normalize
        if normalizer is None or not normalizer.norm_obs or key not in (normalizer.norm_obs_keys or []):
            return goal
        assert isinstance(normalizer.obs_rms, dict)
        rms = normalizer.obs_rms[key]
        return goal * np.sqrt(rms.var + normalizer.epsilon) + rms.mean

    def __call__(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """Rewards of the transitions ``obs -> next_obs`` (flat layout), shape ``(batch,)``."""
        start = self.obs_dim
        achieved = next_obs[:, start : start + self.goal_dim].detach().cpu().numpy()
        desired = next_obs[:, start + self.goal_dim :].detach().cpu().numpy()
        achieved, desired = self._raw_goal(achieved, "achieved_goal"), self._raw_goal(desired, "desired_goal")
        infos: list[dict[str, Any]] = [{} for _ in range(len(achieved))]
        rewards = np.asarray(self.env.env_method("compute_reward", achieved, desired, infos, indices=[0])[0], dtype=np.float32)
        if self.vec_normalize is not None:
            rewards = self.vec_normalize.normalize_reward(rewards)
        return th.as_tensor(rewards.reshape(-1), dtype=th.float32, device=next_obs.device)
