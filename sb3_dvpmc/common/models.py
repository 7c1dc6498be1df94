"""Learned models shared by the model-based algorithms: dynamics, reward, termination and value."""

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, cast

import numpy as np
import torch as th
from torch import nn

from sb3_dvpmc.common.normalization import Normalizer
from sb3_dvpmc.common.utils import is_finite_number


class MLP(nn.Sequential):
    """
    A fully connected network: ``nn.Linear`` layers with activations in between (see :func:`build_mlp`).

    Its layers, parameter names and outputs are those of the ``nn.Sequential`` it extends. Without
    autograd (``torch.no_grad`` or ``torch.inference_mode``, as the planners run) a network of only
    linear layers and ReLUs is evaluated by one loop of ``linear`` and in-place ``relu_`` calls: the
    same products and results, without a module call per layer and a new tensor per activation,
    which weigh on the many small products of a planning step.

    :param layers: The layers, in order.
    """

    def __init__(self, *layers: nn.Module) -> None:
        super().__init__(*layers)
        # Linear layers alternating with ReLUs, ending with a linear layer.
        self.plain_relu = (
            all(type(layer) is (nn.Linear if i % 2 == 0 else nn.ReLU) for i, layer in enumerate(layers))
            and len(layers) % 2 == 1
        )

    def forward(self, x: th.Tensor) -> th.Tensor:
        if th.is_grad_enabled() or not self.plain_relu:
            return super().forward(x)
        linears = cast(list[nn.Linear], list(self._modules.values())[::2])
        x = nn.functional.linear(x, linears[0].weight, linears[0].bias)
        for linear in linears[1:]:
            # The output of linear is a new tensor, so the activation may overwrite it.
            x = nn.functional.linear(x.relu_(), linear.weight, linear.bias)
        return x


def build_mlp(
    input_dim: int,
    output_dim: int,
    net_arch: list[int],
    activation_fn: type[nn.Module] = nn.ReLU,
    batch_norm: bool = False,
    layer_norm: bool = False,
) -> MLP:
    """
    A fully connected network.

    :param input_dim: Size of the input.
    :param output_dim: Size of the output (a linear layer, no activation).
    :param net_arch: Width of each hidden layer.
    :param activation_fn: Activation after each hidden layer.
    :param batch_norm: Insert ``BatchNorm1d`` before each activation (the architecture of Antonyshyn & Givigi 2024).
    :param layer_norm: Insert ``LayerNorm`` before each activation (see :class:`ValueModel`).
    """
    if batch_norm and layer_norm:
        raise ValueError("A network takes batch_norm=True or layer_norm=True, not both")
    layers: list[nn.Module] = []
    last = input_dim
    for width in net_arch:
        layers.append(nn.Linear(last, width))
        if batch_norm:
            layers.append(nn.BatchNorm1d(width))
        if layer_norm:
            layers.append(nn.LayerNorm(width))
        layers.append(activation_fn())
        last = width
    layers.append(nn.Linear(last, output_dim))
    return MLP(*layers)


class EnsembleLinear(nn.Module):
    """
    ``n_members`` independent linear layers applied in one batched matrix product.

    Each member is initialised like ``nn.Linear`` (uniform in ``[-1/sqrt(in), 1/sqrt(in)]``), each
    with its own draw, so the members differ before any training.

    :param n_members: Number of members.
    :param in_features: Input size.
    :param out_features: Output size.
    """

    def __init__(self, n_members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(th.empty(n_members, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: th.Tensor) -> th.Tensor:
        """``(n_members, batch, in) -> (n_members, batch, out)``."""
        return th.baddbmm(self.bias, x, self.weight)


class EnsembleLayerNorm(nn.Module):
    """
    ``n_members`` independent layer normalisations: each member's features are standardised over
    their last dimension and scaled and shifted by the member's own parameters (1 and 0 at first).

    :param n_members: Number of members.
    :param width: Size of the normalised features.
    :param eps: Added to the variance, as in ``nn.LayerNorm``.
    """

    def __init__(self, n_members: int, width: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(th.ones(n_members, 1, width))
        self.bias = nn.Parameter(th.zeros(n_members, 1, width))

    def forward(self, x: th.Tensor) -> th.Tensor:
        """``(n_members, batch, width) -> (n_members, batch, width)``."""
        return th.addcmul(self.bias, nn.functional.layer_norm(x, x.shape[-1:], eps=self.eps), self.weight)


def build_ensemble_mlp(
    n_members: int,
    input_dim: int,
    output_dim: int,
    net_arch: list[int],
    activation_fn: type[nn.Module] = nn.ReLU,
    layer_norm: bool = False,
) -> nn.Sequential:
    """
    ``n_members`` independent fully connected networks in one batched product per layer:
    ``(n_members, batch, input_dim) -> (n_members, batch, output_dim)``.

    :param n_members: Number of networks.
    :param input_dim: Size of the input.
    :param output_dim: Size of the output (a linear layer, no activation).
    :param net_arch: Width of each hidden layer.
    :param activation_fn: Activation after each hidden layer.
    :param layer_norm: Each member's own layer normalisation before each activation.
    """
    layers: list[nn.Module] = []
    last = input_dim
    for width in net_arch:
        layers.append(EnsembleLinear(n_members, last, width))
        if layer_norm:
            layers.append(EnsembleLayerNorm(n_members, width))
        layers.append(activation_fn())
        last = width
    layers.append(EnsembleLinear(n_members, last, output_dim))
    return nn.Sequential(*layers)


#: ``fn(obs, scaled_action) -> next_obs``: model-frame observations (see
#: :class:`~sb3_dvpmc.common.frame.ModelFrame`) and actions scaled to ``[-1, 1]``, batch-first.
DynamicsFn = Callable[[th.Tensor, th.Tensor], th.Tensor]


class DynamicsModel(nn.Module, ABC):
    """
    Interface of the learned one-step dynamics models, :math:`\\Delta \\hat s_{t+1} = \\hat f(s_t, u_t)`.

    Observations are in the model frame (:class:`~sb3_dvpmc.common.frame.ModelFrame`), actions scaled
    to ``[-1, 1]``. Inputs and state-difference targets are standardised with statistics of the
    data (:meth:`set_normalizers`, refreshed at every fit), and ``fixed_dim`` trailing entries of the
    observation (the desired goal of goal-based tasks) are neither read nor changed. A model fits
    minibatches (:meth:`begin_fit`, :meth:`minibatch`, :meth:`loss`), reports its validation logs
    (:meth:`validation_logs`) and propagates imagined particles (:meth:`propagator`,
    :attr:`n_particles`, :attr:`uncertainty_penalty`).

    :param obs_dim: Size of the (flat) observation.
    :param action_dim: Size of the action.
    :param fixed_dim: Trailing entries of the observation held fixed.
    """

    #: Particles imagined per action sequence.
    n_particles: int = 1
    #: Weight of the standard deviation of the particles' returns in the score.
    uncertainty_penalty: float = 0.0

    def __init__(self, obs_dim: int, action_dim: int, fixed_dim: int = 0) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.fixed_dim = fixed_dim
        self.moving_dim = obs_dim - fixed_dim
        self.obs_normalizer = Normalizer((self.moving_dim,))
        self.delta_normalizer = Normalizer((self.moving_dim,))

    def _moving(self, obs: th.Tensor) -> th.Tensor:
        return obs[..., : self.moving_dim]

    def _with_fixed(self, moved: th.Tensor, obs: th.Tensor) -> th.Tensor:
        if self.fixed_dim == 0:
            return moved
        return th.cat([moved, obs[..., self.moving_dim :]], dim=-1)

    def set_normalizers(self, obs: np.ndarray, next_obs: np.ndarray) -> None:
        """Input and target statistics from stored transitions ``(n, obs_dim)``."""
        moving = self.moving_dim
        self.obs_normalizer.set_from_data(obs[:, :moving])
        self.delta_normalizer.set_from_data(next_obs[:, :moving] - obs[:, :moving])

    def target(self, obs: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """The training target: the standardised state difference."""
        return self.delta_normalizer.normalize(self._moving(next_obs) - self._moving(obs))

    @abstractmethod
    def forward(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        """The deterministic prediction of the next observation (model frame)."""

    def _moved_by(self, obs: th.Tensor, normalized_delta: th.Tensor) -> th.Tensor:
        # The observation after a predicted standardised state difference, the fixed entries kept.
        return self._with_fixed(self._moving(obs) + self.delta_normalizer.unnormalize(normalized_delta), obs)

    @abstractmethod
    def loss(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """Training loss on a minibatch indexed as :meth:`minibatch` returns it."""

    #: Whether :meth:`multi_step_loss` can train it.
    supports_multi_step_loss: bool = True

    def multi_step_loss(
        self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor, valid: th.Tensor, decay: float
    ) -> th.Tensor:
        """
        The loss of the model's own ``k``-step predictions: from ``obs`` ``(batch, obs_dim)`` the model
        moves by its prediction under the stored ``actions`` ``(steps, batch, action_dim)``, and at
        each step ``k`` its standardised state-difference error from its predicted state against the
        stored ``next_obs`` ``(steps, batch, obs_dim)`` (that is, the error of the predicted state
        after ``k + 1`` steps, in units of the state differences' std) enters with weight
        ``decay ** k``, averaged over the rows that are ``valid`` ``(steps, batch)`` at that step.
        Gradients flow through the predicted states, so the model is also trained to keep its
        errors from compounding, as TD-MPC trains its latent model over a horizon with the weight
        :math:`\\lambda^t` of step :math:`t` (Hansen, Wang & Su, "Temporal Difference Learning for
        Model Predictive Control", ICML 2022, https://arxiv.org/abs/2203.04955, Sec. 3), here in
        the model's own state space. The result is the weighted mean of the step losses over the
        steps that have a valid row; with one step it is :meth:`loss`.
        """
        state = obs
        total = th.zeros((), device=obs.device)
        # Step 0 always counts, so the weights never sum to 0; a later step without a valid row adds
        # nothing to the total and, by the mask, nothing to the weights (no host sync per step).
        weights = th.ones((), device=obs.device)
        for k in range(actions.shape[0]):
            mask = valid[k].float()
            n_valid = mask.sum()
            delta = self.predict_normalized(state, actions[k])
            error = ((delta - self.target(state, next_obs[k])) ** 2).mean(dim=-1)
            total = total + decay**k * (error * mask).sum() / n_valid.clamp(min=1.0)
            if k > 0:
                weights = weights + decay**k * (n_valid > 0).float()
            if k + 1 < actions.shape[0]:
                # The same prediction moves the state on: one pass of the network per step.
                state = self._moved_by(state, delta)
        return total / weights

    def can_fit(self, batch_size: int) -> bool:
        """Whether minibatches of ``batch_size`` can train it (batch normalisation needs two samples)."""
        return batch_size >= 2 or not any(isinstance(m, nn.BatchNorm1d) for m in self.modules())

    def begin_fit(self, train_idx: th.Tensor) -> None:
        """Called before the minibatches of a fit, with the indices of the training split."""

    def minibatch(self, train_idx: th.Tensor, shared: th.Tensor) -> th.Tensor:
        """
        Indices of the model's training minibatch, given the indices ``shared`` (a uniform draw of the
        training split ``train_idx``) that the reward and termination models train on.
        """
        return shared

    def validation_logs(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> dict[str, float]:
        """``model/dynamics_val_loss``: MSE of the standardised state differences on held-out transitions."""
        error = self.predict_normalized(obs, action) - self.target(obs, next_obs)
        return {"model/dynamics_val_loss": th.mean(error**2).item()}

    @abstractmethod
    def predict_normalized(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        """The deterministic prediction of the standardised state difference."""

    def propagator(self, batch_size: int, generator: th.Generator | None = None) -> DynamicsFn | None:
        """
        The one-step function that moves ``batch_size`` imagined particles (rows) at every step of a
        rollout, or ``None`` when every row moves by the model's own prediction (the deterministic model).
        """
        return None


class PredictiveModel(DynamicsModel):
    """
    Deterministic one-step predictive model :math:`\\hat f^\\phi(s_t, u_t) = \\Delta \\hat s_{t+1}`.

    Antonyshyn & Givigi, "Deep Model-Based Reinforcement Learning for Predictive Control of Robotic
    Systems with Dense and Sparse Rewards" (J Intell Robot Syst 2024), Algorithm 1
    lines 18-19: an MLP with ReLU activations and optional batch normalisation maps the state and
    action to the state difference, trained with the MSE of line 19 and Adam.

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
        super().__init__(obs_dim, action_dim, fixed_dim)
        self.net = build_mlp(self.moving_dim + action_dim, self.moving_dim, net_arch, activation_fn, batch_norm)

    def predict_normalized(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        return self.net(th.cat([self.obs_normalizer.normalize(self._moving(obs)), action], dim=-1))

    def forward(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        """Predicted next observation for ``obs`` and scaled ``action``."""
        return self._moved_by(obs, self.predict_normalized(obs, action))

    def loss(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """MSE between predicted and true standardised state differences (Algorithm 1 line 19)."""
        return th.mean((self.predict_normalized(obs, action) - self.target(obs, next_obs)) ** 2)


class RewardModel(nn.Module):
    """
    Learned reward :math:`\\hat r(s_t, u_t, s_{t+1})`, the improvement Antonyshyn & Givigi (2024) suggest in
    their conclusion.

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
    State-value function :math:`\\hat V^\\theta(s)` (Antonyshyn & Givigi 2024, Algorithm 1 line 16),
    optionally an ensemble of ``n_heads`` independent networks.

    With :math:`K` = ``n_heads`` > 1 the value is the lower confidence bound of the heads,
    :math:`\\hat V(s) = \\operatorname{mean}_k \\hat V_k(s) - \\kappa \\operatorname{std}_k \\hat V_k(s)`
    with :math:`\\kappa` = ``penalty`` (the population standard deviation). The heads are trained on
    the same data from different initialisations, so they agree where data are and disagree away
    from them: used as TD target this is the pessimistic bootstrap of Bai et al., "Pessimistic
    Bootstrapping for Uncertainty-Driven Offline Reinforcement Learning", ICLR 2022,
    https://arxiv.org/abs/2202.11566 (the target penalised by the ensemble's standard deviation), and
    in the planner's score it keeps plans away from states the value has not learned, as the value
    ensembles of Lowrey et al., "Plan Online, Learn Offline: Efficient Learning and Exploration via
    Model-Based Control", ICLR 2019, https://arxiv.org/abs/1811.01848 are used in MPC (there with
    optimism instead).

    :param obs_dim: Size of the observation.
    :param net_arch: Hidden layer widths (of every head).
    :param activation_fn: Activation function.
    :param normalize_input: Standardise the input with statistics of the data (set by the algorithm at
        every model fit). Goal-conditioned values V(s, g) need it: goals differ by centimetres around
        a workspace offset of a metre.
    :param n_heads: Independent value networks, at least 1 (1: one MLP, the paper's value model).
    :param penalty: :math:`\\kappa`, at least 0; only with ``n_heads`` > 1.
    :param layer_norm: Layer normalisation before each activation (each head its own), as in the
        critics of Nauman et al., "Bigger, Regularized, Optimistic: scaling for compute and
        sample-efficient continuous control", NeurIPS 2024, https://arxiv.org/abs/2405.16158 and
        of Hansen, Su & Wang, "TD-MPC2: Scalable, Robust World Models for Continuous Control",
        ICLR 2024, https://arxiv.org/abs/2310.16828: it bounds the features the TD targets
        bootstrap from.
    """

    def __init__(
        self,
        obs_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_input: bool = False,
        n_heads: int = 1,
        penalty: float = 0.0,
        layer_norm: bool = False,
    ) -> None:
        super().__init__()
        check_value_ensemble(n_heads, penalty)
        self.n_heads = int(n_heads)
        self.penalty = float(penalty)
        self.obs_normalizer = Normalizer((obs_dim,)) if normalize_input else None
        self.net: nn.Sequential
        if self.n_heads == 1:
            self.net = build_mlp(obs_dim, 1, net_arch, activation_fn, layer_norm=layer_norm)
        else:  # all heads in one batched product per layer
            self.net = build_ensemble_mlp(self.n_heads, obs_dim, 1, net_arch, activation_fn, layer_norm)

    def heads(self, obs: th.Tensor) -> th.Tensor:
        """Value of every head for raw observations ``(batch, obs_dim)``, shape ``(n_heads, batch)``."""
        if self.obs_normalizer is not None:
            obs = self.obs_normalizer.normalize(obs)
        if self.n_heads == 1:
            return self.net(obs).squeeze(-1).unsqueeze(0)
        return self.net(obs.unsqueeze(0).expand(self.n_heads, *obs.shape)).squeeze(-1)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        """Value of raw observations, shape ``(batch,)`` (with several heads: their lower confidence bound)."""
        if self.n_heads == 1:
            return self.heads(obs)[0]
        lead = obs.shape[:-1]
        heads = self.heads(obs.reshape(-1, obs.shape[-1]))
        value = heads.mean(dim=0)
        if self.penalty > 0.0:
            value = value - self.penalty * heads.std(dim=0, correction=0)
        return value.reshape(lead)


def expectile_loss(predictions: th.Tensor, target: th.Tensor, expectile: float, weights: th.Tensor | None = None) -> th.Tensor:
    """
    The asymmetric squared error of expectile regression, :math:`L_2^\\tau(u) = |\\tau - 1(u < 0)|\\, u^2`
    with :math:`u` = target - prediction (the loss of Kostrikov, Nair & Levine, "Offline Reinforcement
    Learning with Implicit Q-Learning", ICLR 2022, https://arxiv.org/abs/2110.06169), times 2 so that
    ``expectile`` 0.5 is the mean squared error. Above 0.5 a prediction is pulled more towards the
    targets above it: fitted to the TD targets of the transitions stored near a state, the value
    leans towards the better of the actions taken there instead of their average. (That paper fits
    :math:`V` to :math:`Q` because a stochastic env's lucky transitions would raise a value fitted to
    :math:`r + \\gamma V(s')` directly; the MuJoCo tasks are deterministic.)

    :param predictions: The predictions, any shape that broadcasts with ``target``.
    :param target: The regression targets.
    :param expectile: :math:`\\tau` in (0, 1).
    :param weights: Optional non-negative weights of the last dimension's entries (a weighted mean
        over it, then the mean over the leading dimensions); None: the plain mean.
    :return: The loss, a scalar.
    """
    errors = target - predictions
    squared = errors**2
    if expectile != 0.5:
        squared = squared * th.where(errors < 0, 2.0 * (1.0 - expectile), 2.0 * expectile)
    if weights is None:
        return squared.mean()
    return (squared * weights).sum(dim=-1).mean() / weights.sum().clamp(min=1e-8)


def check_value_ensemble(n_heads: Any, penalty: Any) -> None:
    """Refuse value-ensemble settings that are not supported, naming what is."""
    if not (isinstance(n_heads, (int, np.integer)) and not isinstance(n_heads, bool) and n_heads >= 1):
        raise ValueError(f"n_values={n_heads!r}: it must be an integer >= 1 (1: a single value network)")
    if not is_finite_number(penalty) or penalty < 0:
        raise ValueError(f"value_penalty={penalty!r}: it must be a finite number >= 0")
    if penalty > 0 and n_heads == 1:
        raise ValueError(
            f"value_penalty={penalty!r} needs n_values >= 2: the penalty is the standard deviation over the value heads"
        )
