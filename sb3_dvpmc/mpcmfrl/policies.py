"""Policy of MPCMFRL: the base learner's actor-critic plus a learned model, acting by lookahead."""

from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

from sb3_dvpmc.common.models import PredictiveModel, RewardModel
from sb3_dvpmc.common.planners import PLANNERS, BasePlanner, check_planner_settings, make_planner, planner_parameters

#: ``fn(obs, action) -> next_obs`` on raw observations and env-unit actions (torch tensors).
DynamicsFn = Callable[[th.Tensor, th.Tensor], th.Tensor]
#: ``fn(obs, action, next_obs) -> reward of shape (batch,)`` on raw observations and env-unit actions.
RewardFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]

#: Samplers that optimise action sequences with a planner of :mod:`sb3_dvpmc.common.planners`.
PLANNER_SAMPLERS = tuple(PLANNERS)
SAMPLERS = ("policy", "uniform", *PLANNER_SAMPLERS)
SELECTIONS = ("soft_greedy", "greedy")
# MPCMFRL's own settings that a planner sampler receives (as horizon, population_size, n_elites).
_OWN_PLANNER_SETTINGS = ("horizon", "population_size", "n_elites")


def lookahead_planner_settings(
    sampler: str, horizon: int, n_samples: int, n_elites: int, planner_kwargs: dict[str, Any] | None
) -> dict[str, Any]:
    """
    The settings of the planner of a planner sampler: ``horizon`` H, ``n_samples`` N as the
    population, ``n_elites`` E where the planner has elites (CEM, iCEM), then ``planner_kwargs``.
    """
    own = {"horizon": horizon, "population_size": n_samples, "n_elites": n_elites}
    accepted = planner_parameters(sampler)
    return {**{name: value for name, value in own.items() if name in accepted}, **(planner_kwargs or {})}


def check_lookahead_settings(
    horizon: Any, n_samples: Any, n_elites: Any, sampler: Any, selection: Any, planner_kwargs: Any = None
) -> None:
    """
    Validate the lookahead settings; raises a ``ValueError`` that names the parameter.

    :param horizon: Planning horizon H (>= 1).
    :param n_samples: Number of imagined trajectories N (>= 1).
    :param n_elites: Number of best trajectories E averaged by soft-greedy selection (1 <= E <= N).
    :param sampler: ``"policy"`` (Z = pi, Eq. 5), ``"uniform"`` (Z = U), or a planner:
        ``"cem"`` (the paper's MPC-CEM baseline), ``"mppi"``, ``"icem"``.
    :param selection: ``"soft_greedy"`` (Eq. 7) or ``"greedy"`` (Eq. 4).
    :param planner_kwargs: Further settings of the planner of a planner sampler (``None`` or a dict;
        only planner samplers take them).
    """

    def is_int(value: Any) -> bool:
        return isinstance(value, (int, np.integer)) and not isinstance(value, bool)

    if not is_int(horizon) or horizon < 1:
        raise ValueError(f"Invalid MPCMFRL parameter horizon={horizon!r}: the planning horizon H must be an integer >= 1")
    if not is_int(n_samples) or n_samples < 1:
        raise ValueError(
            f"Invalid MPCMFRL parameter n_samples={n_samples!r}: the number of trajectories N must be an integer >= 1"
        )
    if not is_int(n_elites) or not 1 <= n_elites <= n_samples:
        raise ValueError(
            f"Invalid MPCMFRL parameter n_elites={n_elites!r}: the number of best trajectories E must be an integer "
            f"between 1 and n_samples={n_samples!r}"
        )
    if sampler not in SAMPLERS:
        raise ValueError(f"Invalid MPCMFRL parameter sampler={sampler!r}: supported samplers are {list(SAMPLERS)}")
    if selection not in SELECTIONS:
        raise ValueError(f"Invalid MPCMFRL parameter selection={selection!r}: supported selections are {list(SELECTIONS)}")
    if planner_kwargs is not None and not isinstance(planner_kwargs, dict):
        raise ValueError(f"Invalid MPCMFRL parameter planner_kwargs={planner_kwargs!r}: it must be a dict or None")
    if sampler not in PLANNER_SAMPLERS:
        if planner_kwargs:
            raise ValueError(
                f"Invalid MPCMFRL parameter planner_kwargs={planner_kwargs!r}: only the planner samplers "
                f"{list(PLANNER_SAMPLERS)} take planner settings, sampler={sampler!r} does not"
            )
        return
    accepted = planner_parameters(sampler) - set(_OWN_PLANNER_SETTINGS)
    unknown = set(planner_kwargs or {}) - accepted
    if unknown:
        raise ValueError(
            f"Invalid MPCMFRL parameter planner_kwargs={planner_kwargs!r}: unknown keys {sorted(unknown)}; "
            f"sampler={sampler!r} accepts {sorted(accepted)}"
        )
    # The planner validates its own settings; a throwaway one keeps a single set of rules.
    try:
        check_planner_settings(sampler, **lookahead_planner_settings(sampler, horizon, n_samples, n_elites, planner_kwargs))
    except ValueError as error:
        raise ValueError(f"Invalid MPCMFRL parameter {error}") from error


class MPCMFRLPolicy(BasePolicy):
    """
    Acting policy of MPCMFRL (seed 001, Algorithm 1): the base learner's policy and value function
    (an SB3 :class:`ActorCriticPolicy`, trained model-free) with a learned dynamics model and reward
    model, choosing each action by policy-guided lookahead:

    1. trajectory sampling (Eq. 5): N trajectories of H steps from the current state, actions drawn
       from the policy at every imagined state (or uniformly, Z = U), states from the model;
    2. trajectory evaluation (Eq. 6): discounted predicted rewards plus the discounted value of the
       last imagined state, :math:`\\sum_{h=1}^H \\gamma^{h-1} \\hat r_h + \\gamma^H V(\\hat s_{H+1})`
       (the terminal value can be switched off, :math:`R_\\phi = 0` in Eq. 3);
    3. action selection: the mean first action of the E best trajectories (soft-greedy, Eq. 7) or
       the first action of the best one (greedy, Eq. 4).

    With a planner sampler (``"cem"``, ``"mppi"``, ``"icem"``) the action sequences are not drawn
    step by step but optimised by that planner (the paper's MPC-CEM baseline with ``"cem"``): N
    sequences per iteration over the horizon H (E elites where the planner has them), each scored
    by Eq. 6 on the same model and normalisation path (:meth:`score_sequences`); the planner's first
    action is executed and ``selection`` is not used. The planner starts from the centre of the
    action bounds at every call (no warm start), so the same observation gives the same
    deterministic action, as with the other samplers.

    All N trajectories of all envs are one batch: one model call per horizon step. The models work
    on raw observations; when the training env is a ``VecNormalize``, its statistics (copied into
    buffers by :meth:`sync_normalization`) map between raw states and what the policy, the value
    function and ``predict()`` see, and predicted rewards are scaled like the rewards the value
    function was trained on.

    :param observation_space: Observation space (a flat ``Box``).
    :param action_space: Action space (a ``Box``).
    :param base_policy: The base learner's actor-critic policy (shared, not copied).
    :param horizon: Planning horizon H.
    :param n_samples: Number of imagined trajectories N per env.
    :param n_elites: Number of best trajectories E averaged by soft-greedy selection.
    :param sampler: ``"policy"`` (Eq. 5), ``"uniform"``, or a planner: ``"cem"``, ``"mppi"``, ``"icem"``.
    :param selection: ``"soft_greedy"`` (Eq. 7) or ``"greedy"`` (Eq. 4).
    :param terminal_value: Add :math:`\\gamma^H V` of the last imagined state (Eq. 6); ``False`` scores by rewards only.
    :param lookahead: Act by lookahead; ``False`` acts with the plain base policy.
    :param gamma: Discount factor of the score (the base learner's).
    :param lookahead_seed: Seed of the generator used for ``deterministic=True`` lookahead.
    :param dynamics_net_arch: Hidden layers of the dynamics model.
    :param reward_net_arch: Hidden layers of the reward model.
    :param activation_fn: Activation of the models.
    :param model_learning_rate: Adam learning rate of the models.
    :param dynamics_fn: Known dynamics ``fn(obs, action) -> next_obs`` (raw obs, env-unit actions);
        replaces the learned dynamics model.
    :param reward_fn: Known reward ``fn(obs, action, next_obs)``; replaces the learned reward model.
    :param planner_kwargs: Further settings of the planner of a planner sampler (for instance
        ``n_iterations``, ``temperature``, ``noise_beta``; see :mod:`sb3_dvpmc.common.planners`).
    """

    obs_mean: th.Tensor
    obs_var: th.Tensor
    obs_clip: th.Tensor
    obs_normalized: th.Tensor
    reward_scale: th.Tensor
    action_low: th.Tensor
    action_high: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        base_policy: ActorCriticPolicy,
        horizon: int = 5,
        n_samples: int = 128,
        n_elites: int = 8,
        sampler: str = "policy",
        selection: str = "soft_greedy",
        terminal_value: bool = True,
        lookahead: bool = True,
        gamma: float = 0.99,
        lookahead_seed: int = 0,
        dynamics_net_arch: list[int] | None = None,
        reward_net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        model_learning_rate: float = 1e-3,
        dynamics_fn: DynamicsFn | None = None,
        reward_fn: RewardFn | None = None,
        planner_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(observation_space, action_space, squash_output=False)
        assert isinstance(observation_space, spaces.Box) and isinstance(action_space, spaces.Box)
        check_lookahead_settings(horizon, n_samples, n_elites, sampler, selection, planner_kwargs)
        self.base_policy = base_policy
        self.horizon = horizon
        self.n_samples = n_samples
        self.n_elites = n_elites
        self.sampler = sampler
        self.selection = selection
        self.terminal_value = terminal_value
        self.lookahead = lookahead
        self.gamma = gamma
        self.lookahead_seed = lookahead_seed
        self.dynamics_net_arch = list(dynamics_net_arch or [200, 200])
        self.reward_net_arch = list(reward_net_arch or [200, 200])
        self.dynamics_fn = dynamics_fn
        self.reward_fn = reward_fn
        self.planner_kwargs = dict(planner_kwargs or {})

        obs_dim = int(np.prod(observation_space.shape))
        action_dim = int(np.prod(action_space.shape))
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.dynamics = PredictiveModel(obs_dim, action_dim, self.dynamics_net_arch, activation_fn)
        self.reward_model = RewardModel(obs_dim, action_dim, self.reward_net_arch, activation_fn)
        self.model_optimizer = th.optim.Adam(
            list(self.dynamics.parameters()) + list(self.reward_model.parameters()), lr=model_learning_rate
        )
        # VecNormalize statistics of the training env (identity until synced).
        self.register_buffer("obs_mean", th.zeros(obs_dim))
        self.register_buffer("obs_var", th.ones(obs_dim))
        self.register_buffer("obs_clip", th.tensor(10.0))  # used only once synced
        self.register_buffer("obs_normalized", th.zeros((), dtype=th.bool))
        self.register_buffer("reward_scale", th.ones(()))
        self.register_buffer("action_low", th.as_tensor(action_space.low, dtype=th.float32))
        self.register_buffer("action_high", th.as_tensor(action_space.high, dtype=th.float32))
        self._obs_epsilon = 1e-8

    # ------------------------------------------------------------ normalisation
    def sync_normalization(self, vec_normalize: VecNormalize | None) -> None:
        """Copy the observation and reward statistics of the training env's ``VecNormalize``."""
        if vec_normalize is None:
            return
        self._obs_epsilon = float(vec_normalize.epsilon)
        if vec_normalize.norm_obs:
            assert not isinstance(vec_normalize.obs_rms, dict), "Dict observations are not supported"
            self.obs_mean.copy_(th.as_tensor(vec_normalize.obs_rms.mean, dtype=th.float32).reshape(-1))
            self.obs_var.copy_(th.as_tensor(vec_normalize.obs_rms.var, dtype=th.float32).reshape(-1))
            self.obs_clip.fill_(float(vec_normalize.clip_obs))
            self.obs_normalized.fill_(True)
        if vec_normalize.norm_reward:
            self.reward_scale.fill_(float(1.0 / np.sqrt(vec_normalize.ret_rms.var + vec_normalize.epsilon)))

    def to_policy_obs(self, raw_obs: th.Tensor) -> th.Tensor:
        """Raw observations as the base policy sees them (normalised and clipped like ``VecNormalize``)."""
        if not bool(self.obs_normalized):
            return raw_obs
        normed = (raw_obs - self.obs_mean) / th.sqrt(self.obs_var + self._obs_epsilon)
        return th.clamp(normed, -self.obs_clip, self.obs_clip)

    def to_raw_obs(self, policy_obs: th.Tensor) -> th.Tensor:
        """Inverse of :meth:`to_policy_obs` (exact except where the observation was clipped)."""
        if not bool(self.obs_normalized):
            return policy_obs
        return policy_obs * th.sqrt(self.obs_var + self._obs_epsilon) + self.obs_mean

    # ---------------------------------------------------------------- the model
    def scale_action_tensor(self, action: th.Tensor) -> th.Tensor:
        """Env-unit actions to ``[-1, 1]``, the scale the models are trained on."""
        return 2.0 * (action - self.action_low) / (self.action_high - self.action_low) - 1.0

    def unscale_action_tensor(self, scaled_action: th.Tensor) -> th.Tensor:
        """Actions in ``[-1, 1]`` to env units (the inverse of :meth:`scale_action_tensor`)."""
        return self.action_low + 0.5 * (scaled_action + 1.0) * (self.action_high - self.action_low)

    def predict_next(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        """Next raw observation for raw ``obs`` and env-unit ``action``."""
        if self.dynamics_fn is not None:
            return self.dynamics_fn(obs, action).float()
        return self.dynamics(obs, self.scale_action_tensor(action))

    def predict_reward(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """Reward of a transition, in env units, shape ``(batch,)``."""
        if self.reward_fn is not None:
            return self.reward_fn(obs, action, next_obs).float().reshape(-1)
        return self.reward_model(obs, self.scale_action_tensor(action), next_obs)

    # --------------------------------------------------------------- lookahead
    def _sample_actions(self, raw_obs: th.Tensor, generator: th.Generator | None) -> th.Tensor:
        low, high = self.action_low, self.action_high
        if self.sampler == "uniform":
            noise = th.rand(raw_obs.shape[0], self.action_dim, generator=generator, device=raw_obs.device)
            return low + noise * (high - low)
        distribution = self.base_policy.get_distribution(self.to_policy_obs(raw_obs)).distribution
        assert isinstance(distribution, th.distributions.Normal), "lookahead needs a Gaussian base policy"
        noise = th.randn(distribution.mean.shape, generator=generator, device=raw_obs.device)
        # The env clips the policy's Gaussian actions to the bounds, so the model sees clipped ones.
        return th.clamp(distribution.mean + distribution.stddev * noise, low, high)

    def score(self, raw_obs: th.Tensor, generator: th.Generator | None = None) -> tuple[th.Tensor, th.Tensor]:
        """
        Imagine ``n_samples`` trajectories from each of the ``(n_envs, obs_dim)`` raw observations
        (Eq. 5) and score them (Eq. 6).

        :return: first actions ``(n_envs, n_samples, action_dim)`` (env units) and scores ``(n_envs, n_samples)``.
        """
        n_envs = raw_obs.shape[0]
        first_action, returns = self._imagine(
            raw_obs, self.n_samples, lambda step, state: self._sample_actions(state, generator)
        )
        return first_action.reshape(n_envs, self.n_samples, self.action_dim), returns.reshape(n_envs, self.n_samples)

    def score_sequences(self, raw_obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """
        Score given action sequences by Eq. 6, through the same model and normalisation as :meth:`score`.

        :param raw_obs: Raw observations ``(n_envs, obs_dim)``.
        :param actions: Env-unit action sequences ``(n_envs, n_sequences, horizon, action_dim)``.
        :return: Scores ``(n_envs, n_sequences)``.
        """
        n_envs, n_sequences, horizon, action_dim = actions.shape
        if horizon != self.horizon:
            raise ValueError(f"score_sequences got sequences of {horizon} steps; the horizon is {self.horizon}")
        flat = actions.reshape(n_envs * n_sequences, horizon, action_dim)  # env-major, like the imagined states
        _, returns = self._imagine(raw_obs, n_sequences, lambda step, state: flat[:, step])
        return returns.reshape(n_envs, n_sequences)

    def _imagine(
        self, raw_obs: th.Tensor, n_per_env: int, action_at: Callable[[int, th.Tensor], th.Tensor]
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Roll ``n_per_env`` trajectories per observation through the model (one batched call per step)
        and score them by Eq. 6; ``action_at(step, states)`` gives the env-unit actions of a step.

        :return: First actions ``(n_envs * n_per_env, action_dim)`` and returns ``(n_envs * n_per_env,)``.
        """
        state = raw_obs.repeat_interleave(n_per_env, dim=0)
        returns = th.zeros(state.shape[0], device=state.device)
        discount = 1.0
        first_action = th.empty(0)
        for step in range(self.horizon):
            action = action_at(step, state)
            next_state = self.predict_next(state, action)
            returns = returns + discount * self.reward_scale * self.predict_reward(state, action, next_state)
            discount *= self.gamma
            if step == 0:
                first_action = action
            state = next_state
        if self.terminal_value:
            returns = returns + discount * self.base_policy.predict_values(self.to_policy_obs(state)).reshape(-1)
        return first_action, returns

    @staticmethod
    def select(first_actions: th.Tensor, scores: th.Tensor, n_elites: int) -> th.Tensor:
        """
        Soft-greedy selection (Eq. 7): the mean first action of the ``n_elites`` best trajectories of
        each env (``n_elites=1`` is greedy selection, Eq. 4).

        :param first_actions: ``(n_envs, n_samples, action_dim)``.
        :param scores: ``(n_envs, n_samples)``.
        :return: ``(n_envs, action_dim)``.
        """
        best = th.topk(scores, n_elites, dim=1).indices
        elites = th.gather(first_actions, 1, best.unsqueeze(-1).expand(-1, -1, first_actions.shape[-1]))
        return elites.mean(dim=1)

    def plan(self, policy_obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        """Lookahead actions (env units) for a batch of observations as the policy sees them (Algorithm 1)."""
        generator = None
        if deterministic:
            # The same observation gives the same action at every call, and after save()/load().
            generator = th.Generator(device=policy_obs.device)
            generator.manual_seed(self.lookahead_seed)
        check_lookahead_settings(
            self.horizon, self.n_samples, self.n_elites, self.sampler, self.selection, self.planner_kwargs
        )
        if self.sampler in PLANNER_SAMPLERS:
            return self.plan_with_planner(self.to_raw_obs(policy_obs), generator)
        first_actions, scores = self.score(self.to_raw_obs(policy_obs), generator)
        n_elites = self.n_elites if self.selection == "soft_greedy" else 1
        return self.select(first_actions, scores, n_elites)

    def make_lookahead_planner(self) -> BasePlanner:
        """A fresh planner of the planner sampler, with the current lookahead settings."""
        settings = lookahead_planner_settings(self.sampler, self.horizon, self.n_samples, self.n_elites, self.planner_kwargs)
        return make_planner(self.sampler, self.action_dim, **settings)

    def plan_with_planner(self, raw_obs: th.Tensor, generator: th.Generator | None = None) -> th.Tensor:
        """
        Lookahead with a planner sampler: optimise action sequences by Eq. 6 (:meth:`score_sequences`)
        and return the first action of the plan, in env units, for raw observations ``(n_envs, obs_dim)``.
        """

        def score_fn(obs: th.Tensor, scaled_actions: th.Tensor) -> th.Tensor:
            return self.score_sequences(obs, self.unscale_action_tensor(scaled_actions))

        return self.unscale_action_tensor(self.make_lookahead_planner().plan(raw_obs, score_fn, generator=generator))

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        if not self.lookahead:
            return self.base_policy._predict(observation, deterministic=deterministic)
        assert isinstance(observation, th.Tensor)
        return self.plan(observation.float().reshape(observation.shape[0], -1), deterministic=deterministic)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Act by lookahead, or with the base policy if ``lookahead`` is off (see SB3's ``BasePolicy.predict``)."""
        if not np.all(np.isfinite(np.asarray(observation, dtype=np.float64))):
            raise ValueError("predict() got a non-finite observation (NaN or inf); MPCMFRL plans only from finite states.")
        with th.no_grad():
            return super().predict(observation, state, episode_start, deterministic)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        # The base policy is rebuilt by the base learner; this policy is never saved on its own.
        raise NotImplementedError("Save the MPCMFRL model (model.save) rather than its policy alone.")
