"""A learned policy prior that proposes action sequences to the planner."""

from collections.abc import Callable

import numpy as np
import torch as th
from torch import nn

from sb3_dvpmc.common.models import build_mlp
from sb3_dvpmc.common.normalization import Normalizer
from sb3_dvpmc.common.rollout import ImaginedRollout

#: Where the proposals come from: a prior network that learns by ``"imitation"`` of the executed
#: actions or as an actor through the model and value (``"value"``), or the ``"actor"`` of an
#: actor-critic that the algorithm trains (DVPMC's ``value_learner="sac"``).
PRIOR_OBJECTIVES = ("imitation", "value", "actor")


def propose_sequences(
    policy_fn: Callable[[th.Tensor], th.Tensor],
    action_dim: int,
    noise_std: float,
    obs: th.Tensor,
    rollout: ImaginedRollout,
    n_proposals: int,
    horizon: int,
    generator: th.Generator | None = None,
) -> th.Tensor:
    """
    Action sequences imagined with a deterministic policy plus Gaussian noise through the model's
    deterministic prediction; the first sequence of each env is the noise-free policy's.

    :param policy_fn: ``states -> actions`` in ``[-1, 1]``, on model-frame observations.
    :param action_dim: Size of the action.
    :param noise_std: Standard deviation of the noise, in units of the normalised action range.
    :param obs: Current observations ``(n_envs, obs_dim)`` (model frame).
    :param rollout: The imagined rollout of the planner's model.
    :param n_proposals: Sequences per env.
    :param horizon: Length of each sequence.
    :param generator: Random generator of the noise.
    :return: Proposals ``(n_envs, n_proposals, horizon, action_dim)`` in ``[-1, 1]``.
    """
    n_envs = obs.shape[0]

    def act(step: int, state: th.Tensor) -> th.Tensor:
        noise = th.randn(state.shape[0], action_dim, device=obs.device, generator=generator)
        noise.view(n_envs, n_proposals, -1)[:, 0] = 0.0
        return (policy_fn(state) + noise_std * noise).clamp(-1.0, 1.0)

    imagined = rollout(obs, policy=act, n_sequences=n_proposals, horizon=horizon, score=False, particles=False)
    return imagined.actions


class PolicyPrior(nn.Module):
    """
    A deterministic policy :math:`\\pi_\\psi(s) \\in [-1, 1]^m`, trained either by behaviour cloning to
    imitate the actions the planner executed (:func:`fit_prior`) or as an actor that maximises the
    imagined return of its own short rollouts through the learned models and value
    (:func:`fit_prior_through_model`).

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
        return propose_sequences(self, self.action_dim, self.noise_std, obs, rollout, n_proposals, horizon, generator)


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
    t_act = th.as_tensor(actions, dtype=th.float32, device=prior.obs_normalizer.mean.device)

    def loss(idx: th.Tensor, batch_obs: th.Tensor) -> th.Tensor:
        return prior.loss(batch_obs, t_act[idx])

    return _fit(prior, optimizer, obs, gradient_steps, batch_size, loss)


def fit_prior_through_model(
    prior: PolicyPrior,
    optimizer: th.optim.Optimizer,
    obs: np.ndarray,
    rollout: ImaginedRollout,
    horizon: int,
    gradient_steps: int,
    batch_size: int,
) -> float:
    """
    Train the prior as an actor through the model: ``gradient_steps`` Adam steps that maximise the
    score of the prior's own imagined rollouts of ``horizon`` steps from buffer states,
    :math:`\\sum_{t<H} \\gamma^t c_t \\hat r_t + \\gamma^H c_H \\hat V(\\hat s_H)` (the rollout's
    ``objective``, with a probabilistic ensemble's particles and uncertainty penalty as the planner
    scores), with the gradient taken through the predictive model (reparameterised samples), the
    reward, termination and value models into the prior's parameters only: a value-gradient actor
    (Heess et al., "Learning Continuous Control Policies by Stochastic Value Gradients", NeurIPS 2015,
    https://arxiv.org/abs/1510.09142, SVG(H); the short differentiable
    "training rollout" of Kubo, Parmas & Ishii, "Double Horizon Model-Based Policy Optimization",
    TMLR 2025, https://arxiv.org/abs/2512.15439).

    :param prior: The prior to train.
    :param optimizer: Its optimiser.
    :param obs: Model-frame start states ``(n, obs_dim)``.
    :param rollout: The imagined rollout of the current models (its networks are not updated).
    :param horizon: Imagined steps per rollout, at least 1.
    :param gradient_steps: Number of Adam steps.
    :param batch_size: Start states per step.
    :return: The mean loss, minus the mean imagined score (NaN when there were no data or only
        non-finite losses).
    """

    def act(step: int, state: th.Tensor) -> th.Tensor:
        return prior(state)

    def loss(idx: th.Tensor, batch_obs: th.Tensor) -> th.Tensor:
        scores = rollout(batch_obs, policy=act, horizon=horizon).scores  # the planner's score, particles and all
        assert scores is not None
        return -scores.mean()

    return _fit(prior, optimizer, obs, gradient_steps, batch_size, loss)


def _fit(
    prior: PolicyPrior,
    optimizer: th.optim.Optimizer,
    obs: np.ndarray,
    gradient_steps: int,
    batch_size: int,
    loss_fn: Callable[[th.Tensor, th.Tensor], th.Tensor],
) -> float:
    # The training loop of both objectives: ``loss_fn(idx, obs[idx])`` on uniform minibatches.
    if len(obs) == 0:
        return float("nan")
    prior.obs_normalizer.set_from_data(obs)
    device = prior.obs_normalizer.mean.device
    t_obs = th.as_tensor(obs, dtype=th.float32, device=device)
    params = list(prior.parameters())
    prior.train()
    losses = []
    for _ in range(gradient_steps):
        idx = th.randint(len(obs), (min(batch_size, len(obs)),), device=device)
        loss = loss_fn(idx, t_obs[idx])
        if not th.isfinite(loss):
            continue  # a diverged step must not poison the weights
        optimizer.zero_grad()
        loss.backward(inputs=params)  # through the models, whose own gradients are neither needed nor kept
        optimizer.step()
        losses.append(loss.item())
    prior.eval()
    return float(np.mean(losses)) if losses else float("nan")
