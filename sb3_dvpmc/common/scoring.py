"""Scoring of imagined trajectories: roll action sequences through a learned model and score them."""

from collections.abc import Callable

import torch as th

#: ``fn(obs, action, next_obs) -> tensor of shape (batch,)``, on raw observations and env-scale actions.
TransitionFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]

OBJECTIVES = ("value", "reward_value")

#: ``fn(obs, scaled_action) -> next_obs`` on raw observations.
DynamicsFn = Callable[[th.Tensor, th.Tensor], th.Tensor]

#: ``factory(batch_size) -> dynamics_fn`` for one scoring call of ``batch_size`` rows (particles),
#: e.g. :meth:`~sb3_dvpmc.common.ensemble.ProbabilisticEnsemble.make_propagator`.
PropagatorFactory = Callable[[int], DynamicsFn]


class TrajectoryScorer:
    """
    Scores action sequences by imagination through a one-step model.

    Objectives, with :math:`\\hat s_0 = s`, :math:`\\hat s_{t+1} = \\hat f(\\hat s_t, u_t)` and the
    probability of still being alive :math:`c_0 = 1`, :math:`c_{t+1} = c_t (1 - \\hat p_{t+1})` where
    :math:`\\hat p_{t+1}` is the predicted probability that reaching :math:`\\hat s_{t+1}` terminates:

    * ``"value"`` (seed 000, Algorithm 1 line 11: the CEM objective is built from the value model
      alone): :math:`J = \\sum_{t=1}^{H} \\gamma^{t-1} c_t \\hat V(\\hat s_t)`. Without a termination
      signal :math:`c_t = 1`, which is the seed's objective exactly.
    * ``"reward_value"``: :math:`J = \\sum_{t=0}^{H-1} \\gamma^{t} c_t \\hat r_t + \\gamma^H c_H \\hat V(\\hat s_H)`,
      the discounted predicted return with the value of the last state as terminal value (the form of
      seed 001, Eq. 6), cut at predicted terminations.

    With ``n_particles`` :math:`P > 1` every action sequence is imagined by :math:`P` particles (one
    batch row each, propagated by ``propagator``, e.g. PETS trajectory sampling through a
    probabilistic ensemble), each with its own survival :math:`c_t` and return :math:`J_p`, and the
    sequence scores :math:`\\bar J - \\lambda \\operatorname{std}_p(J_p)` with :math:`\\bar J` the mean
    over particles and :math:`\\lambda` = ``uncertainty_penalty``: the uncertainty-aware objective
    :math:`\\mathbb E[R] - \\lambda \\operatorname{Var}[R]` of seed 002 (Sec. 9, Eq. 7) with the
    standard deviation in place of the variance, so that :math:`\\lambda` is unitless (the penalty is
    in units of return). The standard deviation is the population one (divides by :math:`P`).
    ``n_particles=1`` and ``uncertainty_penalty=0`` is the single-trajectory score exactly.

    :param dynamics_fn: ``(obs, scaled_action) -> next_obs`` on raw observations.
    :param value_fn: ``obs -> value``.
    :param reward_fn: ``(obs, scaled_action, next_obs) -> reward``; required for ``"reward_value"``.
    :param termination_fn: ``(obs, scaled_action, next_obs) -> probability of termination`` or ``None``.
    :param objective: ``"value"`` or ``"reward_value"``.
    :param gamma: Discount factor.
    :param n_particles: Particles per action sequence, at least 1.
    :param uncertainty_penalty: :math:`\\lambda \\geq 0`, weight of the standard deviation of the
        particles' returns.
    :param propagator: ``factory(batch_size) -> (obs, scaled_action) -> next_obs``, called once per
        scoring call with ``batch_size = n_envs * population * n_particles``; rows are ordered
        env-major, then sequence, then particle. ``None``: ``dynamics_fn`` propagates every row.
    """

    def __init__(
        self,
        dynamics_fn: Callable[[th.Tensor, th.Tensor], th.Tensor],
        value_fn: Callable[[th.Tensor], th.Tensor],
        reward_fn: TransitionFn | None,
        termination_fn: TransitionFn | None,
        objective: str,
        gamma: float,
        n_particles: int = 1,
        uncertainty_penalty: float = 0.0,
        propagator: PropagatorFactory | None = None,
    ) -> None:
        if objective not in OBJECTIVES:
            raise ValueError(f"Unknown objective={objective!r}; supported objectives: {list(OBJECTIVES)}")
        if objective == "reward_value" and reward_fn is None:
            raise ValueError("objective='reward_value' needs a reward function or a learned reward model")
        if isinstance(n_particles, bool) or not isinstance(n_particles, int) or n_particles < 1:
            raise ValueError(f"Invalid n_particles={n_particles!r}: it must be an integer >= 1")
        if not uncertainty_penalty >= 0.0:
            raise ValueError(f"Invalid uncertainty_penalty={uncertainty_penalty!r}: it must be >= 0")
        self.dynamics_fn = dynamics_fn
        self.n_particles = n_particles
        self.uncertainty_penalty = uncertainty_penalty
        self.propagator = propagator
        self.value_fn = value_fn
        self.reward_fn = reward_fn
        self.termination_fn = termination_fn
        self.objective = objective
        self.gamma = gamma

    def __call__(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        n_envs, population, horizon, action_dim = actions.shape
        n_particles = self.n_particles
        batch = n_envs * population * n_particles
        # All particles of all samples of all envs form one batch: one model call per horizon step.
        obs_dim = obs.shape[-1]
        state = obs.reshape(n_envs, 1, 1, obs_dim).expand(n_envs, population, n_particles, obs_dim).reshape(batch, obs_dim)
        if n_particles > 1:
            actions = actions.unsqueeze(2).expand(n_envs, population, n_particles, horizon, action_dim)
        actions = actions.reshape(batch, horizon, action_dim)
        dynamics_fn = self.dynamics_fn if self.propagator is None else self.propagator(batch)
        alive = th.ones(batch, device=obs.device)
        score = th.zeros(batch, device=obs.device)
        discount = 1.0
        for t in range(horizon):
            action = actions[:, t]
            next_state = dynamics_fn(state, action)
            if self.objective == "reward_value":
                assert self.reward_fn is not None
                score = score + discount * alive * self.reward_fn(state, action, next_state)
            if self.termination_fn is not None:
                alive = alive * (1.0 - self.termination_fn(state, action, next_state).float().clamp(0.0, 1.0))
            if self.objective == "value":
                score = score + discount * alive * self.value_fn(next_state)
            discount *= self.gamma
            state = next_state
        if self.objective == "reward_value":
            score = score + discount * alive * self.value_fn(state)
        if n_particles == 1 and self.uncertainty_penalty == 0.0:
            return score.reshape(n_envs, population)
        returns = score.reshape(n_envs, population, n_particles)
        mean = returns.mean(dim=-1)
        if self.uncertainty_penalty == 0.0:
            return mean
        return mean - self.uncertainty_penalty * returns.std(dim=-1, correction=0)
