"""
The contract every algorithm configuration keeps with Stable-Baselines3 users (issue 12): learn,
repeatable deterministic predict, the planner's memory in SB3's ``state``, save/load, the replay
buffer file, resuming, callbacks, VecEnvs, VecNormalize, TensorBoard, the progress bar, changing
acting settings with ``set_acting`` and refusing bad settings.

Every test runs on each configuration of :data:`tests.helpers.CONTRACT_CONFIGS` (DVPMC and MPCMFRL,
each with the deterministic model and with the ensemble) on Pendulum-v1, with tiny settings.
"""

import copy
from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecNormalize
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from .helpers import (
    CONTRACT_CONFIGS,
    AlgoConfig,
    CountingCallback,
    StepCounter,
    check_actions,
    pendulum,
    sample_observations,
    short_eval_env,
)


def _ids(configs: list[AlgoConfig]) -> list[str]:
    return [config.name for config in configs]


def only(predicate: Any) -> pytest.MarkDecorator:
    """Run a test on the configurations for which ``predicate(config)`` holds."""
    chosen = [config for config in CONTRACT_CONFIGS if predicate(config)]
    return pytest.mark.parametrize("config", chosen, ids=_ids(chosen), indirect=True, scope="module")


@pytest.fixture(scope="module", params=CONTRACT_CONFIGS, ids=_ids(CONTRACT_CONFIGS))
def config(request: pytest.FixtureRequest) -> AlgoConfig:
    return request.param


@pytest.fixture(scope="module")
def trained(config: AlgoConfig) -> Any:
    """The configuration after ``config.learn_steps`` env steps on Pendulum-v1, shared by the tests that only predict."""
    model = config.make()
    model.learn(config.learn_steps)
    return model


@pytest.fixture(scope="module")
def saved(config: AlgoConfig, trained: Any, tmp_path_factory: pytest.TempPathFactory) -> Any:
    """The file of the trained model, for tests that change a copy of it."""
    path = tmp_path_factory.mktemp(config.name) / "model.zip"
    trained.save(path)
    return path


@pytest.fixture(scope="module")
def obs5() -> np.ndarray:
    """Five true Pendulum-v1 states."""
    return sample_observations(pendulum(), 5, seed=10)


def predict(model: Any, obs: np.ndarray, **kwargs: Any) -> np.ndarray:
    return model.predict(obs, deterministic=True, **kwargs)[0]


# ------------------------------------------------------------------------------ learn, predict


def test_learn_then_actions_are_inside_the_action_space(config, trained, obs5):
    assert trained.num_timesteps == config.learn_steps
    space = trained.action_space
    for deterministic in (True, False):
        check_actions(trained.predict(obs5[0], deterministic=deterministic)[0], space, space.shape)
        check_actions(trained.predict(obs5, deterministic=deterministic)[0], space, (5, *space.shape))
    set_random_seed(0)
    sampled = [trained.predict(obs5, deterministic=False)[0] for _ in range(3)]
    assert any(not np.allclose(sampled[0], other) for other in sampled[1:])  # stochastic predict samples


def test_deterministic_predict_is_a_function_of_its_arguments(trained, obs5):
    single = predict(trained, obs5[0])
    batch = predict(trained, obs5)
    # Calls on other batch sizes and observations in between change nothing.
    predict(trained, obs5[:2] + 0.1)
    predict(trained, obs5[3] - 0.1)
    np.testing.assert_array_equal(predict(trained, obs5[0]), single)
    np.testing.assert_array_equal(predict(trained, obs5), batch)
    np.testing.assert_array_equal(predict(trained, obs5, state=None), batch)
    # Handing the returned state back at the start of episodes is the same as no state.
    for obs, action in ((obs5, batch), (obs5[0], single)):
        _, state = trained.predict(obs, state=None, deterministic=True)
        n = 1 if obs.ndim == 1 else len(obs)
        again = predict(trained, obs, state=state, episode_start=np.ones(n, dtype=bool))
        np.testing.assert_array_equal(again, action)


@only(lambda config: config.planner_memory)
def test_planner_memory_travels_in_state(config, trained, obs5):
    cold, memory = trained.predict(obs5, state=None, deterministic=True)
    assert isinstance(memory, tuple) and memory
    assert all(isinstance(part, np.ndarray) and np.all(np.isfinite(part)) for part in memory)
    kept = copy.deepcopy(memory)
    warm, next_memory = trained.predict(obs5, state=memory, episode_start=np.zeros(5, dtype=bool), deterministic=True)
    check_actions(warm, trained.action_space, (5, *trained.action_space.shape))
    assert isinstance(next_memory, tuple)
    # The memory handed in is read, not changed in place ...
    assert all(np.array_equal(a, b) for a, b in zip(memory, kept, strict=True))
    # ... and a warm start from it is itself repeatable, and plans from somewhere else than a cold start.
    np.testing.assert_array_equal(predict(trained, obs5, state=kept, episode_start=np.zeros(5, dtype=bool)), warm)
    assert not np.allclose(warm, cold)
    # A single observation gets a memory too.
    _, single_memory = trained.predict(obs5[0], state=None, deterministic=True)
    assert isinstance(single_memory, tuple) and single_memory


@only(lambda config: not config.planner_memory)
def test_memoryless_lookahead_ignores_state(config, trained, obs5):
    cold, state = trained.predict(obs5, state=None, deterministic=True)
    assert state is None or all(isinstance(part, np.ndarray) for part in state)
    np.testing.assert_array_equal(predict(trained, obs5, state=state, episode_start=np.zeros(5, dtype=bool)), cold)


def test_evaluate_policy_leaves_deterministic_predict_alone(trained, obs5):
    before = predict(trained, obs5)
    mean_reward, _ = evaluate_policy(trained, short_eval_env("Pendulum-v1", 20), n_eval_episodes=1, deterministic=True)
    assert np.isfinite(mean_reward)
    np.testing.assert_array_equal(predict(trained, obs5, state=None), before)


def test_evaluation_leaves_the_training_memory_alone(config):
    model = config.make()
    model.learn(config.learn_steps // 2)
    never_evaluated = copy.deepcopy(model)
    evaluate_policy(model, short_eval_env("Pendulum-v1", 20), n_eval_episodes=1, deterministic=True)
    # Training goes on exactly as if there had been no evaluation: the same actions, the same data.
    start, more = model.num_timesteps, max(20, config.rollout_steps)
    for twin in (model, never_evaluated):
        set_random_seed(1)
        twin.learn(more, reset_num_timesteps=False)
    assert model.num_timesteps == never_evaluated.num_timesteps >= start + more
    end = model.num_timesteps
    buffer, reference = model.replay_buffer, never_evaluated.replay_buffer
    np.testing.assert_array_equal(buffer.actions[start:end], reference.actions[start:end])
    np.testing.assert_array_equal(buffer.next_observations[start:end], reference.next_observations[start:end])


# ------------------------------------------------------------------------------- persistence


def test_save_load_predicts_like_the_saved_model(config, trained, obs5, tmp_path):
    expected_batch, expected_single = predict(trained, obs5), predict(trained, obs5[0])  # asked before saving
    trained.save(tmp_path / "model.zip")
    loaded = config.algo.load(tmp_path / "model.zip")
    np.testing.assert_allclose(predict(loaded, obs5), expected_batch, atol=1e-6)
    np.testing.assert_allclose(predict(loaded, obs5[0]), expected_single, atol=1e-6)
    np.testing.assert_allclose(predict(loaded, obs5), predict(trained, obs5), atol=1e-6)  # and after
    assert loaded.num_timesteps == trained.num_timesteps


def test_dynamics_model_setting_survives_save_load(config, saved):
    loaded = config.algo.load(saved)
    assert loaded.dynamics_model == config.kwargs.get("dynamics_model", "deterministic")
    if config.ensemble:
        for key, value in config.kwargs["ensemble_kwargs"].items():
            assert loaded.ensemble_kwargs[key] == value, key


def test_replay_buffer_file_round_trip(config, trained, tmp_path):
    trained.save_replay_buffer(tmp_path / "buffer.pkl")
    n = trained.replay_buffer.size()
    assert n > 0
    other = config.make(seed=1)
    other.load_replay_buffer(tmp_path / "buffer.pkl")
    assert other.replay_buffer.size() == n
    np.testing.assert_array_equal(other.replay_buffer.observations[:n], trained.replay_buffer.observations[:n])
    np.testing.assert_array_equal(other.replay_buffer.actions[:n], trained.replay_buffer.actions[:n])


def test_learn_resumes_with_reset_num_timesteps_false(config):
    first, second = 100, 60
    model = config.make()
    model.learn(first)
    after_first = model.num_timesteps
    model.learn(second, reset_num_timesteps=False)
    if config.rollout_steps == 1:
        assert after_first == first and model.num_timesteps == first + second
    else:  # SB3's on-policy learners run whole rollouts
        assert model.num_timesteps >= first + second and model.num_timesteps % config.rollout_steps == 0
        assert model.num_timesteps < first + second + 2 * config.rollout_steps
    assert model.replay_buffer.size() == model.num_timesteps  # one env: every step was stored, none lost


# --------------------------------------------------------------------------------- callbacks


def test_callbacks_see_every_step_and_eval_callback_writes_evaluations(config, tmp_path):
    model = config.make()
    counter = CountingCallback()
    evaluation = EvalCallback(
        short_eval_env("Pendulum-v1", 20), eval_freq=64, n_eval_episodes=1, log_path=str(tmp_path), verbose=0
    )
    model.learn(128, callback=CallbackList([counter, evaluation]))
    assert model.num_timesteps == 128
    assert counter.started and counter.ended and counter.n_steps == 128
    evaluations = np.load(tmp_path / "evaluations.npz")
    np.testing.assert_array_equal(evaluations["timesteps"], [64, 128])
    assert evaluations["results"].shape == (2, 1) and np.all(np.isfinite(evaluations["results"]))


# ------------------------------------------------------------------------- vec envs, logging


def test_two_envs_learn_and_predict_a_batch_of_two(config):
    venv = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    model = config.make(venv)
    model.learn(128)
    assert model.num_timesteps == 128
    assert model.replay_buffer.size() == 64  # transitions per env
    obs = venv.reset()
    actions = predict(model, obs)
    check_actions(actions, venv.action_space, (2, *venv.action_space.shape))
    np.testing.assert_array_equal(predict(model, obs), actions)


def test_vec_normalize_learns_predicts_and_saves_with_its_statistics(config, obs5, tmp_path):
    venv = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1, seed=0))
    model = config.make(venv)
    model.learn(128)
    actions = predict(model, venv.normalize_obs(obs5))
    check_actions(actions, venv.action_space, (5, *venv.action_space.shape))
    model.save(tmp_path / "model.zip")
    venv.save(tmp_path / "vec_normalize.pkl")

    loaded_venv = VecNormalize.load(str(tmp_path / "vec_normalize.pkl"), make_vec_env("Pendulum-v1", n_envs=1, seed=1))
    loaded_venv.training = False
    np.testing.assert_array_equal(loaded_venv.obs_rms.mean, venv.obs_rms.mean)
    loaded = config.algo.load(tmp_path / "model.zip", env=loaded_venv)
    assert loaded.get_vec_normalize_env() is loaded_venv
    np.testing.assert_allclose(predict(loaded, loaded_venv.normalize_obs(obs5)), actions, atol=1e-6)


def test_tensorboard_log_and_progress_bar(config, tmp_path):
    model = config.make(pendulum(max_episode_steps=32), tensorboard_log=str(tmp_path))
    model.learn(64, log_interval=1, progress_bar=True)
    assert model.num_timesteps == 64
    events = list(tmp_path.rglob("events.out.tfevents.*"))
    assert len(events) == 1
    accumulator = EventAccumulator(str(events[0]))
    accumulator.Reload()
    assert "model/dynamics_loss" in accumulator.Tags()["scalars"]


# --------------------------------------------------------------------------- acting settings


def test_set_acting_changes_how_a_trained_model_acts(config, saved, obs5):
    model = config.algo.load(saved)
    default_horizon = model.horizon
    assert default_horizon != 2
    before = predict(model, obs5)
    model.set_acting(horizon=2)
    assert model.horizon == 2
    assert not np.allclose(predict(model, obs5), before)  # the new horizon is used
    model.set_acting(horizon=default_horizon)
    np.testing.assert_array_equal(predict(model, obs5), before)


def assert_acting(model: Any, settings: dict[str, Any]) -> None:
    for key, value in settings.items():
        if key == "planner_kwargs":
            assert {name: model.planner_kwargs[name] for name in value} == value
        else:
            assert getattr(model, key) == value, key


def test_set_acting_accepts_every_acting_setting(config, saved, obs5, tmp_path):
    model = config.algo.load(saved)
    space = model.action_space
    for key, value in config.acting.items():
        model.set_acting(**{key: value})
        assert_acting(model, {key: value})
        check_actions(predict(model, obs5), space, (5, *space.shape))
    if "lookahead" in config.acting:  # lookahead off: the plain base policy acts
        np.testing.assert_array_equal(predict(model, obs5), model.base.predict(obs5, deterministic=True)[0])
    model.save(tmp_path / "model.zip")
    loaded = config.algo.load(tmp_path / "model.zip")
    assert_acting(loaded, config.acting)
    np.testing.assert_allclose(predict(loaded, obs5), predict(model, obs5), atol=1e-6)


def test_set_acting_refuses_unknown_keys_bad_values_and_plain_assignment(config, saved):
    model = config.algo.load(saved)
    horizon = model.horizon
    with pytest.raises(ValueError, match="horizn"):
        model.set_acting(horizn=2)
    with pytest.raises(ValueError, match="gamma"):  # a training setting, not an acting one
        model.set_acting(gamma=0.5)
    with pytest.raises(ValueError, match="horizon"):
        model.set_acting(horizon=0)
    assert model.horizon == horizon  # nothing changed by a refused call
    for key in config.acting:
        with pytest.raises(AttributeError, match="set_acting"):
            setattr(model, key, copy.deepcopy(config.acting[key]))
    assert model.horizon == horizon


def test_acting_settings_survive_save_load(config, saved, obs5, tmp_path):
    model = config.algo.load(saved)
    model.set_acting(horizon=2)
    expected = predict(model, obs5)
    model.save(tmp_path / "model.zip")
    loaded = config.algo.load(tmp_path / "model.zip")
    assert loaded.horizon == 2
    np.testing.assert_allclose(predict(loaded, obs5), expected, atol=1e-6)


# ------------------------------------------------------------------------------ torch threads


class ThreadsSeen(BaseCallback):
    """Records torch's thread count at every step of learn()."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: set[int] = set()

    def _on_step(self) -> bool:
        self.seen.add(th.get_num_threads())
        return True


@pytest.mark.parametrize("num_threads", [2, None])
def test_learn_and_predict_run_with_num_threads_and_restore_torchs_setting(config, num_threads, obs5):
    model = config.make(num_threads=num_threads)
    before = th.get_num_threads()
    seen = ThreadsSeen()
    model.learn(config.rollout_steps, callback=seen)
    assert seen.seen == {before if num_threads is None else num_threads}
    assert th.get_num_threads() == before
    called = []
    original = model.policy.predict

    def spy(*args: Any, **kwargs: Any) -> Any:
        called.append(th.get_num_threads())
        return original(*args, **kwargs)

    model.policy.predict = spy  # type: ignore[method-assign]
    model.predict(obs5, deterministic=True)
    assert called == [before if num_threads is None else num_threads] and th.get_num_threads() == before


# ------------------------------------------------------------------------------ bad settings

BAD_SETTINGS = [
    "gamma-twice",
    "planner-twice",
    "horizon-twice",
    "unknown-planner",
    "horizon-0",
    "bad-ensemble-kwargs",
    "num-threads-0",
]


def bad_setting(config: AlgoConfig, case: str) -> tuple[dict[str, Any], list[str]]:
    """The keyword arguments of a bad setting of ``config`` and the words its ValueError must contain."""
    policy_kwargs = config.kwargs.get("policy_kwargs", {})
    other_planner = "mppi" if config.planner_key == "planner" else "cem"
    cases = {
        "gamma-twice": ({"gamma": 0.9, "policy_kwargs": {**policy_kwargs, "gamma": 0.5}}, ["gamma", "policy_kwargs"]),
        "planner-twice": (
            {"policy_kwargs": {**policy_kwargs, config.planner_key: other_planner}},
            [config.planner_key, "policy_kwargs"],
        ),
        "horizon-twice": ({"policy_kwargs": {**policy_kwargs, "horizon": 4}}, ["horizon", "policy_kwargs"]),
        "unknown-planner": ({config.planner_key: "no_such_planner"}, ["no_such_planner"]),
        "horizon-0": ({"horizon": 0}, ["horizon"]),
        "num-threads-0": ({"num_threads": 0}, ["num_threads"]),
        "bad-ensemble-kwargs": (
            ({"ensemble_kwargs": {"n_members": 0, "n_particles": 2}}, ["n_members"])
            if config.ensemble
            else ({"ensemble_kwargs": {"n_members": 2}}, ["ensemble_kwargs"])  # only for dynamics_model="ensemble"
        ),
    }
    return cases[case]


@pytest.mark.parametrize("case", BAD_SETTINGS)
def test_bad_settings_fail_before_any_env_step(config, case):
    overrides, words = bad_setting(config, case)
    env = StepCounter(pendulum())
    with pytest.raises(ValueError) as error:
        config.make(env, **overrides).learn(config.rollout_steps)
    for word in words:
        assert word in str(error.value), (word, str(error.value))
    assert env.n_steps == 0
