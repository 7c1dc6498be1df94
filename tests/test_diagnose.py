"""The model diagnostic on both algorithms: real trajectories in each model's own frame, open-loop predictions."""

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnvWrapper, VecNormalize

from sb3_dvpmc import DVPMC, MPCMFRL
from sb3_dvpmc.diagnose import horizon_errors, open_loop_predictions, predictive_model, real_episode
from tests.helpers import tiny_dvpmc_kwargs, tiny_mpcmfrl_kwargs


class RawObservations(VecEnvWrapper):
    """Records the raw observations the env returns (below any VecNormalize)."""

    def __init__(self, venv):
        super().__init__(venv)
        self.seen: list[np.ndarray] = []

    def reset(self):
        obs = self.venv.reset()
        self.seen.append(obs[0].copy())
        return obs

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self.seen.append(infos[0]["terminal_observation"].copy() if dones[0] else obs[0].copy())
        return obs, rewards, dones, infos


def trained(algo: str) -> tuple[object, VecNormalize, RawObservations]:
    raw = RawObservations(make_vec_env("Pendulum-v1", n_envs=1, seed=0))
    venv = VecNormalize(raw, gamma=0.99)
    if algo == "dvpmc":
        model = DVPMC("MlpPolicy", venv, seed=0, **tiny_dvpmc_kwargs(model_gradient_steps=100))
    else:
        model = MPCMFRL("MlpPolicy", venv, seed=0, **tiny_mpcmfrl_kwargs(model_gradient_steps=100))
    model.learn(256)
    venv.training = False  # the statistics stay those the models were fitted with
    return model, venv, raw


@pytest.mark.parametrize("algo", ["dvpmc", "mpcmfrl"])
def test_real_episode_is_in_the_frame_the_model_was_trained_in(algo):
    model, venv, raw = trained(algo)
    raw.seen.clear()
    states, actions = real_episode(model, venv, n_steps=30)
    assert states.shape == (31, 3) and actions.shape == (30, 1)
    seen = np.asarray(raw.seen[:31], dtype=np.float32)
    # DVPMC's models see what its value model sees (VecNormalize'd); MPCMFRL's see the raw env.
    expected = venv.normalize_obs(seen) if algo == "dvpmc" else seen
    np.testing.assert_allclose(states, expected, atol=1e-4)
    assert not np.allclose(venv.normalize_obs(seen), seen, atol=0.1)  # the two frames really differ here

    # The plot's 1-step error is the model's own training loss on these transitions: the squared
    # error of the standardised state differences.
    policy = predictive_model(model)
    predictions = open_loop_predictions(policy, states, actions, horizon=1)
    dynamics = policy.dynamics
    delta_std = dynamics.delta_normalizer.std.numpy()
    diagnosed = np.mean(((predictions[:, 0] - states[1:]) / delta_std) ** 2)
    with th.no_grad():
        loss = dynamics.loss(th.as_tensor(states[:-1]), th.as_tensor(actions), th.as_tensor(states[1:])).item()
    assert diagnosed == pytest.approx(loss, rel=1e-4)
    assert loss < 1.0  # a fitted model: better than predicting the mean state difference
    errors = horizon_errors(states, open_loop_predictions(policy, states, actions, horizon=4))
    assert errors.shape == (4, 3) and np.all(np.isfinite(errors))


def test_agents_without_a_dynamics_model_are_refused():
    from stable_baselines3 import SAC

    with pytest.raises(ValueError, match="no learned dynamics model to diagnose.*DVPMC, MPCMFRL"):
        predictive_model(SAC("MlpPolicy", "Pendulum-v1"))
