"""Sampling-based planners behind one small interface.

A planner receives a batch of current observations and a ``score_fn`` that maps action sequences
to scores, and returns one action per observation. Everything is batched: the planner samples the
action sequences of all environments at once as one ``(n_envs, population, horizon, action_dim)``
tensor, and the score function evaluates them in one tensor operation per horizon step.
Actions live in the normalised action space ``[-1, 1]`` that SB3 uses for continuous actions.
"""

import inspect
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from numbers import Integral, Real
from typing import Any

import torch as th

#: ``score_fn(obs, actions) -> scores`` with ``obs`` of shape ``(n_envs, obs_dim)``,
#: ``actions`` of shape ``(n_envs, population, horizon, action_dim)`` and scores ``(n_envs, population)``.
ScoreFn = Callable[[th.Tensor, th.Tensor], th.Tensor]


def _is_int(value: Any) -> bool:
    return isinstance(value, Integral) and not isinstance(value, bool)


class _Text(str):
    """A value described in words, shown without quotes in error messages."""

    def __repr__(self) -> str:
        return str(self)


def _bad(name: str, value: Any, requirement: str) -> ValueError:
    # "name=value: requirement", so that callers can prefix their own context.
    return ValueError(f"{name}={value!r}: {requirement}")


class BasePlanner(ABC):
    """
    Interface of a model-predictive planner with a warm start.

    The planner remembers the last plan of every environment of a batch (keyed by the batch size, so
    training envs and evaluation envs do not overwrite each other) and shifts it by one step to start
    the next optimisation, as MPC does. Planners that carry more than the plan from one env step to
    the next (iCEM's elites) keep it in :attr:`_batch_state`, which is saved, restored and reset
    together with the warm start.

    Every planner accepts *proposals*: extra candidate sequences (for instance drawn from a learned
    policy) that are scored in every iteration in place of as many random samples, so the cost of a
    plan does not change.

    :param action_dim: Size of the action.
    :param horizon: Planning horizon H (number of actions per sequence), at least 1.
    """

    def __init__(self, action_dim: int, horizon: int) -> None:
        if not _is_int(horizon) or horizon < 1:
            raise _bad("horizon", horizon, "it must be an integer >= 1")
        self.action_dim = action_dim
        self.horizon = int(horizon)
        self._warm_start: dict[int, th.Tensor] = {}
        #: Further state carried between env steps: ``{name: {batch size: tensor (n_envs, ...)}}``.
        self._batch_state: dict[str, dict[int, th.Tensor]] = {}

    @abstractmethod
    def _optimize(
        self,
        obs: th.Tensor,
        init_mean: th.Tensor,
        score_fn: ScoreFn,
        generator: th.Generator | None,
        proposals: th.Tensor | None = None,
    ) -> th.Tensor:
        """
        Return the plan to execute, ``(n_envs, horizon, action_dim)``.

        ``proposals`` (``(n_envs, K, horizon, action_dim)``, in ``[-1, 1]``, ``1 <= K <=``
        :meth:`max_proposals`) are candidates to score in every iteration; :meth:`plan` passes the
        argument only when there are proposals, so a subclass written for the four-argument form keeps
        working without them.
        """

    def max_proposals(self) -> int:
        """The largest number K of proposals one :meth:`plan` call accepts (fewer than the smallest population)."""
        return 0

    def _check_proposals(self, proposals: Any, obs: th.Tensor) -> th.Tensor:
        n_envs = obs.shape[0]
        shape_rule = f"a tensor of shape (n_envs={n_envs}, K, horizon={self.horizon}, action_dim={self.action_dim})"
        if not isinstance(proposals, th.Tensor):
            raise _bad("proposals", _Text(type(proposals).__name__), f"it must be {shape_rule}")
        shape = tuple(proposals.shape)
        if len(shape) != 4 or shape[0] != n_envs or shape[2:] != (self.horizon, self.action_dim):
            raise _bad("proposals", _Text(f"<tensor of shape {shape}>"), f"it must be {shape_rule}")
        if shape[1] > self.max_proposals():
            raise _bad(
                "proposals",
                _Text(f"<tensor of shape {shape}>"),
                f"K={shape[1]} proposals must be fewer than the population of every iteration; "
                f"{type(self).__name__} takes at most {self.max_proposals()} with its settings {self.settings()}",
            )
        dtype = obs.dtype if obs.is_floating_point() else th.float32
        proposals = proposals.detach().to(device=obs.device, dtype=dtype)
        if th.isnan(proposals).any():
            raise _bad("proposals", _Text(f"<tensor of shape {shape}>"), "it must not contain NaN")
        return proposals.clamp(-1.0, 1.0)

    def plan(
        self,
        obs: th.Tensor,
        score_fn: ScoreFn,
        generator: th.Generator | None = None,
        proposals: th.Tensor | None = None,
    ) -> th.Tensor:
        """
        Plan one action per observation.

        :param obs: Current observations, shape ``(n_envs, obs_dim)``.
        :param score_fn: Scores candidate action sequences (see :data:`ScoreFn`).
        :param generator: Random generator for the sampling (the global one if ``None``).
        :param proposals: Optional extra candidates ``(n_envs, K, horizon, action_dim)`` in the
            normalised action space (clamped to ``[-1, 1]``), scored in every iteration in place of
            K random samples; K must be at most :meth:`max_proposals`.
        :return: First actions of the optimised plans, shape ``(n_envs, action_dim)``, in ``[-1, 1]``.
        """
        n_envs = obs.shape[0]
        init_mean = self._warm_start.get(n_envs)
        if init_mean is None or init_mean.device != obs.device:
            init_mean = th.zeros(n_envs, self.horizon, self.action_dim, device=obs.device)
        if proposals is not None:
            proposals = self._check_proposals(proposals, obs)
        if proposals is None or proposals.shape[1] == 0:
            mean = self._optimize(obs, init_mean, score_fn, generator)
        else:
            mean = self._optimize(obs, init_mean, score_fn, generator, proposals)
        mean = mean.clamp(-1.0, 1.0)
        # Shift by one step for the next call; the new last step starts at the centre of the bounds.
        self._warm_start[n_envs] = th.cat([mean[:, 1:], th.zeros_like(mean[:, :1])], dim=1)
        return mean[:, 0]

    def reset(self, indices: Sequence[int] | None = None, n_envs: int | None = None) -> None:
        """
        Forget the warm start, of all batches or of some envs of the batch of size ``n_envs``.

        :param indices: Envs whose plan is dropped (all if ``None``).
        :param n_envs: Batch size the indices refer to (all batches if ``None``).
        """
        if indices is None or n_envs is None:
            self._warm_start.clear()
            for states in self._batch_state.values():
                states.clear()
            return
        for states in (self._warm_start, *self._batch_state.values()):
            if n_envs in states:
                states[n_envs][list(indices)] = 0.0

    def get_state(self) -> dict[str, th.Tensor]:
        """
        The warm-start plans (key ``"<n_envs>"``) and any further carried state (key
        ``"<name>/<n_envs>"``), so that a saved model continues exactly where it stopped.
        """
        state = {str(k): v.detach().cpu().clone() for k, v in self._warm_start.items()}
        for name, states in self._batch_state.items():
            state.update({f"{name}/{k}": v.detach().cpu().clone() for k, v in states.items()})
        return state

    def set_state(self, state: dict[str, th.Tensor], device: th.device | str = "cpu") -> None:
        self._warm_start = {}
        for states in self._batch_state.values():
            states.clear()
        for key, value in state.items():
            name, _, n_envs = str(key).rpartition("/")
            if name:
                self._batch_state.setdefault(name, {})[int(n_envs)] = value.to(device)
            else:
                self._warm_start[int(n_envs)] = value.to(device)

    def settings(self) -> dict[str, Any]:
        return {"horizon": self.horizon}

    @classmethod
    def _probe_action_dim(cls, settings: dict[str, Any]) -> int:
        """An action size that fits ``settings``, to validate them before the env is known."""
        return 1


class CEMPlanner(BasePlanner):
    """
    Cross-Entropy Method over action sequences (seed 000, Sec. IV.c and Algorithm 1 line 11).

    Each iteration samples ``population_size`` sequences from a diagonal Gaussian, clipped to the
    action bounds, scores them, and refits mean and standard deviation to the ``n_elites`` best,
    smoothed with the previous estimate: ``new = smoothing * old + (1 - smoothing) * elite``.
    The current mean is always one of the candidates (and the proposals, if any, the next ones),
    so sampling noise never makes the result worse than the warm start under the same scores.
    The first action of the final mean is executed.

    :param action_dim: Size of the action.
    :param horizon: Planning horizon H, at least 1.
    :param population_size: Sequences sampled per iteration, at least 1.
    :param n_elites: Sequences kept to refit the distribution, between 1 and ``population_size``.
    :param n_iterations: CEM iterations per action, at least 1.
    :param smoothing: Weight of the previous mean and std in the update, in ``[0, 1)``.
    :param init_std: Initial standard deviation, in units of the normalised action range ``[-1, 1]``.
    :param min_std: Lower bound on the standard deviation, keeps some exploration.
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int = 10,
        population_size: int = 256,
        n_elites: int = 25,
        n_iterations: int = 3,
        smoothing: float = 0.1,
        init_std: float = 0.25,
        min_std: float = 0.05,
    ) -> None:
        super().__init__(action_dim, horizon)
        _check_elite_search(population_size, n_elites, n_iterations)
        _check_gaussian(smoothing, init_std, min_std)
        self.population_size = int(population_size)
        self.n_elites = int(n_elites)
        self.n_iterations = int(n_iterations)
        self.smoothing = float(smoothing)
        self.init_std = float(init_std)
        self.min_std = float(min_std)

    def max_proposals(self) -> int:
        return self.population_size - 1  # candidate 0 is the current mean

    def _optimize(
        self,
        obs: th.Tensor,
        init_mean: th.Tensor,
        score_fn: ScoreFn,
        generator: th.Generator | None,
        proposals: th.Tensor | None = None,
    ) -> th.Tensor:
        n_envs = obs.shape[0]
        mean = init_mean
        std = th.full_like(mean, self.init_std)
        shape = (n_envs, self.population_size, self.horizon, self.action_dim)
        for _ in range(self.n_iterations):
            noise = th.randn(shape, device=obs.device, generator=generator)
            samples = (mean.unsqueeze(1) + std.unsqueeze(1) * noise).clamp(-1.0, 1.0)
            samples[:, 0] = mean
            if proposals is not None:
                samples[:, 1 : 1 + proposals.shape[1]] = proposals
            scores = score_fn(obs, samples)
            # Non-finite scores (a diverging model) must never be selected as elites.
            scores = th.nan_to_num(scores, nan=-th.inf, posinf=-th.inf)
            elite_idx = scores.topk(self.n_elites, dim=1).indices
            elites = th.gather(samples, 1, elite_idx[:, :, None, None].expand(-1, -1, self.horizon, self.action_dim))
            new_mean = elites.mean(dim=1)
            new_std = elites.std(dim=1, unbiased=False)
            mean = self.smoothing * mean + (1.0 - self.smoothing) * new_mean
            std = (self.smoothing * std + (1.0 - self.smoothing) * new_std).clamp(min=self.min_std)
        return mean

    def settings(self) -> dict[str, Any]:
        return {
            "horizon": self.horizon,
            "population_size": self.population_size,
            "n_elites": self.n_elites,
            "n_iterations": self.n_iterations,
            "smoothing": self.smoothing,
            "init_std": self.init_std,
            "min_std": self.min_std,
        }


def _is_real(value: Any) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)


def _check_elite_search(population_size: Any, n_elites: Any, n_iterations: Any) -> None:
    # The settings CEM and iCEM share: population, elites and iterations per action.
    if not _is_int(population_size) or population_size < 1:
        raise _bad("population_size", population_size, "it must be an integer >= 1")
    if not _is_int(n_elites) or not 1 <= n_elites <= population_size:
        raise _bad("n_elites", n_elites, f"it must be an integer between 1 and population_size={population_size}")
    if not _is_int(n_iterations) or n_iterations < 1:
        raise _bad("n_iterations", n_iterations, "it must be an integer >= 1")


def _check_gaussian(smoothing: Any, init_std: Any, min_std: Any) -> None:
    # The sampling distribution's settings CEM and iCEM share.
    if not _is_real(smoothing) or not 0.0 <= smoothing < 1.0:
        raise _bad("smoothing", smoothing, "it must be in [0, 1)")
    if not _is_real(init_std) or init_std <= 0.0:
        raise _bad("init_std", init_std, "it must be a finite number > 0")
    if not _is_real(min_std) or not 0.0 <= min_std <= init_std:
        raise _bad("min_std", min_std, f"it must be in [0, init_std={init_std}]")


def _nan_to_worst(scores: th.Tensor) -> th.Tensor:
    # Non-finite scores (a diverging model) must never be preferred: NaN and +inf become -inf.
    return th.nan_to_num(scores, nan=-th.inf, posinf=-th.inf)


class MPPIPlanner(BasePlanner):
    """
    Model Predictive Path Integral control (Williams et al., "Information Theoretic MPC for
    Model-Based Reinforcement Learning", ICRA 2017, Algorithm 2 and Eqs. 10-11 of its update).

    Each iteration samples ``population_size`` sequences ``mean + eps`` with Gaussian noise
    ``eps ~ N(0, Sigma)``, ``Sigma = diag(noise_std^2)`` (the same for every horizon step), clipped to
    the action bounds, and scores them. The new mean is the average of the samples weighted by the
    exponentiated scores, ``w_i = softmax(score_i / temperature)``; this is the paper's update
    ``u <- u + sum_i w_i eps_i`` with the cost ``S = -score``, applied to the clipped samples so the
    mean stays in the bounds. The maximum is subtracted before exponentiating, and non-finite scores
    get weight 0 (an env whose scores are all non-finite keeps its mean). The update can be smoothed,
    ``new = smoothing * old + (1 - smoothing) * weighted``. The first action of the final mean is
    executed, and the shifted mean warm-starts the next step, as in the paper.

    The current mean is candidate 0 (and the proposals, if any, the next ones), so with a small
    temperature a warm start that is already optimal is kept. Differences to the paper: the control
    cost term ``lambda * u^T Sigma^-1 eps`` of the weights is left out (the score is the model's
    return only), and several iterations per step are allowed (the paper uses one).

    :param action_dim: Size of the action.
    :param horizon: Planning horizon H, at least 1.
    :param population_size: Sequences sampled per iteration, at least 1.
    :param n_iterations: MPPI updates per action, at least 1 (the paper: 1).
    :param temperature: lambda > 0, in units of the score: small values approach the best sample,
        large ones the plain average. Choose it on the scale of the score differences of the task.
    :param noise_std: Standard deviation of the sampling noise, in units of the normalised action
        range ``[-1, 1]``: one positive number, or one per action dimension.
    :param smoothing: Weight of the previous mean in the update, in ``[0, 1)``.
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int = 10,
        population_size: int = 256,
        n_iterations: int = 1,
        temperature: float = 1.0,
        noise_std: float | Sequence[float] = 0.3,
        smoothing: float = 0.0,
    ) -> None:
        super().__init__(action_dim, horizon)
        if not _is_int(population_size) or population_size < 1:
            raise _bad("population_size", population_size, "it must be an integer >= 1")
        if not _is_int(n_iterations) or n_iterations < 1:
            raise _bad("n_iterations", n_iterations, "it must be an integer >= 1")
        if not _is_real(temperature) or temperature <= 0.0:
            raise _bad("temperature", temperature, "it must be a finite number > 0")
        stds: list[Any] = []
        if _is_real(noise_std):
            stds = [noise_std]
        elif isinstance(noise_std, Sequence) and not isinstance(noise_std, (str, bytes)) and len(noise_std) == action_dim:
            stds = list(noise_std)
        if not stds or not all(_is_real(std) and std > 0.0 for std in stds):
            raise _bad(
                "noise_std", noise_std, f"it must be a finite number > 0 or a list of action_dim={action_dim} such numbers"
            )
        if not _is_real(smoothing) or not 0.0 <= smoothing < 1.0:
            raise _bad("smoothing", smoothing, "it must be in [0, 1)")
        self.population_size = int(population_size)
        self.n_iterations = int(n_iterations)
        self.temperature = float(temperature)
        self.noise_std: float | list[float] = float(stds[0]) if _is_real(noise_std) else [float(std) for std in stds]
        self.smoothing = float(smoothing)

    @classmethod
    def _probe_action_dim(cls, settings: dict[str, Any]) -> int:
        noise_std = settings.get("noise_std")
        if isinstance(noise_std, Sequence) and not isinstance(noise_std, (str, bytes)) and len(noise_std) > 0:
            return len(noise_std)
        return 1

    def max_proposals(self) -> int:
        return self.population_size - 1  # candidate 0 is the current mean

    @staticmethod
    def weights(scores: th.Tensor, temperature: float) -> th.Tensor:
        """
        ``softmax(scores / temperature)`` over the population (dim 1), with weight 0 for non-finite
        scores; an env without any finite score puts all its weight on candidate 0.

        :param scores: ``(n_envs, population)``.
        :return: Weights ``(n_envs, population)`` that sum to 1 per env.
        """
        finite = th.isfinite(scores)
        masked = th.where(finite, scores, th.full_like(scores, -th.inf))
        best = masked.amax(dim=1, keepdim=True)
        none_finite = ~finite.any(dim=1, keepdim=True)
        best = th.where(none_finite, th.zeros_like(best), best)
        logits = th.where(finite, (masked - best) / temperature, th.full_like(scores, -th.inf))
        fallback = th.full_like(scores, -th.inf)
        fallback[:, 0] = 0.0
        logits = th.where(none_finite, fallback, logits)
        return th.softmax(logits, dim=1)

    def _optimize(
        self,
        obs: th.Tensor,
        init_mean: th.Tensor,
        score_fn: ScoreFn,
        generator: th.Generator | None,
        proposals: th.Tensor | None = None,
    ) -> th.Tensor:
        n_envs = obs.shape[0]
        mean = init_mean
        std = th.as_tensor(self.noise_std, dtype=mean.dtype, device=mean.device).expand(self.action_dim)
        shape = (n_envs, self.population_size, self.horizon, self.action_dim)
        for _ in range(self.n_iterations):
            noise = th.randn(shape, device=obs.device, generator=generator)
            samples = (mean.unsqueeze(1) + std * noise).clamp(-1.0, 1.0)
            samples[:, 0] = mean
            if proposals is not None:
                samples[:, 1 : 1 + proposals.shape[1]] = proposals
            weights = self.weights(score_fn(obs, samples), self.temperature)
            new_mean = (weights[:, :, None, None] * samples).sum(dim=1)
            mean = self.smoothing * mean + (1.0 - self.smoothing) * new_mean
        return mean

    def settings(self) -> dict[str, Any]:
        return {
            "horizon": self.horizon,
            "population_size": self.population_size,
            "n_iterations": self.n_iterations,
            "temperature": self.temperature,
            "noise_std": self.noise_std,
            "smoothing": self.smoothing,
        }


def coloured_noise(
    beta: float,
    shape: Sequence[int],
    generator: th.Generator | None = None,
    device: th.device | str | None = None,
) -> th.Tensor:
    """
    Gaussian noise whose power spectral density along the last axis falls as ``1 / f^beta``
    (Pinneri et al. 2020, Sec. 3.1): ``beta = 0`` is white noise, ``beta = 2`` Brownian-like.

    A complex Gaussian spectrum over the ``rfft`` frequencies ``f = k / n`` is scaled by
    ``f^(-beta / 2)`` (the frequency 0 by the scale of the lowest non-zero frequency ``1 / n``) and
    transformed back with ``irfft`` over the ``n = shape[-1]`` steps. The real-only bins (frequency 0
    and, for even ``n``, the Nyquist frequency) get ``sqrt(2)`` times a real Gaussian so that
    ``beta = 0`` gives exactly i.i.d. standard normal noise. The result is divided by its exact
    standard deviation, so every entry has unit variance (the process is stationary); dividing each
    sequence by its sample standard deviation instead would be degenerate for short horizons.

    :param beta: Spectral exponent, finite and >= 0.
    :param shape: Output shape; the last axis is time.
    :param generator: Random generator (the global one if ``None``).
    :param device: Device of the result.
    :return: A float32 tensor of ``shape``.
    """
    shape = tuple(int(n) for n in shape)
    n = shape[-1]
    if math.prod(shape) == 0:
        return th.zeros(shape, device=device)
    if n == 1:  # a single step has no spectrum: the formula below reduces to standard normal noise
        return th.randn(shape, generator=generator, device=device)
    n_freq = n // 2 + 1
    freqs = th.arange(n_freq, dtype=th.float64, device=device) / n
    freqs[0] = 1.0 / n if n > 1 else 1.0
    scale = freqs ** (-beta / 2.0)
    parts = th.randn((*shape[:-1], n_freq, 2), generator=generator, device=device)
    real, imag = parts[..., 0], parts[..., 1]
    # Bins that irfft treats as real: frequency 0 and, for an even length, the Nyquist frequency.
    real_only = th.zeros(n_freq, dtype=th.bool, device=device)
    real_only[0] = True
    if n % 2 == 0:
        real_only[-1] = True
    real = th.where(real_only, real * math.sqrt(2.0), real)
    imag = th.where(real_only, th.zeros_like(imag), imag)
    spectrum = th.complex(real, imag) * scale.float()
    noise = th.fft.irfft(spectrum, n=n, dim=-1)
    # Var(x_t) = (sum over bins of c_k * scale_k^2) / n^2 with c_k = 2 for the real-only bins, 4 otherwise.
    weight = th.where(real_only, 2.0, 4.0).double()
    std = th.sqrt((weight * scale**2).sum()) / n
    return (noise / std.float()).to(th.float32)


class ICEMPlanner(BasePlanner):
    """
    Improved Cross-Entropy Method (Pinneri et al., "Sample-efficient Cross-Entropy Method for
    Real-time Planning", CoRL 2020, Algorithm 1), over the same Gaussian of action sequences as CEM:

    * **coloured noise**: samples are ``mean + std * noise`` with noise whose spectrum falls as
      ``1 / f^noise_beta`` along the horizon (:func:`coloured_noise`, unit variance), clipped to the
      bounds; ``noise_beta = 0`` is CEM's white noise;
    * **population decay**: iteration ``i`` scores ``max(population_size * decay^-i, floor)``
      sequences, with ``floor = min(population_size, 2 * n_elites)`` (the paper's ``2K``, capped so
      it never exceeds the first population);
    * **keeping elites**: the best ``int(keep_elites * n_elites)`` elites of an iteration are
      candidates of the next iteration; at the next env step they are shifted one step in time (the
      new last step at the centre, 0, like the mean) and are candidates of its first iteration. They
      are part of :meth:`get_state`, so save/load continues exactly; a reset env gets zero elites;
    * **the mean as a candidate** in the last iteration (the paper's), and also in the first, so a
      warm start that is already optimal is never lost;
    * mean and standard deviation refitted on the ``n_elites`` best with momentum ``smoothing``,
      the standard deviation kept at least ``min_std``.

    The executed plan is the best sequence seen in all iterations (the paper executes the best
    elite of the last iteration, which is the same sequence when the scores are deterministic and at
    least one elite is kept, ``n_keep >= 1``: the best elite is then a candidate of every later
    iteration). Unlike the paper, which warm-starts from the shifted mean, the shifted executed plan
    warm-starts the next step. Proposals, if any, are candidates of every iteration.

    :param action_dim: Size of the action.
    :param horizon: Planning horizon H, at least 1.
    :param population_size: Sequences of the first iteration, at least 1.
    :param n_elites: Elites per iteration, between 1 and ``population_size``.
    :param n_iterations: Iterations per action, at least 1.
    :param decay: Population decay factor gamma >= 1 (1: constant population).
    :param keep_elites: Fraction xi of the elites carried to the next iteration and env step, in ``[0, 1]``.
    :param noise_beta: Colour beta >= 0 of the sampling noise (0: white; the paper: 2 to 2.5).
    :param smoothing: Momentum alpha of the mean and std updates, in ``[0, 1)``.
    :param init_std: Initial standard deviation, in units of the normalised action range ``[-1, 1]``.
    :param min_std: Lower bound on the standard deviation, in ``[0, init_std]``.
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int = 10,
        population_size: int = 256,
        n_elites: int = 25,
        n_iterations: int = 3,
        decay: float = 1.25,
        keep_elites: float = 0.3,
        noise_beta: float = 2.0,
        smoothing: float = 0.1,
        init_std: float = 0.5,
        min_std: float = 0.05,
    ) -> None:
        super().__init__(action_dim, horizon)
        _check_elite_search(population_size, n_elites, n_iterations)
        if not _is_real(decay) or decay < 1.0:
            raise _bad("decay", decay, "it must be a finite number >= 1")
        if not _is_real(keep_elites) or not 0.0 <= keep_elites <= 1.0:
            raise _bad("keep_elites", keep_elites, "it must be in [0, 1]")
        if not _is_real(noise_beta) or noise_beta < 0.0:
            raise _bad("noise_beta", noise_beta, "it must be a finite number >= 0")
        _check_gaussian(smoothing, init_std, min_std)
        self.population_size = int(population_size)
        self.n_elites = int(n_elites)
        self.n_iterations = int(n_iterations)
        self.decay = float(decay)
        self.keep_elites = float(keep_elites)
        self.noise_beta = float(noise_beta)
        self.smoothing = float(smoothing)
        self.init_std = float(init_std)
        self.min_std = float(min_std)
        #: Elites carried to the next iteration and env step.
        self.n_keep = int(self.keep_elites * self.n_elites)
        self._batch_state["elites"] = {}

    def population(self, iteration: int) -> int:
        """Number of sequences scored in iteration ``iteration`` (0-based)."""
        floor = min(self.population_size, 2 * self.n_elites)
        return max(floor, int(self.population_size * self.decay ** (-iteration)))

    def max_proposals(self) -> int:
        return self.population(self.n_iterations - 1) - 1  # the first and last iterations also score the mean

    def _kept_elites(self, n_envs: int, device: th.device) -> th.Tensor | None:
        kept = self._batch_state.get("elites", {}).get(n_envs)
        if kept is None or kept.device != device or kept.shape[2:] != (self.horizon, self.action_dim):
            return None
        return kept[:, : self.n_keep]

    def _optimize(
        self,
        obs: th.Tensor,
        init_mean: th.Tensor,
        score_fn: ScoreFn,
        generator: th.Generator | None,
        proposals: th.Tensor | None = None,
    ) -> th.Tensor:
        n_envs = obs.shape[0]
        horizon, action_dim = self.horizon, self.action_dim
        mean = init_mean
        std = th.full_like(mean, self.init_std)
        kept = self._kept_elites(n_envs, obs.device)
        best = mean.clone()
        best_score = th.full((n_envs,), -th.inf, device=obs.device)
        for iteration in range(self.n_iterations):
            n_population = self.population(iteration)
            extras = []
            if iteration in (0, self.n_iterations - 1):  # the warm start, and the paper's final mean
                extras.append(mean.unsqueeze(1))
            if proposals is not None:
                extras.append(proposals)
            if kept is not None:
                room = n_population - sum(extra.shape[1] for extra in extras)
                extras.append(kept[:, :room])
            n_random = n_population - sum(extra.shape[1] for extra in extras)
            # Coloured along the time axis: noise of shape (..., action_dim, horizon), then swapped.
            noise = coloured_noise(self.noise_beta, (n_envs, n_random, action_dim, horizon), generator, obs.device)
            random = (mean.unsqueeze(1) + std.unsqueeze(1) * noise.transpose(-1, -2)).clamp(-1.0, 1.0)
            samples = th.cat([*extras, random], dim=1)
            scores = _nan_to_worst(score_fn(obs, samples))
            top = scores.topk(self.n_elites, dim=1)
            elites = th.gather(samples, 1, top.indices[:, :, None, None].expand(-1, -1, horizon, action_dim))
            improved = top.values[:, 0] > best_score
            best = th.where(improved[:, None, None], elites[:, 0], best)
            best_score = th.where(improved, top.values[:, 0], best_score)
            new_mean = elites.mean(dim=1)
            new_std = elites.std(dim=1, unbiased=False)
            mean = self.smoothing * mean + (1.0 - self.smoothing) * new_mean
            std = (self.smoothing * std + (1.0 - self.smoothing) * new_std).clamp(min=self.min_std)
            kept = elites[:, : self.n_keep]
        # The kept elites, shifted by one step, are candidates of the first iteration of the next step.
        assert kept is not None
        shifted = th.cat([kept[:, :, 1:], th.zeros_like(kept[:, :, :1])], dim=2)
        self._batch_state.setdefault("elites", {})[n_envs] = shifted
        return best

    def settings(self) -> dict[str, Any]:
        return {
            "horizon": self.horizon,
            "population_size": self.population_size,
            "n_elites": self.n_elites,
            "n_iterations": self.n_iterations,
            "decay": self.decay,
            "keep_elites": self.keep_elites,
            "noise_beta": self.noise_beta,
            "smoothing": self.smoothing,
            "init_std": self.init_std,
            "min_std": self.min_std,
        }


PLANNERS: dict[str, type[BasePlanner]] = {"cem": CEMPlanner, "mppi": MPPIPlanner, "icem": ICEMPlanner}


def make_planner(name: str, action_dim: int, **kwargs: Any) -> BasePlanner:
    """
    Build a planner by name.

    :param name: One of :data:`PLANNERS` (``"cem"``, ``"mppi"``, ``"icem"``).
    :param action_dim: Size of the action.
    :param kwargs: Planner settings (``horizon``, ``population_size``, ...).
    """
    if name not in PLANNERS:
        raise ValueError(f"Unknown planner={name!r}; supported planners: {sorted(PLANNERS)}")
    return PLANNERS[name](action_dim, **kwargs)


def planner_parameters(name: str) -> set[str]:
    """The settings the planner ``name`` accepts (its constructor's parameters but ``action_dim``)."""
    return set(inspect.signature(PLANNERS[name]).parameters) - {"action_dim"}


def check_planner_settings(name: str, **kwargs: Any) -> None:
    """
    Validate planner settings before the action size is known, by building a throwaway planner;
    raises the planner's ``ValueError`` (``"name=value: requirement"``).
    """
    if name not in PLANNERS:
        raise ValueError(f"Unknown planner={name!r}; supported planners: {sorted(PLANNERS)}")
    PLANNERS[name](PLANNERS[name]._probe_action_dim(kwargs), **kwargs)
