"""Policy of DVPMC: the learned models plus the planner that acts through them."""

from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

from sb3_dvpmc.common.ensemble import make_dynamics
from sb3_dvpmc.common.frame import ModelFrame
from sb3_dvpmc.common.goals import check_goal_spaces, flatten_goal_obs, goal_dims
from sb3_dvpmc.common.models import RewardModel, TerminationModel, ValueModel
from sb3_dvpmc.common.planners import BasePlanner, CEMSettings, PlannerMemory, PlannerSettings, make_planner
from sb3_dvpmc.common.prior import PRIOR_OBJECTIVES, PolicyPrior, propose_sequences
from sb3_dvpmc.common.rollout import OBJECTIVES, ImaginedRollout, TransitionFn, check_score_lambda

#: The planner memory as SB3's ``state``: one numpy array per memory entry, in the planner's order.
PlannerState = tuple[np.ndarray, ...]

#: How the value that ends the planner's scores is learned: ``"td"``, the value model by TD(0), or
#: ``"sac"``, an SB3 SAC actor-critic trained off-policy on the same replay buffer.
VALUE_LEARNERS = ("td", "sac")


class DVPMCPolicy(BasePolicy):
    """
    Policy for DVPMC: predictive model, value model (with its target), optional reward and
    termination models, and a sampling planner that picks every action by scoring imagined
    trajectories (Antonyshyn & Givigi, "Deep Model-Based Reinforcement Learning for Predictive
    Control of Robotic Systems with Dense and Sparse Rewards", J Intell Robot Syst 2024, Algorithm 1
    line 11). The models live in the model frame of :attr:`frame` (the observations and rewards
    the value model is trained on, actions scaled to ``[-1, 1]``).

    With a goal-based Dict observation space (``observation``, ``achieved_goal``, ``desired_goal``,
    the paper's sparse-reward case, Algorithm 1 lines 23-29) the models work on the flat layout
    ``[observation, achieved_goal, desired_goal]``: the predictive model predicts the next observation
    and achieved goal and holds the desired goal fixed, the value model is V(s, g) on the standardised
    layout, and imagined rewards come from the env's ``compute_reward`` (:attr:`goal_reward`, attached
    by the algorithm) instead of a learned reward model.

    ``predict()`` plans from the planner memory passed as SB3's ``state`` (the warm start; ``None``
    for envs that just started) and returns the new memory as the next ``state``; with
    ``deterministic=True`` the planner's random numbers come from a generator reseeded with
    ``planner_seed`` at every call, so the same arguments give the same action, also after a save
    and load. The algorithm owns every setting but the networks' and passes them here.

    :param observation_space: Observation space (a flat ``Box`` or a goal-based ``Dict``).
    :param action_space: Action space (a ``Box``).
    :param lr_schedule: Learning-rate schedule of the value model.
    :param gamma: Discount factor used to score trajectories.
    :param objective: ``"value"``, ``"reward_value"`` or ``"reward"`` (see :class:`~sb3_dvpmc.common.rollout.ImaginedRollout`).
    :param score_lambda: :math:`\\lambda` of the ``"reward_value"`` score's mix of k-step returns, in
        (0, 1] (see :class:`~sb3_dvpmc.common.rollout.ImaginedRollout`); 1 scores the H-step return alone.
    :param planner: The planner's settings (:class:`~sb3_dvpmc.common.planners.PlannerSettings`).
    :param dynamics_net_arch: Hidden layers of the predictive model.
    :param value_net_arch: Hidden layers of the value model (of each of its heads).
    :param value_layer_norm: Layer normalisation before each activation of the value model
        (see :class:`~sb3_dvpmc.common.models.ValueModel`); off by default.
    :param value_normalize_input: Standardise the value model's input with the statistics of the
        buffer's observations, recomputed at every model fit. ``None`` (the default) turns it on for
        goal-based (Dict) observations only, whose goals differ by centimetres around a metre.
    :param n_values: Heads of the value model (see :class:`~sb3_dvpmc.common.models.ValueModel`), 1 by default.
    :param value_penalty: :math:`\\kappa` of the value heads' lower confidence bound
        :math:`\\operatorname{mean} - \\kappa \\operatorname{std}`, used by the planner and the TD targets.
    :param value_learner: ``"td"`` (the value model, trained by TD(0) by the algorithm) or ``"sac"``:
        an SB3 ``SACPolicy`` (:attr:`actor_critic`) whose :meth:`actor_critic_value` is the value of
        the planner's scores, with the log entropy coefficient ``log_ent_coef`` beside it.
    :param actor_critic_kwargs: Keyword arguments of that ``SACPolicy`` (its ``net_arch``, ...); only
        with ``value_learner="sac"``.
    :param reward_net_arch: Hidden layers of the reward model.
    :param termination_net_arch: Hidden layers of the termination classifier.
    :param activation_fn: Activation of all networks (ReLU, as in the paper).
    :param batch_norm: Batch normalisation in the predictive model (the paper's choice).
    :param model_learning_rate: Adam learning rate of the predictive, reward and termination models.
    :param reward_fn: Known reward ``fn(obs, action, next_obs)`` on torch tensors (model-frame
        observations, env-unit actions); replaces the learned reward model.
    :param termination_fn: Known termination ``fn(obs, action, next_obs)`` (same units) returning
        booleans or probabilities; replaces the learned termination model.
    :param learn_termination: Learn a termination classifier when no ``termination_fn`` is given.
    :param planner_seed: Seed of the planner's generator for deterministic predictions.
    :param prior_fraction: Fraction of the planner's population proposed by a learned policy prior
        (:class:`~sb3_dvpmc.common.prior.PolicyPrior`), in ``[0, 1)``; 0 disables the prior.
    :param prior_objective: How the prior learns: ``"imitation"`` (behaviour cloning of the executed
        actions) or ``"value"`` (an actor maximising its imagined return through the models and value);
        ``"actor"``: no prior network, the proposals come from the actor of ``value_learner="sac"``
        (its deterministic action plus ``prior_noise_std`` noise), once the algorithm trained it.
    :param prior_horizon: Imagined steps of the ``"value"`` objective's rollouts, at least 1.
    :param prior_net_arch: Hidden layers of the policy prior.
    :param prior_noise_std: Noise added to the prior's actions in its proposals (normalised units).
    :param dynamics_model: ``"deterministic"`` or ``"ensemble"`` (see
        :func:`~sb3_dvpmc.common.ensemble.make_dynamics`; the ensemble's members use ``dynamics_net_arch``).
    :param ensemble_kwargs: Settings of the ensemble (see :func:`~sb3_dvpmc.common.ensemble.check_ensemble_settings`).
    :param compile_models: Plan with ``torch.compile``-d copies of the deterministic predictive model,
        reward, termination and value models (they share the parameters, so training is unchanged).
        The first planning calls of every new batch shape pay the compilation.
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
        score_lambda: float = 1.0,
        planner: PlannerSettings | None = None,
        dynamics_net_arch: list[int] | None = None,
        value_net_arch: list[int] | None = None,
        value_layer_norm: bool = False,
        value_normalize_input: bool | None = None,
        n_values: int = 1,
        value_penalty: float = 0.0,
        value_learner: str = "td",
        actor_critic_kwargs: dict[str, Any] | None = None,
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
        prior_objective: str = "imitation",
        prior_horizon: int = 5,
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
        check_score_lambda(score_lambda, objective)
        if value_learner not in VALUE_LEARNERS:
            raise ValueError(f"value_learner={value_learner!r}: supported value learners are {list(VALUE_LEARNERS)}")
        if actor_critic_kwargs is not None and value_learner != "sac":
            raise ValueError("actor_critic_kwargs configures the actor-critic of value_learner='sac' only")
        if not 0.0 <= prior_fraction < 1.0:
            raise ValueError(f"prior_fraction={prior_fraction!r}: it must be in [0, 1) (0 disables the policy prior)")
        if prior_objective not in PRIOR_OBJECTIVES:
            raise ValueError(f"prior_objective={prior_objective!r}: supported objectives are {list(PRIOR_OBJECTIVES)}")
        if prior_objective == "actor" and value_learner != "sac":
            raise ValueError("prior_objective='actor' proposes with the actor of value_learner='sac', which is not set")
        if not (isinstance(prior_horizon, (int, np.integer)) and not isinstance(prior_horizon, bool) and prior_horizon >= 1):
            raise ValueError(f"prior_horizon={prior_horizon!r}: it must be an integer >= 1")
        assert isinstance(action_space, spaces.Box)
        # The paper's sparse-reward case: the algorithm only lets goal-based Dict spaces through with HerReplayBuffer.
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
        self.score_lambda = float(score_lambda)
        self.dynamics_model = dynamics_model
        self.ensemble_kwargs = ensemble_kwargs
        self.dynamics_net_arch = list(dynamics_net_arch or [200, 200])
        self.value_net_arch = list(value_net_arch or [256, 256])
        self.value_layer_norm = bool(value_layer_norm)
        self.value_normalize_input = self.goal_based if value_normalize_input is None else bool(value_normalize_input)
        self.reward_net_arch = list(reward_net_arch or [64, 64])
        self.termination_net_arch = list(termination_net_arch or [64, 64])
        self.prior_net_arch = list(prior_net_arch or [256, 256])
        self.activation_fn = activation_fn
        self.batch_norm = batch_norm
        self.model_learning_rate = model_learning_rate
        self.reward_fn = reward_fn
        self.termination_fn = termination_fn
        self.learn_termination = learn_termination
        self.planner_seed = planner_seed
        self.prior_fraction = prior_fraction
        self.prior_objective = prior_objective
        self.prior_horizon = int(prior_horizon)
        self.prior_noise_std = prior_noise_std
        self.compile_models = bool(compile_models)
        # Compiled planning copies, outside the module tree so that state_dict() and save() ignore them.
        self._compiled: dict[str, Any] = {}

        action_dim = int(np.prod(action_space.shape))
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.frame = ModelFrame(action_space, obs_dim, raw=False)
        self.set_planner(planner or CEMSettings())
        self.dynamics = make_dynamics(
            dynamics_model, obs_dim, action_dim, self.dynamics_net_arch, activation_fn, batch_norm, fixed_dim, ensemble_kwargs
        )
        self.n_values, self.value_penalty = int(n_values), float(value_penalty)
        self.value_learner = value_learner
        self.actor_critic_kwargs = dict(actor_critic_kwargs or {})
        self.actor_critic: SACPolicy | None = None
        if value_learner == "sac":
            if self.goal_based:
                raise ValueError("value_learner='sac' is supported for Box observations only, not on goal-based tasks")
            # SB3's SAC networks on the model frame's observations; the algorithm trains them.
            flat_space = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
            self.actor_critic = SACPolicy(flat_space, action_space, lr_schedule, **self.actor_critic_kwargs)
            # The entropy coefficient (log scale) lives here so that it is saved with the weights.
            self.log_ent_coef = nn.Parameter(th.zeros(1))
        normalize = self.value_normalize_input
        value_args = (obs_dim, self.value_net_arch, activation_fn, normalize, self.n_values, self.value_penalty)
        self.value = ValueModel(*value_args, layer_norm=self.value_layer_norm)
        self.value_target = ValueModel(*value_args, layer_norm=self.value_layer_norm)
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
        if prior_fraction > 0 and prior_objective != "actor":
            self.prior = PolicyPrior(obs_dim, action_dim, self.prior_net_arch, activation_fn, prior_noise_std)
        # The prior (or the actor) only proposes once it was fitted.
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

    def set_planner(self, settings: PlannerSettings) -> None:
        """Plan with a new planner of ``settings`` from now on (memories of other settings start afresh)."""
        self.planner: BasePlanner = make_planner(settings, self.action_dim)

    @property
    def n_proposals(self) -> int:
        """Sequences per env that the policy prior proposes to the planner at every call."""
        population = int(getattr(self.planner.settings, "population_size", 0))
        if self.prior_fraction == 0 or population < 2:
            return 0
        return min(max(1, round(self.prior_fraction * population)), self.planner.settings.max_proposals())

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                gamma=self.gamma,
                objective=self.objective,
                score_lambda=self.score_lambda,
                planner=self.planner.settings,
                dynamics_net_arch=self.dynamics_net_arch,
                value_net_arch=self.value_net_arch,
                value_layer_norm=self.value_layer_norm,
                value_normalize_input=self.value_normalize_input,
                n_values=self.n_values,
                value_penalty=self.value_penalty,
                value_learner=self.value_learner,
                actor_critic_kwargs=self.actor_critic_kwargs or None,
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
                prior_objective=self.prior_objective,
                prior_horizon=self.prior_horizon,
                prior_net_arch=self.prior_net_arch,
                prior_noise_std=self.prior_noise_std,
                compile_models=self.compile_models,
                dynamics_model=self.dynamics_model,
                ensemble_kwargs=self.ensemble_kwargs,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
                lr_schedule=self._dummy_schedule,
            )
        )
        return data

    def _planning_module(self, name: str) -> Any:
        """The module ``name`` for planning: itself, or with ``compile_models`` its compiled copy."""
        module = getattr(self, name)
        # The ensemble plans through its particle propagators, which are not compiled.
        if not self.compile_models or module is None or (name == "dynamics" and module.n_particles > 1):
            return module
        if name not in self._compiled:
            self._compiled[name] = th.compile(module)
        return self._compiled[name]

    def _in_env_units(self, fn: TransitionFn) -> TransitionFn:
        # A known function takes env-unit actions; the rollout's are scaled to [-1, 1].
        def wrapped(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
            return fn(obs, self.frame.unscale_action(action), next_obs).float()

        return wrapped

    def make_rollout(self, value_fn: Callable[[th.Tensor], th.Tensor] | None = None) -> ImaginedRollout:
        """The imagined rollout of the current models and settings, scored by :attr:`objective`.

        :param value_fn: The value of its states (``None``: the value model), e.g. the target network.
        """
        reward_fn: TransitionFn | None
        if self.goal_based:
            reward_fn = self.goal_reward
            if reward_fn is None and self.objective != "value":
                raise ValueError(
                    "Goal-based DVPMC scores imagined goals with the env's compute_reward, but it has no env: "
                    "pass env= to DVPMC.load() or call set_env(), or use objective='value'."
                )
        elif self.reward_fn is not None:
            reward_fn = self._in_env_units(self.reward_fn)
        else:
            reward_fn = self._planning_module("reward_model")

        termination_fn: TransitionFn | None = None
        if self.termination_fn is not None:
            termination_fn = self._in_env_units(self.termination_fn)
        elif self.termination_model is not None and bool(self.termination_seen):
            model = self._planning_module("termination_model")

            def termination_fn(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
                return model(next_obs)

        dynamics = self._planning_module("dynamics")
        value = value_fn
        if value is None:
            value = self._planning_module("value") if self.actor_critic is None else self.actor_critic_value
        return ImaginedRollout(
            dynamics, value, reward_fn, termination_fn, self.objective, self.gamma, score_lambda=self.score_lambda
        )

    def actor_critic_value(self, obs: th.Tensor) -> th.Tensor:
        """The value of ``value_learner="sac"`` for model-frame observations ``(batch, obs_dim)``:
        the smaller of the critics' :math:`Q(s, \\mu(s))` at the actor's deterministic action."""
        assert self.actor_critic is not None
        action = self.actor_critic.actor(obs, deterministic=True)
        return th.cat(self.actor_critic.critic(obs, action), dim=1).min(dim=1).values

    def plan(
        self, obs: th.Tensor, memory: PlannerMemory | None = None, deterministic: bool = False
    ) -> tuple[th.Tensor, PlannerMemory]:
        """
        Plan actions in ``[-1, 1]`` for a batch of model-frame observations ``(n_envs, obs_dim)``.

        :param obs: The observations.
        :param memory: The planner memory of these envs (``None``: they just started).
        :param deterministic: Draw the planner's random numbers from a generator seeded with ``planner_seed``.
        :return: The actions and the new memory.
        """
        generator = None
        if deterministic:
            generator = th.Generator(device=obs.device)
            generator.manual_seed(self.planner_seed)
        rollout = self.make_rollout()
        rollout.generator = generator
        proposals = None
        if bool(self.prior_fitted) and self.n_proposals > 0 and self.planner.replans(memory):
            if self.prior is not None:
                proposals = self.prior.propose(obs, rollout, self.n_proposals, self.planner.horizon, generator)
            else:
                assert self.actor_critic is not None
                actor = self.actor_critic.actor
                proposals = propose_sequences(
                    lambda states: actor(states, deterministic=True),
                    self.action_dim,
                    self.prior_noise_std,
                    obs,
                    rollout,
                    self.n_proposals,
                    self.planner.horizon,
                    generator,
                )
        return self.planner.plan(obs, rollout.score, memory, generator=generator, proposals=proposals)

    def _flat_obs(self, observation: PyTorchObs) -> th.Tensor:
        if isinstance(observation, dict):
            return flatten_goal_obs(observation)
        assert isinstance(observation, th.Tensor)
        return observation.float().reshape(observation.shape[0], -1)

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """Plan from fresh envs (no memory), as SB3's stateless interface asks."""
        return self.plan(self._flat_obs(observation), None, deterministic=deterministic)[0]

    def memory_from_state(self, state: PlannerState | None, n_envs: int) -> PlannerMemory | None:
        """The planner memory held in SB3's ``state`` (``None``: fresh envs)."""
        if state is None:
            return None
        keys = list(self.planner.initial_memory(1))
        if not isinstance(state, tuple) or not all(isinstance(value, np.ndarray) for value in state):
            raise ValueError(
                f"state must be what DVPMC's predict() returned (a tuple of numpy arrays: {keys}) or None; "
                f"got {type(state).__name__}"
            )
        if len(state) != len(keys):
            return None  # the memory of another planner (before a set_acting): start afresh
        arrays = zip(keys, state, strict=True)
        return {key: th.as_tensor(np.asarray(value), dtype=th.float32, device=self.device) for key, value in arrays}

    def planned_std(self, state: PlannerState | None) -> np.ndarray:
        """
        The planner's final standard deviation of each env's last planned action, ``(n_envs, action_dim)``
        in units of the normalised action range, from the ``state`` that ``predict()`` returned.

        :raises ValueError: The planner refits no spread (see ``BasePlanner.adapts_spread``), or there is no plan yet.
        """
        if not self.planner.adapts_spread:
            raise ValueError(f"The {self.planner.settings.name!r} planner refits no spread (its memory has no 'action_std')")
        keys = list(self.planner.initial_memory(1))
        if not isinstance(state, tuple) or len(state) != len(keys):
            raise ValueError("planned_std() needs the state that predict() just returned with this planner")
        return np.asarray(state[keys.index("action_std")], dtype=np.float32)

    @staticmethod
    def memory_to_state(memory: PlannerMemory) -> PlannerState:
        """The planner memory as SB3's ``state``: a tuple of numpy arrays."""
        return tuple(value.detach().cpu().numpy() for value in memory.values())

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: PlannerState | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, PlannerState]:
        """
        Plan an action (see SB3's ``BasePolicy.predict``).

        :param observation: The observation (one, or a batch of one per env).
        :param state: The planner memory returned by the previous call for these envs, or ``None``.
        :param episode_start: Envs whose episode begins: their memory is dropped.
        :param deterministic: Seeded planning: the same arguments give the same action.
        :return: The action(s) in env units and the planner memory to pass with the next call.
        """
        values = list(observation.values()) if isinstance(observation, dict) else [observation]
        if not all(np.all(np.isfinite(np.asarray(value, dtype=np.float64))) for value in values):
            raise ValueError("predict() got a non-finite observation (NaN or inf); DVPMC plans only from finite states.")
        self.set_training_mode(False)
        obs_tensor, vectorized_env = self.obs_to_tensor(observation)
        obs = self._flat_obs(obs_tensor)
        memory = self.memory_from_state(state, obs.shape[0])
        if memory is not None and episode_start is not None:
            memory = self.planner.forget(memory, th.as_tensor(np.asarray(episode_start).reshape(-1), dtype=th.bool))
        # Inference mode, not only no_grad: it skips autograd's bookkeeping on each of the planner's
        # many small ops, and nothing planned here is ever differentiated.
        with th.inference_mode():
            action, memory = self.plan(obs, memory, deterministic=deterministic)
        actions = self.unscale_action(action.cpu().numpy().reshape((-1, *self.action_space.shape)))  # type: ignore[misc, arg-type]
        if not vectorized_env:
            actions = actions.squeeze(axis=0)
        return actions, self.memory_to_state(memory)


MlpPolicy = DVPMCPolicy
MultiInputPolicy = DVPMCPolicy
