"""Integration tests of DVPMC on real environments: learning, logging, saving, callbacks, vec envs."""

import pathlib

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import (
    CallbackList,
    CheckpointCallback,
    EvalCallback,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_dvpmc import DVPMC
from sb3_dvpmc.common.models import PredictiveModel
from sb3_dvpmc.dvpmc.policies import DVPMCPolicy

from .helpers import (
    CountingCallback,
    ToyEnv,
    check_actions,
    logged_values,
    read_progress,
    record_inference_mode,
    sample_observations,
    short_eval_env,
    tiny_dvpmc_kwargs,
)

ENV_IDS = ["InvertedPendulum-v5", "Pendulum-v1"]


@pytest.fixture(scope="module")
def trained_pendulum(tmp_path_factory) -> tuple[DVPMC, pathlib.Path]:
    """A DVPMC fitted for a few hundred steps on Pendulum-v1 and saved (with its replay buffer)."""
    folder = tmp_path_factory.mktemp("pendulum")
    model = DVPMC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_dvpmc_kwargs())
    model.learn(250)
    model.save(folder / "model.zip")
    model.save_replay_buffer(folder / "buffer.pkl")
    return model, folder


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_short_learn_logs_losses_and_predicts_in_bounds(env_id, tmp_path):
    model = DVPMC("MlpPolicy", env_id, seed=0, **tiny_dvpmc_kwargs())
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(300, log_interval=1)

    assert model.num_timesteps == 300
    assert model.replay_buffer.size() == 300
    assert model._n_model_fits >= 3  # every model_train_freq=50 steps once learning started
    assert model._n_updates > 0
    rows = read_progress(tmp_path)
    for key in ("model/dynamics_loss", "model/dynamics_val_loss", "model/reward_loss", "train/value_loss"):
        values = logged_values(rows, key)
        assert values, f"{key} was never logged"
        assert all(np.isfinite(values))
    if env_id == "InvertedPendulum-v5":  # episodes end by termination: the classifier is trained
        assert logged_values(rows, "model/termination_loss")
        assert model.policy.termination_seen
    else:  # Pendulum only truncates: no termination is ever learned
        assert not model.policy.termination_seen

    env = gym.make(env_id)
    space = env.action_space
    obs = sample_observations(env, 4)
    action, state = model.predict(obs[0], deterministic=True)
    # The planner memory comes back as SB3's state: the plan of the next steps, for this one env.
    assert isinstance(state, tuple) and state[0].shape == (1, model.horizon, 1)
    check_actions(action, space, space.shape)
    actions, _ = model.predict(obs, deterministic=False)
    check_actions(actions, space, (4, *space.shape))


def test_seed_objective_without_termination_learns(tmp_path):
    model = DVPMC(
        "MlpPolicy", "InvertedPendulum-v5", seed=1, objective="value", learn_termination=False, **tiny_dvpmc_kwargs()
    )
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(200, log_interval=1)
    assert model.policy.reward_model is not None and model.policy.termination_model is None
    rows = read_progress(tmp_path)
    assert logged_values(rows, "model/dynamics_loss")
    assert not logged_values(rows, "model/termination_loss")
    check_actions(model.predict(np.zeros(4, np.float32), deterministic=True)[0], model.action_space, (1,))


def test_known_reward_and_termination_functions(tmp_path):
    calls = {"reward": 0, "termination": 0}

    def reward_fn(obs, action, next_obs):
        calls["reward"] += 1
        return th.ones(obs.shape[0])

    def termination_fn(obs, action, next_obs):
        calls["termination"] += 1
        return next_obs[:, 1].abs() > 0.2

    model = DVPMC(
        "MlpPolicy",
        "InvertedPendulum-v5",
        seed=0,
        reward_fn=reward_fn,
        termination_fn=termination_fn,
        **tiny_dvpmc_kwargs(),
    )
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(120, log_interval=1)
    assert model.policy.reward_model is None and model.policy.termination_model is None
    assert calls["reward"] > 0 and calls["termination"] > 0
    rows = read_progress(tmp_path)
    assert logged_values(rows, "model/dynamics_loss")
    assert not logged_values(rows, "model/reward_loss")
    assert not logged_values(rows, "model/termination_loss")

    # The known functions travel with save()/load().
    model.save(tmp_path / "known.zip")
    loaded = DVPMC.load(tmp_path / "known.zip")
    assert loaded.policy.reward_model is None and loaded.policy.termination_model is None
    next_obs = th.tensor([[0.0, 0.5, 0.0, 0.0], [0.0, 0.1, 0.0, 0.0]])
    assert loaded.policy.termination_fn(next_obs, th.zeros(2, 1), next_obs).tolist() == [True, False]
    obs = np.array([0.0, 0.05, 0.0, 0.0], np.float32)
    expected, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], expected, atol=1e-6)


def test_model_fits_once_per_episode(tmp_path):
    # InvertedPendulum episodes of random actions last a handful of steps: one fit per train call
    # at most, and only when an episode ended since the last fit.
    kwargs = tiny_dvpmc_kwargs(model_train_freq="episode", learning_starts=20)
    model = DVPMC("MlpPolicy", "InvertedPendulum-v5", seed=0, **kwargs)
    model.learn(150)
    n_fits = model._n_model_fits
    assert 1 < n_fits < model._n_updates
    assert n_fits <= model._episode_num + 1  # the first fit, then at most one per finished episode


def test_vec_normalize_env_models_see_normalised_data():
    venv = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1, seed=0), gamma=0.99)
    model = DVPMC("MlpPolicy", venv, seed=0, **tiny_dvpmc_kwargs(validation_fraction=0.0))
    model.learn(150)
    assert model._vec_normalize_env is venv
    model.fit_models()
    # The buffer keeps raw data; the models are fitted on what the planner and the value model see:
    # observations and rewards normalised by the VecNormalize statistics.
    n = model.replay_buffer.size()
    raw_obs = model.replay_buffer.observations[:n, 0]
    raw_rewards = model.replay_buffer.rewards[:n, 0]
    norm_obs, norm_rewards = venv.normalize_obs(raw_obs), venv.normalize_reward(raw_rewards)
    assert not np.allclose(norm_obs.mean(axis=0), raw_obs.mean(axis=0), atol=0.1)
    assert not np.isclose(norm_rewards.mean(), raw_rewards.mean(), atol=0.1)
    policy = model.policy
    np.testing.assert_allclose(policy.dynamics.obs_normalizer.mean.numpy(), norm_obs.mean(axis=0), atol=1e-3)
    np.testing.assert_allclose(policy.reward_model.obs_normalizer.mean.numpy(), norm_obs.mean(axis=0), atol=1e-3)
    np.testing.assert_allclose(policy.reward_model.reward_normalizer.mean.item(), norm_rewards.mean(), rtol=1e-3)
    np.testing.assert_allclose(policy.reward_model.reward_normalizer.var.item(), norm_rewards.var(), rtol=1e-2)
    check_actions(
        model.predict(venv.normalize_obs(np.array([[1.0, 0.0, 0.0]])), deterministic=True)[0], venv.action_space, (1, 1)
    )


@pytest.mark.parametrize("model_loss_steps", [1, 3])
def test_model_loss_steps_trains_the_dynamics_on_its_own_rollouts_and_is_saved(model_loss_steps, monkeypatch, tmp_path):
    calls = []
    original = PredictiveModel.multi_step_loss

    def recording(self, obs, actions, next_obs, valid, decay):
        calls.append((tuple(actions.shape), decay, valid[1:].any().item() if len(valid) > 1 else None))
        return original(self, obs, actions, next_obs, valid, decay)

    monkeypatch.setattr(PredictiveModel, "multi_step_loss", recording)
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    kwargs = tiny_dvpmc_kwargs(model_loss_steps=model_loss_steps, model_loss_decay=0.8)
    model = DVPMC("MlpPolicy", env, seed=0, **kwargs)
    model.learn(200)
    if model_loss_steps == 1:
        assert calls == []  # the one-step loss of the paper, unchanged
    else:
        # Every Adam step of every fit: 3 steps of the 32 starts, later steps from both envs' episodes.
        assert len(calls) == model._n_model_fits * kwargs["model_gradient_steps"] > 0
        assert all(shape == (3, 32, 1) and decay == 0.8 and later for shape, decay, later in calls)
    model.save(tmp_path / "model.zip")
    loaded = DVPMC.load(tmp_path / "model.zip")
    assert (loaded.model_loss_steps, loaded.model_loss_decay) == (model_loss_steps, 0.8)


def test_score_lambda_scores_the_plans_and_is_saved(tmp_path):
    env = make_vec_env("Pendulum-v1", n_envs=1, seed=0)
    model = DVPMC("MlpPolicy", env, seed=0, score_lambda=0.7, **tiny_dvpmc_kwargs())
    model.learn(200)
    rollout = model.policy.make_rollout()
    assert rollout.score_lambda == 0.7
    obs = th.randn(2, model.policy.obs_dim)
    actions = th.rand(2, 5, 3, model.policy.action_dim) * 2.0 - 1.0
    with th.no_grad():
        scores = rollout.score(obs, actions)
        # The same models scored with the H-step return give other scores: the setting is in use.
        model.policy.score_lambda = 1.0
        h_step = model.policy.make_rollout().score(obs, actions)
        model.policy.score_lambda = 0.7
    assert not th.allclose(scores, h_step)
    model.save(tmp_path / "model.zip")
    loaded = DVPMC.load(tmp_path / "model.zip")
    assert loaded.score_lambda == 0.7 and loaded.policy.score_lambda == 0.7
    with th.no_grad():
        assert th.allclose(loaded.policy.make_rollout().score(obs, actions), scores)


# --------------------------------------------------------------------------------- save / load


def test_save_load_round_trip_gives_identical_predictions(trained_pendulum):
    model, folder = trained_pendulum
    loaded = DVPMC.load(folder / "model.zip")
    assert isinstance(loaded.policy, DVPMCPolicy)
    assert loaded.horizon == model.horizon and loaded.population_size == model.population_size
    for (name, a), (_, b) in zip(model.policy.state_dict().items(), loaded.policy.state_dict().items(), strict=True):
        if isinstance(a, th.Tensor):
            assert th.equal(a, b), name
    obs = sample_observations(gym.make("Pendulum-v1"), 5, seed=10)
    state1 = state2 = None
    for o in obs:  # the warm start, passed along as SB3's state, evolves the same way on both
        a1, state1 = model.predict(o, state=state1, deterministic=True)
        a2, state2 = loaded.predict(o, state=state2, deterministic=True)
        np.testing.assert_allclose(a1, a2, atol=1e-6)
    a1, _ = model.predict(obs, deterministic=True)
    a2, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_allclose(a1, a2, atol=1e-6)


@pytest.mark.parametrize(
    "planner, planner_kwargs",
    [("mppi", {"temperature": 0.5, "noise_std": 0.4}), ("icem", {"noise_beta": 2.0, "keep_elites": 0.5})],
)
def test_other_planners_learn_predict_and_save(planner, planner_kwargs, tmp_path):
    model = DVPMC(
        "MlpPolicy",
        "InvertedPendulum-v5",
        seed=0,
        planner=planner,
        planner_kwargs=planner_kwargs,
        **tiny_dvpmc_kwargs(learning_starts=100, model_train_freq=100),
    )
    assert type(model.policy.planner).__name__ == {"mppi": "MPPIPlanner", "icem": "ICEMPlanner"}[planner]
    settings = model.policy.planner.settings.as_dict()
    assert settings["population_size"] == 32 and settings["horizon"] == 3 and settings["n_iterations"] == 2
    assert all(settings[key] == value for key, value in planner_kwargs.items())
    assert ("n_elites" in settings) == (planner == "icem")  # MPPI has no elites
    model.learn(300)
    assert model.num_timesteps == 300 and model._n_model_fits >= 2
    env = gym.make("InvertedPendulum-v5")
    obs = sample_observations(env, 3)
    actions, _ = model.predict(obs, deterministic=True)
    check_actions(actions, env.action_space, (3, 1))

    model.save(tmp_path / "model.zip")
    loaded = DVPMC.load(tmp_path / "model.zip")
    assert loaded.planner == planner and loaded.planner_kwargs == planner_kwargs
    assert loaded.policy.planner.settings == model.policy.planner.settings
    # The training envs' planner memory is saved with the model (iCEM's kept elites too).
    assert model._planner_state is not None and len(model._planner_state) == {"icem": 3, "mppi": 1}[planner]
    assert all(np.array_equal(a, b) for a, b in zip(model._planner_state, loaded._planner_state, strict=True))
    state = loaded_state = None
    for _ in range(2):  # the same deterministic actions, also as the warm start (and iCEM's elites) evolve
        action, state = model.predict(obs, state=state, deterministic=True)
        loaded_action, loaded_state = loaded.predict(obs, state=loaded_state, deterministic=True)
        np.testing.assert_allclose(loaded_action, action, atol=1e-6)


def test_training_continues_after_load(trained_pendulum):
    model, folder = trained_pendulum
    loaded = DVPMC.load(folder / "model.zip", env=gym.make("Pendulum-v1"))
    assert loaded.num_timesteps == model.num_timesteps == 250
    loaded.load_replay_buffer(folder / "buffer.pkl")
    assert loaded.replay_buffer.size() == model.replay_buffer.size() == 250
    np.testing.assert_array_equal(loaded.replay_buffer.observations[:250], model.replay_buffer.observations[:250])
    fits = loaded._n_model_fits
    loaded.learn(60, reset_num_timesteps=False)
    assert loaded.num_timesteps == 310
    assert loaded.replay_buffer.size() == 310
    assert loaded._n_model_fits > fits


def test_two_loaded_copies_act_identically(trained_pendulum):
    _, folder = trained_pendulum
    first, second = DVPMC.load(folder / "model.zip"), DVPMC.load(folder / "model.zip")
    obs = sample_observations(gym.make("Pendulum-v1"), 6, seed=20)
    for o in obs:
        np.testing.assert_allclose(
            first.predict(o, deterministic=True)[0], second.predict(o, deterministic=True)[0], atol=1e-6
        )


def test_deterministic_predict_is_repeatable_and_stochastic_is_not(trained_pendulum):
    _, folder = trained_pendulum
    model = DVPMC.load(folder / "model.zip")
    obs = sample_observations(gym.make("Pendulum-v1"), 3, seed=30)
    a1, state = model.predict(obs, deterministic=True)
    a2, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(a1, a2)
    # With a memory passed back the call is just as repeatable, and the warm start changes the plan.
    a3, _ = model.predict(obs, state=state, deterministic=True)
    np.testing.assert_array_equal(a3, model.predict(obs, state=state, deterministic=True)[0])
    assert not np.allclose(a3, a1)
    th.manual_seed(0)
    stochastic = []
    for _ in range(4):
        stochastic.append(model.predict(obs, deterministic=False)[0])
    assert any(not np.allclose(stochastic[0], s) for s in stochastic[1:])


def test_predict_plans_in_inference_mode_and_matches_a_no_grad_plan(trained_pendulum, monkeypatch):
    _, folder = trained_pendulum
    model = DVPMC.load(folder / "model.zip", env=gym.make("Pendulum-v1"))
    model.load_replay_buffer(folder / "buffer.pkl")
    obs = sample_observations(gym.make("Pendulum-v1"), 3, seed=40)
    plan = model.policy.plan
    modes = record_inference_mode(monkeypatch, model.policy)
    action, _ = model.predict(obs, deterministic=True)
    assert modes == [True]
    # Autograd's bookkeeping was all that inference mode dropped: a no_grad plan acts the same.
    with th.no_grad():
        planned, _ = plan(th.as_tensor(obs, dtype=th.float32), None, deterministic=True)
    np.testing.assert_allclose(action, model.policy.unscale_action(planned.numpy()), atol=1e-6)
    # Training goes on after inference-mode planning (no inference tensor leaks into an update).
    model.learn(20, reset_num_timesteps=False)


# ------------------------------------------------------------------------------------ callbacks


def test_eval_and_checkpoint_callbacks_in_callback_list(tmp_path):
    model = DVPMC("MlpPolicy", "InvertedPendulum-v5", seed=0, **tiny_dvpmc_kwargs())
    eval_callback = EvalCallback(
        short_eval_env(), eval_freq=100, n_eval_episodes=2, log_path=str(tmp_path / "eval"), verbose=0
    )
    checkpoint = CheckpointCallback(save_freq=100, save_path=str(tmp_path / "ckpt"), name_prefix="dvpmc")
    counter = CountingCallback()
    model.learn(250, callback=CallbackList([eval_callback, checkpoint, counter]))

    assert counter.started and counter.ended and counter.n_steps == 250
    assert np.isfinite(eval_callback.last_mean_reward) and eval_callback.last_mean_reward >= 1.0
    evaluations = np.load(tmp_path / "eval" / "evaluations.npz")
    np.testing.assert_array_equal(evaluations["timesteps"], [100, 200])
    assert evaluations["results"].shape == (2, 2)
    files = sorted(p.name for p in (tmp_path / "ckpt").glob("*.zip"))
    assert files == ["dvpmc_100_steps.zip", "dvpmc_200_steps.zip"]
    restored = DVPMC.load(tmp_path / "ckpt" / "dvpmc_200_steps.zip")
    assert restored.num_timesteps == 200


def test_stop_training_on_reward_threshold(tmp_path):
    model = DVPMC("MlpPolicy", "InvertedPendulum-v5", seed=0, **tiny_dvpmc_kwargs())
    stop = StopTrainingOnRewardThreshold(reward_threshold=0.5)  # any episode returns at least 1
    eval_callback = EvalCallback(short_eval_env(), eval_freq=100, n_eval_episodes=1, callback_on_new_best=stop)
    model.learn(2000, callback=eval_callback)
    assert model.num_timesteps == 100


# ------------------------------------------------------------------------------- vec envs, logs


def test_two_envs(tmp_path):
    venv = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    model = DVPMC("MlpPolicy", venv, seed=0, **tiny_dvpmc_kwargs())
    model.learn(300)
    assert model.num_timesteps == 300
    assert model.replay_buffer.size() == 150  # transitions per env
    obs = venv.reset()
    assert obs.shape == (2, 3)
    actions, state = model.predict(obs, deterministic=True)
    check_actions(actions, venv.action_space, (2, 1))
    assert state[0].shape == (2, model.horizon, 1)  # one warm start per env
    # The training envs keep their own memory, which predict() neither reads nor changes.
    assert model._planner_state is not None and model._planner_state[0].shape == (2, model.horizon, 1)
    before = [a.copy() for a in model._planner_state]
    model.predict(obs[0], deterministic=True)
    assert all(np.array_equal(a, b) for a, b in zip(before, model._planner_state, strict=True))
    with pytest.raises(ValueError, match="memory is for 2 envs but 1 observations"):
        model.predict(obs[:1], state=state)


def test_dummy_vec_env_with_episode_start_resets_warm_start():
    model = DVPMC("MlpPolicy", DummyVecEnv([lambda: gym.make("Pendulum-v1")] * 2), seed=0, **tiny_dvpmc_kwargs())
    obs = np.zeros((2, 3), np.float32)
    obs[:, 0] = 1.0
    _, state = model.predict(obs, deterministic=True)
    before = th.as_tensor(state[0])
    captured = {}
    planner = model.policy.planner
    original = planner._optimize

    def spy(obs, memory, score_fn, generator, proposals):
        captured["init"] = memory["plan"].clone()
        return original(obs, memory, score_fn, generator, proposals)

    planner._optimize = spy
    model.predict(obs, state=state, episode_start=np.array([True, False]), deterministic=True)
    assert th.equal(captured["init"][0], th.zeros_like(before[0]))
    assert th.equal(captured["init"][1], before[1])


def test_warm_start_dropped_when_an_episode_ends_during_learning():
    # Env 0 ends its episodes every 5 steps, env 1 every 7: right after an episode ends, that env's
    # plan starts from scratch while the other env keeps its shifted plan.
    venv = DummyVecEnv([lambda: ToyEnv(episode_length=5), lambda: ToyEnv(episode_length=7)])
    model = DVPMC("MlpPolicy", venv, seed=0, **tiny_dvpmc_kwargs(learning_starts=0, model_gradient_steps=2))
    planner = model.policy.planner
    original = planner._optimize
    init_means = []

    def spy(obs, memory, score_fn, generator, proposals):
        init_means.append(memory["plan"].clone())
        return original(obs, memory, score_fn, generator, proposals)

    planner._optimize = spy
    model.learn(2 * 22)
    assert len(init_means) == 22
    for step, init in enumerate(init_means):
        for env, length in enumerate((5, 7)):
            starts_fresh = step % length == 0
            assert bool((init[env] == 0).all()) == starts_fresh, (step, env)


def test_action_noise_perturbs_the_planned_actions_in_the_normalised_space():
    # The env's bounds are [-2, 2], so a missing scale or clip shows; the second dimension's noise
    # pushes every action past the upper bound, where it must be clipped. SB3's Gaussian noise with
    # a zero std is the constant ``noise``, so the perturbed action is known.
    env = ToyEnv(action_space=gym.spaces.Box(-2.0, 2.0, (2,), np.float32))
    noise = np.array([0.3, 5.0])
    action_noise = NormalActionNoise(mean=noise, sigma=np.zeros(2))
    model = DVPMC("MlpPolicy", env, seed=0, action_noise=action_noise, **tiny_dvpmc_kwargs(learning_starts=0))
    planned = []
    original = model.policy.predict

    def spy(*args, **kwargs):
        action, state = original(*args, **kwargs)
        planned.append(action.copy())
        return action, state

    model.policy.predict = spy  # type: ignore[method-assign]
    model.learn(6)
    stored = model.replay_buffer.actions[: model.replay_buffer.pos, 0]
    expected = np.clip(np.concatenate(planned) / 2.0 + noise, -1.0, 1.0)
    assert len(planned) == 6
    np.testing.assert_allclose(stored, expected, atol=1e-6)
    assert (stored[:, 1] == 1.0).all()


def test_progress_bar_and_cpu_device():
    model = DVPMC("MlpPolicy", "Pendulum-v1", seed=0, device="cpu", **tiny_dvpmc_kwargs())
    model.learn(120, progress_bar=True)
    assert model.num_timesteps == 120
    assert all(p.device.type == "cpu" for p in model.policy.parameters())


@pytest.mark.skipif(not th.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_device_plans_on_gpu(tmp_path):
    model = DVPMC("MlpPolicy", "Pendulum-v1", seed=0, device="cuda", **tiny_dvpmc_kwargs())
    model.learn(120)
    assert all(p.device.type == "cuda" for p in model.policy.parameters())
    obs = sample_observations(gym.make("Pendulum-v1"), 3)
    model.save(tmp_path / "cuda_model.zip")
    loaded = DVPMC.load(tmp_path / "cuda_model.zip", device="cuda")
    before = model.predict(obs, deterministic=True)[0]
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], before, atol=1e-5)


# ------------------------------------------------------------------------ probabilistic ensemble


def test_ensemble_dvpmc_learns_predicts_and_round_trips(tmp_path):
    ensemble_kwargs = {"n_members": 3, "n_particles": 6, "propagation": "ts1", "uncertainty_penalty": 0.5}
    kwargs = tiny_dvpmc_kwargs(learning_starts=100, population_size=16, n_elites=4, dynamics_model="ensemble")
    model = DVPMC("MlpPolicy", "InvertedPendulum-v5", seed=0, ensemble_kwargs=ensemble_kwargs, **kwargs)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(300, log_interval=1)
    assert model.num_timesteps == 300 and model._n_model_fits >= 3
    rows = read_progress(tmp_path)
    for key in ("model/dynamics_loss", "model/dynamics_val_loss", "model/dynamics_val_nll", "model/ensemble_spread"):
        values = logged_values(rows, key)
        assert values and all(np.isfinite(values)), key
    assert logged_values(rows, "model/ensemble_spread")[-1] > 0.0  # the members differ

    env = gym.make("InvertedPendulum-v5")
    obs = sample_observations(env, 4, seed=3)
    actions, _ = model.predict(obs, deterministic=True)
    check_actions(actions, env.action_space, (4, 1))

    model.save(tmp_path / "ensemble.zip")
    loaded = DVPMC.load(tmp_path / "ensemble.zip")
    assert loaded.dynamics_model == "ensemble"
    assert loaded.policy.ensemble_kwargs == ensemble_kwargs
    assert loaded.policy.dynamics.n_members == 3
    for o in obs:
        a1, _ = model.predict(o, deterministic=True)
        a2, _ = loaded.predict(o, deterministic=True)
        np.testing.assert_allclose(a1, a2, atol=1e-6)
    # The diagnostic's open-loop predictions run through the ensemble's mean prediction.
    from sb3_dvpmc.diagnose import open_loop_predictions, predictive_model

    states = sample_observations(env, 6, seed=20)
    predictions = open_loop_predictions(predictive_model(loaded), states, np.zeros((5, 1), np.float32), horizon=2)
    assert predictions.shape == (4, 2, 4) and np.all(np.isfinite(predictions))


@pytest.mark.parametrize("planner", ["cem", "icem"])
def test_plan_noise_adds_the_planners_spread_to_training_actions_only(planner, monkeypatch):
    # A unit "standard normal" draw makes the perturbation the scaled spread itself, so a missing
    # scale, unit conversion or clip shows; evaluation-time predict() stays the planned action.
    env = ToyEnv(action_space=gym.spaces.Box(-2.0, 2.0, (2,), np.float32))
    model = DVPMC("MlpPolicy", env, seed=0, planner=planner, plan_noise_scale=3.0, **tiny_dvpmc_kwargs(learning_starts=0))
    planned, stds = [], []
    original = model.policy.predict

    def spy(*args, **kwargs):
        action, state = original(*args, **kwargs)
        planned.append(action.copy())
        stds.append(model.policy.planned_std(state))
        return action, state

    model.policy.predict = spy  # type: ignore[method-assign]
    monkeypatch.setattr(np.random, "standard_normal", lambda shape: np.ones(shape))
    model.learn(6)
    std = np.concatenate(stds)
    min_std = model.policy.planner.settings.min_std
    assert std.shape == (6, 2) and np.all(std >= min_std - 1e-6) and np.all(std <= 1.0)
    stored = model.replay_buffer.actions[: model.replay_buffer.pos, 0]
    np.testing.assert_allclose(stored, np.clip(np.concatenate(planned) / 2.0 + 3.0 * std, -1.0, 1.0), atol=1e-6)
    assert not np.allclose(stored, np.concatenate(planned) / 2.0)
    # The logger reports the mean noise std over the planned steps (in the normalised range).
    assert model.logger.name_to_value["train/plan_noise_std"] == pytest.approx(3.0 * std.mean(), rel=1e-5)


def test_planned_std_needs_a_planner_with_spread_and_its_state():
    model = DVPMC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_dvpmc_kwargs())
    obs = np.zeros((2, 3), np.float32)
    _, state = model.predict(obs, deterministic=True)
    assert model.policy.planned_std(state).shape == (2, 1)
    with pytest.raises(ValueError, match="needs the state that predict"):
        model.policy.planned_std(None)
    model.set_acting(planner="mppi")
    _, state = model.predict(obs, deterministic=True)
    with pytest.raises(ValueError, match="'mppi' planner refits no spread"):
        model.policy.planned_std(state)


@pytest.mark.parametrize("planner", ["cem", "icem", "mppi", "random"])
def test_the_state_keeps_each_memory_entry_in_its_place(planner):
    # SB3's state is a tuple in the planner's memory order: a mix-up would silently drop the warm start.
    model = DVPMC("MlpPolicy", "Pendulum-v1", seed=0, planner=planner, **tiny_dvpmc_kwargs())
    obs = np.zeros((2, 3), np.float32)
    _, state = model.predict(obs, deterministic=True)
    _, state = model.predict(obs, state=state, deterministic=True)
    initial = model.policy.planner.initial_memory(2)
    memory = model.policy.memory_from_state(state, 2)
    assert memory is not None and list(memory) == list(initial)
    assert all(memory[key].shape == initial[key].shape for key in initial)


def test_a_memory_of_another_planner_starts_afresh():
    model = DVPMC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_dvpmc_kwargs())
    obs = np.zeros((2, 3), np.float32)
    _, state = model.predict(obs, deterministic=True)
    model.set_acting(planner="icem")
    fresh, _ = model.predict(obs, state=None, deterministic=True)
    np.testing.assert_array_equal(model.predict(obs, state=state, deterministic=True)[0], fresh)
    with pytest.raises(ValueError, match="state must be what DVPMC's predict"):
        model.predict(obs, state=[np.zeros((2, 3, 1))])


def test_acting_keys_are_the_models_acting_settings():
    # The benchmark checks a row's planner settings upfront from ACTING_KEYS; a setting missing there
    # would only be checked when its run builds the model.
    from sb3_dvpmc.dvpmc.dvpmc import ACTING_KEYS

    model = DVPMC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_dvpmc_kwargs())
    assert sorted(ACTING_KEYS) == sorted(model.acting_settings())


def test_replan_interval_plans_every_k_steps_in_training_and_predict(tmp_path):
    # Two envs, one plan every 3 env steps: one batched plan per 3 training steps, and predict()
    # with the state it returned plans as rarely; saving keeps the setting and the count.
    venv = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    model = DVPMC("MlpPolicy", venv, seed=0, planner_kwargs={"replan_interval": 3}, **tiny_dvpmc_kwargs())
    assert model.policy.planner.settings.replan_interval == 3
    planner = model.policy.planner
    optimize = planner._optimize
    calls = []

    def counting(*args, **kwargs):
        calls.append(1)
        return optimize(*args, **kwargs)

    planner._optimize = counting  # type: ignore[method-assign]
    model.learn(200)  # 100 steps of each env: 25 random, then 75 planned; Pendulum's episodes are longer
    assert len(calls) == 25
    assert model._planner_state is not None and len(model._planner_state) == 3  # plan, action_std, steps_left

    obs = venv.reset()
    calls.clear()
    state = None
    actions = []
    for _ in range(6):
        action, state = model.predict(obs, state=state, deterministic=True)
        actions.append(action)
    assert len(calls) == 2
    # Without the state, every call plans from scratch (SB3's stateless interface).
    model.predict(obs, deterministic=True)
    assert len(calls) == 3

    model.save(tmp_path / "model.zip")
    loaded = DVPMC.load(tmp_path / "model.zip")
    assert loaded.planner_kwargs == {"replan_interval": 3}
    assert loaded.policy.planner.settings.replan_interval == 3
    state = None
    for action in actions:
        loaded_action, state = loaded.predict(obs, state=state, deterministic=True)
        np.testing.assert_allclose(loaded_action, action, atol=1e-6)
    # Back to planning at every step.
    loaded.set_acting(planner_kwargs={})
    _, state = loaded.predict(obs, deterministic=True)
    assert len(state) == 2


def test_replan_interval_longer_than_the_horizon_is_refused():
    with pytest.raises(ValueError, match=r"Invalid DVPMC hyperparameter replan_interval=4: .*between 1 and horizon=3"):
        DVPMC("MlpPolicy", "Pendulum-v1", planner_kwargs={"replan_interval": 4}, **tiny_dvpmc_kwargs(horizon=3))
