"""Bad input: unsupported spaces, invalid hyperparameters and non-finite data fail loudly with ValueError."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import NStepReplayBuffer
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

from sb3_dvpmc import DVPMC

from .helpers import PointGoalEnv, ToyEnv, tiny_dvpmc_kwargs

BOX_OBS = spaces.Box(-1.0, 1.0, (3,), np.float32)
BOX_ACT = spaces.Box(-1.0, 1.0, (2,), np.float32)


@pytest.mark.parametrize(
    "action_space, match",
    [
        (spaces.MultiDiscrete([3, 2]), "MultiDiscrete"),
        (spaces.MultiBinary(3), "MultiBinary"),
        (spaces.Discrete(4), "Discrete"),
    ],
)
def test_non_box_action_spaces_are_rejected(action_space, match):
    with pytest.raises(ValueError, match=rf"action space.*\({match}\).*continuous"):
        DVPMC("MlpPolicy", ToyEnv(BOX_OBS, action_space))


def test_discrete_cartpole_is_rejected():
    with pytest.raises(ValueError, match=r"action space Discrete\(2\)"):
        DVPMC("MlpPolicy", "CartPole-v1")


def test_image_observations_are_rejected():
    env = ToyEnv(spaces.Box(0, 255, (64, 64, 3), np.uint8), BOX_ACT)
    with pytest.raises(ValueError, match="image or multi-dimensional observations"):
        DVPMC("MlpPolicy", env)


def test_multi_dimensional_observations_are_rejected():
    env = ToyEnv(spaces.Box(-1.0, 1.0, (4, 2), np.float32), BOX_ACT)
    with pytest.raises(ValueError, match="multi-dimensional observations"):
        DVPMC("MlpPolicy", env)


def test_non_box_observations_are_rejected():
    with pytest.raises(ValueError, match=r"observation space Discrete\(5\)"):
        DVPMC("MlpPolicy", ToyEnv(spaces.Discrete(5), BOX_ACT))


DICT_OBS = spaces.Dict(
    {
        "observation": spaces.Box(-1.0, 1.0, (3,), np.float32),
        "achieved_goal": spaces.Box(-1.0, 1.0, (2,), np.float32),
        "desired_goal": spaces.Box(-1.0, 1.0, (2,), np.float32),
    }
)


def test_dict_observations_without_her_are_rejected():
    with pytest.raises(ValueError, match="Dict observation space.*without HerReplayBuffer"):
        DVPMC("MlpPolicy", ToyEnv(DICT_OBS, BOX_ACT))


def test_her_on_an_env_without_compute_reward_is_rejected():
    with pytest.raises(ValueError, match="needs an env with a method compute_reward.*has no compute_reward"):
        DVPMC("MultiInputPolicy", ToyEnv(DICT_OBS, BOX_ACT), replay_buffer_class=HerReplayBuffer)


def test_n_step_targets_on_goal_based_tasks_are_rejected():
    with pytest.raises(ValueError, match=r"n-step TD targets \(n_steps=3.*Box observations only"):
        DVPMC("MultiInputPolicy", PointGoalEnv(), replay_buffer_class=HerReplayBuffer, n_steps=3)


def test_value_expansion_on_goal_based_tasks_is_rejected():
    with pytest.raises(ValueError, match=r"value_expansion is supported for Box observations only"):
        DVPMC(
            "MultiInputPolicy", PointGoalEnv(), replay_buffer_class=HerReplayBuffer, prior_fraction=0.25, value_expansion=2
        )


@pytest.mark.parametrize("name", ["value_rollout_steps", "value_improvement_samples"])
def test_imagined_value_targets_on_goal_based_tasks_are_rejected(name):
    with pytest.raises(ValueError, match=rf"{name} is supported for Box observations only"):
        DVPMC("MultiInputPolicy", PointGoalEnv(), replay_buffer_class=HerReplayBuffer, **{name: 3})


@pytest.mark.parametrize("setting", [{"value_learner": "sac"}, {"actor_critic_kwargs": {"net_arch": [8]}}])
def test_value_learner_settings_in_policy_kwargs_are_rejected(setting):
    # DVPMC owns them (the actor-critic's networks come through sac_kwargs' policy_kwargs).
    with pytest.raises(ValueError, match=rf"Setting given twice: DVPMC\({next(iter(setting))}="):
        DVPMC("MlpPolicy", ToyEnv(BOX_OBS, BOX_ACT), policy_kwargs=setting)


def test_sac_value_learner_on_goal_based_tasks_is_rejected():
    with pytest.raises(ValueError, match=r"value_learner='sac' is supported for Box observations only"):
        DVPMC("MultiInputPolicy", PointGoalEnv(), replay_buffer_class=HerReplayBuffer, value_learner="sac")


def test_n_step_buffer_with_another_gamma_is_rejected():
    # The buffer's returns would be discounted with 0.99, the bootstrap with 0.9.
    with pytest.raises(ValueError, match=r"gamma=0\.99.*algorithm's gamma is 0\.9"):
        DVPMC("MlpPolicy", ToyEnv(BOX_OBS, BOX_ACT), gamma=0.9, replay_buffer_class=NStepReplayBuffer)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"horizon": 0}, r"horizon=0"),
        ({"horizon": 2.5}, r"horizon=2\.5"),
        ({"population_size": 0}, r"population_size=0"),
        ({"population_size": 8, "n_elites": 9}, r"n_elites=9.*population_size=8"),
        ({"n_elites": 0}, r"n_elites=0"),
        ({"n_iterations": 0}, r"n_iterations=0"),
        ({"objective": "return"}, r"objective='return'.*\['value', 'reward_value', 'reward'\]"),
        ({"planner": "pets"}, r"planner='pets'"),
        ({"planner": "icem", "population_size": 8, "n_elites": 9}, r"n_elites=9.*population_size=8"),
        ({"planner": "mppi", "n_iterations": 0}, r"n_iterations=0"),
        ({"planner": "mppi", "planner_kwargs": {"temperature": 0.0}}, r"temperature=0\.0"),
        ({"planner": "mppi", "planner_kwargs": {"noise_std": [0.1, -0.2]}}, r"noise_std=\[0\.1, -0\.2\]"),
        ({"planner": "icem", "planner_kwargs": {"noise_beta": -1.0}}, r"noise_beta=-1\.0"),
        ({"planner_kwargs": {"noise_beta": -0.5}}, r"noise_beta=-0\.5"),
        ({"planner": "icem", "planner_kwargs": {"keep_elites": 2.0}}, r"keep_elites=2\.0"),
        ({"planner": "icem", "planner_kwargs": {"decay": 0.5}}, r"decay=0\.5"),
        ({"model_train_freq": 0}, r"model_train_freq=0"),
        ({"model_train_freq": "step"}, r"model_train_freq='step'"),
        ({"model_gradient_steps": 0}, r"model_gradient_steps=0"),
        ({"model_batch_size": True}, r"model_batch_size=True"),
        ({"validation_fraction": 1.0}, r"validation_fraction=1\.0"),
        ({"gamma": 1.5}, r"gamma=1\.5"),
        ({"tau": 0.0}, r"tau=0\.0"),
        ({"n_steps": 0}, r"n_steps=0"),
        ({"n_steps": 2.0}, r"n_steps=2\.0"),
        ({"n_values": 0}, r"n_values=0: it must be an integer >= 1"),
        ({"n_values": 2.0}, r"n_values=2\.0"),
        ({"n_values": True}, r"n_values=True"),
        ({"n_values": 3, "value_penalty": -0.5}, r"value_penalty=-0\.5: it must be a finite number >= 0"),
        ({"n_values": 3, "value_penalty": float("inf")}, r"value_penalty=inf"),
        ({"value_penalty": 1.0}, r"value_penalty=1\.0 needs n_values >= 2"),
        ({"value_expansion": -1, "prior_fraction": 0.25}, r"value_expansion=-1: it must be an integer >= 0"),
        ({"value_expansion": 2.0, "prior_fraction": 0.25}, r"value_expansion=2\.0: it must be an integer"),
        ({"value_expansion": 3}, r"value_expansion=3: it needs the policy prior.*prior_fraction > 0"),
        ({"value_expansion": 3, "prior_fraction": 0.25, "objective": "value"}, r"value_expansion=3.*objective='reward_value'"),
        ({"value_rollout_steps": -1}, r"value_rollout_steps=-1: it must be an integer >= 0"),
        ({"value_rollout_steps": 5.0}, r"value_rollout_steps=5\.0: it must be an integer"),
        ({"value_rollout_steps": 5, "objective": "value"}, r"value_rollout_steps=5.*objective='reward_value'"),
        ({"value_rollout_steps": 5, "objective": "reward"}, r"value_rollout_steps=5.*not 'reward'"),
        ({"value_rollout_noise": -0.1}, r"value_rollout_noise=-0\.1: it must be a finite number >= 0"),
        ({"value_rollout_noise": float("nan")}, r"value_rollout_noise=nan"),
        ({"value_rollout_noise": True}, r"value_rollout_noise=True"),
        ({"value_improvement_samples": -1}, r"value_improvement_samples=-1: it must be an integer >= 0"),
        ({"value_improvement_samples": 4.0}, r"value_improvement_samples=4\.0: it must be an integer"),
        ({"value_improvement_samples": 4, "objective": "value"}, r"value_improvement_samples=4.*objective='reward_value'"),
        ({"value_improvement_noise": -0.1}, r"value_improvement_noise=-0\.1: it must be a finite number >= 0"),
        ({"value_improvement_noise": float("inf")}, r"value_improvement_noise=inf"),
        ({"plan_noise_scale": -0.1}, r"plan_noise_scale=-0\.1: it must be a finite number >= 0"),
        ({"plan_noise_scale": float("nan")}, r"plan_noise_scale=nan"),
        ({"plan_noise_scale": True}, r"plan_noise_scale=True"),
        ({"plan_noise_scale": 1.0, "planner": "mppi"}, r"plan_noise_scale=1\.0:.*'mppi' planner.*\['cem', 'icem'\]"),
        ({"plan_noise_scale": 1.0, "planner": "random"}, r"plan_noise_scale=1\.0:.*'random' planner"),
        ({"value_expectile": 1.0}, r"value_expectile=1\.0: it must be a number in \(0, 1\)"),
        ({"value_expectile": 0.0}, r"value_expectile=0\.0"),
        ({"value_expectile": float("nan")}, r"value_expectile=nan"),
        ({"value_expectile": "0.7"}, r"value_expectile='0\.7'"),
        ({"value_expectile": 0.7, "objective": "reward"}, r"value_expectile=0\.7: objective='reward' learns no value"),
        ({"value_learner": "q"}, r"value_learner='q': supported value learners are \['td', 'sac'\]"),
        ({"value_learner": "sac", "objective": "reward"}, r"value_learner='sac': objective='reward' scores without a value"),
        ({"value_learner": "sac", "n_values": 3}, r"n_values=3: it shapes the TD-learned value model"),
        ({"value_learner": "sac", "value_expectile": 0.7}, r"value_expectile=0\.7: it shapes the TD-learned value"),
        ({"value_learner": "sac", "value_rollout_steps": 3}, r"value_rollout_steps=3: it shapes the TD-learned value"),
        ({"value_learner": "sac", "value_improvement_samples": 4}, r"value_improvement_samples=4: it shapes the TD-learned"),
        (
            {"value_learner": "sac", "policy_kwargs": {"value_layer_norm": True}},
            r"value_layer_norm=True: it shapes the TD-learned value",
        ),
        (
            {"value_learner": "sac", "policy_kwargs": {"value_normalize_input": True}},
            r"value_normalize_input=True: it shapes the TD-learned value",
        ),
        ({"value_learner": "sac", "sac_kwargs": {"buffer_size": 10}}, r"sac_kwargs=.*unknown keys \['buffer_size'\]"),
        ({"value_learner": "sac", "sac_kwargs": [("tau", 0.1)]}, r"sac_kwargs=.*it must be a dict"),
        ({"sac_kwargs": {"tau": 0.1}}, r"sac_kwargs=.*value_learner='sac' only"),
        ({"score_lambda": 0.0}, r"score_lambda=0\.0: it must be a number in \(0, 1\]"),
        ({"score_lambda": float("inf")}, r"score_lambda=inf: it must be a number in \(0, 1\]"),
        ({"score_lambda": 0.9, "objective": "value"}, r"score_lambda=0\.9 mixes k-step returns.*not 'value'"),
        ({"model_loss_steps": 0}, r"model_loss_steps=0: it must be an integer >= 1"),
        ({"model_loss_steps": 2.5}, r"model_loss_steps=2\.5: it must be an integer >= 1"),
        ({"model_loss_steps": True}, r"model_loss_steps=True: it must be an integer >= 1"),
        ({"model_loss_decay": 0.0}, r"model_loss_decay=0\.0: it must be a number in \(0, 1\]"),
        ({"model_loss_decay": 1.5}, r"model_loss_decay=1\.5: it must be a number in \(0, 1\]"),
        ({"model_loss_decay": float("nan")}, r"model_loss_decay=nan: it must be a number in \(0, 1\]"),
        (
            {"model_loss_steps": 3, "dynamics_model": "ensemble"},
            r"model_loss_steps=3: the multi-step loss trains dynamics_model='deterministic' only, not 'ensemble'",
        ),
    ],
)
def test_invalid_hyperparameters_are_rejected(kwargs, match):
    with pytest.raises(ValueError, match=r"Invalid DVPMC hyperparameter " + match):
        DVPMC("MlpPolicy", ToyEnv(BOX_OBS, BOX_ACT), **kwargs)


def test_set_acting_refuses_a_planner_without_spread_under_plan_noise():
    model = DVPMC("MlpPolicy", ToyEnv(BOX_OBS, BOX_ACT), plan_noise_scale=1.0, **tiny_dvpmc_kwargs())
    with pytest.raises(ValueError, match=r"plan_noise_scale=1\.0:.*'mppi' planner"):
        model.set_acting(planner="mppi")
    assert model.planner == "cem" and model.policy.planner.settings.name == "cem"  # nothing changed
    model.set_acting(planner="icem")  # a planner with a spread is accepted
    assert model.policy.planner.settings.name == "icem"


def test_invalid_planner_setting_is_rejected():
    with pytest.raises(ValueError, match=r"smoothing=1\.5"):
        DVPMC("MlpPolicy", ToyEnv(BOX_OBS, BOX_ACT), planner_kwargs={"smoothing": 1.5})


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_predict_rejects_non_finite_observations(bad):
    model = DVPMC("MlpPolicy", ToyEnv(BOX_OBS, BOX_ACT), **tiny_dvpmc_kwargs())
    obs = np.zeros(3, np.float32)
    assert model.predict(obs)[0].shape == (2,)
    obs[1] = bad
    with pytest.raises(ValueError, match="non-finite observation"):
        model.predict(obs)
    with pytest.raises(ValueError, match="non-finite observation"):
        model.predict(np.stack([np.zeros(3, np.float32), obs]), deterministic=True)


@pytest.mark.parametrize("step", [5, 70])  # during the random warm-up and while planning
def test_learn_rejects_nan_reward(step):
    model = DVPMC("MlpPolicy", ToyEnv(BOX_OBS, BOX_ACT, nan_reward_at=step), **tiny_dvpmc_kwargs())
    with pytest.raises(ValueError, match="non-finite reward"):
        model.learn(100)
    assert model.replay_buffer.size() == step - 1  # nothing non-finite entered the buffer
    assert np.all(np.isfinite(model.replay_buffer.rewards))


@pytest.mark.parametrize("step", [5, 70])
def test_learn_rejects_nan_observation(step):
    model = DVPMC("MlpPolicy", ToyEnv(BOX_OBS, BOX_ACT, nan_obs_at=step), **tiny_dvpmc_kwargs())
    with pytest.raises(ValueError, match="non-finite observation"):
        model.learn(100)
    assert model.replay_buffer.size() == step - 1
    assert np.all(np.isfinite(model.replay_buffer.observations))


def test_learn_rejects_nan_terminal_observation():
    # The NaN arrives with the last step of an episode: the VecEnv resets, so it is only in the
    # terminal observation of the info dict.
    model = DVPMC("MlpPolicy", ToyEnv(BOX_OBS, BOX_ACT, episode_length=10, nan_obs_at=10), **tiny_dvpmc_kwargs())
    with pytest.raises(ValueError, match="non-finite terminal observation"):
        model.learn(30)


def test_save_refuses_nan_weights(tmp_path):
    model = DVPMC("MlpPolicy", gym.make("Pendulum-v1"), **tiny_dvpmc_kwargs())
    model.save(tmp_path / "ok.zip")
    assert (tmp_path / "ok.zip").exists()
    with th.no_grad():
        model.policy.dynamics.net[0].weight[0, 0] = float("nan")
    for name in ("bad.zip", "bad"):
        with pytest.raises(ValueError, match=r"Refusing to save.*dynamics\.net\.0\.weight"):
            model.save(tmp_path / name)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ok.zip"]


def test_save_refuses_inf_in_normaliser(tmp_path):
    model = DVPMC("MlpPolicy", gym.make("Pendulum-v1"), **tiny_dvpmc_kwargs())
    model.policy.value_target.net[-1].bias.data.fill_(float("inf"))
    with pytest.raises(ValueError, match="value_target"):
        model.save(tmp_path / "bad.zip")
    assert not (tmp_path / "bad.zip").exists()


@pytest.mark.parametrize(
    "planner_kwargs, match",
    [
        ({"temperature": 1.0}, r"planner_kwargs.*unknown keys"),
        ({"horizon": 5}, r"planner_kwargs.*\['horizon'\] are DVPMC parameters"),
    ],
)
def test_unknown_or_duplicated_planner_kwargs_are_named(planner_kwargs, match):
    with pytest.raises(ValueError, match=match):
        DVPMC("MlpPolicy", "Pendulum-v1", planner_kwargs=planner_kwargs)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"dynamics_model": "gp"}, r"dynamics_model='gp'.*'deterministic', 'ensemble'"),
        ({"ensemble_kwargs": {"n_members": 3}}, r"ensemble_kwargs.*only apply to dynamics_model='ensemble'"),
        ({"dynamics_model": "ensemble", "ensemble_kwargs": {"n_members": 0}}, r"n_members=0.*>= 1"),
        ({"dynamics_model": "ensemble", "ensemble_kwargs": {"n_particles": 0}}, r"n_particles=0.*>= 1"),
        ({"dynamics_model": "ensemble", "ensemble_kwargs": {"propagation": "ts"}}, r"propagation='ts'.*'ts1', 'tsinf'"),
        ({"dynamics_model": "ensemble", "ensemble_kwargs": {"uncertainty_penalty": -1.0}}, r"uncertainty_penalty=-1\.0"),
        ({"dynamics_model": "ensemble", "ensemble_kwargs": {"particles": 4}}, r"Unknown ensemble_kwargs keys \['particles'\]"),
        ({"dynamics_model": "ensemble", "policy_kwargs": {"batch_norm": True}}, r"batch_norm=True.*ensemble"),
        ({"policy_kwargs": {"value_layer_norm": "yes"}}, r"value_layer_norm='yes'; use True or False"),
        ({"policy_kwargs": {"value_normalize_input": 1}}, r"value_normalize_input=1; use True, False or None"),
    ],
)
def test_invalid_model_settings_are_rejected_before_any_env_is_built(kwargs, match):
    # An env id that does not exist: building it would fail with gymnasium's error instead.
    with pytest.raises(ValueError, match=r"Invalid DVPMC hyperparameter.*" + match):
        DVPMC("MlpPolicy", "NoSuchEnv-v0", **kwargs)


@pytest.mark.parametrize(
    "planner, planner_kwargs, match",
    [
        (
            "cem",
            {"temperature": 1.0},
            r"unknown keys \['temperature'\]; 'cem' accepts "
            r"\['init_std', 'min_std', 'noise_beta', 'replan_interval', 'smoothing'\]",
        ),
        (
            "mppi",
            {"init_std": 0.5},
            r"unknown keys \['init_std'\]; 'mppi' accepts \['noise_std', 'replan_interval', 'smoothing', 'temperature'\]",
        ),
        # DVPMC's own settings are set once, as DVPMC(n_elites=...), whatever the planner.
        ("mppi", {"n_elites": 3}, r"\['n_elites'\] are DVPMC parameters"),
        ("icem", {"temperature": 1.0, "population_size": 8}, r"\['population_size'\] are DVPMC parameters"),
        ("icem", {"temperature": 1.0}, r"unknown keys \['temperature'\]; 'icem' accepts"),
    ],
)
def test_planner_kwargs_are_checked_against_the_chosen_planner(planner, planner_kwargs, match):
    with pytest.raises(ValueError, match=r"Invalid DVPMC hyperparameter planner_kwargs=.*" + match):
        DVPMC("MlpPolicy", ToyEnv(BOX_OBS, BOX_ACT), planner=planner, planner_kwargs=planner_kwargs)


def test_mppi_noise_std_per_action_dimension_must_fit_the_action_space():
    model = DVPMC("MlpPolicy", ToyEnv(BOX_OBS, BOX_ACT), planner="mppi", planner_kwargs={"noise_std": [0.1, 0.3]})
    assert model.policy.planner.settings.noise_std == (0.1, 0.3)
    with pytest.raises(ValueError, match=r"noise_std=\[0\.1, 0\.2, 0\.3\].*action_dim=2"):
        DVPMC("MlpPolicy", ToyEnv(BOX_OBS, BOX_ACT), planner="mppi", planner_kwargs={"noise_std": [0.1, 0.2, 0.3]})
