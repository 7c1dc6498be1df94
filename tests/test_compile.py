"""The optional torch.compile planning path: same plans as eager execution, nothing extra saved."""

import numpy as np
import torch as th

from sb3_dvpmc import DVPMC


def test_compiled_planning_models_plan_like_the_eager_ones_and_save_cleanly(tmp_path):
    model = DVPMC(
        "MlpPolicy", "Pendulum-v1", seed=0, learning_starts=50, population_size=32, n_elites=4, horizon=4,
        model_train_freq=50, model_gradient_steps=20, policy_kwargs=dict(compile_models=True),
    )
    model.learn(120)
    policy = model.policy
    assert set(policy._compiled) >= {"dynamics", "value", "reward_model"}
    assert all(isinstance(fn, th.nn.Module) for fn in policy._compiled.values())
    obs = np.array([[0.2, -0.9, 0.4], [1.0, 0.0, -2.0]], dtype=np.float32)
    compiled = model.predict(obs, deterministic=True)[0]
    policy.compile_models = False
    eager = model.predict(obs, deterministic=True)[0]
    np.testing.assert_allclose(compiled, eager, atol=1e-5)

    policy.compile_models = True
    model.save(tmp_path / "compiled.zip")
    loaded = DVPMC.load(tmp_path / "compiled.zip")
    assert loaded.policy.compile_models and loaded.policy._compiled == {}
    assert not any("_orig_mod" in key for key in loaded.policy.state_dict())
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], eager, atol=1e-5)


def test_the_rollout_steps_with_the_compiled_dynamics_model(monkeypatch):
    model = DVPMC(
        "MlpPolicy", "Pendulum-v1", seed=0, population_size=8, n_elites=2, horizon=2, policy_kwargs=dict(compile_models=True)
    )
    policy = model.policy
    rollout = policy.make_rollout()
    compiled = policy._compiled["dynamics"]
    assert rollout.dynamics is compiled and compiled is not policy.dynamics
    calls = []
    original = type(compiled).__call__

    def spy(self, *args, **kwargs):
        calls.append(self)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(type(compiled), "__call__", spy)
    rollout.score(th.zeros(1, 3), th.zeros(1, 4, 2, 1))
    assert sum(module is compiled for module in calls) == 2  # both steps of the horizon went through the compiled copy
