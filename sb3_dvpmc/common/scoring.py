"""Scoring of imagined trajectories: roll action sequences through a learned model and score them."""

from collections.abc import Callable

import torch as th

#: ``fn(obs, action, next_obs) -> tensor of shape (batch,)``, on raw observations and env-scale actions.
TransitionFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]

OBJECTIVES = ("value", "reward_value")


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

    :param dynamics_fn: ``(obs, scaled_action) -> next_obs`` on raw observations.
    :param value_fn: ``obs -> value``.
    :param reward_fn: ``(obs, scaled_action, next_obs) -> reward``; required for ``"reward_value"``.
    :param termination_fn: ``(obs, scaled_action, next_obs) -> probability of termination`` or ``None``.
    :param objective: ``"value"`` or ``"reward_value"``.
    :param gamma: Discount factor.
    """

    def __init__(
        self,
        dynamics_fn: Callable[[th.Tensor, th.Tensor], th.Tensor],
        value_fn: Callable[[th.Tensor], th.Tensor],
        reward_fn: TransitionFn | None,
        termination_fn: TransitionFn | None,
        objective: str,
        gamma: float,
    ) -> None:
        if objective not in OBJECTIVES:
            raise ValueError(f"Unknown objective={objective!r}; supported objectives: {list(OBJECTIVES)}")
        if objective == "reward_value" and reward_fn is None:
            raise ValueError("objective='reward_value' needs a reward function or a learned reward model")
        self.dynamics_fn = dynamics_fn
        self.value_fn = value_fn
        self.reward_fn = reward_fn
        self.termination_fn = termination_fn
        self.objective = objective
        self.gamma = gamma

    def __call__(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        n_envs, population, horizon, action_dim = actions.shape
        batch = n_envs * population
        # All samples of all envs form one batch: one model call per horizon step.
        state = obs.unsqueeze(1).expand(n_envs, population, obs.shape[-1]).reshape(batch, obs.shape[-1])
        actions = actions.reshape(batch, horizon, action_dim)
        alive = th.ones(batch, device=obs.device)
        score = th.zeros(batch, device=obs.device)
        discount = 1.0
        for t in range(horizon):
            action = actions[:, t]
            next_state = self.dynamics_fn(state, action)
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
        return score.reshape(n_envs, population)
