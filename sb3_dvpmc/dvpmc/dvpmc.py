"""DVPMC: Deep Value-and-Predictive-Model Control as an SB3 off-policy algorithm."""

import io
import pathlib
import time
import warnings
from collections.abc import Iterable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import get_parameters_by_name, polyak_update
from stable_baselines3.sac import SAC

from sb3_dvpmc.common.buffer_utils import check_n_step_buffer, sample_action_sequences
from sb3_dvpmc.common.ensemble import check_ensemble_settings
from sb3_dvpmc.common.goals import GoalReward, check_goal_env, check_goal_spaces, flatten_goal_obs, is_goal_based
from sb3_dvpmc.common.model_fitting import check_model_loss_steps, fit_transition_models, validation_split
from sb3_dvpmc.common.models import check_value_ensemble, expectile_loss
from sb3_dvpmc.common.planners import PLANNER_SETTINGS, PLANNERS, PlannerSettings, planner_settings
from sb3_dvpmc.common.prior import PRIOR_OBJECTIVES, fit_prior, fit_prior_through_model
from sb3_dvpmc.common.rollout import OBJECTIVES, TransitionFn, check_score_lambda
from sb3_dvpmc.common.utils import (
    ActingMixin,
    ActingSetting,
    check_finite_weights,
    check_not_in_policy_kwargs,
    check_num_threads,
    is_finite_number,
    torch_threads,
)
from sb3_dvpmc.dvpmc.policies import VALUE_LEARNERS, DVPMCPolicy, MlpPolicy, MultiInputPolicy, PlannerState

SelfDVPMC = TypeVar("SelfDVPMC", bound="DVPMC")

#: The SB3 SAC settings that ``sac_kwargs`` may give the actor-critic of ``value_learner="sac"``;
#: its batch size, discount and updates per env step are DVPMC's own.
SAC_KEYS = ("learning_rate", "tau", "ent_coef", "target_update_interval", "target_entropy", "policy_kwargs")

#: The value-target settings that imagine steps through the models, with what their 0 means.
_MODEL_VALUE_TARGETS = {
    "value_expansion": "no expansion",
    "value_rollout_steps": "real transitions only",
    "value_improvement_samples": "the plain TD target",
}
# DVPMC's own planner settings; each planner gets those it has (MPPI has no elites).
_PLANNER_ARGS = ("horizon", "population_size", "n_elites", "n_iterations")
#: The acting settings :func:`dvpmc_planner_settings` reads, as DVPMC's constructor names them.
ACTING_KEYS = ("planner", *_PLANNER_ARGS, "planner_kwargs")


def check_plan_noise(plan_noise_scale: float, settings: PlannerSettings) -> None:
    """
    Refuse noise from the planner's spread with a planner that has none.

    :raises ValueError: ``plan_noise_scale > 0`` with a planner that does not refit a spread.
    """
    if plan_noise_scale > 0 and not PLANNERS[settings.name].adapts_spread:
        spread = sorted(name for name, planner in PLANNERS.items() if planner.adapts_spread)
        raise ValueError(
            f"Invalid DVPMC hyperparameter plan_noise_scale={plan_noise_scale!r}: it scales the planner's refitted "
            f"spread, which the {settings.name!r} planner does not have; use planner in {spread}, or action_noise"
        )


def check_model_loss_settings(model_loss_steps: Any, model_loss_decay: Any, dynamics_model: str) -> None:
    """
    Refuse DVPMC's multi-step model loss where it cannot train: bad steps or decay, or more than
    one step with a dynamics model other than the deterministic one.

    :raises ValueError: ``"Invalid DVPMC hyperparameter name=value: requirement"``.
    """
    try:
        check_model_loss_steps(model_loss_steps, model_loss_decay)
    except ValueError as error:
        raise ValueError(f"Invalid DVPMC hyperparameter {error}") from error
    if model_loss_steps > 1 and dynamics_model != "deterministic":
        raise ValueError(
            f"Invalid DVPMC hyperparameter model_loss_steps={model_loss_steps!r}: the multi-step loss trains "
            f"dynamics_model='deterministic' only, not {dynamics_model!r} (whose members are fitted by their own likelihood)"
        )


def dvpmc_planner_settings(acting: dict[str, Any]) -> PlannerSettings:
    """
    The planner settings of DVPMC's acting settings ``planner``, ``horizon``, ``population_size``,
    ``n_elites``, ``n_iterations`` and ``planner_kwargs``.

    :raises ValueError: ``"Invalid DVPMC hyperparameter name=value: requirement"``.
    """
    name, extra = acting["planner"], dict(acting["planner_kwargs"] or {})
    if name not in PLANNER_SETTINGS:
        raise ValueError(f"Invalid DVPMC hyperparameter planner={name!r}: supported planners are {sorted(PLANNER_SETTINGS)}")
    accepted = PLANNER_SETTINGS[name].keys()
    own = {key: acting[key] for key in _PLANNER_ARGS if key in accepted}
    twice = sorted(set(extra) & set(_PLANNER_ARGS))
    if twice:
        raise ValueError(
            f"Invalid DVPMC hyperparameter planner_kwargs={extra!r}: {twice} are DVPMC parameters; "
            "set them as DVPMC(horizon=..., ...) only"
        )
    unknown = sorted(set(extra) - set(accepted))
    if unknown:
        others = sorted(set(accepted) - set(_PLANNER_ARGS))
        raise ValueError(
            f"Invalid DVPMC hyperparameter planner_kwargs={extra!r}: unknown keys {unknown}; {name!r} accepts {others}"
        )
    try:
        return planner_settings(name, **own, **extra)
    except ValueError as error:
        raise ValueError(f"Invalid DVPMC hyperparameter {error}") from error


class DVPMC(ActingMixin, OffPolicyAlgorithm):
    """
    Deep Value-and-Predictive-Model Control (DVPMC).

    Antonyshyn & Givigi, "Deep Model-Based Reinforcement Learning for Predictive Control of Robotic
    Systems with Dense and Sparse Rewards" (J Intell Robot Syst 2024), Algorithm 1: every action is
    chosen by a planner (CEM, line 11) that scores imagined trajectories of a learned predictive
    model of state differences (lines 13, 18-19) with a state-value function learned by TD(0) from
    the replay buffer (lines 14-16). SB3's machinery does the rest: the replay
    buffer, rollout collection, ``learning_starts``, ``train_freq``/``gradient_steps``, action noise,
    callbacks and the logger.

    Goal-based tasks (the paper's sparse-reward flag g, Algorithm 1 lines 23-29) are detected, not configured: a Dict
    observation space with ``observation``/``achieved_goal``/``desired_goal`` and
    ``replay_buffer_class=HerReplayBuffer`` (SB3's, which relabels with achieved goals). The value
    model becomes V(s, g), trained by TD on the buffer's relabelled minibatches, and the planner scores
    predicted achieved goals with the env's own ``compute_reward`` (see ``docs/her.md``).

    Differences to the paper, all optional: the default objective ``"reward_value"`` adds a learned
    reward model (an improvement the paper suggests) and a learned termination classifier that cuts
    imagined trajectories; ``objective="value", learn_termination=False`` is the paper's objective.

    :param policy: The policy model to use (``"MlpPolicy"``, ``"MultiInputPolicy"`` for goal-based Dict
        observations, or :class:`DVPMCPolicy`).
    :param env: The environment to learn from (if registered in Gym, can be str).
    :param learning_rate: Learning rate of the value model, a float or a schedule.
    :param buffer_size: Size of the replay buffer, which is also the dataset D of the predictive model.
    :param learning_starts: Steps of uniform random actions before planning and learning start.
    :param batch_size: Minibatch size of each TD update of the value model.
    :param tau: Polyak coefficient of the value target network.
    :param gamma: Discount factor (TD targets and trajectory scores).
    :param train_freq: Update the value model every ``train_freq`` steps (int or ``(n, "step"|"episode")``).
    :param gradient_steps: TD updates per training round (``-1``: as many as env steps collected).
    :param action_noise: Optional exploration noise added to the planner's action.
    :param plan_noise_scale: Exploration from the planner's own spread: while training, each planned
        action gets Gaussian noise of ``plan_noise_scale`` times the planner's final standard deviation
        of that action (per dimension, in units of the normalised action range ``[-1, 1]``), clipped to
        the bounds, as TD-MPC2 explores (Hansen, Su & Wang, "TD-MPC2: Scalable, Robust World Models
        for Continuous Control", ICLR 2024, https://arxiv.org/abs/2310.16828, in its code,
        https://github.com/nicklashansen/tdmpc2). ``0``: no such
        noise. It needs a planner that refits its spread (``"cem"`` or ``"icem"``); evaluation and
        ``predict`` never add it.
    :param replay_buffer_class: Replay buffer class (``None``: SB3's ``ReplayBuffer``; SB3's
        ``HerReplayBuffer`` for goal-based tasks).
    :param replay_buffer_kwargs: Keyword arguments of the replay buffer.
    :param optimize_memory_usage: SB3's memory-efficient replay buffer variant.
    :param n_steps: Real transitions per TD target of the value model: with ``n_steps > 1`` SB3's
        ``NStepReplayBuffer`` samples n-step returns, and the target bootstraps with
        :math:`\\gamma^k V_{target}(s_{t+k})`, :math:`k \\le n` cut at the episode's end (Sutton & Barto,
        "Reinforcement Learning: An Introduction", 2nd ed. 2018, Sec. 7.1,
        http://incompleteideas.net/book/the-book-2nd.html). Box observations only, as in SB3.
    :param n_values: Heads of the value model, at least 1 (default 1: one network, as in the paper).
        With more, the heads are trained on the same minibatches from different initialisations and
        the value is their lower confidence bound ``mean - value_penalty * std`` (see
        :class:`~sb3_dvpmc.common.models.ValueModel`), in the planner's scores and in the TD targets.
    :param value_penalty: The factor of the heads' standard deviation in that bound, at least 0
        (0: the mean of the heads); needs ``n_values >= 2``.
    :param value_expansion: Imagined steps H of model-based value expansion in the TD targets, at
        least 0 (default 0: the target bootstraps with :math:`V_{target}(s')`). With H > 0 the policy
        prior acts for H steps from :math:`s'` through the fitted models, and the target bootstraps
        with that rollout's ``"reward_value"`` score,
        :math:`\\sum_{k<H} \\gamma^k c_k \\hat r_k + \\gamma^H c_H V_{target}(\\hat s_H)` (Feinberg et
        al., "Model-Based Value Estimation for Efficient Model-Free Reinforcement Learning", 2018,
        https://arxiv.org/abs/1803.00101, with the prior in place of the actor). Needs the
        prior (``prior_fraction > 0``), which stands in for the planner in imagination, and
        ``objective="reward_value"``; TD(0) until the prior is first fitted; Box observations only.
    :param value_rollout_steps: Imagined steps k of model rollouts that feed the value learner, at
        least 0 (default 0: the value learns from real transitions only). With k > 0 every TD update
        also draws :math:`\\lceil` ``batch_size`` / k :math:`\\rceil` stored states (so about as many
        imagined transitions as real ones) with the k actions that really followed them, adds
        Gaussian noise of standard deviation ``value_rollout_noise`` to those actions, rolls them
        through the fitted models, and regresses the value of every imagined state
        :math:`\\hat s_t` on :math:`\\hat r_t + \\gamma (1 - \\hat p_{t+1}) V_{target}(\\hat s_{t+1})`,
        weighted by the predicted probability of still being alive at :math:`\\hat s_t` (and cut where
        the real episode ended). The value is then trained on states near the data that the
        planner's perturbed sequences reach, including those that the termination model says lead
        to falls, in the manner of the model rollouts of MBPO (Janner et al., "When to Trust Your
        Model: Model-Based Policy Optimization", NeurIPS 2019, https://arxiv.org/abs/1906.08253,
        Algorithm 2), with the executed planner actions in place of the actor. Needs
        ``objective="reward_value"``; Box observations only.
    :param value_rollout_noise: Standard deviation of that action noise, in units of the normalised
        action range ``[-1, 1]``, at least 0 (default 0.25, CEM's initial standard deviation).
    :param value_improvement_samples: Actions K tried through the models at every TD update's states,
        at least 0 (default 0: the plain TD target). The TD value estimates the planners that
        collected the data; with K > 0 its target also takes the one-step improvement that the
        models find over the stored action :math:`a`:
        :math:`y = r + \\gamma (1 - d) V_{target}(s') + \\max(0, \\max_k \\hat q(s, a_k) - \\hat q(s, a))`,
        where :math:`\\hat q(s, u) = \\hat r + \\gamma (1 - \\hat p) V_{target}(\\hat s')` is the
        ``"reward_value"`` score of the one step :math:`u` from :math:`s` and the :math:`a_k` are
        :math:`a` plus Gaussian noise of standard deviation ``value_improvement_noise``, clipped to
        ``[-1, 1]``. Value targets from a lookahead that maximises over actions through the model
        are those of Oh, Singh & Lee, "Value Prediction Network", NeurIPS 2017,
        https://arxiv.org/abs/1707.03497, and of Lowrey et al., "Plan Online, Learn Offline",
        ICLR 2019, https://arxiv.org/abs/1811.01848; here the model scores only the difference to
        the stored action, so the real transition's reward and next state stay in the target and an
        error the model makes alike for nearby actions cancels. Each TD update costs about K + 1
        one-step imagined transitions per minibatch row. Needs ``objective="reward_value"``; Box
        observations only.
    :param value_improvement_noise: Standard deviation of those actions' noise, in units of the
        normalised action range ``[-1, 1]``, at least 0 (default 0.25, CEM's initial standard deviation).
    :param value_expectile: :math:`\\tau` of the value's TD regression, in (0, 1): 0.5 (default) is
        the mean squared error of the paper; above 0.5 the expectile loss of
        :func:`~sb3_dvpmc.common.models.expectile_loss` weighs the targets above the prediction more
        (by :math:`\\tau` against :math:`1 - \\tau`), so the value of a state leans towards the best of
        the stored transitions near it instead of the average over all the planners that collected
        them (Kostrikov, Nair & Levine, "Offline Reinforcement Learning with Implicit Q-Learning",
        ICLR 2022, https://arxiv.org/abs/2110.06169); below 0.5, towards the worst. It applies to
        the real TD targets and to those of ``value_rollout_steps``. Needs
        ``objective="reward_value"`` or ``"value"``.
    :param value_learner: How the value that ends the planner's scores is learned: ``"td"``
        (default, the paper's): the value model :math:`V(s)` by TD(0) on the replay buffer, which
        estimates the value of the planners that collected the data; ``"sac"``: an SB3 SAC
        actor-critic trained off-policy on the same buffer, ``gradient_steps`` SAC updates (SB3's
        own ``SAC.train``) per training round, and the value is
        :math:`\\min_i Q_i(s, \\mu(s))` at the actor's deterministic action, the value of an
        improving actor (the terminal value of Sikchi, Zhou & Held, "Learning Off-Policy with
        Online Planning", CoRL 2021, https://arxiv.org/abs/2008.10066). The TD value
        model's settings (``n_values``, ``value_penalty``, ``value_expansion``,
        ``value_rollout_steps``, ``value_expectile``, ``value_layer_norm``, ``value_normalize_input``) then do not apply and
        are refused; Box observations only.
    :param sac_kwargs: Settings of that SAC (only with ``value_learner="sac"``): ``learning_rate``,
        ``tau``, ``ent_coef``, ``target_update_interval``, ``target_entropy`` and ``policy_kwargs``
        (its networks), each SB3's default when not given; its batch size and discount are
        ``batch_size`` and ``gamma``.
    :param planner: Planner name: ``"cem"`` (the paper's), ``"mppi"``, ``"icem"`` or ``"random"`` (random shooting; see
        :mod:`sb3_dvpmc.common.planners` and ``docs/dvpmc.md``).
    :param objective: Trajectory score, ``"reward_value"`` (default), ``"value"`` (the paper's) or
        ``"reward"`` (the predicted return alone, without a value: model-predictive control as in
        MPC-MBRL; the value model is then not trained). With ``planner="random"`` or ``"cem"`` this is
        the MPC-Random and MPC-CEM baseline of Hong, Pajarinen & Peters, "Model-based Lookahead
        Reinforcement Learning", 2019, https://arxiv.org/abs/1908.06012 (see ``docs/mpcmfrl.md``).
    :param score_lambda: lambda in (0, 1] of the ``"reward_value"`` score (default 1: the H-step
        predicted return plus the value of the last imagined state). Below 1 a sequence scores the
        lambda-weighted mix of its k-step returns, each ending with the value of the k-th imagined
        state, for k = 1..H (weights ``(1 - lambda) * lambda ** (k - 1)``, and ``lambda ** (H - 1)``
        for k = H), the blend of MPC and a learned value of Bhardwaj, Choudhury & Boots, ICLR 2021,
        https://arxiv.org/abs/2012.05909 (see :class:`~sb3_dvpmc.common.rollout.ImaginedRollout`).
        It costs one value call on every imagined state instead of the last ones only.
    :param horizon: Planning horizon H, at least 1.
    :param population_size: Action sequences sampled per planner iteration, at least 1.
    :param n_elites: Elite sequences of CEM and iCEM, between 1 and ``population_size`` (MPPI has none
        and ignores it).
    :param n_iterations: Planner iterations per action, at least 1.
    :param planner_kwargs: Further planner settings: for CEM ``smoothing``, ``init_std``, ``min_std``,
        ``noise_beta``;
        for MPPI ``temperature``, ``noise_std``, ``smoothing``; for iCEM ``decay``, ``keep_elites``,
        ``noise_beta``, ``smoothing``, ``init_std``, ``min_std``; for every planner ``replan_interval``
        k, between 1 and ``horizon`` (default 1): plan every k env steps and execute the plan's
        actions open loop in between, k times less planning per step, in training and in
        ``predict`` calls that pass their ``state`` back.
    :param model_train_freq: When to fit the predictive, reward and termination models: an int
        ``N`` (every N env steps) or ``"episode"`` (whenever an episode ended, as in the paper).
    :param model_gradient_steps: Adam steps per model fit.
    :param model_batch_size: Minibatch size of model fitting.
    :param model_learning_rate: Adam learning rate of the models.
    :param model_loss_steps: Steps of the dynamics model's own predictions in its loss, at least 1
        (default 1: the one-step MSE of the paper). With k > 1 each minibatch start is rolled k steps
        through the model under the stored actions that followed it in its episode, and the
        standardised error of every predicted state enters the loss, with the gradient through the
        predicted states (see :meth:`~sb3_dvpmc.common.models.DynamicsModel.multi_step_loss`), so
        the model is fitted to the multi-step predictions the planner makes. The reward and
        termination models keep their one-step losses; the logged validation loss stays one-step.
        ``dynamics_model="deterministic"`` only.
    :param model_loss_decay: Weight ``model_loss_decay ** j`` of step j of that loss, in (0, 1]
        (default 0.5).
    :param validation_fraction: Fraction of stored transitions held out to report validation loss.
    :param reward_fn: Known reward ``fn(obs, action, next_obs) -> (batch,)`` on torch tensors, with
        observations as the value model sees them (after ``VecNormalize``, if any) and actions in env
        units; used instead of the learned reward model.
    :param termination_fn: Known termination ``fn(obs, action, next_obs) -> (batch,)`` (bool or
        probability); used instead of the learned termination model.
    :param learn_termination: Learn a termination classifier on the ``terminated`` flags.
    :param prior_fraction: Fraction of the planner's population proposed by a learned policy prior,
        in ``[0, 1)`` (0: no prior). The prior is fitted at every model fit and proposes sequences
        imagined through the predictive model; ``policy_kwargs`` may set ``prior_net_arch``,
        ``prior_noise_std`` and ``prior_horizon``.
    :param prior_objective: How the prior is fitted: ``"imitation"`` (behaviour cloning of the
        executed, planned actions) or ``"value"`` (an actor trained through the models and value to
        maximise the imagined return of its own ``prior_horizon``-step rollouts from buffer states),
        or ``"actor"``: no prior network; the SAC actor of ``value_learner="sac"`` proposes, its
        deterministic action plus noise of standard deviation ``prior_noise_std`` at every imagined
        step (the actor-guided proposals of Sikchi, Zhou & Held 2021, cited at ``value_learner``).
    :param dynamics_model: The predictive model: ``"deterministic"`` (default, one MLP trained with
        the MSE, as in the paper) or ``"ensemble"`` (a probabilistic ensemble trained with the
        Gaussian NLL on bootstrap resamples, whose imagined trajectories are PETS particles; see
        ``docs/dvpmc.md``, section "Deterministic model or probabilistic ensemble").
    :param ensemble_kwargs: Settings of ``dynamics_model="ensemble"`` (refused otherwise), a dict with
        the keys ``n_members`` (5, members of the ensemble), ``n_particles`` (20, particles imagined
        per action sequence; a multiple of ``n_members`` gives every sequence the same mix of members),
        ``propagation`` (``"tsinf"``: a particle keeps its member for the whole horizon; ``"ts1"``:
        it is handed to a new member at every step; ``"mean"``: no sampling, the mean over members)
        and ``uncertainty_penalty`` (0.0, lambda of the score mean - lambda * std over the particles'
        returns). Planning costs about ``n_particles`` times the deterministic model's.
    :param num_threads: Torch threads while DVPMC learns and predicts (restored after each call);
        ``None`` leaves torch's setting. One thread is the default because planning runs many small
        matrix products, which lose badly to thread contention when another process shares the cores.
    :param policy_kwargs: The policy's network settings (``dynamics_net_arch``, ``value_net_arch``,
        ``value_layer_norm``, ``value_normalize_input``, ``reward_net_arch``, ``termination_net_arch``, ``prior_net_arch``,
        ``prior_noise_std``, ``activation_fn``, ``batch_norm``, ``compile_models``, ``optimizer_class``, ``optimizer_kwargs``);
        DVPMC's own settings given there too raise a ``ValueError`` naming both places.
    :param stats_window_size: Window size for the rollout logging.
    :param tensorboard_log: The log location for TensorBoard (if None, no logging).
    :param verbose: Verbosity level: 0 none, 1 info, 2 debug.
    :param seed: Seed for the pseudo random generators (also seeds deterministic planning).
    :param device: Device (cpu, cuda, ...) on which the code should be run.
    :param _init_setup_model: Whether or not to build the networks at the creation of the instance.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "MultiInputPolicy": MultiInputPolicy}
    policy: DVPMCPolicy

    # Acting settings: read as attributes, changed with ``set_acting(...)``.
    planner = ActingSetting()
    horizon = ActingSetting()
    population_size = ActingSetting()
    n_elites = ActingSetting()
    n_iterations = ActingSetting()
    planner_kwargs = ActingSetting()

    def __init__(
        self,
        policy: str | type[DVPMCPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 1_000_000,
        learning_starts: int = 500,
        batch_size: int = 256,
        tau: float = 0.02,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 2,
        action_noise: ActionNoise | None = None,
        plan_noise_scale: float = 0.0,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        n_values: int = 1,
        value_penalty: float = 0.0,
        value_expansion: int = 0,
        value_rollout_steps: int = 0,
        value_rollout_noise: float = 0.25,
        value_improvement_samples: int = 0,
        value_improvement_noise: float = 0.25,
        value_expectile: float = 0.5,
        value_learner: str = "td",
        sac_kwargs: dict[str, Any] | None = None,
        planner: str = "cem",
        objective: str = "reward_value",
        score_lambda: float = 1.0,
        horizon: int = 10,
        population_size: int = 256,
        n_elites: int = 25,
        n_iterations: int = 3,
        planner_kwargs: dict[str, Any] | None = None,
        model_train_freq: int | str = 250,
        model_gradient_steps: int = 250,
        model_batch_size: int = 256,
        model_learning_rate: float = 1e-3,
        model_loss_steps: int = 1,
        model_loss_decay: float = 0.5,
        validation_fraction: float = 0.1,
        reward_fn: TransitionFn | None = None,
        termination_fn: TransitionFn | None = None,
        learn_termination: bool = True,
        prior_fraction: float = 0.0,
        prior_objective: str = "imitation",
        dynamics_model: str = "deterministic",
        ensemble_kwargs: dict[str, Any] | None = None,
        num_threads: int | None = 1,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        # Invalid hyperparameters fail before any environment is built or any training starts.
        self._check_hyperparameters(
            objective=objective,
            score_lambda=score_lambda,
            model_train_freq=model_train_freq,
            model_gradient_steps=model_gradient_steps,
            model_batch_size=model_batch_size,
            model_loss_steps=model_loss_steps,
            model_loss_decay=model_loss_decay,
            dynamics_model=dynamics_model,
            validation_fraction=validation_fraction,
            gamma=gamma,
            tau=tau,
            prior_fraction=prior_fraction,
            prior_objective=prior_objective,
            n_steps=n_steps,
            n_values=n_values,
            value_penalty=value_penalty,
            value_expansion=value_expansion,
            value_rollout_steps=value_rollout_steps,
            value_rollout_noise=value_rollout_noise,
            value_improvement_samples=value_improvement_samples,
            value_improvement_noise=value_improvement_noise,
            value_expectile=value_expectile,
            value_learner=value_learner,
            sac_kwargs=sac_kwargs,
            plan_noise_scale=plan_noise_scale,
            value_layer_norm=(policy_kwargs or {}).get("value_layer_norm", False),
            value_normalize_input=(policy_kwargs or {}).get("value_normalize_input"),
        )
        acting = dict(
            planner=planner,
            horizon=horizon,
            population_size=population_size,
            n_elites=n_elites,
            n_iterations=n_iterations,
            planner_kwargs=dict(planner_kwargs or {}),
        )
        check_plan_noise(plan_noise_scale, dvpmc_planner_settings(acting))  # fails here, before any env is built
        try:
            ensemble_settings = check_ensemble_settings(dynamics_model, ensemble_kwargs)
        except ValueError as error:
            raise ValueError(f"Invalid DVPMC hyperparameter: {error}") from error
        own = dict(
            acting,
            gamma=gamma,
            objective=objective,
            score_lambda=score_lambda,
            model_learning_rate=model_learning_rate,
            reward_fn=reward_fn,
            termination_fn=termination_fn,
            learn_termination=learn_termination,
            prior_fraction=prior_fraction,
            prior_objective=prior_objective,
            dynamics_model=dynamics_model,
            ensemble_kwargs=ensemble_kwargs,
            n_values=n_values,
            value_penalty=value_penalty,
            value_learner=value_learner,
            actor_critic_kwargs=(sac_kwargs or {}).get("policy_kwargs"),
            planner_seed=seed,
        )
        check_not_in_policy_kwargs("DVPMC", own, policy_kwargs)
        check_num_threads("DVPMC", num_threads)
        layer_norm = (policy_kwargs or {}).get("value_layer_norm", False)
        if not isinstance(layer_norm, (bool, np.bool_)):
            raise ValueError(f"Invalid DVPMC hyperparameter: policy_kwargs value_layer_norm={layer_norm!r}; use True or False")
        normalize_input = (policy_kwargs or {}).get("value_normalize_input")
        if normalize_input is not None and not isinstance(normalize_input, (bool, np.bool_)):
            raise ValueError(
                f"Invalid DVPMC hyperparameter: policy_kwargs value_normalize_input={normalize_input!r}; "
                "use True, False or None (on for goal-based observations only)"
            )
        if dynamics_model == "ensemble" and (policy_kwargs or {}).get("batch_norm"):
            raise ValueError(
                "Invalid DVPMC hyperparameter: policy_kwargs batch_norm=True is not supported with dynamics_model='ensemble'"
            )
        # Unsupported spaces fail with DVPMC's message, before SB3's own checks. Not when loading
        # (``_init_setup_model=False``): the saved spaces were checked when the model was built, and
        # SB3's ``load`` checks the new env against them (the buffer class only arrives afterwards).
        if env is not None and _init_setup_model:
            env = maybe_make_env(env, verbose)
            self._check_spaces(env.observation_space, env.action_space, replay_buffer_class)
            check_n_step_buffer(n_steps, gamma, env.observation_space, replay_buffer_class, replay_buffer_kwargs)
            if is_goal_based(env.observation_space, replay_buffer_class):
                check_goal_env(env)
                settings = dict(
                    value_expansion=value_expansion,
                    value_rollout_steps=value_rollout_steps,
                    value_improvement_samples=value_improvement_samples,
                )
                for name in _MODEL_VALUE_TARGETS:
                    if settings[name]:
                        raise ValueError(
                            f"DVPMC's {name} is supported for Box observations only, not on goal-based "
                            "tasks (HerReplayBuffer relabels goals that an imagined rollout would not)."
                        )
                if reward_fn is not None:
                    raise ValueError(
                        "DVPMC on a goal-based task takes its rewards from the env's compute_reward; "
                        "reward_fn is supported for Box observations only."
                    )
                if value_learner == "sac":
                    raise ValueError(
                        "DVPMC's value_learner='sac' is supported for Box observations only, not on goal-based tasks "
                        "(use value_learner='td', whose value V(s, g) learns from HerReplayBuffer's relabelled goals)."
                    )
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size,
            learning_starts,
            batch_size,
            tau,
            gamma,
            train_freq,
            gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            supported_action_spaces=None,  # checked above, with a ValueError that says what is supported
            support_multi_env=True,
        )
        self._acting = acting
        self.num_threads = num_threads
        self.objective = objective
        self.score_lambda = float(score_lambda)
        self.model_train_freq = model_train_freq
        self.model_gradient_steps = model_gradient_steps
        self.model_batch_size = model_batch_size
        self.model_learning_rate = model_learning_rate
        self.model_loss_steps = int(model_loss_steps)
        self.model_loss_decay = float(model_loss_decay)
        self.validation_fraction = validation_fraction
        self.reward_fn = reward_fn
        self.termination_fn = termination_fn
        self.learn_termination = learn_termination
        self.prior_fraction = prior_fraction
        self.prior_objective = prior_objective
        self.dynamics_model = dynamics_model
        self.ensemble_kwargs = ensemble_settings or None
        self.n_values = int(n_values)
        self.value_penalty = float(value_penalty)
        self.value_expansion = int(value_expansion)
        self.value_rollout_steps = int(value_rollout_steps)
        self.value_rollout_noise = float(value_rollout_noise)
        self.value_improvement_samples = int(value_improvement_samples)
        self.value_improvement_noise = float(value_improvement_noise)
        self.plan_noise_scale = float(plan_noise_scale)
        self.value_expectile = float(value_expectile)
        self.value_learner = value_learner
        self.sac_kwargs = dict(sac_kwargs or {})
        #: The SB3 SAC that trains the policy's actor-critic (``value_learner="sac"``), rebuilt at load.
        self._sac: SAC | None = None

        self._last_model_fit_step = -1
        self._episodes_since_model_fit = 0
        self._n_model_fits = 0
        self._n_skipped_updates = 0
        self._planning_time = 0.0
        self._planning_calls = 0
        self._plan_noise_std_sum = 0.0  # the mean training noise std of plan_noise_scale, for the logger
        #: The planner memory of the training envs (SB3's ``state`` of the rollout's ``predict`` calls).
        self._planner_state: PlannerState | None = None

        if _init_setup_model:
            self._setup_model()

    @staticmethod
    def _check_hyperparameters(**params: Any) -> None:
        def bad(name: str, requirement: str) -> ValueError:
            return ValueError(f"Invalid DVPMC hyperparameter {name}={params[name]!r}: {requirement}")

        def is_int(value: Any) -> bool:
            return isinstance(value, (int, np.integer)) and not isinstance(value, bool)

        if params["objective"] not in OBJECTIVES:
            raise bad("objective", f"supported objectives are {list(OBJECTIVES)}")
        try:
            check_score_lambda(params["score_lambda"], params["objective"])
        except ValueError as error:
            raise ValueError(f"Invalid DVPMC hyperparameter {error}") from error
        for name in ("model_gradient_steps", "model_batch_size"):
            if not is_int(params[name]) or params[name] < 1:
                raise bad(name, "it must be an integer >= 1")
        freq = params["model_train_freq"]
        if not (freq == "episode" or (is_int(freq) and freq >= 1)):
            raise bad("model_train_freq", "it must be an integer >= 1 (env steps) or 'episode'")
        check_model_loss_settings(params["model_loss_steps"], params["model_loss_decay"], params["dynamics_model"])
        if not 0.0 <= params["validation_fraction"] < 1.0:
            raise bad("validation_fraction", "it must be in [0, 1)")
        if not 0.0 <= params["gamma"] <= 1.0:
            raise bad("gamma", "it must be in [0, 1]")
        if not 0.0 < params["tau"] <= 1.0:
            raise bad("tau", "it must be in (0, 1]")
        if not (isinstance(params["prior_fraction"], (int, float)) and 0.0 <= params["prior_fraction"] < 1.0):
            raise bad("prior_fraction", "it must be in [0, 1) (0 disables the policy prior)")
        if params["prior_objective"] not in PRIOR_OBJECTIVES:
            raise bad("prior_objective", f"supported objectives are {list(PRIOR_OBJECTIVES)}")
        if not is_int(params["n_steps"]) or params["n_steps"] < 1:
            raise bad("n_steps", "it must be an integer >= 1 (1: TD(0) targets)")
        # Each imagines steps through the models whose predicted rewards end with the value.
        for name, off in _MODEL_VALUE_TARGETS.items():
            if not is_int(params[name]) or params[name] < 0:
                raise bad(name, f"it must be an integer >= 0 (0: {off})")
            if params[name] > 0 and params["objective"] != "reward_value":
                raise bad(
                    name,
                    f"it adds predicted rewards to the value: it needs objective='reward_value', not {params['objective']!r}",
                )
        if params["value_expansion"] > 0 and params["prior_fraction"] == 0:
            raise bad("value_expansion", "it needs the policy prior, whose actions it imagines: set prior_fraction > 0")
        for name in ("value_rollout_noise", "value_improvement_noise"):
            if not is_finite_number(params[name]) or params[name] < 0:
                raise bad(name, "it must be a finite number >= 0")
        if not is_finite_number(params["plan_noise_scale"]) or params["plan_noise_scale"] < 0:
            raise bad("plan_noise_scale", "it must be a finite number >= 0 (0: no noise from the planner's spread)")
        if not is_finite_number(params["value_expectile"]) or not 0.0 < params["value_expectile"] < 1.0:
            raise bad("value_expectile", "it must be a number in (0, 1) (0.5: the mean squared error)")
        if params["value_expectile"] != 0.5 and params["objective"] == "reward":
            raise bad("value_expectile", "objective='reward' learns no value: use objective='reward_value' or 'value'")
        try:
            check_value_ensemble(params["n_values"], params["value_penalty"])
        except ValueError as error:
            raise ValueError(f"Invalid DVPMC hyperparameter {error}") from error
        if params["value_learner"] not in VALUE_LEARNERS:
            raise bad("value_learner", f"supported value learners are {list(VALUE_LEARNERS)}")
        sac_kwargs = params["sac_kwargs"]
        if params["value_learner"] == "sac":
            if params["objective"] == "reward":
                raise bad("value_learner", "objective='reward' scores without a value: use 'reward_value' or 'value'")
            # Settings of the TD value model, which the actor-critic replaces.
            td_only = dict(
                n_values=1,
                value_penalty=0.0,
                value_expansion=0,
                value_rollout_steps=0,
                value_improvement_samples=0,
                value_expectile=0.5,
                value_layer_norm=False,
                value_normalize_input=None,
            )
            for name, default in td_only.items():
                if params[name] != default:
                    raise ValueError(
                        f"Invalid DVPMC hyperparameter {name}={params[name]!r}: it shapes the TD-learned value "
                        f"model of value_learner='td', not the actor-critic of value_learner='sac'"
                    )
            if sac_kwargs is not None:
                if not isinstance(sac_kwargs, dict):
                    raise bad("sac_kwargs", f"it must be a dict with keys among {list(SAC_KEYS)}")
                unknown = sorted(set(sac_kwargs) - set(SAC_KEYS))
                if unknown:
                    raise bad("sac_kwargs", f"unknown keys {unknown}; supported keys are {list(SAC_KEYS)}")
        elif sac_kwargs is not None:
            raise bad("sac_kwargs", "it configures the actor-critic of value_learner='sac' only")
        if params["prior_objective"] == "actor" and params["value_learner"] != "sac":
            raise bad("prior_objective", "the proposals come from the actor of value_learner='sac': set it")

    @staticmethod
    def _check_spaces(observation_space: spaces.Space, action_space: spaces.Space, replay_buffer_class: Any) -> None:
        if not isinstance(action_space, spaces.Box):
            raise ValueError(
                f"DVPMC does not support the action space {action_space} ({type(action_space).__name__}): "
                "only continuous gymnasium.spaces.Box action spaces are supported."
            )
        if isinstance(observation_space, spaces.Dict):
            if is_goal_based(observation_space, replay_buffer_class):
                check_goal_spaces(observation_space)
                return
            raise ValueError(
                f"DVPMC does not support the Dict observation space {observation_space} without HerReplayBuffer: "
                "supported are flat Box observations, and goal-based Dict observations (keys observation, "
                "achieved_goal, desired_goal) with replay_buffer_class=HerReplayBuffer."
            )
        if not isinstance(observation_space, spaces.Box):
            raise ValueError(
                f"DVPMC does not support the observation space {observation_space} ({type(observation_space).__name__}): "
                "only flat gymnasium.spaces.Box observations are supported."
            )
        if is_image_space(observation_space, check_channels=False) or len(observation_space.shape) != 1:
            raise ValueError(
                f"DVPMC does not support image or multi-dimensional observations {observation_space}: "
                "only flat (1-D) Box observations are supported."
            )

    def _setup_model(self) -> None:
        # The policy gets DVPMC's settings from here, next to the user's network settings; the
        # user's policy_kwargs stay as given (they are saved as such).
        user_kwargs = self.policy_kwargs
        self.policy_kwargs = dict(
            user_kwargs,
            gamma=self.gamma,
            objective=self.objective,
            score_lambda=self.score_lambda,
            planner=dvpmc_planner_settings(self._acting),
            model_learning_rate=self.model_learning_rate,
            reward_fn=self.reward_fn,
            termination_fn=self.termination_fn,
            learn_termination=self.learn_termination,
            prior_fraction=self.prior_fraction,
            prior_objective=self.prior_objective,
            dynamics_model=self.dynamics_model,
            ensemble_kwargs=self.ensemble_kwargs,
            n_values=self.n_values,
            value_penalty=self.value_penalty,
            value_learner=self.value_learner,
            actor_critic_kwargs=self.sac_kwargs.get("policy_kwargs"),
            planner_seed=0 if self.seed is None else int(self.seed),
        )
        try:
            super()._setup_model()
        finally:
            self.policy_kwargs = user_kwargs
        self._attach_goal_reward()
        if self.value_learner == "sac":
            self._sac = self._make_sac()

    def _make_sac(self) -> SAC:
        """An SB3 SAC that trains the policy's actor-critic on DVPMC's replay buffer (its own
        ``train``), with ``sac_kwargs``, DVPMC's batch size and discount."""
        actor_critic = self.policy.actor_critic
        assert actor_critic is not None
        settings = {key: value for key, value in self.sac_kwargs.items() if key != "policy_kwargs"}
        if settings.get("target_entropy", "auto") == "auto":
            # SAC's own "auto" (-dim of the action space), which it would read from an env it has not got.
            settings["target_entropy"] = -float(np.prod(self.action_space.shape))  # type: ignore[arg-type]
        sac = SAC(
            "MlpPolicy",
            None,  # type: ignore[arg-type]
            buffer_size=1,  # it samples DVPMC's buffer
            batch_size=self.batch_size,
            gamma=self.gamma,
            policy_kwargs=self.sac_kwargs.get("policy_kwargs"),
            device=self.device,
            _init_setup_model=False,
            **settings,
        )
        sac.observation_space, sac.action_space, sac.n_envs = actor_critic.observation_space, self.action_space, self.n_envs
        sac._setup_model()
        # Train the policy's networks, not those SAC just built, and its saved entropy coefficient.
        sac.policy = actor_critic
        sac._create_aliases()
        sac.batch_norm_stats = get_parameters_by_name(sac.critic, ["running_"])
        sac.batch_norm_stats_target = get_parameters_by_name(sac.critic_target, ["running_"])
        if sac.ent_coef_optimizer is not None:
            assert sac.log_ent_coef is not None
            with th.no_grad():
                self.policy.log_ent_coef.copy_(sac.log_ent_coef)
            sac.log_ent_coef = self.policy.log_ent_coef
            sac.ent_coef_optimizer = th.optim.Adam([sac.log_ent_coef], lr=sac.lr_schedule(1))
        return sac

    def _apply_acting(self, acting: dict[str, Any]) -> None:
        settings = dvpmc_planner_settings(acting)
        check_plan_noise(self.plan_noise_scale, settings)
        self.policy.set_planner(settings)
        self._planner_state = None  # the training memory was made for the old settings

    def _attach_goal_reward(self) -> None:
        # The planner's rewards of imagined goals come from the env, which is never saved with the model.
        if self.policy.goal_based and self.env is not None:
            self.policy.goal_reward = GoalReward(
                self.env, self._vec_normalize_env, self.policy.goal_obs_dim, self.policy.goal_dim
            )

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        super().set_env(env, force_reset=force_reset)
        if force_reset:
            self._planner_state = None
        self._attach_goal_reward()

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        optimizers = ["policy.optimizer", "policy.model_optimizer"]
        if self.policy.prior_optimizer is not None:
            optimizers.append("policy.prior_optimizer")
        if self._sac is not None:
            optimizers += ["policy.actor_critic.actor.optimizer", "policy.actor_critic.critic.optimizer"]
            if self._sac.ent_coef_optimizer is not None:
                optimizers.append("_sac.ent_coef_optimizer")
        return ["policy", *optimizers], []

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_sac"]

    # ------------------------------------------------------------------ acting
    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.num_timesteps < learning_starts:
            return super()._sample_action(learning_starts, action_noise, n_envs)
        # Planned actions, with the training envs' own planner memory (no evaluation touches it).
        start = time.perf_counter()
        assert self._last_obs is not None
        unscaled, self._planner_state = self.policy.predict(self._last_obs, state=self._planner_state)
        self._planning_time += time.perf_counter() - start
        self._planning_calls += 1
        scaled = self.policy.scale_action(unscaled)
        if self.plan_noise_scale > 0:
            std = self.plan_noise_scale * self.policy.planned_std(self._planner_state)
            self._plan_noise_std_sum += float(std.mean())
            # NumPy's global generator, as SB3's action noise: set_random_seed seeds it.
            scaled = np.clip(scaled + std * np.random.standard_normal(std.shape), -1, 1)
        if action_noise is not None:
            scaled = np.clip(scaled + action_noise(), -1, 1)
        return self.policy.unscale_action(scaled), scaled

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: Any = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, Any]:
        if reset_num_timesteps or self._last_obs is None:
            self._planner_state = None  # SB3 resets the envs: every episode starts afresh
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        # Non-finite data would poison every model fitted on the buffer: refuse them at the door.
        def finite(obs: Any) -> bool:
            values = obs.values() if isinstance(obs, dict) else [obs]
            return all(np.all(np.isfinite(np.asarray(value, dtype=np.float64))) for value in values)

        if not np.all(np.isfinite(reward)):
            raise ValueError(f"The environment returned a non-finite reward {reward} at timestep {self.num_timesteps}.")
        if not finite(new_obs):
            raise ValueError(f"The environment returned a non-finite observation at timestep {self.num_timesteps}.")
        for info in infos:
            terminal = info.get("terminal_observation")
            if terminal is not None and not finite(terminal):
                raise ValueError(
                    f"The environment returned a non-finite terminal observation at timestep {self.num_timesteps}."
                )
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        if np.any(dones):
            self._episodes_since_model_fit += int(np.sum(dones))
            if self._planner_state is not None:
                memory = self.policy.memory_from_state(self._planner_state, len(dones))
                assert memory is not None
                self._planner_state = self.policy.memory_to_state(self.policy.planner.forget(memory, th.as_tensor(dones)))

    # ---------------------------------------------------------------- learning
    def _model_fit_due(self) -> bool:
        if self._last_model_fit_step < 0:
            return True
        if self.model_train_freq == "episode":
            return self._episodes_since_model_fit > 0
        assert isinstance(self.model_train_freq, int)
        return self.num_timesteps - self._last_model_fit_step >= self.model_train_freq

    def fit_models(self) -> dict[str, float]:
        """
        Fit the predictive model (and the reward and termination models) on the stored transitions
        (Algorithm 1 lines 18-19), with a held-out validation split.

        :return: The logged losses.
        """
        assert self.replay_buffer is not None
        policy = self.policy
        data = policy.frame.dataset(self.replay_buffer, self._vec_normalize_env)
        n_total = len(data["obs"])
        if n_total == 0:
            return {}
        train_idx, _ = validation_split(n_total, self.validation_fraction)
        for value_model in (policy.value, policy.value_target):
            if value_model.obs_normalizer is not None:
                value_model.obs_normalizer.set_from_data(data["obs"][train_idx])
        policy.set_training_mode(True)
        logs = fit_transition_models(
            policy.dynamics,
            policy.reward_model,
            policy.model_optimizer,
            data,
            gradient_steps=self.model_gradient_steps,
            batch_size=self.model_batch_size,
            validation_fraction=self.validation_fraction,
            termination_model=policy.termination_model,
            on_skip=lambda: self._skip_update("model fitting"),
            loss_steps=self.model_loss_steps,
            loss_decay=self.model_loss_decay,
        )
        policy.set_training_mode(False)
        if policy.termination_model is not None and logs["model/n_terminal"] > 0:
            policy.termination_seen.fill_(True)  # the classifier is trusted once it saw a termination
        if policy.prior is not None and policy.prior_objective == "value":
            # Through the freshly fitted models and the current value, from all stored states.
            assert policy.prior_optimizer is not None
            logs["model/prior_loss"] = fit_prior_through_model(
                policy.prior,
                policy.prior_optimizer,
                data["obs"][train_idx],
                policy.make_rollout(),
                policy.prior_horizon,
                self.model_gradient_steps,
                self.model_batch_size,
            )
            policy.prior_fitted.fill_(True)
        elif policy.prior is not None:
            assert policy.prior_optimizer is not None
            planned = self._planned_transitions(n_total)
            if len(planned) > 0:
                logs["model/prior_loss"] = fit_prior(
                    policy.prior,
                    policy.prior_optimizer,
                    data["obs"][planned],
                    data["actions"][planned],
                    self.model_gradient_steps,
                    self.model_batch_size,
                )
                policy.prior_fitted.fill_(True)
        self._last_model_fit_step = self.num_timesteps
        self._episodes_since_model_fit = 0
        self._n_model_fits += 1
        for key, value in logs.items():
            self.logger.record(key, value)
        self.logger.record("model/n_fits", self._n_model_fits)
        self.logger.record("model/n_transitions", n_total)
        return logs

    def _planned_transitions(self, n_total: int) -> np.ndarray:
        """
        Indices (in :func:`buffer_transitions` order) of the transitions whose action the planner
        chose: all once the buffer has wrapped, otherwise those collected from ``learning_starts`` on
        (the earlier ones are SB3's uniform random warm-up actions, which the prior must not imitate).
        """
        assert self.replay_buffer is not None
        if self.replay_buffer.full:
            return np.arange(n_total)
        first_position = -(-self.learning_starts // self.n_envs)  # ceil: one position holds n_envs transitions
        return np.arange(first_position * self.n_envs, n_total)

    def _bootstrap(self, next_obs: th.Tensor) -> th.Tensor:
        """The value a TD target bootstraps with at ``next_obs``: :math:`V_{target}(s')`, or with
        ``value_expansion`` H > 0 and a fitted prior the score of the prior's H imagined steps from it."""
        policy = self.policy
        if self.value_expansion == 0 or not bool(policy.prior_fitted):
            return policy.value_target(next_obs)
        prior = policy.prior
        assert prior is not None
        rollout = policy.make_rollout(value_fn=policy.value_target)
        imagined = rollout(next_obs, policy=lambda step, state: prior(state), horizon=self.value_expansion, particles=False)
        assert imagined.scores is not None
        return imagined.scores[:, 0]

    def _imagined_value_loss(self, batch_size: int) -> th.Tensor:
        """The value loss on ``value_rollout_steps`` imagined steps from about ``batch_size / steps``
        stored states (see ``value_rollout_steps``): the survival-weighted TD(0) error of every head,
        squared (with ``value_expectile``, asymmetrically)."""
        assert self.replay_buffer is not None
        policy, steps = self.policy, self.value_rollout_steps
        batch_size = -(-batch_size // steps)  # ceil: about batch_size imagined transitions in all
        obs_np, actions_np, valid_np = sample_action_sequences(self.replay_buffer, batch_size, steps, self._vec_normalize_env)
        obs, actions = th.as_tensor(obs_np, device=self.device), th.as_tensor(actions_np, device=self.device)
        valid = th.as_tensor(valid_np, device=self.device, dtype=th.float32)
        with th.no_grad():
            actions = (actions + self.value_rollout_noise * th.randn_like(actions)).clamp(-1.0, 1.0)
            rollout = policy.make_rollout(value_fn=policy.value_target)
            imagined = rollout(obs, actions=actions.unsqueeze(1), score=False, particles=False, keep_states=True)
            assert imagined.states is not None and rollout.reward_fn is not None
            states = imagined.states[:, 0]  # (batch, steps + 1, obs_dim)
            # All imagined transitions of all starts in one call of each model.
            here, after = states[:, :-1].reshape(batch_size * steps, -1), states[:, 1:].reshape(batch_size * steps, -1)
            flat_actions = actions.reshape(batch_size * steps, -1)
            rewards = rollout.reward_fn(here, flat_actions, after).reshape(batch_size, steps)
            ends = th.zeros_like(rewards)
            if rollout.termination_fn is not None:
                ends = rollout.termination_fn(here, flat_actions, after).float().clamp(0.0, 1.0).reshape(batch_size, steps)
            target = rewards + self.gamma * (1.0 - ends) * policy.value_target(after).reshape(batch_size, steps)
            # The probability of being alive at step t: the product of (1 - p) over the steps before it.
            alive = th.cumprod(th.cat([th.ones_like(ends[:, :1]), 1.0 - ends[:, :-1]], dim=1), dim=1)
            weights = (valid * alive).flatten()
        return expectile_loss(policy.value.heads(here), target.flatten(), self.value_expectile, weights)

    def _improvement(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The one-step improvement over the stored actions that the models find (see
        ``value_improvement_samples``): :math:`\\max(0, \\max_k \\hat q(s, a_k) - \\hat q(s, a))`, ``(batch,)``."""
        policy, n_samples = self.policy, self.value_improvement_samples
        stored = actions.unsqueeze(1)  # (batch, 1, action_dim)
        noise = self.value_improvement_noise * th.randn(actions.shape[0], n_samples, actions.shape[1], device=actions.device)
        # Candidate 0 is the stored action; one step each, all rows in one imagined rollout.
        candidates = th.cat([stored, (stored + noise).clamp(-1.0, 1.0)], dim=1).unsqueeze(2)
        rollout = policy.make_rollout(value_fn=policy.value_target)
        q = rollout(obs, actions=candidates, particles=False).scores
        assert q is not None
        return (q[:, 1:].max(dim=1).values - q[:, 0]).clamp(min=0.0)

    def _skip_update(self, what: str) -> None:
        self._n_skipped_updates += 1
        if self._n_skipped_updates == 1:
            warnings.warn(f"DVPMC skipped a {what} update with a non-finite loss; see train/n_skipped_updates in the logs.")
        self.logger.record("train/n_skipped_updates", self._n_skipped_updates)

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """
        Fit the models when due, then ``gradient_steps`` TD(0) updates of the value model
        (Algorithm 1 lines 15-16): the target is :math:`r + \\gamma (1 - d) V_{target}(s')`
        with :math:`d` the ``terminated`` flag only, so time-limit truncations bootstrap. With n-step
        returns (``n_steps > 1``) :math:`r` is the discounted sum and :math:`\\gamma` the buffer's
        per-sample :math:`\\gamma^k`; with ``value_expansion`` the bootstrap goes through the
        models (:meth:`_bootstrap`); with ``value_improvement_samples`` the target adds the models'
        one-step improvement over the stored action (:meth:`_improvement`); with
        ``value_rollout_steps`` each update adds the loss on imagined transitions
        (:meth:`_imagined_value_loss`); ``value_expectile`` other than 0.5 makes both losses the
        asymmetric expectile loss instead of the mean squared error.
        """
        assert self.replay_buffer is not None
        if self._model_fit_due():
            self.fit_models()
        if self._planning_calls:
            self.logger.record("time/planning_ms", 1000.0 * self._planning_time / self._planning_calls)
            if self.plan_noise_scale > 0:
                self.logger.record("train/plan_noise_std", self._plan_noise_std_sum / self._planning_calls)
        if self.objective == "reward":
            return  # no value in the score: nothing to learn by TD
        if self._sac is not None:
            # SB3's SAC updates on DVPMC's buffer, at DVPMC's progress (its learning-rate schedule).
            sac = self._sac
            sac.replay_buffer, sac._vec_normalize_env = self.replay_buffer, self._vec_normalize_env
            sac._current_progress_remaining = self._current_progress_remaining
            sac.set_logger(self.logger)
            sac.train(gradient_steps, batch_size)
            if self.prior_fraction > 0 and self.prior_objective == "actor":
                self.policy.prior_fitted.fill_(True)
            self._n_updates += gradient_steps
            self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
            return
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        value, value_target = self.policy.value, self.policy.value_target
        losses: list[float] = []
        imagined_losses: list[float] = []
        spreads: list[float] = []
        gains: list[float] = []
        for _ in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            if isinstance(data.observations, dict):  # goal-based: relabelled by HerReplayBuffer
                obs, next_obs = flatten_goal_obs(data.observations), flatten_goal_obs(data.next_observations)
            else:
                obs, next_obs = data.observations.float(), data.next_observations.float()
            # NStepReplayBuffer's discounts are gamma**k, with k the real steps summed into the reward.
            discounts = self.gamma if data.discounts is None else data.discounts.flatten()
            with th.no_grad():
                # With several heads, value_target is their lower confidence bound: every head
                # regresses on the same pessimistic target.
                target = data.rewards.flatten() + (1.0 - data.dones.flatten()) * discounts * self._bootstrap(next_obs)
                if self.value_improvement_samples:
                    gain = self._improvement(obs, data.actions.float())
                    target = target + gain
                    gains.append(gain.mean().item())
            heads = value.heads(obs)
            loss = expectile_loss(heads, target, self.value_expectile)
            imagined_loss = self._imagined_value_loss(batch_size) if self.value_rollout_steps else None
            total = loss if imagined_loss is None else loss + imagined_loss
            if not th.isfinite(total):
                self._skip_update("value")
                continue
            self.policy.optimizer.zero_grad()
            total.backward()
            self.policy.optimizer.step()
            polyak_update(value.parameters(), value_target.parameters(), self.tau)
            losses.append(loss.item())
            if imagined_loss is not None:
                imagined_losses.append(imagined_loss.item())
            if value.n_heads > 1:
                spreads.append(heads.detach().std(dim=0, correction=0).mean().item())
        self.policy.set_training_mode(False)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if losses:
            self.logger.record("train/value_loss", float(np.mean(losses)))
        if imagined_losses:
            self.logger.record("train/imagined_value_loss", float(np.mean(imagined_losses)))
        if spreads:
            self.logger.record("train/value_head_std", float(np.mean(spreads)))
        if gains:
            self.logger.record("train/value_improvement", float(np.mean(gains)))

    def learn(
        self: SelfDVPMC,
        total_timesteps: int,
        callback: Any = None,
        log_interval: int = 4,
        tb_log_name: str = "DVPMC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDVPMC:
        with torch_threads(self.num_threads):
            return super().learn(
                total_timesteps=total_timesteps,
                callback=callback,
                log_interval=log_interval,
                tb_log_name=tb_log_name,
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
            )

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: PlannerState | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, PlannerState]:
        """
        Plan an action (see :meth:`~sb3_dvpmc.dvpmc.policies.DVPMCPolicy.predict`): pass the returned
        planner memory back as ``state`` with the next call; ``state=None`` is a fresh env.
        """
        with torch_threads(self.num_threads):
            return self.policy.predict(observation, state, episode_start, deterministic)

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """Save the model (see SB3's ``save``); refuses to write a file whose weights are not finite."""
        check_finite_weights(self.policy)
        super().save(path, exclude=exclude, include=include)
