"""Policy of MPCMFRL: the base learner's actor-critic plus a learned model, acting by lookahead."""

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_dvpmc.common.ensemble import make_dynamics
from sb3_dvpmc.common.frame import ModelFrame
from sb3_dvpmc.common.models import RewardModel, TerminationModel
from sb3_dvpmc.common.planners import PLANNER_SETTINGS, PlannerSettings, make_planner, planner_settings
from sb3_dvpmc.common.rollout import Imagined, ImaginedRollout, TransitionFn

#: ``fn(obs, action) -> next_obs`` on raw observations and env-unit actions (torch tensors).
DynamicsFn = Callable[[th.Tensor, th.Tensor], th.Tensor]
#: ``fn(obs, action, next_obs) -> reward of shape (batch,)`` on raw observations and env-unit actions.
RewardFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]

#: Samplers that optimise action sequences with a planner of :mod:`sb3_dvpmc.common.planners`
#: (random shooting is already the sampler ``"uniform"`` with ``selection="greedy"``).
PLANNER_SAMPLERS = tuple(name for name in PLANNER_SETTINGS if name != "random")
SAMPLERS = ("policy", "uniform", *PLANNER_SAMPLERS)
SELECTIONS = ("soft_greedy", "greedy")


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


@dataclasses.dataclass(frozen=True)
class LookaheadSettings:
    """
    The validated acting settings of MPCMFRL; its fields are the accepted keys of
    :meth:`~sb3_dvpmc.mpcmfrl.MPCMFRL.set_acting`. A bad value raises a ``ValueError`` naming it.

    :param horizon: Planning horizon H (>= 1).
    :param n_samples: Number of imagined trajectories N (>= 1).
    :param n_elites: Number of best trajectories E averaged by soft-greedy selection (1 <= E <= N).
    :param sampler: ``"policy"`` (Z = pi, Eq. 5), ``"uniform"`` (Z = U), or a planner:
        ``"cem"`` (the planner of the paper's MPC-CEM baseline), ``"mppi"``, ``"icem"``.
    :param selection: ``"soft_greedy"`` (Eq. 7) or ``"greedy"`` (Eq. 4).
    :param terminal_value: Add :math:`\\gamma^H V` of the last imagined state (Eq. 6); ``False`` scores by rewards only.
    :param lookahead: Act by lookahead; ``False`` acts with the plain base policy.
    :param planner_kwargs: Further settings of the planner of a planner sampler (only they take them);
        its population is ``n_samples``, its horizon ``horizon`` and its elites ``n_elites``.
    :param policy_proposals: With a planner sampler, the number K of policy-sampled trajectories
        (Eq. 5) the planner scores in every iteration in place of K of its own samples, so that it
        refines the policy's lookahead instead of starting from the centre of the bounds (0: none;
        at most the planner's ``max_proposals()``, ``n_samples - 1``).
    """

    horizon: int = 5
    n_samples: int = 128
    n_elites: int = 8
    sampler: str = "policy"
    selection: str = "soft_greedy"
    terminal_value: bool = True
    lookahead: bool = True
    planner_kwargs: dict[str, Any] | None = None
    policy_proposals: int = 0

    def __post_init__(self) -> None:
        def bad(name: str, requirement: str) -> ValueError:
            return ValueError(f"Invalid MPCMFRL parameter {name}={getattr(self, name)!r}: {requirement}")

        if not _is_int(self.horizon) or self.horizon < 1:
            raise bad("horizon", "the planning horizon H must be an integer >= 1")
        if not _is_int(self.n_samples) or self.n_samples < 1:
            raise bad("n_samples", "the number of trajectories N must be an integer >= 1")
        if not _is_int(self.n_elites) or not 1 <= self.n_elites <= self.n_samples:
            requirement = f"the number of best trajectories E must be an integer between 1 and n_samples={self.n_samples!r}"
            raise bad("n_elites", requirement)
        if self.sampler not in SAMPLERS:
            raise bad("sampler", f"supported samplers are {list(SAMPLERS)}")
        if self.selection not in SELECTIONS:
            raise bad("selection", f"supported selections are {list(SELECTIONS)}")
        if self.planner_kwargs is not None and not isinstance(self.planner_kwargs, dict):
            raise bad("planner_kwargs", "it must be a dict or None")
        if self.sampler not in PLANNER_SAMPLERS and self.planner_kwargs:
            raise bad(
                "planner_kwargs",
                f"only the planner samplers {list(PLANNER_SAMPLERS)} take planner settings, sampler={self.sampler!r} does not",
            )
        planner = self.planner()  # a planner sampler's settings are validated now, not at the first action
        if not _is_int(self.policy_proposals) or self.policy_proposals < 0:
            raise bad("policy_proposals", "it must be an integer >= 0")
        if self.policy_proposals and planner is None:
            requirement = f"only the planner samplers {list(PLANNER_SAMPLERS)} take proposals, not {self.sampler!r}"
            raise bad("policy_proposals", requirement)
        if planner is not None and self.policy_proposals > planner.max_proposals():
            requirement = f"{self.sampler} takes at most {planner.max_proposals()} with n_samples={self.n_samples}"
            raise bad("policy_proposals", requirement)

    def planner(self) -> PlannerSettings | None:
        """The settings of the planner of a planner sampler (``None`` for the others)."""
        if self.sampler not in PLANNER_SAMPLERS:
            return None
        own = {"horizon": self.horizon, "population_size": self.n_samples, "n_elites": self.n_elites}
        accepted = PLANNER_SETTINGS[self.sampler].keys()
        extra = dict(self.planner_kwargs or {})
        if "replan_interval" in extra:
            raise ValueError(
                f"Invalid MPCMFRL parameter planner_kwargs={extra!r}: MPCMFRL plans at every env step and keeps no "
                "plan between steps, so it has no replan_interval (DVPMC has)"
            )
        # What a user may set: neither what MPCMFRL sets itself nor the replanning interval.
        free = set(accepted) - set(own) - {"replan_interval"}
        unknown = sorted(set(extra) - free)
        if unknown:
            raise ValueError(
                f"Invalid MPCMFRL parameter planner_kwargs={extra!r}: unknown keys {unknown}; "
                f"sampler={self.sampler!r} accepts {sorted(free)}"
            )
        try:
            return planner_settings(self.sampler, **{k: v for k, v in own.items() if k in accepted}, **extra)
        except ValueError as error:
            raise ValueError(f"Invalid MPCMFRL parameter {error}") from error


class MPCMFRLPolicy(BasePolicy):
    """
    Acting policy of MPCMFRL (Hong, Pajarinen & Peters, "Model-based Lookahead Reinforcement
    Learning", 2019, https://arxiv.org/abs/1908.06012, Algorithm 1): the base learner's policy and
    value function (an SB3 :class:`ActorCriticPolicy`, trained model-free) with learned dynamics,
    reward (and optionally termination) models, choosing each action by policy-guided lookahead:

    1. trajectory sampling (Eq. 5): N trajectories of H steps from the current state, actions drawn
       from the policy at every imagined state (or uniformly, Z = U), states from the model;
    2. trajectory evaluation (Eq. 6): discounted predicted rewards plus the discounted value of the
       last imagined state, :math:`\\sum_{h=1}^H \\gamma^{h-1} \\hat r_h + \\gamma^H V(\\hat s_{H+1})`
       (the terminal value can be switched off, :math:`R_\\phi = 0` in Eq. 3), cut at predicted
       terminations when a termination model is learned;
    3. action selection: the mean first action of the E best trajectories (soft-greedy, Eq. 7) or
       the first action of the best one (greedy, Eq. 4).

    Both are :class:`~sb3_dvpmc.common.rollout.ImaginedRollout`, with its ensemble particles and
    uncertainty penalty when ``dynamics_model="ensemble"`` (the policy acts at the mean state of a
    sequence's particles). With a planner sampler (``"cem"``, ``"mppi"``, ``"icem"``) the action
    sequences are optimised by that planner under the same score (with ``"cem"``, the planner of the
    paper's MPC-CEM baseline on MPC-MFRL's own model and data); the planner's first action is
    executed and ``selection`` is not used. The planner starts from the centre of the action bounds
    at every call (no warm start), so the same observation gives the same deterministic action, as
    with the other samplers.

    The models work in a raw model frame (:class:`~sb3_dvpmc.common.frame.ModelFrame`): when the
    training env is a ``VecNormalize``, its statistics (copied into the frame at every model fit and
    action) map raw states to what the policy, the value function and ``predict()`` see, and
    predicted rewards are scaled like the rewards the value function was trained on.

    :param observation_space: Observation space (a flat ``Box``).
    :param action_space: Action space (a ``Box``).
    :param base_policy: The base learner's actor-critic policy (shared, not copied).
    :param settings: The acting settings (:class:`LookaheadSettings`).
    :param gamma: Discount factor of the score (the base learner's).
    :param lookahead_seed: Seed of the generator used for ``deterministic=True`` lookahead.
    :param dynamics_model: ``"deterministic"`` or ``"ensemble"`` (see :func:`~sb3_dvpmc.common.ensemble.make_dynamics`).
    :param ensemble_kwargs: Settings of the ensemble (see :func:`~sb3_dvpmc.common.ensemble.check_ensemble_settings`).
    :param dynamics_net_arch: Hidden layers of the dynamics model.
    :param reward_net_arch: Hidden layers of the reward model.
    :param termination_net_arch: Hidden layers of the termination classifier.
    :param learn_termination: Learn a termination classifier and cut imagined trajectories with it.
    :param activation_fn: Activation of the models.
    :param model_learning_rate: Adam learning rate of the models.
    :param dynamics_fn: Known dynamics ``fn(obs, action) -> next_obs`` (raw obs, env-unit actions);
        replaces the learned dynamics model.
    :param reward_fn: Known reward ``fn(obs, action, next_obs)``; replaces the learned reward model.
    """

    termination_seen: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        base_policy: ActorCriticPolicy,
        settings: LookaheadSettings | None = None,
        gamma: float = 0.99,
        lookahead_seed: int = 0,
        dynamics_model: str = "deterministic",
        ensemble_kwargs: dict[str, Any] | None = None,
        dynamics_net_arch: list[int] | None = None,
        reward_net_arch: list[int] | None = None,
        termination_net_arch: list[int] | None = None,
        learn_termination: bool = False,
        activation_fn: type[nn.Module] = nn.ReLU,
        model_learning_rate: float = 1e-3,
        dynamics_fn: DynamicsFn | None = None,
        reward_fn: RewardFn | None = None,
    ) -> None:
        super().__init__(observation_space, action_space, squash_output=False)
        assert isinstance(observation_space, spaces.Box) and isinstance(action_space, spaces.Box)
        self.base_policy = base_policy
        self.settings = settings or LookaheadSettings()
        self.gamma = gamma
        self.lookahead_seed = lookahead_seed
        self.dynamics_fn = dynamics_fn
        self.reward_fn = reward_fn
        obs_dim = int(np.prod(observation_space.shape))
        action_dim = int(np.prod(action_space.shape))
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.frame = ModelFrame(action_space, obs_dim, raw=True)
        dynamics_arch = list(dynamics_net_arch or [200, 200])
        self.dynamics = make_dynamics(
            dynamics_model, obs_dim, action_dim, dynamics_arch, activation_fn, ensemble_kwargs=ensemble_kwargs
        )
        self.reward_model = RewardModel(obs_dim, action_dim, list(reward_net_arch or [200, 200]), activation_fn)
        self.termination_model = (
            TerminationModel(obs_dim, list(termination_net_arch or [64, 64]), activation_fn) if learn_termination else None
        )
        # An untrained classifier predicts p = 0.5 everywhere: only trust it once terminations were seen.
        self.register_buffer("termination_seen", th.zeros((), dtype=th.bool))
        params = list(self.dynamics.parameters()) + list(self.reward_model.parameters())
        if self.termination_model is not None:
            params += list(self.termination_model.parameters())
        self.model_optimizer = th.optim.Adam(params, lr=model_learning_rate)

    # --------------------------------------------------------------- lookahead
    def make_rollout(self, generator: th.Generator | None = None) -> ImaginedRollout:
        """The imagined rollout of Eq. 5-6 through the current models, in the raw model frame."""
        frame = self.frame
        dynamics_fn = None
        if self.dynamics_fn is not None:
            known_dynamics = self.dynamics_fn

            def dynamics_fn(obs: th.Tensor, action: th.Tensor) -> th.Tensor:
                return known_dynamics(obs, frame.unscale_action(action)).float()

        known_reward = self.reward_fn

        def reward_fn(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
            if known_reward is not None:
                reward = known_reward(obs, frame.unscale_action(action), next_obs).float().reshape(-1)
            else:
                reward = self.reward_model(obs, action, next_obs)
            return frame.reward_to_value(reward)

        termination_fn: TransitionFn | None = None
        if self.termination_model is not None and bool(self.termination_seen):
            model = self.termination_model

            def termination_fn(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
                return model(next_obs)

        value_fn = None
        if self.settings.terminal_value:

            def value_fn(obs: th.Tensor) -> th.Tensor:
                return self.base_policy.predict_values(frame.to_policy_obs(obs)).reshape(-1)

        return ImaginedRollout(
            self.dynamics, value_fn, reward_fn, termination_fn, "reward_value", self.gamma, dynamics_fn, generator
        )

    def _sample_actions(self, obs: th.Tensor, generator: th.Generator | None) -> th.Tensor:
        """Actions of a policy or uniform sampler at model-frame states, scaled to ``[-1, 1]``."""
        low, high = self.frame.action_low, self.frame.action_high
        if self.settings.sampler == "uniform":
            noise = th.rand(obs.shape[0], self.action_dim, generator=generator, device=obs.device)
            return self.frame.scale_action(low + noise * (high - low))
        distribution = self.base_policy.get_distribution(self.frame.to_policy_obs(obs)).distribution
        assert isinstance(distribution, th.distributions.Normal), "lookahead needs a Gaussian base policy"
        noise = th.randn(distribution.mean.shape, generator=generator, device=obs.device)
        # The env clips the policy's Gaussian actions to the bounds, so the model sees clipped ones.
        return self.frame.scale_action(th.clamp(distribution.mean + distribution.stddev * noise, low, high))

    def score(self, raw_obs: th.Tensor, generator: th.Generator | None = None) -> tuple[th.Tensor, th.Tensor]:
        """
        Imagine ``n_samples`` trajectories from each of the ``(n_envs, obs_dim)`` raw observations
        (Eq. 5) and score them (Eq. 6).

        :return: first actions ``(n_envs, n_samples, action_dim)`` (env units) and scores ``(n_envs, n_samples)``.
        """
        imagined = self._imagine(self.make_rollout(generator), raw_obs, self.settings.n_samples, generator)
        assert imagined.scores is not None
        return self.frame.unscale_action(imagined.actions[:, :, 0]), imagined.scores

    def _imagine(
        self,
        rollout: ImaginedRollout,
        raw_obs: th.Tensor,
        n_sequences: int,
        generator: th.Generator | None,
        score: bool = True,
    ) -> Imagined:
        """``n_sequences`` trajectories per observation with actions from the sampler (Eq. 5), states from the model."""
        return rollout(
            raw_obs,
            policy=lambda step, state: self._sample_actions(state, generator),
            n_sequences=n_sequences,
            horizon=self.settings.horizon,
            score=score,
        )

    def score_sequences(self, raw_obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """
        Score given action sequences by Eq. 6, through the same rollout as :meth:`score`.

        :param raw_obs: Raw observations ``(n_envs, obs_dim)``.
        :param actions: Env-unit action sequences ``(n_envs, n_sequences, horizon, action_dim)``.
        :return: Scores ``(n_envs, n_sequences)``.
        """
        if actions.shape[2] != self.settings.horizon:
            raise ValueError(
                f"score_sequences got sequences of {actions.shape[2]} steps; the horizon is {self.settings.horizon}"
            )
        return self.make_rollout().score(raw_obs, self.frame.scale_action(actions))

    @staticmethod
    def select(first_actions: th.Tensor, scores: th.Tensor, n_elites: int) -> th.Tensor:
        """
        Soft-greedy selection (Eq. 7): the mean first action of the ``n_elites`` best trajectories of
        each env (``n_elites=1`` is greedy selection, Eq. 4).

        :param first_actions: ``(n_envs, n_samples, action_dim)``.
        :param scores: ``(n_envs, n_samples)``.
        :param n_elites: Number of best trajectories averaged.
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
        raw_obs = self.frame.to_model_obs(policy_obs)
        planner = self.settings.planner()
        if planner is not None:
            rollout = self.make_rollout(generator)
            proposals = None
            if self.settings.policy_proposals:
                proposals = self._imagine(rollout, raw_obs, self.settings.policy_proposals, generator, score=False).actions
            planned = make_planner(planner, self.action_dim)
            action, _ = planned.plan(raw_obs, rollout.score, generator=generator, proposals=proposals)
            return self.frame.unscale_action(action)
        first_actions, scores = self.score(raw_obs, generator)
        n_elites = self.settings.n_elites if self.settings.selection == "soft_greedy" else 1
        return self.select(first_actions, scores, n_elites)

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        if not self.settings.lookahead:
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
        # Inference mode, as in DVPMC: the lookahead's many small ops skip autograd's bookkeeping.
        with th.inference_mode():
            return super().predict(observation, state, episode_start, deterministic)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        # The base policy is rebuilt by the base learner; this policy is never saved on its own.
        raise NotImplementedError("Save the MPCMFRL model (model.save) rather than its policy alone.")
