"""MPCMFRL: Model Predictive Control with Model-Free RL (policy-guided lookahead over TRPO or PPO)."""

import dataclasses
import inspect
import io
import pathlib
import warnings
from collections.abc import Iterable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib import TRPO
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm, maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback

from sb3_dvpmc.common.ensemble import check_ensemble_settings
from sb3_dvpmc.common.model_fitting import fit_transition_models
from sb3_dvpmc.common.utils import (
    ActingMixin,
    ActingSetting,
    check_finite_weights,
    check_not_in_policy_kwargs,
    check_num_threads,
    torch_threads,
)
from sb3_dvpmc.mpcmfrl.policies import DynamicsFn, LookaheadSettings, MPCMFRLPolicy, RewardFn

SelfMPCMFRL = TypeVar("SelfMPCMFRL", bound="MPCMFRL")

BASE_ALGOS: dict[str, type[OnPolicyAlgorithm]] = {"trpo": TRPO, "ppo": PPO}

# Attributes of the base learner that carry its training progress across save()/load(); its
# hyperparameters are rebuilt from ``base_kwargs``.
_BASE_PROGRESS = (
    "num_timesteps",
    "_total_timesteps",
    "_num_timesteps_at_start",
    "_n_updates",
    "_episode_num",
    "_current_progress_remaining",
    "ep_info_buffer",
    "ep_success_buffer",
)



class _MPCMFRLCallback(BaseCallback):
    """
    Runs inside the base learner's ``learn()``: appends every real transition to the dataset
    (Sec. 3.1), fits the models after each rollout, and forwards every event to the user's
    callbacks, which are initialised with the MPCMFRL model so that ``EvalCallback`` and friends
    act through the lookahead and save the whole MPCMFRL model.
    """

    def __init__(self, algo: "MPCMFRL", user_callback: BaseCallback | None) -> None:
        super().__init__()
        self.algo = algo
        self.user_callback = user_callback
        self._raw_obs: np.ndarray | None = None

    def _sync(self) -> None:
        self.algo.num_timesteps = self.model.num_timesteps
        self.algo._total_timesteps = self.model._total_timesteps

    def _init_callback(self) -> None:
        self._sync()
        if self.user_callback is not None:
            self.user_callback.init_callback(self.algo)

    def _current_raw_obs(self, new_obs: Any = None) -> np.ndarray:
        """
        The raw observation the next step starts from: ``new_obs`` of the step just taken (SB3 sets
        ``_last_obs`` only after the callback), or ``_last_obs`` before a rollout.
        """
        vec_normalize = self.algo.get_vec_normalize_env()
        if vec_normalize is not None:
            return np.array(vec_normalize.get_original_obs(), dtype=np.float32)
        obs = self.model._last_obs if new_obs is None else new_obs
        assert obs is not None
        return np.array(obs, dtype=np.float32)

    def _on_training_start(self) -> None:
        self._sync()
        self._raw_obs = self._current_raw_obs()
        if self.user_callback is not None:
            self.user_callback.on_training_start(self.locals, self.globals)

    def _on_rollout_start(self) -> None:
        self._sync()
        self._raw_obs = self._current_raw_obs()
        if self.user_callback is not None:
            self.user_callback.on_rollout_start()

    def _on_step(self) -> bool:
        self._sync()
        self.algo._record_transitions(self._raw_obs, self.locals)
        self._raw_obs = self._current_raw_obs(self.locals["new_obs"])
        if self.user_callback is not None:
            self.user_callback.update_locals(self.locals)
            return self.user_callback.on_step()
        return True

    def _on_rollout_end(self) -> None:
        self._sync()
        self.algo.fit_models()
        if self.user_callback is not None:
            self.user_callback.update_locals(self.locals)
            self.user_callback.on_rollout_end()

    def _on_training_end(self) -> None:
        self._sync()
        if self.user_callback is not None:
            self.user_callback.on_training_end()


class MPCMFRL(ActingMixin, BaseAlgorithm):
    """
    Model Predictive Control with Model-Free RL (MPC-MFRL; Hong, Pajarinen & Peters, "Model-based
    Lookahead Reinforcement Learning", 2019, https://arxiv.org/abs/1908.06012).

    Training (Sec. 3.1): an SB3 on-policy learner (TRPO, the paper's choice, or PPO) trains its
    policy and value function on its own rollouts, unchanged; every real transition of those
    rollouts is appended to a capped dataset (an SB3 ``ReplayBuffer``), and after each rollout a
    dynamics model of state differences (Eq. 1, normalised) and a reward model (and optionally a
    termination classifier) are fitted on it, in the raw model frame.
    Exploration data always come from the base policy, never from the planner.

    Acting (Algorithm 1, Eqs. 5-7): see :class:`~sb3_dvpmc.mpcmfrl.policies.MPCMFRLPolicy`.
    ``predict()`` (and so ``EvalCallback`` and ``evaluate_policy``) acts by lookahead;
    ``model.set_acting(lookahead=False)`` acts with the plain base policy (MF(S)/MF(D) in the paper).
    The acting settings (``horizon``, ``n_samples``, ``n_elites``, ``sampler``, ``selection``,
    ``terminal_value``, ``lookahead``, ``planner_kwargs``, ``policy_proposals``) change on a trained model with
    :meth:`set_acting`, which is how the paper's ablations (and its MPC-CEM baseline's planner,
    ``sampler="cem"``) are evaluated on one training run. The MPC-Random and MPC-CEM baselines
    themselves, which collect their own data, are DVPMC settings (``objective="reward"``, see
    ``docs/mpcmfrl.md``).

    :param policy: The base learner's policy (``"MlpPolicy"`` or an ``ActorCriticPolicy`` class).
    :param env: The environment to learn from (if registered in Gym, can be str).
    :param base_algo: ``"trpo"`` (sb3-contrib TRPO), ``"ppo"`` (SB3 PPO) or an SB3 on-policy
        algorithm class.
    :param horizon: Planning horizon H (>= 1).
    :param n_samples: Number of imagined trajectories N (>= 1).
    :param n_elites: Number of best trajectories E averaged by soft-greedy selection (1 <= E <= N).
    :param sampler: Trajectory sampler Z: ``"policy"`` (Eq. 5), ``"uniform"`` (Z = U), or a planner
        that optimises the action sequences under the same Eq. 6 score and executes its first action:
        ``"cem"`` (the planner of the paper's MPC-CEM baseline), ``"mppi"`` or ``"icem"``.
    :param selection: ``"soft_greedy"`` (Eq. 7) or ``"greedy"`` (Eq. 4).
    :param terminal_value: Score with the terminal value :math:`\\gamma^H V` (Eq. 6); ``False`` sets
        :math:`R_\\phi = 0` (Eq. 3).
    :param lookahead: Act by lookahead (``True``) or with the plain base policy.
    :param planner_kwargs: Further settings of a planner sampler (``n_iterations``, ``smoothing``,
        ``temperature``, ``noise_beta``, ...; see :mod:`sb3_dvpmc.common.planners`); its population
        is ``n_samples``, its horizon ``horizon`` and its elites ``n_elites``. Only planner samplers
        take it.
    :param policy_proposals: With a planner sampler, K policy-sampled trajectories (Eq. 5) scored
        in every planner iteration in place of K of its samples: the planner refines the policy's
        lookahead (0: it starts from the centre of the bounds, as MPC-CEM).
    :param dynamics_model: ``"deterministic"`` (default) or ``"ensemble"`` (a probabilistic ensemble
        with PETS trajectory sampling, as in DVPMC; see ``docs/dvpmc.md``).
    :param ensemble_kwargs: Settings of ``dynamics_model="ensemble"``: ``n_members``, ``n_particles``,
        ``propagation``, ``uncertainty_penalty``.
    :param learn_termination: Learn a termination classifier on the ``terminated`` flags and cut
        imagined trajectories with it (off by default, as in the paper).
    :param termination_net_arch: Hidden layers of the termination classifier.
    :param dataset_size: Capacity of the model's dataset D, in transitions (oldest dropped first).
    :param model_gradient_steps: Adam steps per model fit (one fit after every rollout).
    :param model_batch_size: Minibatch size of model fitting.
    :param model_learning_rate: Adam learning rate of the dynamics and reward models.
    :param validation_fraction: Fraction of the dataset held out to log the models' validation loss.
    :param dynamics_net_arch: Hidden layers of the dynamics model.
    :param reward_net_arch: Hidden layers of the reward model.
    :param dynamics_fn: Known dynamics ``fn(obs, action) -> next_obs`` on torch tensors (raw
        observations, env-unit actions); replaces the learned dynamics model.
    :param reward_fn: Known reward ``fn(obs, action, next_obs) -> (batch,)``; replaces the learned
        reward model.
    :param num_threads: Torch threads while MPCMFRL learns and predicts (restored after each call);
        ``None`` leaves torch's setting. One thread is the default: the lookahead's small matrix
        products lose badly to thread contention when another process shares the cores.
    :param policy_kwargs: Keyword arguments of the base learner's policy (its network settings; MPCMFRL's
        and the base learner's own settings given there raise a ``ValueError``).
    :param tensorboard_log: The log location for TensorBoard (if None, no logging).
    :param verbose: Verbosity level: 0 none, 1 info, 2 debug.
    :param seed: Seed for the pseudo random generators (also seeds deterministic lookahead).
    :param device: Device (cpu, cuda, ...) on which the code should be run.
    :param _init_setup_model: Whether or not to build the networks at the creation of the instance.
    :param base_kwargs: Every further keyword argument goes to the base learner's constructor
        (``n_steps``, ``batch_size``, ``learning_rate``, ``gamma``, ``gae_lambda``, ``target_kl``, ...).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MPCMFRLPolicy}
    policy: MPCMFRLPolicy
    base: OnPolicyAlgorithm

    # Acting settings: read as attributes, changed with ``set_acting(...)``.
    horizon = ActingSetting()
    n_samples = ActingSetting()
    n_elites = ActingSetting()
    sampler = ActingSetting()
    selection = ActingSetting()
    terminal_value = ActingSetting()
    lookahead = ActingSetting()
    planner_kwargs = ActingSetting()
    policy_proposals = ActingSetting()

    def __init__(
        self,
        policy: str | type[ActorCriticPolicy],
        env: GymEnv | str,
        base_algo: str | type[OnPolicyAlgorithm] = "trpo",
        horizon: int = 5,
        n_samples: int = 128,
        n_elites: int = 8,
        sampler: str = "policy",
        selection: str = "soft_greedy",
        terminal_value: bool = True,
        lookahead: bool = True,
        planner_kwargs: dict[str, Any] | None = None,
        policy_proposals: int = 0,
        dynamics_model: str = "deterministic",
        ensemble_kwargs: dict[str, Any] | None = None,
        learn_termination: bool = False,
        termination_net_arch: list[int] | None = None,
        dataset_size: int = 1_000_000,
        model_gradient_steps: int = 500,
        model_batch_size: int = 256,
        model_learning_rate: float = 1e-3,
        validation_fraction: float = 0.1,
        dynamics_net_arch: list[int] | None = None,
        reward_net_arch: list[int] | None = None,
        dynamics_fn: DynamicsFn | None = None,
        reward_fn: RewardFn | None = None,
        num_threads: int | None = 1,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
        **base_kwargs: Any,
    ) -> None:
        # Invalid settings fail before any environment is built or any training starts.
        base_class = self._resolve_base_algo(base_algo)
        acting: dict[str, Any] = dict(
            horizon=horizon,
            n_samples=n_samples,
            n_elites=n_elites,
            sampler=sampler,
            selection=selection,
            terminal_value=terminal_value,
            lookahead=lookahead,
            planner_kwargs=dict(planner_kwargs) if isinstance(planner_kwargs, dict) else planner_kwargs,
            policy_proposals=policy_proposals,
        )
        LookaheadSettings(**acting)  # fails here, before any env is built
        try:
            check_ensemble_settings(dynamics_model, ensemble_kwargs)
        except ValueError as error:
            raise ValueError(f"Invalid MPCMFRL parameter: {error}") from error
        self._check_base_kwargs(base_class, base_kwargs)
        # policy_kwargs go to the base learner's policy: a setting of MPCMFRL or of its base learner is no network setting.
        own = dict(acting, dynamics_model=dynamics_model, ensemble_kwargs=ensemble_kwargs, learn_termination=learn_termination)
        for name, parameter in inspect.signature(base_class.__init__).parameters.items():
            if name not in ("self", "policy", "env", "policy_kwargs", "_init_setup_model"):
                own[name] = base_kwargs.get(name, parameter.default)
        check_not_in_policy_kwargs("MPCMFRL", own, policy_kwargs)
        check_num_threads("MPCMFRL", num_threads)
        for name, value in (
            ("dataset_size", dataset_size),
            ("model_gradient_steps", model_gradient_steps),
            ("model_batch_size", model_batch_size),
        ):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueError(f"Invalid MPCMFRL parameter {name}={value!r}: it must be an integer >= 1")
        if not 0.0 <= validation_fraction < 1.0:
            raise ValueError(f"Invalid MPCMFRL parameter validation_fraction={validation_fraction!r}: it must be in [0, 1)")
        if env is not None:
            env = maybe_make_env(env, verbose)
            self._check_spaces(env.observation_space, env.action_space)

        super().__init__(
            policy=MPCMFRLPolicy,
            env=env,
            learning_rate=0.0,  # the base learner has its own; the models use model_learning_rate
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            seed=seed,
            supported_action_spaces=(spaces.Box,),
        )
        self.base_policy = policy
        self.base_algo = base_class
        self.base_kwargs = dict(base_kwargs)
        self._acting = acting
        self.num_threads = num_threads
        self.dynamics_model = dynamics_model
        self.ensemble_kwargs = ensemble_kwargs
        self.learn_termination = learn_termination
        self.termination_net_arch = termination_net_arch
        self.dataset_size = dataset_size
        self.model_gradient_steps = model_gradient_steps
        self.model_batch_size = model_batch_size
        self.model_learning_rate = model_learning_rate
        self.validation_fraction = validation_fraction
        self.dynamics_net_arch = dynamics_net_arch
        self.reward_net_arch = reward_net_arch
        self.dynamics_fn = dynamics_fn
        self.reward_fn = reward_fn
        self._base_progress: dict[str, Any] = {}
        self._n_model_fits = 0
        self._n_clipped_terminals = 0
        self.replay_buffer: ReplayBuffer | None = None

        if _init_setup_model:
            self._setup_model()

    # ----------------------------------------------------------------- checks
    @staticmethod
    def _resolve_base_algo(base_algo: Any) -> type[OnPolicyAlgorithm]:
        if isinstance(base_algo, str):
            if base_algo.lower() not in BASE_ALGOS:
                raise ValueError(
                    f"Invalid MPCMFRL parameter base_algo={base_algo!r}: supported are {sorted(BASE_ALGOS)} "
                    "or an SB3 on-policy algorithm class"
                )
            return BASE_ALGOS[base_algo.lower()]
        if inspect.isclass(base_algo) and issubclass(base_algo, OffPolicyAlgorithm):
            raise ValueError(
                f"Invalid MPCMFRL parameter base_algo={base_algo.__name__}: it is an off-policy algorithm; MPCMFRL needs "
                "an on-policy learner with a value function V(s) (TRPO, PPO or another OnPolicyAlgorithm subclass)"
            )
        if not (inspect.isclass(base_algo) and issubclass(base_algo, OnPolicyAlgorithm)):
            raise ValueError(
                f"Invalid MPCMFRL parameter base_algo={base_algo!r}: supported are {sorted(BASE_ALGOS)} "
                "or an SB3 on-policy algorithm class (a subclass of OnPolicyAlgorithm)"
            )
        return base_algo

    @staticmethod
    def _check_base_kwargs(base_class: type[OnPolicyAlgorithm], base_kwargs: dict[str, Any]) -> None:
        accepted = set(inspect.signature(base_class.__init__).parameters) - {"self", "policy", "env", "_init_setup_model"}
        unknown = set(base_kwargs) - accepted
        if unknown:
            raise ValueError(
                f"Invalid MPCMFRL parameters {sorted(unknown)}: they are neither MPCMFRL parameters nor accepted by the "
                f"base learner {base_class.__name__} (which accepts {sorted(accepted)})"
            )

    @staticmethod
    def _check_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
        if not isinstance(action_space, spaces.Box):
            raise ValueError(
                f"MPCMFRL does not support the action space {action_space} ({type(action_space).__name__}): "
                "only continuous gymnasium.spaces.Box action spaces are supported."
            )
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise ValueError(
                f"MPCMFRL does not support the observation space {observation_space}: "
                "only flat (1-D) gymnasium.spaces.Box observations are supported."
            )

    # ------------------------------------------------------------------ setup
    def _setup_model(self) -> None:
        base_args = dict(
            policy_kwargs=self.policy_kwargs,
            tensorboard_log=self.tensorboard_log,
            verbose=self.verbose,
            seed=self.seed,
            device=self.device,
            **self.base_kwargs,
        )
        if self.env is not None:
            self.base = self.base_algo(self.base_policy, self.env, **base_args)
        else:
            # Loaded without an env (for prediction, or before set_env): build the base learner
            # from the saved spaces, as SB3's own load() does.
            self.base = self.base_algo(self.base_policy, None, _init_setup_model=False, **base_args)  # type: ignore[arg-type]
            self.base.observation_space = self.observation_space
            self.base.action_space = self.action_space
            self.base.n_envs = self.n_envs
            self.base._setup_model()
        for key, value in self._base_progress.items():
            setattr(self.base, key, value)
        base_policy = self.base.policy
        if not isinstance(base_policy, ActorCriticPolicy):
            raise ValueError(f"MPCMFRL needs an ActorCriticPolicy base policy, got {type(base_policy).__name__}")
        # An agent saved before an acting setting existed loads with its default.
        defaults = {f.name: f.default for f in dataclasses.fields(LookaheadSettings)}
        self._acting = {**defaults, **self._acting}
        self.policy = MPCMFRLPolicy(
            self.observation_space,
            self.action_space,  # type: ignore[arg-type]
            base_policy=base_policy,
            settings=LookaheadSettings(**self._acting),
            gamma=self.base.gamma,
            lookahead_seed=0 if self.seed is None else int(self.seed),
            dynamics_model=self.dynamics_model,
            ensemble_kwargs=self.ensemble_kwargs,
            dynamics_net_arch=self.dynamics_net_arch,
            reward_net_arch=self.reward_net_arch,
            termination_net_arch=self.termination_net_arch,
            learn_termination=self.learn_termination,
            model_learning_rate=self.model_learning_rate,
            dynamics_fn=self.dynamics_fn,
            reward_fn=self.reward_fn,
        ).to(self.device)
        self.replay_buffer = ReplayBuffer(
            self.dataset_size,  # SB3 splits the capacity over the envs
            self.observation_space,
            self.action_space,
            device=self.device,
            n_envs=self.n_envs,
            handle_timeout_termination=True,
        )

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.base_policy.optimizer", "policy.model_optimizer"], []

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "base"]

    # ---------------------------------------------------------------- logging
    @property
    def logger(self) -> Logger:
        """The base learner's logger (MPCMFRL logs its models' losses next to the base learner's)."""
        return self.base.logger

    def set_logger(self, logger: Logger) -> None:
        self.base.set_logger(logger)

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        super().set_env(env, force_reset=force_reset)
        assert self.env is not None
        self.base.set_env(self.env, force_reset=force_reset)

    # --------------------------------------------------------------- learning
    def _record_transitions(self, raw_obs: np.ndarray | None, step_locals: dict[str, Any]) -> None:
        """Append one VecEnv step of real transitions (raw observations and rewards) to the dataset."""
        assert self.replay_buffer is not None and raw_obs is not None
        infos: list[dict[str, Any]] = step_locals["infos"]
        dones = np.asarray(step_locals["dones"])
        vec_normalize = self.get_vec_normalize_env()
        if vec_normalize is not None:
            next_obs = np.array(vec_normalize.get_original_obs(), dtype=np.float32)
            rewards = np.array(vec_normalize.get_original_reward(), dtype=np.float32)
        else:
            next_obs = np.array(step_locals["new_obs"], dtype=np.float32)
            rewards = np.array(step_locals["rewards"], dtype=np.float32)
        for idx in np.flatnonzero(dones):
            # After a reset the VecEnv returns the first observation of the next episode.
            terminal = infos[idx].get("terminal_observation")
            if terminal is not None:
                if vec_normalize is not None:
                    # VecNormalize replaced the raw terminal observation by its normalised copy;
                    # undoing it is exact unless clip_obs clipped it, which is then flagged.
                    if vec_normalize.norm_obs and np.any(np.abs(terminal) >= vec_normalize.clip_obs):
                        self._warn_clipped_terminal(vec_normalize.clip_obs)
                    terminal = vec_normalize.unnormalize_obs(terminal)
                next_obs[idx] = np.asarray(terminal, dtype=np.float32)
        # Non-finite data would poison every model fitted on the dataset: refuse them at the door.
        if not (np.all(np.isfinite(next_obs)) and np.all(np.isfinite(rewards))):
            raise ValueError(
                f"The environment returned a non-finite observation or reward at timestep {self.num_timesteps}; "
                "MPCMFRL refuses to add it to the model's dataset."
            )
        actions = self.policy.scale_action(np.asarray(step_locals["clipped_actions"], dtype=np.float32))
        self.replay_buffer.add(raw_obs, next_obs, actions, rewards, dones, infos)

    def _warn_clipped_terminal(self, clip_obs: float) -> None:
        self._n_clipped_terminals += 1
        if self._n_clipped_terminals == 1:
            warnings.warn(
                f"A terminal observation was clipped by VecNormalize(clip_obs={clip_obs}); its raw value cannot be "
                "recovered, so the dataset holds the clipped one. Raise clip_obs if this happens often "
                "(counted in model/n_clipped_terminals)."
            )

    def fit_models(self) -> dict[str, float]:
        """
        Fit the dynamics and reward models on the dataset (Sec. 3.1, Eq. 1), as done after every rollout.

        :return: The logged losses.
        """
        assert self.replay_buffer is not None
        policy = self.policy
        policy.frame.sync(self.get_vec_normalize_env())
        data = policy.frame.dataset(self.replay_buffer)
        logs = fit_transition_models(
            policy.dynamics,
            policy.reward_model,
            policy.model_optimizer,
            data,
            gradient_steps=self.model_gradient_steps,
            batch_size=self.model_batch_size,
            validation_fraction=self.validation_fraction,
            termination_model=policy.termination_model,
        )
        if policy.termination_model is not None and logs.get("model/n_terminal", 0) > 0:
            policy.termination_seen.fill_(True)  # the classifier is trusted once it saw a termination
        self._n_model_fits += 1
        if getattr(self.base, "_logger", None) is not None:  # SB3 creates the logger in learn()
            for key, value in logs.items():
                self.logger.record(key, value)
            self.logger.record("model/n_fits", self._n_model_fits)
            self.logger.record("model/n_transitions", len(data["obs"]))
            self.logger.record("model/n_clipped_terminals", self._n_clipped_terminals)
        return logs

    def learn(
        self: SelfMPCMFRL,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "MPCMFRL",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMPCMFRL:
        """
        Train the base learner (its own ``learn()``: rollouts, updates, logging, progress bar), with
        the dataset and model fitting of Sec. 3.1 hooked in as a callback. ``callback`` receives this
        MPCMFRL model, so evaluation callbacks act by lookahead.
        """
        if isinstance(callback, list):
            callback = CallbackList(callback)
        elif callback is not None and not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        with torch_threads(self.num_threads):
            self.base.learn(
                total_timesteps,
                callback=_MPCMFRLCallback(self, callback),
                log_interval=log_interval,
                tb_log_name=tb_log_name,
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
            )
        self.num_timesteps = self.base.num_timesteps
        return self

    # ----------------------------------------------------------------- acting
    def _apply_acting(self, acting: dict[str, Any]) -> None:
        self.policy.settings = LookaheadSettings(**acting)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        The lookahead action (Algorithm 1), or the base policy's if ``lookahead`` is off. With
        ``deterministic=True`` the same observation always gives the same action, also after
        ``save()``/``load()``.
        """
        self.policy.frame.sync(self.get_vec_normalize_env())
        with torch_threads(self.num_threads):
            return self.policy.predict(observation, state, episode_start, deterministic)

    # ------------------------------------------------------------ persistence
    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """Save the base learner, the models and the settings in one file (see SB3's ``save``)."""
        check_finite_weights(self.policy)
        self._base_progress = {key: getattr(self.base, key) for key in _BASE_PROGRESS if hasattr(self.base, key)}
        super().save(path, exclude=exclude, include=include)

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Save the model's dataset (an SB3 ``ReplayBuffer``) to a pickle file."""
        assert self.replay_buffer is not None, "The dataset is not defined"
        save_to_pkl(path, self.replay_buffer, self.verbose)

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Load the model's dataset saved by :meth:`save_replay_buffer`."""
        buffer = load_from_pkl(path, self.verbose)
        if not isinstance(buffer, ReplayBuffer):
            raise ValueError(f"{path} does not hold an SB3 ReplayBuffer (got {type(buffer).__name__})")
        if buffer.observation_space != self.observation_space or buffer.action_space != self.action_space:
            raise ValueError(f"The dataset in {path} was recorded with other observation or action spaces")
        self.replay_buffer = buffer
