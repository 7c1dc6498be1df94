"""Policy of DVPMC: the learned models plus the planner that acts through them."""

from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_dvpmc.common.ensemble import ProbabilisticEnsemble, check_ensemble_settings
from sb3_dvpmc.common.goals import check_goal_spaces, flatten_goal_obs, goal_dims
from sb3_dvpmc.common.models import PredictiveModel, RewardModel, TerminationModel, ValueModel
from sb3_dvpmc.common.planners import BasePlanner, make_planner
from sb3_dvpmc.common.prior import PolicyPrior
from sb3_dvpmc.common.scoring import OBJECTIVES, TrajectoryScorer, TransitionFn


class DVPMCPolicy(BasePolicy):
    """
    Policy for DVPMC: predictive model, value model (with its target), optional reward and
    termination models, and a sampling planner that picks every action by scoring imagined
    trajectories (seed 000, Algorithm 1 line 11).

    With a goal-based Dict observation space (``observation``, ``achieved_goal``, ``desired_goal``,
    seed 000 Algorithm 1 with the flag g set) the models work on the flat layout
    ``[observation, achieved_goal, desired_goal]``: the predictive model predicts the next observation
    and achieved goal and holds the desired goal fixed, the value model is V(s, g) on the standardised
    layout, and imagined rewards come from the env's ``compute_reward`` (:attr:`goal_reward`, attached
    by the algorithm) instead of a learned reward model.

    ``predict()`` plans; with ``deterministic=True`` the planner's random numbers come from a
    generator reseeded with ``planner_seed`` at every call, so a model and its saved copy act alike.

    :param observation_space: Observation space (a flat ``Box`` or a goal-based ``Dict``).
    :param action_space: Action space (a ``Box``).
    :param lr_schedule: Learning-rate schedule of the value model.
    :param gamma: Discount factor used to score trajectories.
    :param objective: ``"value"`` or ``"reward_value"`` (see :class:`~sb3_dvpmc.common.scoring.TrajectoryScorer`).
    :param planner: Planner name (``"cem"``, ``"mppi"`` or ``"icem"``).
    :param planner_kwargs: Planner settings (``horizon``, ``population_size``, ``n_elites``, ...).
    :param dynamics_net_arch: Hidden layers of the predictive model.
    :param value_net_arch: Hidden layers of the value model.
    :param reward_net_arch: Hidden layers of the reward model.
    :param termination_net_arch: Hidden layers of the termination classifier.
    :param activation_fn: Activation of all networks (ReLU, as in the seed).
    :param batch_norm: Batch normalisation in the predictive model (the seed's choice).
    :param model_learning_rate: Adam learning rate of the predictive, reward and termination models.
    :param reward_fn: Known reward ``fn(obs, action, next_obs)`` on torch tensors (env-scale actions);
        replaces the learned reward model.
    :param termination_fn: Known termination ``fn(obs, action, next_obs)`` returning booleans or
        probabilities; replaces the learned termination model.
    :param learn_termination: Learn a termination classifier when no ``termination_fn`` is given.
    :param planner_seed: Seed of the planner's generator for deterministic predictions.
    :param prior_fraction: Fraction of the planner's population proposed by a learned policy prior
        (:class:`~sb3_dvpmc.common.prior.PolicyPrior`, behaviour cloning of the executed actions), in
        ``[0, 1)``; 0 disables the prior.
    :param prior_net_arch: Hidden layers of the policy prior.
    :param prior_noise_std: Noise added to the prior's actions in its proposals (normalised units).
    :param dynamics_model: ``"deterministic"`` (a :class:`~sb3_dvpmc.common.models.PredictiveModel`)
        or ``"ensemble"`` (a :class:`~sb3_dvpmc.common.ensemble.ProbabilisticEnsemble` with PETS
        trajectory sampling; its members use ``dynamics_net_arch``).
    :param ensemble_kwargs: Settings of the ensemble, only with ``dynamics_model="ensemble"``:
        ``n_members`` (5), ``n_particles`` (20, particles per action sequence), ``propagation``
        (``"tsinf"``, ``"ts1"`` or ``"mean"``) and ``uncertainty_penalty`` (0.0, the weight of the
        standard deviation of the particles' returns).
    :param compile_models: Plan with ``torch.compile``-d copies of the predictive (deterministic MLP
        only), reward, termination and value models (they share the parameters, so training is
        unchanged). The first planning calls of every new batch shape pay the compilation.
    :param optimizer_class: Optimiser class (Adam by default).
    :param optimizer_kwargs: Extra keyword arguments of the optimisers.
    :param normalize_images: Unused (images are not supported), kept for SB3's interface.
    """

    termination_seen: th.Tensor
    prior_fitted: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        gamma: float = 0.99,
        objective: str = "reward_value",
        planner: str = "cem",
        planner_kwargs: dict[str, Any] | None = None,
        dynamics_net_arch: list[int] | None = None,
        value_net_arch: list[int] | None = None,
        reward_net_arch: list[int] | None = None,
        termination_net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        batch_norm: bool = False,
        model_learning_rate: float = 1e-3,
        reward_fn: TransitionFn | None = None,
        termination_fn: TransitionFn | None = None,
        learn_termination: bool = True,
        planner_seed: int = 0,
        prior_fraction: float = 0.0,
        prior_net_arch: list[int] | None = None,
        prior_noise_std: float = 0.1,
        dynamics_model: str = "deterministic",
        ensemble_kwargs: dict[str, Any] | None = None,
        compile_models: bool = False,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = False,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
            squash_output=True,
        )
        if objective not in OBJECTIVES:
            raise ValueError(f"Unknown objective={objective!r}; supported objectives: {list(OBJECTIVES)}")
        assert isinstance(action_space, spaces.Box)
        self.dynamics_model = dynamics_model
        self.ensemble_kwargs = check_ensemble_settings(dynamics_model, ensemble_kwargs)
        if dynamics_model == "ensemble" and batch_norm:
            raise ValueError("batch_norm=True is not supported with dynamics_model='ensemble'; use batch_norm=False.")
        # The seed's flag g: the algorithm only lets goal-based Dict spaces through with HerReplayBuffer.
        self.goal_based = isinstance(observation_space, spaces.Dict)
        fixed_dim = 0
        if self.goal_based:
            assert isinstance(observation_space, spaces.Dict)
            check_goal_spaces(observation_space)
            self.goal_obs_dim, self.goal_dim = goal_dims(observation_space)
            obs_dim = self.goal_obs_dim + 2 * self.goal_dim
            fixed_dim = self.goal_dim
        else:
            assert isinstance(observation_space, spaces.Box)
            obs_dim = int(np.prod(observation_space.shape))
        #: The env's reward of imagined goals, ``(obs, action, next_obs) -> (batch,)``; set by the algorithm.
        self.goal_reward: TransitionFn | None = None
        self.gamma = gamma
        self.objective = objective
        self.planner_name = planner
        self.planner_kwargs = dict(planner_kwargs or {})
        self.dynamics_net_arch = list(dynamics_net_arch or [200, 200])
        self.value_net_arch = list(value_net_arch or [256, 256])
        self.reward_net_arch = list(reward_net_arch or [64, 64])
        self.termination_net_arch = list(termination_net_arch or [64, 64])
        self.activation_fn = activation_fn
        self.batch_norm = batch_norm
        self.model_learning_rate = model_learning_rate
        self.reward_fn = reward_fn
        self.termination_fn = termination_fn
        self.learn_termination = learn_termination
        self.planner_seed = planner_seed
        if not 0.0 <= prior_fraction < 1.0:
            raise ValueError(f"prior_fraction={prior_fraction!r}: it must be in [0, 1) (0 disables the policy prior)")
        self.prior_fraction = prior_fraction
        self.prior_net_arch = list(prior_net_arch or [256, 256])
        self.prior_noise_std = prior_noise_std
        self.compile_models = bool(compile_models)
        # Compiled planning copies, outside the module tree so that state_dict() and save() ignore them.
        self._compiled: dict[str, Any] = {}

        action_dim = int(np.prod(action_space.shape))
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.planner: BasePlanner = make_planner(planner, action_dim, **self.planner_kwargs)
        self._action_low = th.as_tensor(action_space.low, dtype=th.float32)
        self._action_high = th.as_tensor(action_space.high, dtype=th.float32)

        self.dynamics: PredictiveModel | ProbabilisticEnsemble
        if dynamics_model == "ensemble":
            self.dynamics = ProbabilisticEnsemble(
                obs_dim, action_dim, self.dynamics_net_arch, activation_fn, fixed_dim, self.ensemble_kwargs["n_members"]
            )
        else:
            self.dynamics = PredictiveModel(obs_dim, action_dim, self.dynamics_net_arch, activation_fn, batch_norm, fixed_dim)
        self.value = ValueModel(obs_dim, self.value_net_arch, activation_fn, normalize_input=self.goal_based)
        self.value_target = ValueModel(obs_dim, self.value_net_arch, activation_fn, normalize_input=self.goal_based)
        self.value_target.load_state_dict(self.value.state_dict())
        self.value_target.requires_grad_(False)
        self.reward_model = (
            RewardModel(obs_dim, action_dim, self.reward_net_arch, activation_fn)
            if reward_fn is None and not self.goal_based
            else None
        )
        self.termination_model = (
            TerminationModel(obs_dim, self.termination_net_arch, activation_fn)
            if termination_fn is None and learn_termination
            else None
        )
        # An untrained classifier predicts p = 0.5 everywhere: only trust it once terminations were seen.
        self.register_buffer("termination_seen", th.zeros((), dtype=th.bool))
        self.prior = None
        if prior_fraction > 0:
            self.prior = PolicyPrior(obs_dim, action_dim, self.prior_net_arch, activation_fn, prior_noise_std)
        # The prior only proposes once it was fitted on planned actions.
        self.register_buffer("prior_fitted", th.zeros((), dtype=th.bool))

        self.optimizer = optimizer_class(self.value.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]
        model_params = list(self.dynamics.parameters())
        for extra in (self.reward_model, self.termination_model):
            if extra is not None:
                model_params += list(extra.parameters())
        self.model_optimizer = optimizer_class(model_params, lr=model_learning_rate, **self.optimizer_kwargs)  # type: ignore[call-arg]
        self.prior_optimizer = (
            optimizer_class(self.prior.parameters(), lr=model_learning_rate, **self.optimizer_kwargs)  # type: ignore[call-arg]
            if self.prior is not None
            else None
        )

    @property
    def n_proposals(self) -> int:
        """Sequences per env that the policy prior proposes to the planner at every call."""
        population = int(getattr(self.planner, "population_size", 0))
        if self.prior is None or population < 2:
            return 0
        return min(max(1, round(self.prior_fraction * population)), self.planner.max_proposals())

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                gamma=self.gamma,
                objective=self.objective,
                planner=self.planner_name,
                planner_kwargs=self.planner_kwargs,
                dynamics_net_arch=self.dynamics_net_arch,
                value_net_arch=self.value_net_arch,
                reward_net_arch=self.reward_net_arch,
                termination_net_arch=self.termination_net_arch,
                activation_fn=self.activation_fn,
                batch_norm=self.batch_norm,
                model_learning_rate=self.model_learning_rate,
                reward_fn=self.reward_fn,
                termination_fn=self.termination_fn,
                learn_termination=self.learn_termination,
                planner_seed=self.planner_seed,
                prior_fraction=self.prior_fraction,
                prior_net_arch=self.prior_net_arch,
                prior_noise_std=self.prior_noise_std,
                compile_models=self.compile_models,
                dynamics_model=self.dynamics_model,
                ensemble_kwargs=dict(self.ensemble_kwargs) or None,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
                lr_schedule=self._dummy_schedule,
            )
        )
        return data

    def _load_from_state_dict(self, state_dict: Any, prefix: str, *args: Any, **kwargs: Any) -> None:
        # Models saved before the policy prior existed have no ``prior_fitted`` flag: they had no prior.
        state_dict.setdefault(prefix + "prior_fitted", th.zeros((), dtype=th.bool))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # The planner's warm start travels with state_dict(), hence with save()/load().
    def get_extra_state(self) -> dict[str, th.Tensor]:
        return self.planner.get_state()

    def set_extra_state(self, state: Any) -> None:
        self.planner.set_state(dict(state), device=self.termination_seen.device)

    def _env_action(self, scaled_action: th.Tensor) -> th.Tensor:
        low, high = self._action_low.to(scaled_action.device), self._action_high.to(scaled_action.device)
        return low + 0.5 * (scaled_action + 1.0) * (high - low)

    def _planning_module(self, name: str) -> Any:
        """The module ``name`` for planning: itself, or with ``compile_models`` its compiled copy."""
        module = getattr(self, name)
        if not self.compile_models or module is None or isinstance(module, ProbabilisticEnsemble):
            return module
        if name not in self._compiled:
            self._compiled[name] = th.compile(module)
        return self._compiled[name]

    def make_scorer(self, generator: th.Generator | None = None) -> TrajectoryScorer:
        """
        The trajectory scorer for the current models and settings.

        :param generator: Generator of the ensemble's random numbers (member draws of TS-1, sampling
            noise); ``None``: torch's global generator. Unused by the deterministic model.
        """
        reward_fn: TransitionFn | None
        if self.goal_based:
            reward_fn = self.goal_reward
            if reward_fn is None and self.objective == "reward_value":
                raise ValueError(
                    "Goal-based DVPMC scores imagined goals with the env's compute_reward, but it has no env: "
                    "pass env= to DVPMC.load() or call set_env(), or use objective='value'."
                )
        elif self.reward_fn is not None:
            user_reward = self.reward_fn

            def reward_fn(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
                return user_reward(obs, self._env_action(action), next_obs).float()

        else:
            assert self.reward_model is not None
            reward_fn = self._planning_module("reward_model")

        termination_fn: TransitionFn | None = None
        if self.termination_fn is not None:
            user_termination = self.termination_fn

            def termination_fn(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
                return user_termination(obs, self._env_action(action), next_obs).float()

        elif self.termination_model is not None and bool(self.termination_seen):
            model = self._planning_module("termination_model")

            def termination_fn(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
                return model(next_obs)

        if isinstance(self.dynamics, ProbabilisticEnsemble):
            ensemble, settings = self.dynamics, self.ensemble_kwargs

            def propagator(batch_size: int) -> Callable[[th.Tensor, th.Tensor], th.Tensor]:
                return ensemble.make_propagator(batch_size, settings["propagation"], generator)

            return TrajectoryScorer(
                self.dynamics,
                self._planning_module("value"),
                reward_fn,
                termination_fn,
                self.objective,
                self.gamma,
                n_particles=settings["n_particles"],
                uncertainty_penalty=settings["uncertainty_penalty"],
                propagator=propagator,
            )
        return TrajectoryScorer(
            self._planning_module("dynamics"),
            self._planning_module("value"),
            reward_fn,
            termination_fn,
            self.objective,
            self.gamma,
        )

    def plan(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        """Plan actions in ``[-1, 1]`` for a batch of raw observations ``(n_envs, obs_dim)``."""
        generator = None
        if deterministic:
            generator = th.Generator(device=obs.device)
            generator.manual_seed(self.planner_seed)
        proposals = None
        if self.prior is not None and bool(self.prior_fitted) and self.n_proposals > 0:
            proposals = self.prior.propose(obs, self.dynamics, self.n_proposals, self.planner.horizon, generator)
        return self.planner.plan(obs, self.make_scorer(generator=generator), generator=generator, proposals=proposals)

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        if isinstance(observation, dict):
            obs = flatten_goal_obs(observation)
        else:
            assert isinstance(observation, th.Tensor)
            obs = observation.float().reshape(observation.shape[0], -1)
        return self.plan(obs, deterministic=deterministic)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        Plan an action (see SB3's ``BasePolicy.predict``); ``episode_start`` drops the warm start of
        the envs whose episode begins.
        """
        values = list(observation.values()) if isinstance(observation, dict) else [observation]
        if not all(np.all(np.isfinite(np.asarray(value, dtype=np.float64))) for value in values):
            raise ValueError("predict() got a non-finite observation (NaN or inf); DVPMC plans only from finite states.")
        if episode_start is not None:
            starts = np.asarray(episode_start).reshape(-1)
            if starts.any():
                self.planner.reset(np.flatnonzero(starts).tolist(), n_envs=len(starts))
        return super().predict(observation, state, episode_start, deterministic)


MlpPolicy = DVPMCPolicy
MultiInputPolicy = DVPMCPolicy
