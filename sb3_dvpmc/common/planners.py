"""Sampling-based planners behind one small interface, each with one validated settings object.

A planner receives a batch of current observations and a ``score_fn`` that maps action sequences
to scores, and returns one action per observation. Everything is batched: the planner samples the
action sequences of all environments at once as one ``(n_envs, population, horizon, action_dim)``
tensor, and the score function evaluates them with one dynamics call per horizon step.
Actions live in the normalised action space ``[-1, 1]`` that SB3 uses for continuous actions.

Planners hold no memory of their own: what carries over from one env step to the next (the warm
start, iCEM's kept elites) is a :data:`PlannerMemory` that :meth:`BasePlanner.plan` takes and returns,
so the same arguments always give the same plan; the policies pass it through SB3's ``state``.
"""

import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from numbers import Integral
from typing import Any, ClassVar

import torch as th

from sb3_dvpmc.common.utils import is_finite_number

#: ``score_fn(obs, actions) -> scores`` with ``obs`` of shape ``(n_envs, obs_dim)`` (the model frame),
#: ``actions`` in ``[-1, 1]`` of shape ``(n_envs, population, horizon, action_dim)`` and scores ``(n_envs, population)``.
ScoreFn = Callable[[th.Tensor, th.Tensor], th.Tensor]

#: What a planner carries from one env step to the next: ``{"plan": (n_envs, horizon, action_dim)}``
#: (the warm start, in ``[-1, 1]``), plus ``{"elites": (n_envs, n_keep, horizon, action_dim)}`` for iCEM
#: and ``{"steps_left": (n_envs,)}`` (the actions still to execute before the next plan) with
#: ``replan_interval > 1``.
PlannerMemory = dict[str, th.Tensor]


def _is_int(value: Any) -> bool:
    return isinstance(value, Integral) and not isinstance(value, bool)


def _bad(name: str, value: Any, requirement: str) -> ValueError:
    # "name=value: requirement", so that callers can prefix their own context.
    return ValueError(f"{name}={value!r}: {requirement}")


def _check_int(name: str, value: Any, low: int = 1) -> None:
    if not _is_int(value) or value < low:
        raise _bad(name, value, f"it must be an integer >= {low}")


def _check_gaussian(smoothing: Any, init_std: Any, min_std: Any) -> None:
    # The sampling distribution's settings CEM and iCEM share.
    if not is_finite_number(smoothing) or not 0.0 <= smoothing < 1.0:
        raise _bad("smoothing", smoothing, "it must be in [0, 1)")
    if not is_finite_number(init_std) or init_std <= 0.0:
        raise _bad("init_std", init_std, "it must be a finite number > 0")
    if not is_finite_number(min_std) or not 0.0 <= min_std <= init_std:
        raise _bad("min_std", min_std, f"it must be in [0, init_std={init_std}]")


@dataclasses.dataclass(frozen=True)
class PlannerSettings:
    """
    Settings every planner has; each planner's subclass adds its own. The fields are the accepted
    keys, and every instance is validated when it is made.

    :param horizon: Planning horizon H (number of actions per sequence), at least 1.
    :param replan_interval: Env steps per plan, between 1 and ``horizon`` (default 1: plan at every
        step, as MPC does). With k > 1 a plan's first k actions are executed one per step, open loop,
        and the next plan starts from what is left of it (see :meth:`BasePlanner.plan`).
    """

    #: Name of the planner in :data:`PLANNERS`.
    name: ClassVar[str] = ""
    horizon: int = 10
    replan_interval: int = 1

    def __post_init__(self) -> None:
        _check_int("horizon", self.horizon)
        if not _is_int(self.replan_interval) or not 1 <= self.replan_interval <= self.horizon:
            requirement = f"it must be an integer between 1 and horizon={self.horizon} (the actions one plan holds)"
            raise _bad("replan_interval", self.replan_interval, requirement)

    @classmethod
    def keys(cls) -> list[str]:
        """The accepted setting names."""
        return [field.name for field in dataclasses.fields(cls)]

    def replace(self, **changes: Any) -> "PlannerSettings":
        """A validated copy with ``changes``; unknown keys raise a ``ValueError`` that lists the accepted ones."""
        unknown = sorted(set(changes) - set(self.keys()))
        if unknown:
            raise ValueError(f"unknown {self.name} planner settings {unknown}; {self.name!r} accepts {self.keys()}")
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def max_proposals(self) -> int:
        """The largest number K of proposals one plan accepts (fewer than the smallest population)."""
        return 0

    def check_action_dim(self, action_dim: int) -> None:
        """Raise a ``ValueError`` if a per-dimension setting does not fit ``action_dim``."""


@dataclasses.dataclass(frozen=True)
class RandomShootingSettings(PlannerSettings):
    """
    Settings of :class:`RandomShootingPlanner`.

    :param horizon: Planning horizon H, at least 1.
    :param population_size: Uniformly sampled sequences per action, at least 1.
    """

    name: ClassVar[str] = "random"
    population_size: int = 256

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_int("population_size", self.population_size)

    def max_proposals(self) -> int:
        return self.population_size - 1  # at least one uniform sample


@dataclasses.dataclass(frozen=True)
class CEMSettings(PlannerSettings):
    """
    Settings of :class:`CEMPlanner`.

    :param horizon: Planning horizon H, at least 1.
    :param population_size: Sequences sampled per iteration, at least 1.
    :param n_elites: Sequences kept to refit the distribution, between 1 and ``population_size``.
    :param n_iterations: CEM iterations per action, at least 1.
    :param smoothing: Weight of the previous mean and std in the update, in ``[0, 1)``.
    :param init_std: Initial standard deviation, in units of the normalised action range ``[-1, 1]``.
    :param min_std: Lower bound on the standard deviation, keeps some exploration.
    :param noise_beta: Colour beta >= 0 of the sampling noise along the horizon (:func:`coloured_noise`;
        0: white noise, CEM's own; iCEM's paper: 2 to 2.5).
    """

    name: ClassVar[str] = "cem"
    population_size: int = 256
    n_elites: int = 25
    n_iterations: int = 3
    smoothing: float = 0.1
    init_std: float = 0.25
    min_std: float = 0.05
    noise_beta: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_int("population_size", self.population_size)
        if not _is_int(self.n_elites) or not 1 <= self.n_elites <= self.population_size:
            requirement = f"it must be an integer between 1 and population_size={self.population_size}"
            raise _bad("n_elites", self.n_elites, requirement)
        _check_int("n_iterations", self.n_iterations)
        _check_gaussian(self.smoothing, self.init_std, self.min_std)
        if not is_finite_number(self.noise_beta) or self.noise_beta < 0.0:
            raise _bad("noise_beta", self.noise_beta, "it must be a finite number >= 0")

    def max_proposals(self) -> int:
        return self.population_size - 1  # candidate 0 is the current mean


@dataclasses.dataclass(frozen=True)
class MPPISettings(PlannerSettings):
    """
    Settings of :class:`MPPIPlanner`.

    :param horizon: Planning horizon H, at least 1.
    :param population_size: Sequences sampled per iteration, at least 1.
    :param n_iterations: MPPI updates per action, at least 1 (the paper: 1).
    :param temperature: lambda > 0, in units of the score: small values approach the best sample,
        large ones the plain average. Choose it on the scale of the score differences of the task.
    :param noise_std: Standard deviation of the sampling noise, in units of the normalised action
        range ``[-1, 1]``: one positive number, or one per action dimension.
    :param smoothing: Weight of the previous mean in the update, in ``[0, 1)``.
    """

    name: ClassVar[str] = "mppi"
    population_size: int = 256
    n_iterations: int = 1
    temperature: float = 1.0
    noise_std: float | tuple[float, ...] = 0.3
    smoothing: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_int("population_size", self.population_size)
        _check_int("n_iterations", self.n_iterations)
        if not is_finite_number(self.temperature) or self.temperature <= 0.0:
            raise _bad("temperature", self.temperature, "it must be a finite number > 0")
        stds = self.stds()
        if not stds or not all(is_finite_number(std) and std > 0.0 for std in stds):
            requirement = "it must be a finite number > 0 or a list of such numbers, one per action dimension"
            raise _bad("noise_std", self.noise_std, requirement)
        if not is_finite_number(self.noise_std):  # a list from a yml file or JSON: stored as a tuple, hashable and frozen
            object.__setattr__(self, "noise_std", tuple(float(std) for std in stds))
        if not is_finite_number(self.smoothing) or not 0.0 <= self.smoothing < 1.0:
            raise _bad("smoothing", self.smoothing, "it must be in [0, 1)")

    def stds(self) -> list[Any]:
        if is_finite_number(self.noise_std):
            return [self.noise_std]
        if isinstance(self.noise_std, Sequence) and not isinstance(self.noise_std, (str, bytes)):
            return list(self.noise_std)
        return []

    def check_action_dim(self, action_dim: int) -> None:
        if not is_finite_number(self.noise_std) and len(self.stds()) != action_dim:
            raise _bad("noise_std", list(self.stds()), f"it must be one number or a list of action_dim={action_dim} numbers")

    def max_proposals(self) -> int:
        return self.population_size - 1  # candidate 0 is the current mean


@dataclasses.dataclass(frozen=True)
class ICEMSettings(CEMSettings):
    """
    Settings of :class:`ICEMPlanner`: those of :class:`CEMSettings` (``population_size`` is the
    first iteration's), a wider ``init_std`` (0.5), the paper's coloured noise (``noise_beta`` 2) and

    :param decay: Population decay factor gamma >= 1 (1: constant population).
    :param keep_elites: Fraction xi of the elites carried to the next iteration and env step, in ``[0, 1]``.
    """

    name: ClassVar[str] = "icem"
    init_std: float = 0.5
    decay: float = 1.25
    keep_elites: float = 0.3
    noise_beta: float = 2.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if not is_finite_number(self.decay) or self.decay < 1.0:
            raise _bad("decay", self.decay, "it must be a finite number >= 1")
        if not is_finite_number(self.keep_elites) or not 0.0 <= self.keep_elites <= 1.0:
            raise _bad("keep_elites", self.keep_elites, "it must be in [0, 1]")

    @property
    def n_keep(self) -> int:
        """Elites carried to the next iteration and env step."""
        return int(self.keep_elites * self.n_elites)

    def population(self, iteration: int) -> int:
        """Number of sequences scored in iteration ``iteration`` (0-based)."""
        floor = min(self.population_size, 2 * self.n_elites)
        return max(floor, int(self.population_size * self.decay ** (-iteration)))

    def max_proposals(self) -> int:
        return self.population(self.n_iterations - 1) - 1  # the first and last iterations also score the mean


#: Settings classes by planner name.
PLANNER_SETTINGS: dict[str, type[PlannerSettings]] = {
    cls.name: cls for cls in (CEMSettings, MPPISettings, ICEMSettings, RandomShootingSettings)
}


def planner_settings(name: str, **kwargs: Any) -> PlannerSettings:
    """
    The validated settings of the planner ``name``.

    :param name: One of ``"cem"``, ``"mppi"``, ``"icem"``, ``"random"``.
    :param kwargs: Settings; those not given take the planner's defaults.
    :raises ValueError: ``"name=value: requirement"`` for a bad value, or naming unknown keys and the accepted ones.
    """
    if name not in PLANNER_SETTINGS:
        raise ValueError(f"Unknown planner={name!r}; supported planners: {sorted(PLANNER_SETTINGS)}")
    return PLANNER_SETTINGS[name]().replace(**kwargs)


class _Text(str):
    """A value described in words, shown without quotes in error messages."""

    def __repr__(self) -> str:
        return str(self)


class BasePlanner(ABC):
    """
    Interface of a model-predictive planner with a warm start.

    :meth:`plan` starts from the ``memory`` it is given (the last plan of every env, shifted by one
    step, as MPC does; nothing for a first step) and returns the new memory with the action, so a
    planner is a function of its arguments. Every planner accepts *proposals*: extra candidate
    sequences (for instance drawn from a learned policy) that are scored in every iteration in place
    of as many random samples, so the cost of a plan does not change.

    With ``settings.replan_interval`` k > 1 an env plans only every k steps: in between, the next
    action of its last plan is executed and the memory moves one step on, with no model call. Envs
    keep their own count in the memory's ``"steps_left"``, and a reset env plans at once.

    :param action_dim: Size of the action.
    :param settings: The planner's validated settings.
    """

    settings: PlannerSettings

    #: The memory entries that hold action sequences, with their time dimension: shifted by one step
    #: at every env step, planned or not.
    sequence_dims: ClassVar[dict[str, int]] = {"plan": 1}

    #: Whether the planner refits a sampling spread. Then its memory also holds ``"action_std"``,
    #: ``(n_envs, action_dim)``: the final standard deviation of the first action of the plan it just
    #: made (zeros before the first plan). It is an output for exploration, never read back by the
    #: planner, so a memory without it (``{"plan": ...}``) is accepted.
    adapts_spread: ClassVar[bool] = False

    def __init__(self, action_dim: int, settings: PlannerSettings) -> None:
        settings.check_action_dim(action_dim)
        self.action_dim = action_dim
        self.settings = settings
        self.horizon = settings.horizon
        self._memory_keys = tuple(self.initial_memory(1))

    @abstractmethod
    def _optimize(
        self,
        obs: th.Tensor,
        memory: PlannerMemory,
        score_fn: ScoreFn,
        generator: th.Generator | None,
        proposals: th.Tensor | None,
    ) -> tuple[th.Tensor, PlannerMemory]:
        """
        Return the plan to execute ``(n_envs, horizon, action_dim)`` and any memory besides the plan.

        ``memory`` holds at least ``"plan"``, the warm start; ``proposals`` (``(n_envs, K, horizon,
        action_dim)``, in ``[-1, 1]``, ``1 <= K <=`` :meth:`PlannerSettings.max_proposals`) are
        candidates to score in every iteration, or ``None``.
        """

    def initial_memory(self, n_envs: int, device: th.device | str = "cpu") -> PlannerMemory:
        """The memory of envs at the start of an episode: a zero plan (the centre of the bounds)."""
        memory = {"plan": th.zeros(n_envs, self.horizon, self.action_dim, device=device)}
        if self.adapts_spread:
            memory["action_std"] = th.zeros(n_envs, self.action_dim, device=device)
        if self.settings.replan_interval > 1:
            memory["steps_left"] = th.zeros(n_envs, device=device)
        return memory

    def replans(self, memory: PlannerMemory | None) -> bool:
        """Whether :meth:`plan` with this memory plans for at least one env (``None``: fresh envs, which do)."""
        if memory is None or self.settings.replan_interval == 1 or "steps_left" not in memory:
            return True
        return bool((memory["steps_left"] <= 0).any())

    def _check_proposals(self, proposals: Any, obs: th.Tensor) -> th.Tensor:
        n_envs = obs.shape[0]
        shape_rule = f"a tensor of shape (n_envs={n_envs}, K, horizon={self.horizon}, action_dim={self.action_dim})"
        if not isinstance(proposals, th.Tensor):
            raise _bad("proposals", _Text(type(proposals).__name__), f"it must be {shape_rule}")
        shape = tuple(proposals.shape)
        if len(shape) != 4 or shape[0] != n_envs or shape[2:] != (self.horizon, self.action_dim):
            raise _bad("proposals", _Text(f"<tensor of shape {shape}>"), f"it must be {shape_rule}")
        if shape[1] > self.settings.max_proposals():
            raise _bad(
                "proposals",
                _Text(f"<tensor of shape {shape}>"),
                f"K={shape[1]} proposals must be fewer than the population of every iteration; "
                f"{type(self).__name__} takes at most {self.settings.max_proposals()} with its settings {self.settings}",
            )
        dtype = obs.dtype if obs.is_floating_point() else th.float32
        proposals = proposals.detach().to(device=obs.device, dtype=dtype)
        if th.isnan(proposals).any():
            raise _bad("proposals", _Text(f"<tensor of shape {shape}>"), "it must not contain NaN")
        return proposals.clamp(-1.0, 1.0)

    def _checked_memory(self, memory: PlannerMemory | None, obs: th.Tensor) -> PlannerMemory:
        fresh = self.initial_memory(obs.shape[0], obs.device)
        if memory is None:
            return fresh
        checked = {}
        for key, initial in fresh.items():
            value = memory.get(key)
            if value is None and key in ("action_std", "steps_left"):
                value = initial  # an output only, or no plan to go on with: plan now
            if value is None:
                raise ValueError(f"The planner memory has no {key!r}; pass the state that predict() returned, or None")
            if value.shape[0] != obs.shape[0]:
                raise ValueError(
                    f"The planner memory is for {value.shape[0]} envs but {obs.shape[0]} observations were given; "
                    "pass the state returned for this batch of envs, or None"
                )
            # A memory from other settings (another horizon) cannot warm-start: start from the centre.
            checked[key] = value.to(obs.device) if value.shape == initial.shape else initial
        for key, value in memory.items():
            checked.setdefault(key, value.to(obs.device))
        return checked

    def plan(
        self,
        obs: th.Tensor,
        score_fn: ScoreFn,
        memory: PlannerMemory | None = None,
        generator: th.Generator | None = None,
        proposals: th.Tensor | None = None,
    ) -> tuple[th.Tensor, PlannerMemory]:
        """
        Plan one action per observation.

        :param obs: Current observations, shape ``(n_envs, obs_dim)``.
        :param score_fn: Scores candidate action sequences (see :data:`ScoreFn`).
        :param memory: What the last call returned for these envs, or ``None`` for fresh envs.
        :param generator: Random generator for the sampling (the global one if ``None``).
        :param proposals: Optional extra candidates ``(n_envs, K, horizon, action_dim)`` in the
            normalised action space (clamped to ``[-1, 1]``), scored in every iteration in place of
            K random samples; K must be at most :meth:`PlannerSettings.max_proposals`.
        :return: First actions of the optimised plans ``(n_envs, action_dim)`` in ``[-1, 1]`` (with
            ``replan_interval > 1``, the next actions of the last plans for envs not yet due), and
            the memory for the next env step.
        """
        memory = self._checked_memory(memory, obs)
        interval = self.settings.replan_interval
        if interval > 1:
            reuse = memory["steps_left"] > 0
            # Between plans: the stored plan's next action, and the memory one step on.
            kept = {key: shift(value, self.sequence_dims[key]) if key in self.sequence_dims else value
                    for key, value in memory.items() if key in self._memory_keys}
            kept["steps_left"] = memory["steps_left"] - 1
            if not self.replans(memory):
                return memory["plan"][:, 0], kept
        if proposals is not None:
            proposals = self._check_proposals(proposals, obs)
            if proposals.shape[1] == 0:
                proposals = None
        mean, extra = self._optimize(obs, memory, score_fn, generator, proposals)
        mean = mean.clamp(-1.0, 1.0)
        # Shift by one step for the next call; the new last step starts at the centre of the bounds.
        planned = {"plan": shift(mean, dim=1), **extra}
        if interval == 1:
            return mean[:, 0], planned
        planned["steps_left"] = th.full_like(memory["steps_left"], interval - 1)
        # Each env takes the plan it is due for; the memory keeps the key order of initial_memory().
        action = th.where(reuse[:, None], memory["plan"][:, 0], mean[:, 0])
        merged = {}
        for key in self._memory_keys:
            mask = reuse.reshape(-1, *([1] * (planned[key].dim() - 1)))
            merged[key] = th.where(mask, kept[key], planned[key])
        return action, merged

    @staticmethod
    def forget(memory: PlannerMemory, done: th.Tensor) -> PlannerMemory:
        """
        The memory with the rows of the envs whose episode begins (``done``, bool ``(n_envs,)``) set
        back to the start of an episode (zeros).
        """
        keep = (~done.to(th.bool)).float()
        return {key: value * keep.to(value.device).reshape(-1, *([1] * (value.dim() - 1))) for key, value in memory.items()}


def shift(sequences: th.Tensor, dim: int) -> th.Tensor:
    """Sequences shifted one step back in time along ``dim``; the new last step is the centre, 0."""
    last = sequences.narrow(dim, sequences.shape[dim] - 1, 1)
    return th.cat([sequences.narrow(dim, 1, sequences.shape[dim] - 1), th.zeros_like(last)], dim=dim)


def _nan_to_worst(scores: th.Tensor) -> th.Tensor:
    # Non-finite scores (a diverging model) must never be preferred: NaN and +inf become -inf.
    return th.nan_to_num(scores, nan=-th.inf, posinf=-th.inf)


def _gaussian_candidates(
    mean: th.Tensor,
    std: th.Tensor,
    population_size: int,
    generator: th.Generator | None,
    proposals: th.Tensor | None,
    noise_beta: float = 0.0,
) -> th.Tensor:
    # ``population_size`` sequences ``mean + std * noise`` clipped to the bounds, with the mean as
    # candidate 0 and the proposals (if any) next, in place of as many random samples. The noise is
    # standard normal, white (drawn directly, as before the colour existed) or coloured along the horizon.
    n_envs, horizon, action_dim = mean.shape
    if noise_beta == 0.0:
        noise = th.randn((n_envs, population_size, horizon, action_dim), device=mean.device, generator=generator)
    else:
        noise = coloured_noise(noise_beta, (n_envs, population_size, action_dim, horizon), generator, mean.device)
        noise = noise.transpose(-1, -2)
    samples = (mean.unsqueeze(1) + std.unsqueeze(1) * noise).clamp(-1.0, 1.0)
    samples[:, 0] = mean
    if proposals is not None:
        samples[:, 1 : 1 + proposals.shape[1]] = proposals
    return samples


def _refit_to_elites(
    samples: th.Tensor, scores: th.Tensor, mean: th.Tensor, std: th.Tensor, settings: CEMSettings
) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    # The cross-entropy step of CEM and iCEM: the ``n_elites`` best samples (best first, with their
    # scores; non-finite ones count as worst), and mean and std refitted to them with momentum
    # ``smoothing``, std at least ``min_std``.
    top = _nan_to_worst(scores).topk(settings.n_elites, dim=1)
    elites = th.gather(samples, 1, top.indices[:, :, None, None].expand(-1, -1, *samples.shape[2:]))
    mean = settings.smoothing * mean + (1.0 - settings.smoothing) * elites.mean(dim=1)
    std = settings.smoothing * std + (1.0 - settings.smoothing) * elites.std(dim=1, unbiased=False)
    return elites, top.values, mean, std.clamp(min=settings.min_std)


class RandomShootingPlanner(BasePlanner):
    """
    Random shooting: ``population_size`` action sequences drawn uniformly from the action bounds,
    scored once, and the first action of the best one executed (the MPC of Nagabandi, Kahn, Fearing
    & Levine, "Neural Network Dynamics for Model-Based Deep Reinforcement Learning with Model-Free
    Fine-Tuning", ICRA 2018, https://arxiv.org/abs/1708.02596; the MPC-Random baseline of Hong,
    Pajarinen & Peters, "Model-based Lookahead Reinforcement Learning", 2019,
    https://arxiv.org/abs/1908.06012, Eqs. 2-4). Nothing carries over between env steps: the
    returned memory's plan is never sampled from. Proposals, if any, replace as many uniform samples.

    :param action_dim: Size of the action.
    :param settings: Its :class:`RandomShootingSettings`.
    """

    settings: RandomShootingSettings

    def _optimize(
        self,
        obs: th.Tensor,
        memory: PlannerMemory,
        score_fn: ScoreFn,
        generator: th.Generator | None,
        proposals: th.Tensor | None,
    ) -> tuple[th.Tensor, PlannerMemory]:
        shape = (obs.shape[0], self.settings.population_size, self.horizon, self.action_dim)
        samples = 2.0 * th.rand(shape, device=obs.device, generator=generator) - 1.0
        if proposals is not None:
            samples[:, : proposals.shape[1]] = proposals
        best = _nan_to_worst(score_fn(obs, samples)).argmax(dim=1)
        return samples[th.arange(obs.shape[0], device=obs.device), best], {}


class CEMPlanner(BasePlanner):
    """
    Cross-Entropy Method over action sequences (Antonyshyn & Givigi, "Deep Model-Based Reinforcement
    Learning for Predictive Control of Robotic Systems with Dense and Sparse Rewards", J Intell Robot
    Syst 2024, Algorithm 1 line 11).

    Each iteration samples ``population_size`` sequences from a diagonal Gaussian (with
    ``noise_beta > 0``, its noise coloured along the horizon as in iCEM), clipped to the
    action bounds, scores them, and refits mean and standard deviation to the ``n_elites`` best,
    smoothed with the previous estimate: ``new = smoothing * old + (1 - smoothing) * elite``.
    The current mean is always one of the candidates (and the proposals, if any, the next ones),
    so sampling noise never makes the result worse than the warm start under the same scores.
    The first action of the final mean is executed.

    :param action_dim: Size of the action.
    :param settings: Its :class:`CEMSettings`.
    """

    settings: CEMSettings
    adapts_spread = True

    def _optimize(
        self,
        obs: th.Tensor,
        memory: PlannerMemory,
        score_fn: ScoreFn,
        generator: th.Generator | None,
        proposals: th.Tensor | None,
    ) -> tuple[th.Tensor, PlannerMemory]:
        s = self.settings
        mean = memory["plan"]
        std = th.full_like(mean, s.init_std)
        for _ in range(s.n_iterations):
            samples = _gaussian_candidates(mean, std, s.population_size, generator, proposals, s.noise_beta)
            _, _, mean, std = _refit_to_elites(samples, score_fn(obs, samples), mean, std, s)
        return mean, {"action_std": std[:, 0]}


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
    :param settings: Its :class:`MPPISettings`.
    """

    settings: MPPISettings

    @staticmethod
    def weights(scores: th.Tensor, temperature: float) -> th.Tensor:
        """
        ``softmax(scores / temperature)`` over the population (dim 1), with weight 0 for non-finite
        scores; an env without any finite score puts all its weight on candidate 0.

        :param scores: ``(n_envs, population)``.
        :param temperature: The softmax temperature, > 0.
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
        memory: PlannerMemory,
        score_fn: ScoreFn,
        generator: th.Generator | None,
        proposals: th.Tensor | None,
    ) -> tuple[th.Tensor, PlannerMemory]:
        s = self.settings
        mean = memory["plan"]
        std = th.as_tensor(s.stds(), dtype=mean.dtype, device=mean.device).expand(self.action_dim)
        for _ in range(s.n_iterations):
            samples = _gaussian_candidates(mean, std.expand_as(mean), s.population_size, generator, proposals)
            weights = self.weights(score_fn(obs, samples), s.temperature)
            mean = s.smoothing * mean + (1.0 - s.smoothing) * (weights[:, :, None, None] * samples).sum(dim=1)
        return mean, {}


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
      are the memory's ``"elites"``, so they travel with SB3's ``state``; a reset env gets zero elites;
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
    :param settings: Its :class:`ICEMSettings`.
    """

    settings: ICEMSettings
    adapts_spread = True
    sequence_dims: ClassVar[dict[str, int]] = {"plan": 1, "elites": 2}

    def initial_memory(self, n_envs: int, device: th.device | str = "cpu") -> PlannerMemory:
        memory = super().initial_memory(n_envs, device)  # "plan", "action_std" (, "steps_left"): plan()'s order
        memory["elites"] = th.zeros(n_envs, self.settings.n_keep, self.horizon, self.action_dim, device=device)
        return memory

    def _optimize(
        self,
        obs: th.Tensor,
        memory: PlannerMemory,
        score_fn: ScoreFn,
        generator: th.Generator | None,
        proposals: th.Tensor | None,
    ) -> tuple[th.Tensor, PlannerMemory]:
        s = self.settings
        n_envs = obs.shape[0]
        horizon, action_dim = self.horizon, self.action_dim
        mean = memory["plan"]
        std = th.full_like(mean, s.init_std)
        kept = memory["elites"]
        best = mean.clone()
        best_score = th.full((n_envs,), -th.inf, device=obs.device)
        for iteration in range(s.n_iterations):
            n_population = s.population(iteration)
            extras = []
            if iteration in (0, s.n_iterations - 1):  # the warm start, and the paper's final mean
                extras.append(mean.unsqueeze(1))
            if proposals is not None:
                extras.append(proposals)
            room = n_population - sum(extra.shape[1] for extra in extras)
            extras.append(kept[:, :room])
            n_random = n_population - sum(extra.shape[1] for extra in extras)
            # Coloured along the time axis: noise of shape (..., action_dim, horizon), then swapped.
            noise = coloured_noise(s.noise_beta, (n_envs, n_random, action_dim, horizon), generator, obs.device)
            random = (mean.unsqueeze(1) + std.unsqueeze(1) * noise.transpose(-1, -2)).clamp(-1.0, 1.0)
            samples = th.cat([*extras, random], dim=1)
            elites, elite_scores, mean, std = _refit_to_elites(samples, score_fn(obs, samples), mean, std, s)
            improved = elite_scores[:, 0] > best_score
            best = th.where(improved[:, None, None], elites[:, 0], best)
            best_score = th.where(improved, elite_scores[:, 0], best_score)
            kept = elites[:, : s.n_keep]
        # The kept elites, shifted by one step, are candidates of the first iteration of the next step.
        return best, {"action_std": std[:, 0], "elites": shift(kept, dim=2)}


PLANNERS: dict[str, type[BasePlanner]] = {
    "cem": CEMPlanner,
    "mppi": MPPIPlanner,
    "icem": ICEMPlanner,
    "random": RandomShootingPlanner,
}


def make_planner(name_or_settings: str | PlannerSettings, action_dim: int, **kwargs: Any) -> BasePlanner:
    """
    Build a planner.

    :param name_or_settings: A planner name of :data:`PLANNERS` (``"cem"``, ``"mppi"``, ``"icem"``, ``"random"``),
        with its settings as ``kwargs``, or a :class:`PlannerSettings` (then ``kwargs`` replace some).
    :param action_dim: Size of the action.
    :param kwargs: Planner settings (``horizon``, ``population_size``, ...).
    """
    if isinstance(name_or_settings, PlannerSettings):
        settings = name_or_settings.replace(**kwargs) if kwargs else name_or_settings
    else:
        settings = planner_settings(name_or_settings, **kwargs)
    return PLANNERS[settings.name](action_dim, settings)
