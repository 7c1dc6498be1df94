"""The frame of the learned models: which units their observations, actions and rewards are in."""

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

from sb3_dvpmc.common.buffer_utils import buffer_transitions


class ModelFrame(nn.Module):
    """
    Owner of the model frame: the units in which an algorithm's dynamics, reward and termination
    models are trained and imagined trajectories are rolled out.

    * **Actions** are always scaled to ``[-1, 1]`` (as SB3 stores them in its replay buffer):
      :meth:`scale_action` and :meth:`unscale_action` map from and to env units.
    * **Observations and rewards**: with ``raw=False`` (DVPMC) the models see what the policy and the
      value function see, i.e. observations and rewards after the training env's ``VecNormalize``
      if it has one, normalised with its current statistics when the dataset is read (as SB3's
      ``buffer.sample()`` does). With ``raw=True`` (MPCMFRL) the models see raw env observations and
      rewards; the ``VecNormalize`` statistics, copied into buffers by :meth:`sync` (so they are saved
      with the policy), map them to what the policy and the value function see.
    * **State differences**: the dynamics models predict differences of model-frame observations
      (standardised inside each model, :class:`~sb3_dvpmc.common.models.DynamicsModel`).

    Without a ``VecNormalize`` both frames are the env's own units and every map is the identity.

    :param action_space: The env's action space (a ``Box``).
    :param obs_dim: Size of the flat observation.
    :param raw: Models in raw env units (``True``) or in the policy's (``False``).
    """

    obs_mean: th.Tensor
    obs_var: th.Tensor
    obs_clip: th.Tensor
    obs_normalized: th.Tensor
    reward_scale: th.Tensor
    action_low: th.Tensor
    action_high: th.Tensor

    def __init__(self, action_space: spaces.Box, obs_dim: int, raw: bool) -> None:
        super().__init__()
        self.raw = raw
        self.register_buffer("obs_mean", th.zeros(obs_dim))
        self.register_buffer("obs_var", th.ones(obs_dim))
        self.register_buffer("obs_clip", th.tensor(10.0))
        self.register_buffer("obs_normalized", th.zeros((), dtype=th.bool))
        self.register_buffer("reward_scale", th.ones(()))
        self.register_buffer("action_low", th.as_tensor(action_space.low, dtype=th.float32).reshape(-1))
        self.register_buffer("action_high", th.as_tensor(action_space.high, dtype=th.float32).reshape(-1))
        self._epsilon = 1e-8

    def sync(self, vec_normalize: VecNormalize | None) -> None:
        """Copy the observation and reward statistics of the training env's ``VecNormalize`` (raw frames)."""
        if vec_normalize is None or not self.raw:
            return
        self._epsilon = float(vec_normalize.epsilon)
        if vec_normalize.norm_obs:
            if isinstance(vec_normalize.obs_rms, dict):
                raise ValueError("A raw model frame supports VecNormalize on Box observations only, not Dict observations.")
            self.obs_mean.copy_(th.as_tensor(vec_normalize.obs_rms.mean, dtype=th.float32).reshape(-1))
            self.obs_var.copy_(th.as_tensor(vec_normalize.obs_rms.var, dtype=th.float32).reshape(-1))
            self.obs_clip.fill_(float(vec_normalize.clip_obs))
            self.obs_normalized.fill_(True)
        if vec_normalize.norm_reward:
            self.reward_scale.fill_(float(1.0 / np.sqrt(vec_normalize.ret_rms.var + vec_normalize.epsilon)))

    def dataset(
        self, buffer: ReplayBuffer | DictReplayBuffer, vec_normalize: VecNormalize | None = None
    ) -> dict[str, np.ndarray]:
        """
        Every stored transition of ``buffer`` in the model frame (see
        :func:`~sb3_dvpmc.common.buffer_utils.buffer_transitions`).

        :param buffer: The replay buffer (a raw frame's buffer holds raw observations and rewards).
        :param vec_normalize: The training env's ``VecNormalize``, if any.
        """
        return buffer_transitions(buffer, None if self.raw else vec_normalize)

    def to_policy_obs(self, model_obs: th.Tensor) -> th.Tensor:
        """Model-frame observations as the policy and the value function see them."""
        if not self.raw or not bool(self.obs_normalized):
            return model_obs
        normed = (model_obs - self.obs_mean) / th.sqrt(self.obs_var + self._epsilon)
        return th.clamp(normed, -self.obs_clip, self.obs_clip)

    def to_model_obs(self, policy_obs: Any) -> Any:
        """Observations as the policy sees them (torch or numpy) in the model frame; exact except where clipped."""
        if not self.raw or not bool(self.obs_normalized):
            return policy_obs
        if isinstance(policy_obs, th.Tensor):
            return policy_obs * th.sqrt(self.obs_var + self._epsilon) + self.obs_mean
        std = np.sqrt(self.obs_var.cpu().numpy() + self._epsilon)
        return (np.asarray(policy_obs) * std + self.obs_mean.cpu().numpy()).astype(np.float32)

    def reward_to_value(self, model_reward: th.Tensor) -> th.Tensor:
        """Model-frame rewards in the units of the rewards the value function was trained on."""
        return model_reward * self.reward_scale if self.raw else model_reward

    def scale_action(self, env_action: th.Tensor) -> th.Tensor:
        """Env-unit actions to ``[-1, 1]``."""
        return 2.0 * (env_action - self.action_low) / (self.action_high - self.action_low) - 1.0

    def unscale_action(self, scaled_action: th.Tensor) -> th.Tensor:
        """Actions in ``[-1, 1]`` to env units (the inverse of :meth:`scale_action`)."""
        return self.action_low + 0.5 * (scaled_action + 1.0) * (self.action_high - self.action_low)
