"""A learned policy prior that proposes action sequences to the planner."""

import numpy as np
import torch as th
from torch import nn

from sb3_dvpmc.common.models import build_mlp
from sb3_dvpmc.common.normalization import Normalizer
from sb3_dvpmc.common.rollout import ImaginedRollout


class PolicyPrior(nn.Module):
    """
    A deterministic policy :math:`\\pi_\\psi(s) \\in [-1, 1]^m` trained by behaviour cloning to imitate
    the actions the planner executed (MSE on the scaled actions of the replay buffer).

    At planning time it proposes action sequences by imagination: starting from the current state,
    the action at every imagined step is the prior's action plus Gaussian noise, and the next state
    comes from the predictive model (as MPCMFRL samples its lookahead trajectories from its TRPO
    policy; Hong, Pajarinen & Peters, "Model-based Lookahead Reinforcement Learning", 2019, Eq. 5).
    The planner scores these proposals with its own samples, so a prior that imitates good plans
    starts each optimisation near them, and a poor prior costs nothing but the proposals it replaces.

    :param obs_dim: Size of the (flat) observation.
    :param action_dim: Size of the action.
    :param net_arch: Hidden layer widths.
    :param activation_fn: Activation function.
    :param noise_std: Standard deviation of the noise added to the prior's actions in the proposals,
        in units of the normalised action range ``[-1, 1]``.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        noise_std: float = 0.1,
    ) -> None:
        super().__init__()
        if not noise_std >= 0.0:
            raise ValueError(f"prior_noise_std={noise_std!r}: it must be >= 0")
        self.action_dim = action_dim
        self.noise_std = noise_std
        self.obs_normalizer = Normalizer((obs_dim,))
        self.net = build_mlp(obs_dim, action_dim, net_arch, activation_fn)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        """The prior's action in ``[-1, 1]`` for model-frame observations."""
        return th.tanh(self.net(self.obs_normalizer.normalize(obs)))

    def loss(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        return th.mean((self(obs) - action) ** 2)

    def propose(
        self,
        obs: th.Tensor,
        rollout: ImaginedRollout,
        n_proposals: int,
        horizon: int,
        generator: th.Generator | None = None,
    ) -> th.Tensor:
        """
        Action sequences imagined with the prior through the model's deterministic prediction.

        :param obs: Current observations ``(n_envs, obs_dim)`` (model frame).
        :param rollout: The imagined rollout of the planner's model.
        :param n_proposals: Sequences per env.
        :param horizon: Length of each sequence.
        :param generator: Random generator of the noise.
        :return: Proposals ``(n_envs, n_proposals, horizon, action_dim)`` in ``[-1, 1]``.
        """
        n_envs = obs.shape[0]

        def act(step: int, state: th.Tensor) -> th.Tensor:
            noise = th.randn(state.shape[0], self.action_dim, device=obs.device, generator=generator)
            noise.view(n_envs, n_proposals, -1)[:, 0] = 0.0  # the first proposal of each env is the noise-free prior
            return (self(state) + self.noise_std * noise).clamp(-1.0, 1.0)

        imagined = rollout(obs, policy=act, n_sequences=n_proposals, horizon=horizon, score=False, particles=False)
        return imagined.actions


def fit_prior(
    prior: PolicyPrior,
    optimizer: th.optim.Optimizer,
    obs: np.ndarray,
    actions: np.ndarray,
    gradient_steps: int,
    batch_size: int,
) -> float:
    """
    Behaviour cloning of the executed actions: ``gradient_steps`` Adam minibatches of the MSE.

    :param prior: The prior to fit.
    :param optimizer: Its optimiser.
    :param obs: Raw observations ``(n, obs_dim)`` of the planned transitions.
    :param actions: The executed actions, scaled to ``[-1, 1]``, ``(n, action_dim)``.
    :param gradient_steps: Number of Adam steps.
    :param batch_size: Minibatch size.
    :return: The mean training loss (NaN when there were no data or only non-finite losses).
    """
    if len(obs) == 0:
        return float("nan")
    prior.obs_normalizer.set_from_data(obs)
    device = prior.obs_normalizer.mean.device
    t_obs = th.as_tensor(obs, dtype=th.float32, device=device)
    t_act = th.as_tensor(actions, dtype=th.float32, device=device)
    prior.train()
    losses = []
    for _ in range(gradient_steps):
        idx = th.randint(len(obs), (min(batch_size, len(obs)),), device=device)
        loss = prior.loss(t_obs[idx], t_act[idx])
        if not th.isfinite(loss):
            continue  # a diverged step must not poison the weights
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    prior.eval()
    return float(np.mean(losses)) if losses else float("nan")
