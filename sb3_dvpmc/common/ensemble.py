"""
Probabilistic ensemble dynamics model with PETS trajectory sampling.

Chua et al., "Deep Reinforcement Learning in a Handful of Trials using Probabilistic Dynamics
Models" (PETS, NeurIPS 2018): an ensemble of ``n_members`` networks, each predicting a Gaussian over
the (normalised) state difference, trained with the Gaussian negative log-likelihood on its own
bootstrap resample of the data (Sec. 4, "probabilistic ensembles"), with learned soft bounds on the
log-variance (the appendix on the probabilistic networks). Imagined trajectories are propagated by
particles (Sec. 5, "trajectory sampling"): with TS-inf every particle keeps one member for the whole
trajectory, with TS-1 it is handed to a newly drawn member at every step; the next state of a
particle is a sample of its member's Gaussian.

The members run in one batched matrix product per layer: the weights of a layer have the shape
``(n_members, in, out)`` and inputs are laid out member-grouped, ``(n_members, batch, in)``.
"""

import math
from typing import Any

import numpy as np
import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_dvpmc.common.models import DynamicsFn, DynamicsModel, PredictiveModel, build_ensemble_mlp
from sb3_dvpmc.common.utils import is_finite_number

#: Propagation schemes of :meth:`ProbabilisticEnsemble.make_propagator`.
PROPAGATIONS = ("ts1", "tsinf", "mean")

#: Dynamics models of the algorithms (``dynamics_model=``).
DYNAMICS_MODELS = ("deterministic", "ensemble")

#: Defaults of the algorithms' ``ensemble_kwargs``.
ENSEMBLE_DEFAULTS: dict[str, Any] = {
    "n_members": 5,
    "n_particles": 20,
    "propagation": "tsinf",
    "uncertainty_penalty": 0.0,
}


def check_ensemble_settings(dynamics_model: str, ensemble_kwargs: dict[str, Any] | None) -> dict[str, Any]:
    """
    Validate an algorithm's ``dynamics_model`` and ``ensemble_kwargs``.

    :param dynamics_model: ``"deterministic"`` or ``"ensemble"``.
    :param ensemble_kwargs: Settings of the ensemble (keys of :data:`ENSEMBLE_DEFAULTS`) or ``None``;
        only allowed with ``dynamics_model="ensemble"``.
    :return: The ensemble settings with the defaults filled in (empty for the deterministic model).
    :raises ValueError: Naming the bad parameter and what is supported.
    """

    def is_int(value: Any) -> bool:
        return isinstance(value, (int, np.integer)) and not isinstance(value, bool)

    if dynamics_model not in DYNAMICS_MODELS:
        raise ValueError(f"Unknown dynamics_model={dynamics_model!r}; supported dynamics models: {list(DYNAMICS_MODELS)}")
    if dynamics_model == "deterministic":
        if ensemble_kwargs:
            raise ValueError(
                f"ensemble_kwargs={ensemble_kwargs!r} only apply to dynamics_model='ensemble' "
                "(the deterministic model has no members or particles)."
            )
        return {}
    kwargs = dict(ensemble_kwargs or {})
    unknown = set(kwargs) - set(ENSEMBLE_DEFAULTS)
    if unknown:
        raise ValueError(f"Unknown ensemble_kwargs keys {sorted(unknown)}; supported keys: {sorted(ENSEMBLE_DEFAULTS)}")
    settings = {**ENSEMBLE_DEFAULTS, **kwargs}
    for name in ("n_members", "n_particles"):
        if not is_int(settings[name]) or settings[name] < 1:
            raise ValueError(f"Invalid ensemble_kwargs {name}={settings[name]!r}: it must be an integer >= 1")
        settings[name] = int(settings[name])
    if settings["propagation"] not in PROPAGATIONS:
        raise ValueError(
            f"Invalid ensemble_kwargs propagation={settings['propagation']!r}: supported propagations are {list(PROPAGATIONS)}"
        )
    penalty = settings["uncertainty_penalty"]
    if not is_finite_number(penalty) or penalty < 0:
        raise ValueError(f"Invalid ensemble_kwargs uncertainty_penalty={penalty!r}: it must be a finite number >= 0")
    settings["uncertainty_penalty"] = float(penalty)
    return settings


class ProbabilisticEnsemble(DynamicsModel):
    """
    Probabilistic ensemble of one-step models of the normalised state difference (PETS, "PE").

    Member :math:`m` predicts :math:`\\Delta s \\sim \\mathcal N(\\mu_m(s, u), \\operatorname{diag}\\sigma^2_m(s, u))`
    for the normalised state difference. The log-variance head is softly clamped between learned
    bounds, :math:`\\log\\sigma^2 \\leftarrow b_{max} - \\operatorname{softplus}(b_{max} - \\log\\sigma^2)`, then
    :math:`\\log\\sigma^2 \\leftarrow b_{min} + \\operatorname{softplus}(\\log\\sigma^2 - b_{min})`, so the
    variance cannot explode or vanish away from the data (the result lies in
    :math:`[b_{min}, b_{max} + \\log(1 + e^{-(b_{max} - b_{min})})]`, a margin of 5e-5 for the initial bounds);
    :meth:`loss` adds ``bound_coef * (sum(b_max) - sum(b_min))`` so the bounds tighten around the variances seen.

    It implements :class:`~sb3_dvpmc.common.models.DynamicsModel`: ``forward(obs, action)`` is the
    deterministic prediction (the mean over the members of their predicted means, model frame),
    minibatches are ``(n_members, batch)`` bootstrapped indices, and :meth:`propagator` moves the
    ``n_particles`` particles of every imagined action sequence by ``propagation``.

    :param obs_dim: Size of the (flat) observation.
    :param action_dim: Size of the action (scaled to ``[-1, 1]``).
    :param net_arch: Hidden layer widths of every member.
    :param activation_fn: Activation function.
    :param fixed_dim: Trailing entries of the observation held fixed (goal-based tasks).
    :param n_members: Number of members, at least 1.
    :param max_logvar_init: Initial upper bound of the log-variance (normalised units).
    :param min_logvar_init: Initial lower bound of the log-variance.
    :param bound_coef: Weight of the bound regulariser in :meth:`loss`.
    :param n_particles: Particles imagined per action sequence, at least 1.
    :param propagation: ``"tsinf"``, ``"ts1"`` or ``"mean"`` (see :meth:`make_propagator`).
    :param uncertainty_penalty: Weight lambda >= 0 of the standard deviation of the particles' returns.
    """

    # Its members are fitted by their NLL on their own resamples, not by the error of a mean rollout.
    supports_multi_step_loss = False

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        fixed_dim: int = 0,
        n_members: int = 5,
        max_logvar_init: float = 0.5,
        min_logvar_init: float = -10.0,
        bound_coef: float = 0.01,
        n_particles: int = 20,
        propagation: str = "tsinf",
        uncertainty_penalty: float = 0.0,
    ) -> None:
        super().__init__(obs_dim, action_dim, fixed_dim)
        planning = dict(n_particles=n_particles, propagation=propagation, uncertainty_penalty=uncertainty_penalty)
        check_ensemble_settings("ensemble", dict(n_members=n_members, **planning))
        self.n_members = n_members
        self.bound_coef = bound_coef
        self.n_particles = n_particles
        self.propagation = propagation
        self.uncertainty_penalty = uncertainty_penalty
        self._bootstrap: th.Tensor | None = None
        mlp = build_ensemble_mlp(n_members, self.moving_dim + action_dim, 2 * self.moving_dim, net_arch, activation_fn)
        self.hidden, self.head = mlp[:-1], mlp[-1]
        self.max_logvar = nn.Parameter(th.full((self.moving_dim,), float(max_logvar_init)))
        self.min_logvar = nn.Parameter(th.full((self.moving_dim,), float(min_logvar_init)))

    def member_forward(self, obs: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Gaussian of every member on its own inputs.

        :param obs: Raw observations ``(n_members, batch, obs_dim)``; row ``m`` goes to member ``m``.
        :param action: Scaled actions ``(n_members, batch, action_dim)``.
        :return: Mean and soft-bounded log-variance of the normalised state difference, each
            ``(n_members, batch, obs_dim - fixed_dim)``.
        """
        x = th.cat([self.obs_normalizer.normalize(self._moving(obs)), action], dim=-1)
        mean, logvar = self.head(self.hidden(x)).chunk(2, dim=-1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    def _all_members(self, obs: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Every member on the same batch ``(batch, dim)``: mean and log-variance ``(n_members, batch, moving_dim)``."""
        shape = (self.n_members, *obs.shape)
        return self.member_forward(obs.unsqueeze(0).expand(shape), action.unsqueeze(0).expand(self.n_members, *action.shape))

    def forward(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        """Predicted next observation (model frame): the mean over the members of their predicted means."""
        lead = obs.shape[:-1]
        flat_obs, flat_action = obs.reshape(-1, obs.shape[-1]), action.reshape(-1, action.shape[-1])
        mean, _ = self._all_members(flat_obs, flat_action)
        return self._moved_by(flat_obs, mean.mean(dim=0)).reshape(*lead, self.obs_dim)

    def _member_inputs(self, *tensors: th.Tensor) -> list[th.Tensor]:
        # A batch (batch, dim) is shown to every member; (n_members, batch, dim) is already per member.
        return [t if t.dim() == 3 else t.unsqueeze(0).expand(self.n_members, *t.shape) for t in tensors]

    def nll(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """
        Gaussian negative log-likelihood of the normalised state differences, per member.

        :param obs: ``(n_members, batch, obs_dim)`` (member ``m`` sees row ``m``) or ``(batch, obs_dim)``
            (every member sees the same batch); likewise ``action`` and ``next_obs``.
        :return: ``(n_members,)``: the mean over samples and dimensions of
            :math:`\\tfrac12 (\\log 2\\pi + \\log\\sigma^2 + (y - \\mu)^2 / \\sigma^2)`.
        """
        obs, action, next_obs = self._member_inputs(obs, action, next_obs)
        mean, logvar = self.member_forward(obs, action)
        target = self.target(obs, next_obs)
        per_entry = 0.5 * (math.log(2.0 * math.pi) + logvar + (target - mean) ** 2 * th.exp(-logvar))
        return per_entry.mean(dim=(1, 2))

    def loss(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """
        Training loss: the sum over members of their Gaussian NLL (each member is fitted as if
        alone, PETS Sec. 4) plus the bound regulariser ``bound_coef * (sum(max_logvar) - sum(min_logvar))``.

        Inputs as in :meth:`nll`; pass ``(n_members, batch, ...)`` bootstrapped minibatches to train.
        """
        bounds = self.bound_coef * (self.max_logvar.sum() - self.min_logvar.sum())
        return self.nll(obs, action, next_obs).sum() + bounds

    def mean_mse(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """MSE of the ensemble mean against the normalised state differences, batch ``(batch, dim)``."""
        mean, _ = self._all_members(obs, action)
        return th.mean((mean.mean(dim=0) - self.target(obs, next_obs)) ** 2)

    def spread(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        """Disagreement of the members: the variance over members of their means, averaged (normalised units)."""
        mean, _ = self._all_members(obs, action)
        return mean.var(dim=0, unbiased=False).mean()

    def predict_normalized(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        mean, _ = self._all_members(obs, action)
        return mean.mean(dim=0)

    def can_fit(self, batch_size: int) -> bool:
        return True

    def begin_fit(self, train_idx: th.Tensor) -> None:
        # One bootstrap resample of the training split per member (PETS Sec. 4), drawn anew at every fit.
        self._bootstrap = train_idx[th.randint(len(train_idx), (self.n_members, len(train_idx)), device=train_idx.device)]

    def minibatch(self, train_idx: th.Tensor, shared: th.Tensor) -> th.Tensor:
        """Indices ``(n_members, batch)``: member ``m`` draws its minibatch from its own resample."""
        if self._bootstrap is None:
            self.begin_fit(train_idx)
        assert self._bootstrap is not None
        picks = th.randint(self._bootstrap.shape[1], (self.n_members, len(shared)), device=train_idx.device)
        return th.gather(self._bootstrap, 1, picks)

    def validation_logs(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> dict[str, float]:
        """
        ``model/dynamics_val_loss``: MSE of the ensemble mean (comparable with the deterministic
        model's); ``model/dynamics_val_nll``: the members' mean NLL; ``model/ensemble_spread``: the
        variance over members of their predicted means (standardised units), which shows they differ.
        """
        return {
            "model/dynamics_val_loss": self.mean_mse(obs, action, next_obs).item(),
            "model/dynamics_val_nll": self.nll(obs, action, next_obs).mean().item(),
            "model/ensemble_spread": self.spread(obs, action).item(),
        }

    def propagator(self, batch_size: int, generator: th.Generator | None = None) -> DynamicsFn:
        return self.make_propagator(batch_size, self.propagation, generator)

    def make_propagator(
        self,
        batch_size: int,
        propagation: str = "tsinf",
        generator: th.Generator | None = None,
        sample: bool = True,
    ) -> DynamicsFn:
        """
        A one-step propagation function for a batch of particles (PETS Sec. 5).

        * ``"tsinf"`` (TS-inf): particle (row) ``i`` is propagated by member ``i % n_members`` at
          every step of the trajectory.
        * ``"ts1"`` (TS-1): at every call the particles are handed to members anew: a random
          permutation of the rows is cut into ``n_members`` equal groups (so all members are used
          and each sees the same number of rows), one batched matrix product propagates all groups,
          and the results are put back in row order.
        * ``"mean"``: every row goes through every member and moves by the mean of their means,
          without noise (the deterministic prediction of :meth:`forward`; ``n_members`` times the cost).

        Batch sizes that are not a multiple of ``n_members`` are padded with zero rows, which are
        propagated and dropped; in the scorer a number of particles per sequence that is a multiple
        of ``n_members`` gives every sequence the same mix of members under TS-inf.

        :param batch_size: Rows of every call.
        :param propagation: ``"ts1"``, ``"tsinf"`` or ``"mean"``.
        :param generator: Generator of the permutations and of the sampling noise (``None``: torch's
            global generator).
        :param sample: Draw the next state from the member's Gaussian (mean + std * eps); ``False``
            moves every particle by its member's mean.
        :return: ``fn(obs (batch, obs_dim), scaled_action (batch, action_dim)) -> next_obs``.
        """
        if propagation not in PROPAGATIONS:
            raise ValueError(f"Unknown propagation={propagation!r}; supported propagations: {list(PROPAGATIONS)}")
        if batch_size < 1:
            raise ValueError(f"Invalid batch_size={batch_size!r}: it must be >= 1")
        n_members = self.n_members
        per_member = -(-batch_size // n_members)
        padded = per_member * n_members

        def check(obs: th.Tensor) -> None:
            if obs.shape[0] != batch_size:
                raise ValueError(f"The propagator was made for batch_size={batch_size}, got {obs.shape[0]} rows")

        if propagation == "mean":

            def propagate_mean(obs: th.Tensor, action: th.Tensor) -> th.Tensor:
                check(obs)
                return self.forward(obs, action)

            return propagate_mean

        fixed_order: th.Tensor | None = None
        if propagation == "tsinf":
            # Row i = k * n_members + m goes to member m: member m gets rows m, m + M, m + 2M, ...
            fixed_order = th.arange(padded).reshape(per_member, n_members).T.contiguous()

        def propagate(obs: th.Tensor, action: th.Tensor) -> th.Tensor:
            check(obs)
            device = obs.device
            if fixed_order is not None:
                order = fixed_order.to(device)
            else:
                # Position j of the permutation goes to member j % n_members.
                perm = th.randperm(padded, generator=generator, device=device)
                order = perm.reshape(per_member, n_members).T
            flat_order = order.reshape(-1)
            pad = padded - batch_size
            obs_p = F.pad(obs, (0, 0, 0, pad)) if pad else obs
            action_p = F.pad(action, (0, 0, 0, pad)) if pad else action
            grouped_obs = obs_p[order]  # (n_members, per_member, obs_dim)
            mean, logvar = self.member_forward(grouped_obs, action_p[order])
            delta = mean
            if sample:
                noise = th.randn(mean.shape, generator=generator, device=device, dtype=mean.dtype)
                delta = mean + th.exp(0.5 * logvar) * noise
            grouped_next = self._moved_by(grouped_obs, delta).reshape(padded, self.obs_dim)
            next_obs = th.empty_like(grouped_next)
            next_obs[flat_order] = grouped_next  # back to row order
            return next_obs[:batch_size]

        return propagate


def make_dynamics(
    dynamics_model: str,
    obs_dim: int,
    action_dim: int,
    net_arch: list[int],
    activation_fn: type[nn.Module] = nn.ReLU,
    batch_norm: bool = False,
    fixed_dim: int = 0,
    ensemble_kwargs: dict[str, Any] | None = None,
) -> DynamicsModel:
    """
    The dynamics model ``dynamics_model`` of an algorithm: a :class:`~sb3_dvpmc.common.models.PredictiveModel`
    (``"deterministic"``) or a :class:`ProbabilisticEnsemble` (``"ensemble"``, whose members use ``net_arch``).

    :param dynamics_model: ``"deterministic"`` or ``"ensemble"``.
    :param obs_dim: Size of the flat observation.
    :param action_dim: Size of the action.
    :param net_arch: Hidden layer widths.
    :param activation_fn: Activation function.
    :param batch_norm: Batch normalisation (deterministic model only).
    :param fixed_dim: Trailing observation entries held fixed (goal-based tasks).
    :param ensemble_kwargs: Settings of the ensemble (see :func:`check_ensemble_settings`).
    :raises ValueError: Naming the bad setting.
    """
    settings = check_ensemble_settings(dynamics_model, ensemble_kwargs)
    if dynamics_model == "deterministic":
        return PredictiveModel(obs_dim, action_dim, net_arch, activation_fn, batch_norm, fixed_dim)
    if batch_norm:
        raise ValueError("batch_norm=True is not supported with dynamics_model='ensemble'; use batch_norm=False.")
    return ProbabilisticEnsemble(
        obs_dim,
        action_dim,
        net_arch,
        activation_fn,
        fixed_dim,
        settings["n_members"],
        n_particles=settings["n_particles"],
        propagation=settings["propagation"],
        uncertainty_penalty=settings["uncertainty_penalty"],
    )
