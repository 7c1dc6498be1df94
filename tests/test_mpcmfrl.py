"""
Fast tests of MPCMFRL (Hong, Pajarinen & Peters, "Model-based Lookahead Reinforcement Learning", 2019): soft-greedy
selection (Eq. 7), trajectory scoring (Eq. 6), lookahead with a known model, learning, saving,
vec envs and VecNormalize, the dataset, model fitting, acting options, logging and bad input.
"""

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from sb3_contrib import TRPO
from stable_baselines3 import A2C, PPO, SAC
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import Logger, configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_dvpmc import DVPMC, MPCMFRL
from sb3_dvpmc.mpcmfrl.policies import MPCMFRLPolicy

from .helpers import (
    ToyEnv,
    check_actions,
    read_progress,
    record_inference_mode,
    sample_observations,
    state_dicts_equal,
    tiny_mpcmfrl_kwargs,
)
from .lq_env import LQEnv


def top_elite_mean(first_actions: np.ndarray, scores: np.ndarray, n_elites: int) -> np.ndarray:
    """Reference Eq. 7 in numpy: per env, the mean first action of the ``n_elites`` best scores."""
    order = np.argsort(-scores, axis=1)[:, :n_elites]
    return np.stack([first_actions[env, order[env]].mean(axis=0) for env in range(len(scores))])


class TransitionRecorder(gym.Wrapper):
    """Records every real transition ``(obs, clipped action, reward, next_obs, done)`` of the env it wraps."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.transitions: list[tuple[np.ndarray, np.ndarray, float, np.ndarray, bool]] = []
        self._last_obs: np.ndarray | None = None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._last_obs = np.array(obs, dtype=np.float32)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        space = self.action_space
        assert self._last_obs is not None
        clipped = np.clip(np.asarray(action, dtype=np.float32), space.low, space.high)
        self.transitions.append(
            (self._last_obs, clipped, float(reward), np.array(obs, dtype=np.float32), terminated or truncated)
        )
        self._last_obs = np.array(obs, dtype=np.float32)
        return obs, reward, terminated, truncated, info

    def arrays(self, n: int) -> dict[str, np.ndarray]:
        """The first ``n`` transitions as arrays."""
        rows = self.transitions[:n]
        return {
            "obs": np.stack([row[0] for row in rows]),
            "actions": np.stack([row[1] for row in rows]),
            "rewards": np.array([row[2] for row in rows], dtype=np.float32),
            "next_obs": np.stack([row[3] for row in rows]),
            "dones": np.array([row[4] for row in rows]),
        }


def recorded_lq_vec_env(n_envs: int = 2, episode_length: int = 10) -> DummyVecEnv:
    return make_vec_env(
        LQEnv, n_envs=n_envs, seed=0, env_kwargs={"episode_length": episode_length}, wrapper_class=TransitionRecorder
    )


class KnownModel:
    """
    Known dynamics ``s' = s + 0.5 a`` and reward ``-|s'|^2 - 0.1 |a|^2`` (for the 2-D ``ToyEnv``),
    recording every dynamics call so that the imagined trajectories can be re-scored by hand.
    """

    def __init__(self) -> None:
        self.calls: list[tuple[th.Tensor, th.Tensor, th.Tensor]] = []

    def dynamics(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        next_obs = obs + 0.5 * action
        self.calls.append((obs.clone(), action.clone(), next_obs.clone()))
        return next_obs

    @staticmethod
    def reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        return -(next_obs**2).sum(-1) - 0.1 * (action**2).sum(-1)


# ------------------------------------------------------------------------ selection (Eq. 7)


@pytest.mark.parametrize("n_elites", [1, 2, 3, 6])
def test_select_is_the_mean_first_action_of_the_top_elites(n_elites):
    rng = np.random.default_rng(0)
    n_envs, n_samples, action_dim = 3, 6, 2
    first_actions = rng.uniform(-1.0, 1.0, (n_envs, n_samples, action_dim)).astype(np.float32)
    # Distinct scores (a permutation per env): no ties.
    scores = np.stack([rng.permutation(n_samples) for _ in range(n_envs)]).astype(np.float32) - 2.5
    selected = MPCMFRLPolicy.select(th.as_tensor(first_actions), th.as_tensor(scores), n_elites).numpy()
    assert selected.shape == (n_envs, action_dim)
    np.testing.assert_allclose(selected, top_elite_mean(first_actions, scores, n_elites), atol=1e-6)
    if n_elites == 1:  # greedy selection (Eq. 4): the first action of the best trajectory
        best = scores.argmax(axis=1)
        np.testing.assert_allclose(selected, first_actions[np.arange(n_envs), best], atol=1e-7)
    if n_elites == n_samples:
        np.testing.assert_allclose(selected, first_actions.mean(axis=1), atol=1e-6)


def test_select_on_a_hand_made_set():
    # One env, one action dim: scores 0.1, 0.9, 0.5, 0.7 for first actions 0, 1, 2, 3.
    first_actions = th.tensor([[[0.0], [1.0], [2.0], [3.0]]])
    scores = th.tensor([[0.1, 0.9, 0.5, 0.7]])
    assert MPCMFRLPolicy.select(first_actions, scores, 1).tolist() == [[1.0]]
    assert MPCMFRLPolicy.select(first_actions, scores, 2).tolist() == [[2.0]]  # mean of 1 and 3
    assert MPCMFRLPolicy.select(first_actions, scores, 3).tolist() == [[2.0]]  # mean of 1, 3 and 2
    assert MPCMFRLPolicy.select(first_actions, scores, 4).tolist() == [[1.5]]


@pytest.mark.parametrize("terminal_value", [True, False])
@pytest.mark.parametrize("horizon", [1, 3])
def test_plan_scores_by_eq6_and_selects_by_eq7(horizon, terminal_value):
    """The full predict() -> plan() path with known dynamics and reward: the imagined trajectories
    are re-scored by hand (Eq. 6) and the selected action is the greedy or soft-greedy one (Eq. 7)."""
    known = KnownModel()
    gamma, n_samples, n_elites = 0.9, 32, 5
    # Wide bounds: the policy's Gaussian samples are (almost surely) not clipped, so no scores tie.
    wide = spaces.Box(-5.0, 5.0, (2,), np.float32)
    model = MPCMFRL(
        "MlpPolicy",
        ToyEnv(action_space=wide),
        seed=0,
        dynamics_fn=known.dynamics,
        reward_fn=known.reward,
        **tiny_mpcmfrl_kwargs(
            horizon=horizon, n_samples=n_samples, n_elites=n_elites, terminal_value=terminal_value, gamma=gamma
        ),
    )
    policy = model.policy
    obs = np.array([[0.5, -0.3], [-1.0, 2.0]], dtype=np.float32)
    n_envs = len(obs)
    actions = {}
    for selection in ("soft_greedy", "greedy"):
        model.set_acting(selection=selection)
        known.calls.clear()
        actions[selection], _ = model.predict(obs, deterministic=True)
        assert len(known.calls) == horizon  # one batched model call per horizon step

        # Eq. 5: trajectories start from each env's state and chain through the model.
        start = known.calls[0][0].reshape(n_envs, n_samples, -1)
        np.testing.assert_allclose(start.numpy(), np.repeat(obs[:, None], n_samples, axis=1), atol=1e-6)
        for (_, _, next_obs), (obs_next_step, _, _) in zip(known.calls[:-1], known.calls[1:], strict=True):
            assert th.equal(next_obs, obs_next_step)
        # Eq. 6: discounted predicted rewards plus the discounted value of the last state.
        returns = th.zeros(n_envs * n_samples)
        for step, (s, a, s_next) in enumerate(known.calls):
            returns += gamma**step * known.reward(s, a, s_next)
        if terminal_value:
            with th.no_grad():
                last = policy.frame.to_policy_obs(known.calls[-1][2])
                returns += gamma**horizon * policy.base_policy.predict_values(last).reshape(-1)
        scores = returns.reshape(n_envs, n_samples).numpy()
        first_actions = known.calls[0][1].reshape(n_envs, n_samples, -1).numpy()
        assert len(np.unique(scores)) == scores.size  # no ties
        expected = top_elite_mean(first_actions, scores, n_elites if selection == "soft_greedy" else 1)
        np.testing.assert_allclose(actions[selection], expected, atol=1e-5)
        # The policy's own scores agree with the hand-made ones.
        generator = th.Generator().manual_seed(policy.lookahead_seed)
        with th.no_grad():
            own_first, own_scores = policy.score(th.as_tensor(obs), generator)
        np.testing.assert_allclose(own_first.numpy(), first_actions, atol=1e-6)
        np.testing.assert_allclose(own_scores.numpy(), scores, rtol=1e-5, atol=1e-5)
    assert not np.allclose(actions["greedy"], actions["soft_greedy"])


# -------------------------------------------------------- lookahead with the true LQ model


def evaluate_from_fixed_starts(model: MPCMFRL) -> float:
    """Mean return of 10 deterministic LQ episodes from the same start states at every call."""
    env = Monitor(LQEnv())
    env.reset(seed=100)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=10, deterministic=True)
    return float(mean)


def test_lookahead_with_the_true_lq_model_beats_the_base_policy():
    model = MPCMFRL(
        "MlpPolicy",
        LQEnv(),
        base_algo="trpo",
        seed=0,
        dynamics_fn=LQEnv.torch_dynamics,
        reward_fn=LQEnv.torch_reward,
        **tiny_mpcmfrl_kwargs(horizon=5, n_samples=32, n_elites=4),
    )

    lookahead_return = evaluate_from_fixed_starts(model)
    model.set_acting(lookahead=False)
    base_return = evaluate_from_fixed_starts(model)
    # The untrained policy barely acts (cost ~160 per episode); planning with the true model and
    # policy-guided samples should at least halve the cost (it reaches ~10).
    assert base_return < 0 and lookahead_return < 0
    assert lookahead_return > 0.5 * base_return, (lookahead_return, base_return)


PLANNER_SAMPLERS = ["cem", "mppi", "icem"]


@pytest.mark.parametrize(
    "sampler, planner_kwargs",
    [
        ("cem", {"init_std": 0.5}),
        ("mppi", {"temperature": 0.1, "noise_std": 0.5, "n_iterations": 3}),
        ("icem", {}),
    ],
)
def test_planner_lookahead_with_the_true_lq_model_beats_the_base_policy(sampler, planner_kwargs):
    """The paper's MPC-CEM baseline (and MPPI, iCEM) on the true LQ model, scored by Eq. 6."""
    model = MPCMFRL(
        "MlpPolicy",
        LQEnv(),
        base_algo="trpo",
        seed=0,
        sampler=sampler,
        planner_kwargs=planner_kwargs,
        dynamics_fn=LQEnv.torch_dynamics,
        reward_fn=LQEnv.torch_reward,
        **tiny_mpcmfrl_kwargs(horizon=5, n_samples=32, n_elites=4),
    )

    planner_return = evaluate_from_fixed_starts(model)
    model.set_acting(sampler="uniform", planner_kwargs={})
    uniform_return = evaluate_from_fixed_starts(model)
    model.set_acting(lookahead=False)
    base_return = evaluate_from_fixed_starts(model)
    assert base_return < 0 and planner_return < 0
    # As the policy-guided lookahead (see above): at least half the cost of the untrained policy,
    # and optimising the sequences does no worse than the same number of uniform samples.
    assert planner_return > 0.5 * base_return, (planner_return, base_return)
    assert planner_return >= uniform_return, (planner_return, uniform_return)


@pytest.mark.parametrize(
    "sampler, planner_kwargs",
    [
        ("cem", {"init_std": 0.5, "n_iterations": 5, "smoothing": 0.0}),
        ("mppi", {"temperature": 0.01, "noise_std": 0.5, "n_iterations": 5}),
        ("icem", {"n_iterations": 5}),
    ],
)
def test_planner_samplers_stay_within_asymmetric_bounds_and_are_deterministic(sampler, planner_kwargs):
    action_space = spaces.Box(np.array([-2.0, 0.5], np.float32), np.array([-1.0, 3.0], np.float32))
    dynamics = RecordingDynamics()
    target = np.array([-1.2, 2.5], np.float32)  # the best action, inside the bounds
    width = th.as_tensor(action_space.high - action_space.low)
    model = MPCMFRL(
        "MlpPolicy",
        ToyEnv(action_space=action_space),
        seed=0,
        sampler=sampler,
        planner_kwargs=planner_kwargs,
        terminal_value=False,
        dynamics_fn=dynamics,
        # Distance in units of the bounds' width: every action dimension matters alike.
        reward_fn=lambda obs, action, next_obs: -(((action - th.as_tensor(target)) / width) ** 2).sum(-1),
        **tiny_mpcmfrl_kwargs(horizon=3, n_samples=128, n_elites=16),
    )
    obs = np.array([[0.0, 1.0], [3.0, -2.0]], dtype=np.float32)
    actions, _ = model.predict(obs, deterministic=True)
    check_actions(actions, action_space, (2, 2))
    # One batched model call per horizon step and iteration, all sequences of all envs at once.
    assert len(dynamics.actions) == 3 * 5
    sampled = th.cat(dynamics.actions).numpy()
    assert np.all(sampled >= action_space.low - 1e-6) and np.all(sampled <= action_space.high + 1e-6)
    # The planner optimises Eq. 6: the executed action approaches the best one.
    np.testing.assert_allclose((actions - target) / width.numpy(), np.zeros((2, 2)), atol=0.1)
    # Deterministic: the same observation gives the same action at every call (no warm start).
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], actions)
    single = model.predict(obs[1], deterministic=True)[0]
    check_actions(single, action_space, (2,))
    np.testing.assert_array_equal(model.predict(obs[1], deterministic=True)[0], single)


@pytest.mark.parametrize("sampler", PLANNER_SAMPLERS)
def test_policy_proposals_let_the_planner_refine_the_policys_lookahead(sampler):
    """A planner that barely moves from the centre of the bounds (one narrow iteration) reaches a far
    optimum only through the policy's trajectories, and the policy here acts at that optimum."""
    target = np.array([0.8, -0.8], np.float32)
    narrow = {
        "cem": {"n_iterations": 1, "init_std": 0.05, "smoothing": 0.0},
        "mppi": {"n_iterations": 1, "noise_std": 0.05, "temperature": 0.01},
        "icem": {"n_iterations": 1, "init_std": 0.05, "smoothing": 0.0},
    }[sampler]
    model = MPCMFRL(
        "MlpPolicy",
        ToyEnv(),
        seed=0,
        sampler=sampler,
        planner_kwargs=narrow,
        terminal_value=False,
        dynamics_fn=RecordingDynamics(),
        reward_fn=lambda obs, action, next_obs: -((action - th.as_tensor(target)) ** 2).sum(-1),
        **tiny_mpcmfrl_kwargs(horizon=2, n_samples=32, n_elites=4),
    )
    with th.no_grad():  # a base policy whose Gaussian sits at the optimum
        model.base.policy.action_net.weight.zero_()
        model.base.policy.action_net.bias.copy_(th.as_tensor(target))
        model.base.policy.log_std.fill_(-4.0)
    obs = np.zeros((2, 2), np.float32)
    alone = model.predict(obs, deterministic=True)[0]
    assert np.abs(alone - target).max() > 0.5  # the planner alone stays near the centre
    model.set_acting(policy_proposals=16)
    refined = model.predict(obs, deterministic=True)[0]
    np.testing.assert_allclose(refined, np.tile(target, (2, 1)), atol=0.1)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], refined)  # still deterministic


def test_an_agent_saved_before_policy_proposals_existed_loads_with_none(trained_lq, tmp_path):
    old = copy.copy(trained_lq)
    old._acting = {k: v for k, v in trained_lq._acting.items() if k != "policy_proposals"}
    old.save(tmp_path / "old.zip")
    loaded = MPCMFRL.load(tmp_path / "old.zip")
    assert loaded.acting_settings()["policy_proposals"] == 0
    loaded.set_acting(sampler="cem", policy_proposals=3)
    assert loaded.policy_proposals == 3


def test_score_sequences_is_eq6_on_the_same_path_as_score():
    known = KnownModel()
    model = MPCMFRL(
        "MlpPolicy",
        ToyEnv(action_space=spaces.Box(-5.0, 5.0, (2,), np.float32)),
        seed=0,
        dynamics_fn=known.dynamics,
        reward_fn=known.reward,
        **tiny_mpcmfrl_kwargs(horizon=3, n_samples=8, n_elites=2, gamma=0.9),
    )
    policy = model.policy
    obs = th.tensor([[0.5, -0.3], [-1.0, 2.0]])
    with th.no_grad():
        _, scores = policy.score(obs, th.Generator().manual_seed(0))
    # The policy's sampled actions, as sequences (n_envs, n_samples, horizon, action_dim) ...
    sequences = th.stack([call[1] for call in known.calls], dim=1).reshape(2, 8, 3, 2)
    known.calls.clear()
    with th.no_grad():
        sequence_scores = policy.score_sequences(obs, sequences)
    # ... get the same scores through score_sequences, bit for bit.
    assert th.equal(sequence_scores, scores)
    # And by hand (Eq. 6): discounted rewards plus gamma^H V of the last state.
    state = obs.repeat_interleave(8, dim=0)
    returns = th.zeros(16)
    flat = sequences.reshape(16, 3, 2)
    for step in range(3):
        next_state = state + 0.5 * flat[:, step]
        returns += 0.9**step * known.reward(state, flat[:, step], next_state)
        state = next_state
    with th.no_grad():
        returns += 0.9**3 * policy.base_policy.predict_values(state).reshape(-1)
    np.testing.assert_allclose(sequence_scores.numpy(), returns.reshape(2, 8).numpy(), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="horizon is 3"):
        policy.score_sequences(obs, sequences[:, :, :2])


def test_planner_sampler_settings_are_saved_and_can_change_on_a_trained_model(trained_lq, tmp_path):
    model = trained_lq
    obs = np.array([[0.5, -0.5], [0.1, 0.2]], dtype=np.float32)
    try:
        model.set_acting(sampler="icem", planner_kwargs={"n_iterations": 2, "noise_beta": 1.0})
        actions, _ = model.predict(obs, deterministic=True)
        check_actions(actions, model.action_space, (2, 1))
        settings = model.policy.settings.planner()
        assert settings is not None and settings.n_iterations == 2 and settings.noise_beta == 1.0
        assert settings.population_size == 16 and settings.n_elites == 4
        model.save(tmp_path / "model.zip")
        loaded = MPCMFRL.load(tmp_path / "model.zip")
        assert loaded.sampler == "icem" and loaded.planner_kwargs == {"n_iterations": 2, "noise_beta": 1.0}
        np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], actions, atol=1e-6)
        # Changed settings are checked when they are set, and a refused change changes nothing.
        with pytest.raises(ValueError, match=r"planner_kwargs=.*unknown keys \['temperature'\]"):
            model.set_acting(planner_kwargs={"temperature": 1.0})
        assert model.planner_kwargs == {"n_iterations": 2, "noise_beta": 1.0}
        model.set_acting(sampler="mppi", planner_kwargs={"temperature": 1.0})
        check_actions(model.predict(obs, deterministic=True)[0], model.action_space, (2, 1))
    finally:
        model.set_acting(sampler="policy", planner_kwargs={})
    check_actions(model.predict(obs, deterministic=True)[0], model.action_space, (2, 1))


# ------------------------------------------------------------- learn / predict / save / load


@pytest.mark.parametrize("base_algo, base_class", [("trpo", TRPO), ("ppo", PPO)])
def test_learn_predict_save_load_and_continue(base_algo, base_class, tmp_path):
    model = MPCMFRL("MlpPolicy", "Pendulum-v1", base_algo=base_algo, seed=0, **tiny_mpcmfrl_kwargs())
    model.learn(128)
    assert isinstance(model.base, base_class)
    assert model.policy.base_policy is model.base.policy
    assert model.num_timesteps == model.base.num_timesteps == 128
    assert model.replay_buffer.size() == 128
    assert model._n_model_fits == 2  # one fit after each of the two rollouts

    env = gym.make("Pendulum-v1")
    space = env.action_space
    obs = sample_observations(env, 4)
    action, state = model.predict(obs[0], deterministic=True)
    assert state is None
    check_actions(action, space, (1,))
    actions, _ = model.predict(obs, deterministic=True)
    check_actions(actions, space, (4, 1))
    # Deterministic lookahead: the same observation gives the same action at every call.
    np.testing.assert_array_equal(model.predict(obs[0], deterministic=True)[0], action)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], actions)
    th.manual_seed(0)
    stochastic = [model.predict(obs, deterministic=False)[0] for _ in range(4)]
    for a in stochastic:
        check_actions(a, space, (4, 1))
    assert any(not np.allclose(stochastic[0], a) for a in stochastic[1:])

    model.save(tmp_path / "model.zip")
    loaded = MPCMFRL.load(tmp_path / "model.zip", env=gym.make("Pendulum-v1"))
    assert isinstance(loaded.base, base_class) and loaded.base_algo is base_class
    assert loaded.policy.base_policy is loaded.base.policy
    for name in ("horizon", "n_samples", "n_elites", "sampler", "selection", "terminal_value", "lookahead", "base_kwargs"):
        assert getattr(loaded, name) == getattr(model, name), name
    assert loaded.base.n_steps == 64 and loaded.base.batch_size == 32
    # The base learner's weights and the models' weights are restored exactly.
    assert state_dicts_equal(loaded.base.policy, model.base.policy)
    assert state_dicts_equal(loaded.policy.dynamics, model.policy.dynamics)
    assert state_dicts_equal(loaded.policy.reward_model, model.policy.reward_model)
    assert loaded.num_timesteps == loaded.base.num_timesteps == 128
    assert loaded.base._n_updates == model.base._n_updates > 0
    np.testing.assert_allclose(loaded.predict(obs[0], deterministic=True)[0], action, atol=1e-6)
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], actions, atol=1e-6)

    # Training continues after load.
    base_before = copy.deepcopy(loaded.base.policy.state_dict())
    dynamics_before = copy.deepcopy(loaded.policy.dynamics.state_dict())
    loaded.learn(64, reset_num_timesteps=False)
    assert loaded.num_timesteps == loaded.base.num_timesteps == 192
    assert loaded.replay_buffer.size() == 64  # the dataset is not part of save(); see save_replay_buffer
    assert any(not th.equal(v, base_before[k]) for k, v in loaded.base.policy.state_dict().items())
    assert any(not th.equal(v, dynamics_before[k]) for k, v in loaded.policy.dynamics.state_dict().items())
    check_actions(loaded.predict(obs, deterministic=True)[0], space, (4, 1))


def test_other_on_policy_class_as_base_algo_and_kwargs_pass_through():
    kwargs = tiny_mpcmfrl_kwargs(n_steps=8)
    del kwargs["batch_size"]  # not an A2C parameter
    model = MPCMFRL("MlpPolicy", LQEnv(), base_algo=A2C, seed=0, **kwargs)
    assert isinstance(model.base, A2C) and model.base.n_steps == 8
    ppo = MPCMFRL("MlpPolicy", LQEnv(), base_algo="ppo", seed=0, n_epochs=2, gamma=0.9, **tiny_mpcmfrl_kwargs())
    assert ppo.base.n_epochs == 2 and ppo.base.gamma == ppo.policy.gamma == 0.9


# ------------------------------------------------------------------- the dataset, vec envs


def test_two_envs_with_vec_normalize_store_raw_transitions():
    recorded = recorded_lq_vec_env(n_envs=2, episode_length=10)
    venv = VecNormalize(recorded, gamma=0.99)
    model = MPCMFRL("MlpPolicy", venv, base_algo="ppo", seed=0, **tiny_mpcmfrl_kwargs(n_steps=32))
    model.learn(128)
    assert model.num_timesteps == 128
    buffer = model.replay_buffer
    n = buffer.size()
    assert n == 64  # transitions per env
    for env_idx in range(2):
        true = recorded.envs[env_idx].arrays(n)
        np.testing.assert_allclose(buffer.observations[:n, env_idx], true["obs"], atol=1e-5)
        np.testing.assert_allclose(buffer.next_observations[:n, env_idx], true["next_obs"], atol=1e-5)
        np.testing.assert_allclose(buffer.rewards[:n, env_idx], true["rewards"], atol=1e-5)
        np.testing.assert_allclose(buffer.actions[:n, env_idx], true["actions"], atol=1e-6)  # bounds are [-1, 1]
        np.testing.assert_array_equal(buffer.dones[:n, env_idx].astype(bool), true["dones"])
        np.testing.assert_array_equal(buffer.timeouts[:n, env_idx].astype(bool), true["dones"])  # truncations
        # The next observation of a finished episode is its terminal one, not the next reset.
        done_steps = np.flatnonzero(true["dones"][:-1])
        assert len(done_steps) == 6
        assert not np.allclose(buffer.next_observations[done_steps, env_idx], buffer.observations[done_steps + 1, env_idx])
    # Raw, not normalised: VecNormalize would have changed them noticeably.
    raw_obs, raw_rewards = buffer.observations[:n].reshape(-1, 2), buffer.rewards[:n].reshape(-1)
    assert not np.allclose(venv.normalize_obs(raw_obs), raw_obs, atol=0.1)
    assert not np.allclose(venv.normalize_reward(raw_rewards), raw_rewards, atol=0.1)
    # The last stored next observations are the env's current raw observations.
    np.testing.assert_allclose(buffer.next_observations[n - 1], venv.get_original_obs(), atol=1e-5)
    np.testing.assert_allclose(buffer.rewards[n - 1], venv.get_original_reward(), atol=1e-5)

    policy_obs = venv.normalize_obs(raw_obs[:2])
    actions, _ = model.predict(policy_obs, deterministic=True)  # syncs the statistics
    check_actions(actions, venv.action_space, (2, 1))
    policy = model.policy
    assert bool(policy.frame.obs_normalized)
    x = th.as_tensor(raw_obs)
    np.testing.assert_allclose(policy.frame.to_policy_obs(x).numpy(), venv.normalize_obs(raw_obs), atol=1e-4)
    np.testing.assert_allclose(policy.frame.to_model_obs(policy.frame.to_policy_obs(x)).numpy(), raw_obs, atol=1e-4)
    np.testing.assert_allclose(policy.frame.reward_scale.item(), 1.0 / np.sqrt(venv.ret_rms.var + venv.epsilon), rtol=1e-5)


def test_two_envs_store_true_next_observations_rewards_and_actions():
    recorded = recorded_lq_vec_env(n_envs=2, episode_length=10)
    model = MPCMFRL("MlpPolicy", recorded, seed=0, **tiny_mpcmfrl_kwargs(n_steps=32))
    model.learn(128)
    buffer = model.replay_buffer
    n = buffer.size()
    assert n == 64
    obs = np.array([[0.3, -0.2], [1.0, 0.5]], dtype=np.float32)
    check_actions(model.predict(obs, deterministic=True)[0], recorded.action_space, (2, 1))
    for env_idx in range(2):
        true = recorded.envs[env_idx].arrays(n)
        np.testing.assert_allclose(buffer.next_observations[:n, env_idx], true["next_obs"], atol=1e-6)
        np.testing.assert_allclose(buffer.rewards[:n, env_idx], true["rewards"], atol=1e-6)
        np.testing.assert_allclose(buffer.actions[:n, env_idx], true["actions"], atol=1e-6)
        np.testing.assert_array_equal(buffer.timeouts[:n, env_idx].astype(bool), true["dones"])


def test_two_envs_store_the_true_observations():
    recorded = recorded_lq_vec_env(n_envs=2, episode_length=10)
    model = MPCMFRL("MlpPolicy", recorded, seed=0, **tiny_mpcmfrl_kwargs(n_steps=32))
    model.learn(128)
    buffer = model.replay_buffer
    n = buffer.size()
    for env_idx in range(2):
        true = recorded.envs[env_idx].arrays(n)
        np.testing.assert_allclose(buffer.observations[:n, env_idx], true["obs"], atol=1e-6)
        # Within an episode a transition starts where the previous one ended.
        within = ~true["dones"][:-1]
        np.testing.assert_allclose(
            buffer.observations[1:n, env_idx][within], buffer.next_observations[: n - 1, env_idx][within], atol=1e-6
        )


def test_vec_normalize_clipped_terminal_observations_are_flagged():
    # VecNormalize overwrites the raw terminal observation with its normalised, clipped copy; where
    # clip_obs binds the raw value is lost, so MPCMFRL must say so. Unclipped ones stay exact.
    recorded = recorded_lq_vec_env(n_envs=2, episode_length=10)
    venv = VecNormalize(recorded, clip_obs=1.0)
    model = MPCMFRL("MlpPolicy", venv, base_algo="ppo", seed=0, **tiny_mpcmfrl_kwargs(n_steps=32))
    with pytest.warns(UserWarning, match="clip_obs"):
        model.learn(64)
    assert model._n_clipped_terminals > 0
    n = model.replay_buffer.size()
    n_exact = 0
    for env_idx in range(2):
        true = recorded.envs[env_idx].arrays(n)
        stored = model.replay_buffer.next_observations[:n, env_idx]
        close = np.all(np.abs(stored - true["next_obs"]) < 1e-4, axis=1)
        # Non-terminal next observations are exact; terminal ones are exact unless clipped.
        assert close[~true["dones"]].all()
        n_exact += int(close[true["dones"]].sum())
    assert n_exact > 0


@pytest.mark.parametrize("n_envs", [1, 2])
def test_dataset_size_caps_the_dataset(n_envs):
    venv = make_vec_env(LQEnv, n_envs=n_envs, seed=0)
    model = MPCMFRL("MlpPolicy", venv, seed=0, dataset_size=50, **tiny_mpcmfrl_kwargs(n_steps=32))
    model.learn(128)
    assert model.replay_buffer.full
    assert model.replay_buffer.size() * n_envs == 50
    fitted = model.fit_models()
    assert np.isfinite(fitted["model/dynamics_loss"])


# ------------------------------------------------------------------------------- model fitting


def true_lq_transitions(n: int, seed: int) -> dict[str, np.ndarray]:
    """``n`` real LQ transitions under uniformly random actions (episodes of 25 steps)."""
    env, rng = LQEnv(episode_length=25), np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows: dict[str, list] = {"obs": [], "actions": [], "next_obs": [], "rewards": [], "truncated": []}
    for _ in range(n):
        action = rng.uniform(-1.0, 1.0, (1,)).astype(np.float32)
        next_obs, reward, _, truncated, _ = env.step(action)
        for key, value in zip(rows, (obs, action, next_obs, reward, truncated), strict=True):
            rows[key].append(value)
        obs = env.reset()[0] if truncated else next_obs
    return {key: np.array(value, dtype=np.float32) for key, value in rows.items()}


def fill_dataset(model: MPCMFRL, data: dict[str, np.ndarray]) -> None:
    """Append transitions of one env to the model's dataset, as learn() does."""
    for i in range(len(data["obs"])):
        truncated = bool(data["truncated"][i])
        model.replay_buffer.add(
            data["obs"][i : i + 1],
            data["next_obs"][i : i + 1],
            data["actions"][i : i + 1],
            data["rewards"][i : i + 1],
            np.array([truncated]),
            [{"TimeLimit.truncated": truncated}],
        )


def test_fit_models_before_learn():
    model = MPCMFRL("MlpPolicy", LQEnv(), seed=0, **tiny_mpcmfrl_kwargs())
    fill_dataset(model, true_lq_transitions(100, seed=0))
    logs = model.fit_models()
    assert np.isfinite(logs["model/dynamics_loss"])


def test_model_fitting_lowers_the_dynamics_loss():
    model = MPCMFRL("MlpPolicy", LQEnv(), seed=0, **tiny_mpcmfrl_kwargs(model_gradient_steps=1, validation_fraction=0.2))
    model.set_logger(Logger(folder=None, output_formats=[]))  # see test_fit_models_before_learn
    fill_dataset(model, true_lq_transitions(400, seed=0))
    held_out = true_lq_transitions(200, seed=1)

    def held_out_error() -> float:
        with th.no_grad():
            scaled = model.policy.frame.scale_action(th.as_tensor(held_out["actions"]))
            predicted = model.policy.dynamics(th.as_tensor(held_out["obs"]), scaled)
        return float(((predicted.numpy() - held_out["next_obs"]) ** 2).mean())

    untrained = held_out_error()
    first = model.fit_models()  # a single Adam step
    model.model_gradient_steps = 300
    second = model.fit_models()
    for key in ("model/dynamics_val_loss", "model/reward_val_loss", "model/dynamics_loss"):
        assert np.isfinite(first[key]) and np.isfinite(second[key]), key
    assert second["model/dynamics_val_loss"] < 0.2 * first["model/dynamics_val_loss"]
    assert second["model/reward_val_loss"] < 0.5 * first["model/reward_val_loss"]
    assert held_out_error() < 0.2 * untrained


# ----------------------------------------------------- exploration, evaluation, base policy


def test_exploration_data_come_from_the_policy_and_evaluation_uses_the_lookahead(monkeypatch, tmp_path):
    calls = {"plan": 0}
    original_plan = MPCMFRLPolicy.plan

    def counting_plan(self, *args, **kwargs):
        calls["plan"] += 1
        return original_plan(self, *args, **kwargs)

    monkeypatch.setattr(MPCMFRLPolicy, "plan", counting_plan)
    model = MPCMFRL("MlpPolicy", LQEnv(episode_length=16), seed=0, **tiny_mpcmfrl_kwargs())
    model.learn(128)
    assert calls["plan"] == 0  # the planner never acts during training
    # The dataset's actions are the base learner's own rollout actions (clipped to the bounds).
    # (The rollout buffer is flattened over envs once the base learner has trained on it; one env here.)
    rollout_actions = np.clip(model.base.rollout_buffer.actions, -1.0, 1.0).reshape(64, 1, 1)
    np.testing.assert_allclose(model.replay_buffer.actions[64:128], rollout_actions, atol=1e-5)

    # EvalCallback receives the MPCMFRL model and acts by lookahead: one plan per evaluation step.
    eval_callback = EvalCallback(
        Monitor(LQEnv(episode_length=8)),
        eval_freq=64,
        n_eval_episodes=1,
        best_model_save_path=str(tmp_path),
        verbose=0,
    )
    model.learn(128, callback=eval_callback)
    assert eval_callback.model is model
    assert calls["plan"] == 2 * 8  # two evaluations of one 8-step episode
    best = MPCMFRL.load(tmp_path / "best_model.zip", env=LQEnv())
    assert isinstance(best.base, TRPO)

    calls["plan"] = 0
    evaluate_policy(model, Monitor(LQEnv(episode_length=8)), n_eval_episodes=2, deterministic=True)
    assert calls["plan"] == 2 * 8

    # lookahead=False routes predict() to the plain base policy.
    model.set_acting(lookahead=False)
    calls["plan"] = 0
    obs = sample_observations(LQEnv(), 3)
    for o in (obs, obs[0]):
        expected, _ = model.base.predict(o, deterministic=True)
        np.testing.assert_array_equal(model.predict(o, deterministic=True)[0], expected)
    evaluate_policy(model, Monitor(LQEnv(episode_length=8)), n_eval_episodes=1, deterministic=True)
    assert calls["plan"] == 0
    model.set_acting(lookahead=True)
    assert not np.allclose(model.predict(obs, deterministic=True)[0], model.base.predict(obs, deterministic=True)[0])
    assert calls["plan"] == 1


# ---------------------------------------------------------------------------- acting options


class RecordingDynamics:
    """Dynamics ``s' = s`` (or a known function) that records the actions it is called with."""

    def __init__(self) -> None:
        self.actions: list[th.Tensor] = []

    def __call__(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        self.actions.append(action.clone())
        return obs.clone()


@pytest.mark.parametrize("sampler", ["uniform", "policy"])
def test_sampled_actions_stay_within_asymmetric_bounds(sampler):
    action_space = spaces.Box(np.array([-2.0, 0.5], np.float32), np.array([-1.0, 3.0], np.float32))
    dynamics = RecordingDynamics()
    model = MPCMFRL(
        "MlpPolicy",
        ToyEnv(action_space=action_space),
        seed=0,
        sampler=sampler,
        dynamics_fn=dynamics,
        reward_fn=lambda obs, action, next_obs: -((action - 1.0) ** 2).sum(-1),
        **tiny_mpcmfrl_kwargs(horizon=3, n_samples=256, n_elites=8),
    )
    obs = np.array([[0.0, 1.0], [3.0, -2.0]], dtype=np.float32)
    actions, _ = model.predict(obs, deterministic=True)
    check_actions(actions, action_space, (2, 2))
    assert len(dynamics.actions) == 3
    sampled = th.cat(dynamics.actions).numpy()
    assert sampled.shape == (3 * 2 * 256, 2)
    low, high = action_space.low, action_space.high
    assert np.all(sampled >= low) and np.all(sampled <= high)
    if sampler == "uniform":  # Z = U: spread over the whole box, mean at its centre
        width = high - low
        assert np.all(sampled.min(axis=0) < low + 0.05 * width) and np.all(sampled.max(axis=0) > high - 0.05 * width)
        np.testing.assert_allclose(sampled.mean(axis=0), (low + high) / 2, atol=0.05 * width.max())
        assert len(np.unique(sampled[:, 0])) == len(sampled)  # continuous, not clipped to the bounds
    else:  # Z = pi: the Gaussian samples are clipped to the bounds, like the env does
        assert np.any(sampled == low) or np.any(sampled == high)


@pytest.mark.parametrize("horizon", [1, 7])
def test_terminal_value_and_horizon(horizon):
    """With s' = s and zero reward, a trajectory's score is exactly gamma^H V(s) with the terminal
    value, and 0 without; any horizon keeps the shapes."""
    dynamics = RecordingDynamics()
    model = MPCMFRL(
        "MlpPolicy",
        ToyEnv(),
        seed=0,
        dynamics_fn=dynamics,
        reward_fn=lambda obs, action, next_obs: th.zeros(obs.shape[0]),
        **tiny_mpcmfrl_kwargs(horizon=horizon, n_samples=16, n_elites=4, gamma=0.9),
    )
    policy = model.policy
    obs = np.array([[0.5, -0.3], [-1.0, 2.0], [4.0, 4.0]], dtype=np.float32)
    with th.no_grad():
        values = policy.base_policy.predict_values(th.as_tensor(obs)).reshape(-1).numpy()
    assert len(np.unique(values)) == 3
    for terminal_value in (True, False):
        model.set_acting(terminal_value=terminal_value)
        dynamics.actions.clear()
        with th.no_grad():
            first_actions, scores = policy.score(th.as_tensor(obs), th.Generator().manual_seed(0))
        assert len(dynamics.actions) == horizon
        assert first_actions.shape == (3, 16, 2) and scores.shape == (3, 16)
        expected = 0.9**horizon * values[:, None] * np.ones((1, 16)) if terminal_value else np.zeros((3, 16))
        np.testing.assert_allclose(scores.numpy(), expected, rtol=1e-5, atol=1e-7)
        actions, _ = model.predict(obs, deterministic=True)
        check_actions(actions, model.action_space, (3, 2))
        check_actions(model.predict(obs[0], deterministic=True)[0], model.action_space, (2,))


# ------------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize("env_factory", [lambda: "CartPole-v1", lambda: ToyEnv(action_space=spaces.Discrete(3))])
def test_discrete_action_spaces_are_rejected(env_factory):
    with pytest.raises(ValueError, match=r"action space Discrete\(\d\) \(Discrete\).*continuous"):
        MPCMFRL("MlpPolicy", env_factory())


def test_other_non_box_spaces_are_rejected():
    with pytest.raises(ValueError, match=r"action space.*MultiDiscrete"):
        MPCMFRL("MlpPolicy", ToyEnv(action_space=spaces.MultiDiscrete([3, 2])))
    with pytest.raises(ValueError, match=r"observation space.*flat \(1-D\)"):
        MPCMFRL("MlpPolicy", ToyEnv(observation_space=spaces.Box(0, 255, (8, 8, 3), np.uint8)))


@pytest.mark.parametrize(
    "base_algo, match",
    [
        (SAC, r"base_algo=SAC: it is an off-policy algorithm"),
        (DVPMC, r"base_algo=DVPMC: it is an off-policy algorithm"),
        ("a2c", r"base_algo='a2c'"),
        ("sac", r"base_algo='sac'"),
        (ActorCriticPolicy, r"base_algo=<class .*ActorCriticPolicy"),
        (object, r"base_algo=<class 'object'>"),
        (42, r"base_algo=42"),
        (None, r"base_algo=<stable_baselines3.ppo.ppo.PPO object"),  # an instance, not a class
    ],
)
def test_invalid_base_algo_is_rejected(base_algo, match):
    if base_algo is None:
        base_algo = PPO("MlpPolicy", LQEnv(), n_steps=64)
    with pytest.raises(ValueError, match=r"Invalid MPCMFRL parameter " + match):
        MPCMFRL("MlpPolicy", LQEnv(), base_algo=base_algo)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"horizon": 0}, r"horizon=0"),
        ({"horizon": -1}, r"horizon=-1"),
        ({"horizon": 2.5}, r"horizon=2\.5"),
        ({"horizon": 3.0}, r"horizon=3\.0"),
        ({"horizon": True}, r"horizon=True"),
        ({"n_samples": 0}, r"n_samples=0"),
        ({"n_samples": -4}, r"n_samples=-4"),
        ({"n_samples": 16.0}, r"n_samples=16\.0"),
        ({"n_samples": 8, "n_elites": 9}, r"n_elites=9.*n_samples=8"),
        ({"n_elites": 0}, r"n_elites=0"),
        ({"n_elites": 2.0}, r"n_elites=2\.0"),
        ({"sampler": "random"}, r"sampler='random'"),
        ({"sampler": "cem", "planner_kwargs": {"smoothing": 1.0}}, r"smoothing=1\.0"),
        ({"sampler": "mppi", "planner_kwargs": {"temperature": -1.0}}, r"temperature=-1\.0"),
        ({"sampler": "icem", "planner_kwargs": {"noise_beta": -2.0}}, r"noise_beta=-2\.0"),
        (
            {"sampler": "icem", "planner_kwargs": {"population_size": 8}},
            r"planner_kwargs=.*unknown keys \['population_size'\]",
        ),
        (
            {"sampler": "mppi", "planner_kwargs": {"n_elites": 2}},
            r"planner_kwargs=.*unknown keys \['n_elites'\].*'mppi' accepts",
        ),
        ({"sampler": "policy", "planner_kwargs": {"n_iterations": 2}}, r"planner_kwargs=.*sampler='policy' does not"),
        ({"sampler": "cem", "planner_kwargs": {"replan_interval": 2}}, r"planner_kwargs=.*no replan_interval \(DVPMC has\)"),
        ({"sampler": "cem", "planner_kwargs": [("n_iterations", 2)]}, r"planner_kwargs=.*it must be a dict"),
        ({"selection": "max"}, r"selection='max'"),
        ({"policy_proposals": 4}, r"policy_proposals=4: only the planner samplers .* not 'policy'"),
        ({"sampler": "cem", "policy_proposals": -1}, r"policy_proposals=-1: it must be an integer >= 0"),
        ({"sampler": "cem", "policy_proposals": 2.0}, r"policy_proposals=2\.0"),
        ({"sampler": "cem", "n_samples": 8, "n_elites": 2, "policy_proposals": 8}, r"policy_proposals=8: cem takes at most 7"),
        ({"dataset_size": 0}, r"dataset_size=0"),
        ({"dataset_size": -10}, r"dataset_size=-10"),
        ({"dataset_size": 100.5}, r"dataset_size=100\.5"),
        ({"model_gradient_steps": 0}, r"model_gradient_steps=0"),
        ({"model_batch_size": 0}, r"model_batch_size=0"),
        ({"validation_fraction": 1.0}, r"validation_fraction=1\.0"),
    ],
)
def test_invalid_settings_are_rejected(kwargs, match):
    with pytest.raises(ValueError, match=r"Invalid MPCMFRL parameter " + match):
        MPCMFRL("MlpPolicy", LQEnv(), **kwargs)


@pytest.mark.parametrize(
    "base_algo, kwargs, match",
    [
        ("trpo", {"foo": 1}, r"\['foo'\].*neither MPCMFRL parameters nor accepted by the base learner TRPO"),
        ("trpo", {"n_epochs": 3}, r"\['n_epochs'\].*TRPO"),  # a PPO parameter
        ("ppo", {"n_critic_updates": 3}, r"\['n_critic_updates'\].*PPO"),  # a TRPO parameter
        ("ppo", {"learning_starts": 10, "tau": 0.5}, r"\['learning_starts', 'tau'\]"),
    ],
)
def test_unknown_keywords_are_rejected(base_algo, kwargs, match):
    with pytest.raises(ValueError, match=r"Invalid MPCMFRL parameters " + match):
        MPCMFRL("MlpPolicy", LQEnv(), base_algo=base_algo, **kwargs)


@pytest.fixture(scope="module")
def trained_lq(tmp_path_factory) -> MPCMFRL:
    model = MPCMFRL("MlpPolicy", LQEnv(), seed=0, **tiny_mpcmfrl_kwargs())
    model.learn(64)
    return model


def test_changed_acting_settings_are_checked_when_set(trained_lq):
    model = trained_lq
    obs = np.array([0.5, -0.5], dtype=np.float32)
    before = model.predict(obs, deterministic=True)[0]
    with pytest.raises(ValueError, match=r"n_elites=17.*n_samples=16"):
        model.set_acting(n_elites=model.n_samples + 1)
    with pytest.raises(ValueError, match=r"horizon=0"):
        model.set_acting(horizon=0)
    with pytest.raises(ValueError, match=r"selection='argmax'"):
        model.set_acting(selection="argmax")
    with pytest.raises(ValueError, match=r"Unknown acting settings \['n_iterations'\]"):
        model.set_acting(n_iterations=3)
    with pytest.raises(AttributeError, match=r"set_acting\(horizon=7\)"):
        model.horizon = 7
    assert (model.n_elites, model.horizon, model.selection) == (4, 2, "soft_greedy")
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], before)


def test_predict_looks_ahead_in_inference_mode(trained_lq, monkeypatch):
    model = trained_lq
    modes = record_inference_mode(monkeypatch, model.policy)
    action, _ = model.predict(np.array([0.5, -0.2], dtype=np.float32), deterministic=True)
    assert modes == [True]
    assert np.all(np.isfinite(action))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("lookahead", [True, False])
def test_predict_rejects_non_finite_observations(trained_lq, bad, lookahead):
    model = trained_lq
    obs = np.array([0.5, bad], dtype=np.float32)
    try:
        model.set_acting(lookahead=lookahead)
        with pytest.raises(ValueError, match="non-finite observation"):
            model.predict(obs, deterministic=True)
        with pytest.raises(ValueError, match="non-finite observation"):
            model.predict(np.stack([np.zeros(2, np.float32), obs]))
    finally:
        model.set_acting(lookahead=True)


@pytest.mark.parametrize("step", [5, 70])  # during the first rollout and during the second
@pytest.mark.parametrize("what", ["obs", "reward"])
def test_learn_rejects_non_finite_env_output(step, what):
    env = ToyEnv(**{f"nan_{what}_at": step})
    model = MPCMFRL("MlpPolicy", env, seed=0, **tiny_mpcmfrl_kwargs())
    with pytest.raises(ValueError, match="non-finite observation or reward"):
        model.learn(128)
    assert model.replay_buffer.size() == step - 1  # nothing non-finite entered the dataset
    assert np.all(np.isfinite(model.replay_buffer.next_observations))
    assert np.all(np.isfinite(model.replay_buffer.rewards))


def test_learn_rejects_nan_terminal_observation():
    # The NaN arrives with the last step of an episode: the VecEnv resets, so it is only in the
    # info dict's terminal observation.
    model = MPCMFRL("MlpPolicy", ToyEnv(episode_length=10, nan_obs_at=10), seed=0, **tiny_mpcmfrl_kwargs())
    with pytest.raises(ValueError, match="non-finite observation or reward"):
        model.learn(64)
    assert model.replay_buffer.size() == 9


@pytest.mark.parametrize(
    "module, name", [("dynamics", r"dynamics\.net\.0\.weight"), ("base_policy", r"base_policy\.value_net\.weight")]
)
def test_save_refuses_nan_weights_and_keeps_the_existing_file(tmp_path, module, name):
    model = MPCMFRL("MlpPolicy", LQEnv(), seed=0, **tiny_mpcmfrl_kwargs())
    path = tmp_path / "model.zip"
    model.save(path)
    saved = path.read_bytes()
    with th.no_grad():
        if module == "dynamics":
            model.policy.dynamics.net[0].weight[0, 0] = float("nan")
        else:
            model.policy.base_policy.value_net.weight[0, 0] = float("inf")
    for target in (path, tmp_path / "other.zip", tmp_path / "other"):
        with pytest.raises(ValueError, match=r"Refusing to save.*" + name):
            model.save(target)
    assert path.read_bytes() == saved
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.zip"]


# ---------------------------------------------------------------------------------- logging


def test_csv_logger_gets_model_losses_next_to_the_base_learners(tmp_path):
    model = MPCMFRL("MlpPolicy", LQEnv(), seed=0, **tiny_mpcmfrl_kwargs())
    model.set_logger(configure(str(tmp_path), ["csv"]))
    assert model.logger is model.base.logger
    model.learn(192, log_interval=1)
    rows = read_progress(tmp_path)
    assert rows
    columns = set(rows[0])
    for key in ("model/dynamics_loss", "model/dynamics_val_loss", "model/reward_loss", "train/value_loss"):
        assert key in columns, key
    both = [row for row in rows if row["model/dynamics_val_loss"] and row["train/value_loss"]]
    assert both, "the model losses and the base learner's losses are never logged together"
    for row in both:
        for key in ("model/dynamics_loss", "model/dynamics_val_loss", "train/value_loss"):
            assert np.isfinite(float(row[key])), key


# ----------------------------------------------------------------------------- replay buffer


def test_replay_buffer_round_trip_and_mismatched_spaces(trained_lq, tmp_path):
    model = trained_lq
    path = tmp_path / "dataset.pkl"
    model.save_replay_buffer(path)
    other = MPCMFRL("MlpPolicy", LQEnv(), seed=1, **tiny_mpcmfrl_kwargs())
    other.load_replay_buffer(path)
    n = model.replay_buffer.size()
    assert other.replay_buffer.size() == n == 64
    for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        np.testing.assert_array_equal(getattr(other.replay_buffer, name)[:n], getattr(model.replay_buffer, name)[:n])
    other.learn(64)
    assert other.replay_buffer.size() == 128  # training appends to the loaded dataset

    pendulum = MPCMFRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny_mpcmfrl_kwargs())
    with pytest.raises(ValueError, match="other observation or action spaces"):
        pendulum.load_replay_buffer(path)
    with open(tmp_path / "not_a_buffer.pkl", "wb") as handle:
        pickle.dump({"observations": np.zeros(3)}, handle)
    with pytest.raises(ValueError, match="does not hold an SB3 ReplayBuffer"):
        pendulum.load_replay_buffer(tmp_path / "not_a_buffer.pkl")


def test_learned_termination_cuts_the_lookahead_once_terminations_were_seen():
    model = MPCMFRL("MlpPolicy", "InvertedPendulum-v5", seed=0, learn_termination=True, **tiny_mpcmfrl_kwargs())
    assert model.policy.make_rollout().termination_fn is None  # nothing learned yet: no cut
    model.learn(256)
    model.model_gradient_steps = 300
    logs = model.fit_models()
    assert logs["model/n_terminal"] > 0 and np.isfinite(logs["model/termination_loss"])
    rollout = model.policy.make_rollout()
    assert rollout.termination_fn is not None
    # A fallen pole (|angle| > 0.2) is predicted to terminate, an upright one not.
    upright, fallen = th.zeros(1, 4), th.tensor([[0.0, 0.6, 0.0, 0.0]])
    with th.no_grad():
        assert rollout.termination_fn(upright, th.zeros(1, 1), upright).item() < 0.5
        assert rollout.termination_fn(fallen, th.zeros(1, 1), fallen).item() > 0.5
    without = MPCMFRL("MlpPolicy", "InvertedPendulum-v5", seed=0, **tiny_mpcmfrl_kwargs())
    assert without.policy.termination_model is None
