"""Learned models shared by the model-based algorithms: dynamics, reward, termination and value."""

import numpy as np
import torch as th
from torch import nn

from sb3_dvpmc.common.normalization import Normalizer


def build_mlp(
    input_dim: int,
    output_dim: int,
    net_arch: list[int],
    activation_fn: type[nn.Module] = nn.ReLU,
    batch_norm: bool = False,
) -> nn.Sequential:
    """
    A fully connected network.

    :param input_dim: Size of the input.
    :param output_dim: Size of the output (a linear layer, no activation).
    :param net_arch: Width of each hidden layer.
    :param activation_fn: Activation after each hidden layer.
    :param batch_norm: Insert ``BatchNorm1d`` before each activation (the seed's architecture).
    """
    layers: list[nn.Module] = []
    last = input_dim
    for width in net_arch:
        layers.append(nn.Linear(last, width))
        if batch_norm:
            layers.append(nn.BatchNorm1d(width))
        layers.append(activation_fn())
        last = width
    layers.append(nn.Linear(last, output_dim))
    return nn.Sequential(*layers)


class PredictiveModel(nn.Module):
    """
    Deterministic one-step predictive model :math:`\\hat f^\\phi(s_t, u_t) = \\Delta \\hat s_{t+1}`.

    Seed 000 (Sec. IV.a, Algorithm 1 lines 18-19): an MLP with ReLU activations and optional batch
    normalisation maps the state and action to the state difference, trained with the MSE of
    Algorithm 1 line 19 and Adam. Inputs and targets are standardised with statistics of the data;
    actions are expected already scaled to ``[-1, 1]`` (as SB3 stores them in its replay buffer).

    :param obs_dim: Size of the (flat) observation.
    :param action_dim: Size of the action.
    :param net_arch: Hidden layer widths.
    :param activation_fn: Activation function.
    :param batch_norm: Use batch normalisation between layers.
    :param fixed_dim: Trailing entries of the observation that the model neither reads nor changes
        (the desired goal of goal-based tasks, held fixed along imagined trajectories).
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        batch_norm: bool = False,
        fixed_dim: int = 0,
    ) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.fixed_dim = fixed_dim
        moving_dim = obs_dim - fixed_dim
        self.obs_normalizer = Normalizer((moving_dim,))
        self.delta_normalizer = Normalizer((moving_dim,))
        self.net = build_mlp(moving_dim + action_dim, moving_dim, net_arch, activation_fn, batch_norm)

    def _moving(self, obs: th.Tensor) -> th.Tensor:
        return obs[..., : self.obs_dim - self.fixed_dim]

    def set_normalizers(self, obs: np.ndarray, next_obs: np.ndarray) -> None:
        """Input and target statistics from stored transitions ``(n, obs_dim)``."""
        moving = self.obs_dim - self.fixed_dim
        self.obs_normalizer.set_from_data(obs[:, :moving])
        self.delta_normalizer.set_from_data(next_obs[:, :moving] - obs[:, :moving])

    def forward_normalized(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        """Normalised state difference predicted for raw ``obs`` and scaled ``action``."""
        return self.net(th.cat([self.obs_normalizer.normalize(self._moving(obs)), action], dim=-1))

    def forward(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        """Predicted next observation (raw scale) for raw ``obs`` and scaled ``action``."""
        moved = self._moving(obs) + self.delta_normalizer.unnormalize(self.forward_normalized(obs, action))
        if self.fixed_dim == 0:
            return moved
        return th.cat([moved, obs[..., moved.shape[-1] :]], dim=-1)

    def loss(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """MSE between predicted and true normalised state differences (seed 000, Algorithm 1 line 19)."""
        target = self.delta_normalizer.normalize(self._moving(next_obs) - self._moving(obs))
        return th.mean((self.forward_normalized(obs, action) - target) ** 2)


class RewardModel(nn.Module):
    """
    Learned reward :math:`\\hat r(s_t, u_t, s_{t+1})`, the improvement seed 000 suggests in its conclusion.

    The target is standardised with the reward statistics of the data.

    :param obs_dim: Size of the observation.
    :param action_dim: Size of the action.
    :param net_arch: Hidden layer widths.
    :param activation_fn: Activation function.
    """

    def __init__(self, obs_dim: int, action_dim: int, net_arch: list[int], activation_fn: type[nn.Module] = nn.ReLU) -> None:
        super().__init__()
        self.obs_normalizer = Normalizer((obs_dim,))
        self.reward_normalizer = Normalizer(())
        self.net = build_mlp(2 * obs_dim + action_dim, 1, net_arch, activation_fn)

    def _features(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        norm = self.obs_normalizer.normalize
        return th.cat([norm(obs), action, norm(next_obs)], dim=-1)

    def forward(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """Predicted reward, shape ``(batch,)``."""
        return self.reward_normalizer.unnormalize(self.net(self._features(obs, action, next_obs)).squeeze(-1))

    def loss(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor, reward: th.Tensor) -> th.Tensor:
        target = self.reward_normalizer.normalize(reward)
        return th.mean((self.net(self._features(obs, action, next_obs)).squeeze(-1) - target) ** 2)


class TerminationModel(nn.Module):
    """
    Classifier of the ``terminated`` flag from the reached state, :math:`p(\\text{term} \\mid s_{t+1})`.

    Terminations of the MuJoCo tasks (a pendulum that falls, a robot that flips) are functions of the
    reached state, so the classifier sees the next state only, which makes it data efficient: it is
    trained with a class-balancing positive weight because terminations are rare.

    :param obs_dim: Size of the observation.
    :param net_arch: Hidden layer widths.
    :param activation_fn: Activation function.
    """

    def __init__(self, obs_dim: int, net_arch: list[int], activation_fn: type[nn.Module] = nn.ReLU) -> None:
        super().__init__()
        self.obs_normalizer = Normalizer((obs_dim,))
        self.net = build_mlp(obs_dim, 1, net_arch, activation_fn)

    def logits(self, next_obs: th.Tensor) -> th.Tensor:
        return self.net(self.obs_normalizer.normalize(next_obs)).squeeze(-1)

    def forward(self, next_obs: th.Tensor) -> th.Tensor:
        """Probability that reaching ``next_obs`` terminates the episode, shape ``(batch,)``."""
        return th.sigmoid(self.logits(next_obs))

    def loss(self, next_obs: th.Tensor, terminated: th.Tensor, pos_weight: th.Tensor) -> th.Tensor:
        return nn.functional.binary_cross_entropy_with_logits(self.logits(next_obs), terminated, pos_weight=pos_weight)


class ValueModel(nn.Module):
    """
    State-value function :math:`\\hat V^\\theta(s)` (seed 000, Sec. IV.b and Algorithm 1 line 16).

    :param obs_dim: Size of the observation.
    :param net_arch: Hidden layer widths.
    :param activation_fn: Activation function.
    :param normalize_input: Standardise the input with statistics of the data (set by the algorithm at
        every model fit). Goal-conditioned values V(s, g) need it: goals differ by centimetres around
        a workspace offset of a metre.
    """

    def __init__(
        self, obs_dim: int, net_arch: list[int], activation_fn: type[nn.Module] = nn.ReLU, normalize_input: bool = False
    ) -> None:
        super().__init__()
        self.obs_normalizer = Normalizer((obs_dim,)) if normalize_input else None
        self.net = build_mlp(obs_dim, 1, net_arch, activation_fn)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        """Value of raw observations, shape ``(batch,)``."""
        if self.obs_normalizer is not None:
            obs = self.obs_normalizer.normalize(obs)
        return self.net(obs).squeeze(-1)
