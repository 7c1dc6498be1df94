"""Sampling-based planners behind one small interface.

A planner receives a batch of current observations and a ``score_fn`` that maps action sequences
to scores, and returns one action per observation. Everything is batched: the planner samples the
action sequences of all environments at once as one ``(n_envs, population, horizon, action_dim)``
tensor, and the score function evaluates them in one tensor operation per horizon step.
Actions live in the normalised action space ``[-1, 1]`` that SB3 uses for continuous actions.
"""

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from numbers import Integral
from typing import Any

import torch as th

#: ``score_fn(obs, actions) -> scores`` with ``obs`` of shape ``(n_envs, obs_dim)``,
#: ``actions`` of shape ``(n_envs, population, horizon, action_dim)`` and scores ``(n_envs, population)``.
ScoreFn = Callable[[th.Tensor, th.Tensor], th.Tensor]


def _is_int(value: Any) -> bool:
    return isinstance(value, Integral) and not isinstance(value, bool)


def _bad(name: str, value: Any, requirement: str) -> ValueError:
    # "name=value: requirement", so that callers can prefix their own context.
    return ValueError(f"{name}={value!r}: {requirement}")


class BasePlanner(ABC):
    """
    Interface of a model-predictive planner with a warm start.

    The planner remembers the last plan of every environment of a batch (keyed by the batch size, so
    training envs and evaluation envs do not overwrite each other) and shifts it by one step to start
    the next optimisation, as MPC does.

    :param action_dim: Size of the action.
    :param horizon: Planning horizon H (number of actions per sequence), at least 1.
    """

    def __init__(self, action_dim: int, horizon: int) -> None:
        if not _is_int(horizon) or horizon < 1:
            raise _bad("horizon", horizon, "it must be an integer >= 1")
        self.action_dim = action_dim
        self.horizon = int(horizon)
        self._warm_start: dict[int, th.Tensor] = {}

    @abstractmethod
    def _optimize(self, obs: th.Tensor, init_mean: th.Tensor, score_fn: ScoreFn, generator: th.Generator | None) -> th.Tensor:
        """Return the optimised mean sequence ``(n_envs, horizon, action_dim)``."""

    def plan(self, obs: th.Tensor, score_fn: ScoreFn, generator: th.Generator | None = None) -> th.Tensor:
        """
        Plan one action per observation.

        :param obs: Current observations, shape ``(n_envs, obs_dim)``.
        :param score_fn: Scores candidate action sequences (see :data:`ScoreFn`).
        :param generator: Random generator for the sampling (the global one if ``None``).
        :return: First actions of the optimised plans, shape ``(n_envs, action_dim)``, in ``[-1, 1]``.
        """
        n_envs = obs.shape[0]
        init_mean = self._warm_start.get(n_envs)
        if init_mean is None or init_mean.device != obs.device:
            init_mean = th.zeros(n_envs, self.horizon, self.action_dim, device=obs.device)
        mean = self._optimize(obs, init_mean, score_fn, generator).clamp(-1.0, 1.0)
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
            return
        if n_envs in self._warm_start:
            self._warm_start[n_envs][list(indices)] = 0.0

    def get_state(self) -> dict[str, th.Tensor]:
        """The warm-start plans, so that a saved model continues exactly where it stopped."""
        return {str(k): v.detach().cpu().clone() for k, v in self._warm_start.items()}

    def set_state(self, state: dict[str, th.Tensor], device: th.device | str = "cpu") -> None:
        self._warm_start = {int(k): v.to(device) for k, v in state.items()}

    def settings(self) -> dict[str, Any]:
        return {"horizon": self.horizon}


class CEMPlanner(BasePlanner):
    """
    Cross-Entropy Method over action sequences (seed 000, Sec. IV.c and Algorithm 1 line 11).

    Each iteration samples ``population_size`` sequences from a diagonal Gaussian, clipped to the
    action bounds, scores them, and refits mean and standard deviation to the ``n_elites`` best,
    smoothed with the previous estimate: ``new = smoothing * old + (1 - smoothing) * elite``.
    The current mean is always one of the candidates, so sampling noise never makes the result
    worse than the warm start under the same scores.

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
        if not _is_int(population_size) or population_size < 1:
            raise _bad("population_size", population_size, "it must be an integer >= 1")
        if not _is_int(n_elites) or not 1 <= n_elites <= population_size:
            raise _bad("n_elites", n_elites, f"it must be an integer between 1 and population_size={population_size}")
        if not _is_int(n_iterations) or n_iterations < 1:
            raise _bad("n_iterations", n_iterations, "it must be an integer >= 1")
        if not 0.0 <= smoothing < 1.0:
            raise _bad("smoothing", smoothing, "it must be in [0, 1)")
        if not init_std > 0.0:
            raise _bad("init_std", init_std, "it must be > 0")
        if not 0.0 <= min_std <= init_std:
            raise _bad("min_std", min_std, f"it must be in [0, init_std={init_std}]")
        self.population_size = int(population_size)
        self.n_elites = int(n_elites)
        self.n_iterations = int(n_iterations)
        self.smoothing = smoothing
        self.init_std = init_std
        self.min_std = min_std

    def _optimize(self, obs: th.Tensor, init_mean: th.Tensor, score_fn: ScoreFn, generator: th.Generator | None) -> th.Tensor:
        n_envs = obs.shape[0]
        mean = init_mean
        std = th.full_like(mean, self.init_std)
        shape = (n_envs, self.population_size, self.horizon, self.action_dim)
        for _ in range(self.n_iterations):
            noise = th.randn(shape, device=obs.device, generator=generator)
            samples = (mean.unsqueeze(1) + std.unsqueeze(1) * noise).clamp(-1.0, 1.0)
            samples[:, 0] = mean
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


PLANNERS: dict[str, type[BasePlanner]] = {"cem": CEMPlanner}


def make_planner(name: str, action_dim: int, **kwargs: Any) -> BasePlanner:
    """
    Build a planner by name.

    :param name: One of :data:`PLANNERS` (``"cem"``).
    :param action_dim: Size of the action.
    :param kwargs: Planner settings (``horizon``, ``population_size``, ...).
    """
    if name not in PLANNERS:
        raise ValueError(f"Unknown planner={name!r}; supported planners: {sorted(PLANNERS)}")
    return PLANNERS[name](action_dim, **kwargs)
