"""The data-source study (MPC-MFRL's Sec. 4.4): saved datasets, the fitting protocol, the test error, a tiny end-to-end run."""

import csv
import json

import numpy as np
import pytest
import torch as th

from sb3_dvpmc.benchmark import data_source, protocol
from sb3_dvpmc.benchmark.__main__ import main as benchmark_main


def linear_system(actions: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    """Transitions of s' = s + 0.5 a (2-D state, 2-D action), states uniform in [-1, 1]."""
    obs = np.random.default_rng(seed).uniform(-1, 1, size=(len(actions), 2)).astype(np.float32)
    next_obs = obs + 0.5 * actions
    return {"obs": obs, "actions": actions, "next_obs": next_obs, "rewards": next_obs[:, 0].copy()}


def test_a_model_fitted_on_the_test_distribution_has_the_lower_test_error():
    rng = np.random.default_rng(0)
    wide = linear_system(rng.uniform(-1, 1, size=(2000, 2)).astype(np.float32), seed=1)
    narrow = linear_system(np.clip(0.8 + 0.05 * rng.standard_normal((2000, 2)), -1, 1).astype(np.float32), seed=2)
    test = data_source.held_out([linear_system(rng.uniform(-1, 1, size=(2000, 2)).astype(np.float32), seed=3)], 500, seed=0)
    assert len(test["obs"]) == 500
    errors = {}
    for name, train in (("wide", wide), ("narrow", narrow)):
        dynamics, reward_model = data_source.fresh_models(2, 2, [32, 32])
        data_source.refit(dynamics, reward_model, train, gradient_steps=300, seed=0)
        errors[name] = data_source.model_error(dynamics, test)
    # The wide data cover the test actions; the narrow data (actions near 0.8) extrapolate badly.
    assert errors["wide"] < 0.1 < errors["narrow"]


def test_test_error_is_in_units_of_the_variance_of_state_differences():
    test = linear_system(np.random.default_rng(0).uniform(-1, 1, size=(1000, 2)).astype(np.float32), seed=0)
    mean_delta = th.as_tensor((test["next_obs"] - test["obs"]).mean(axis=0))

    class MeanDifference(th.nn.Module):
        def forward(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
            return obs + mean_delta

    class Exact(th.nn.Module):
        def forward(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
            return obs + 0.5 * action

    assert data_source.model_error(MeanDifference(), test) == pytest.approx(1.0, abs=0.01)  # type: ignore[arg-type]
    assert data_source.model_error(Exact(), test) == pytest.approx(0.0, abs=1e-6)  # type: ignore[arg-type]


def test_refit_starts_afresh_and_is_seeded():
    data = linear_system(np.random.default_rng(0).uniform(-1, 1, size=(500, 2)).astype(np.float32), seed=0)
    first, reward_first = data_source.fresh_models(2, 2, [16])
    data_source.refit(first, reward_first, data, gradient_steps=50, seed=3)
    again = {k: v.clone() for k, v in first.state_dict().items()}
    data_source.refit(first, reward_first, data, gradient_steps=50, seed=3)  # same seed: the same weights again
    for key, value in first.state_dict().items():
        th.testing.assert_close(value, again[key])


def test_first_transitions_and_a_short_dataset():
    data = {"obs": np.arange(10.0)[:, None]}
    assert data_source.first(data, 4)["obs"].ravel().tolist() == [0.0, 1.0, 2.0, 3.0]
    with pytest.raises(ValueError, match="holds 10 transitions, fewer than the checkpoint 11"):
        data_source.first(data, 11)


def test_a_buffer_smaller_than_the_budget_is_refused_before_training():
    model, _ = protocol.make_algo("dvpmc", "Pendulum-v1", 0, {"buffer_size": 100})
    with pytest.raises(ValueError, match="holds 100 transitions, fewer than the budget of 200"):
        protocol.check_dataset_fits(model, 200)


def test_the_study_needs_two_seeds_and_saved_datasets(tmp_path):
    with pytest.raises(ValueError, match="at least 2 seeds"):
        data_source.study(str(tmp_path), "Pendulum-v1", 1, [100])
    with pytest.raises(ValueError, match=r"No dataset .*mpcmfrl_seed0_dataset\.npz.*--save-datasets"):
        data_source.study(str(tmp_path), "Pendulum-v1", 2, [100])


def test_tiny_study_end_to_end(tmp_path):
    out = tmp_path / "bench"
    tiny_mpcmfrl = {"n_steps": 64, "batch_size": 32, "n_critic_updates": 2, "n_samples": 8, "n_elites": 2, "horizon": 2}
    tiny_mpc = {"objective": "reward", "planner": "random", "population_size": 16, "horizon": 2, "learning_starts": 64}
    argv = ["--env", "Pendulum-v1", "--algos", "mpcmfrl", "dvpmc-mpc-random", "--seeds", "2", "--budget", "128"]
    argv += ["--eval-freq", "64", "--eval-episodes", "1", "--workers", "1", "--out", str(out), "--ratio-to", "mf_d"]
    argv += ["--save-models", "--save-datasets"]
    kwargs = {"mpcmfrl": {**tiny_mpcmfrl, "model_gradient_steps": 5}, "dvpmc-mpc-random": tiny_mpc}
    argv += ["--algo-kwargs", json.dumps(kwargs)]
    benchmark_main(argv)
    saved = data_source.load_dataset(protocol.dataset_path(str(out), "dvpmc-mpc-random", 0))
    assert len(saved["obs"]) == 128 and set(saved) == {"obs", "actions", "next_obs", "rewards", "terminated"}
    assert np.abs(saved["actions"]).max() <= 1.0  # scaled actions; Pendulum's bounds are +-2
    # Pendulum's observation is (cos, sin, angular velocity): consecutive transitions chain up.
    np.testing.assert_allclose(saved["next_obs"][:-1][:, :2], saved["obs"][1:][:, :2], atol=1e-6)

    data_source.main(
        ["--env", "Pendulum-v1", "--out", str(out), "--seeds", "2", "--checkpoints", "64", "128"]
        + ["--gradient-steps", "20", "--test-size", "40", "--eval-episodes", "1"]
    )
    with open(out / "data_source.csv") as f:
        results = list(csv.DictReader(f))
    assert {(r["scheme"], r["seed"], r["timesteps"]) for r in results} == {
        (scheme, str(seed), str(step)) for scheme in ("policy", "random_mpc") for seed in (0, 1) for step in (64, 128)
    }
    for r in results:
        assert float(r["test_error"]) > 0 and np.isfinite(float(r["test_error_on_policy"]))
        assert -2000.0 < float(r["mean_return"]) <= 0.0  # one Pendulum episode with MPC-MFRL acting
    assert (out / "data_source.png").stat().st_size > 0
    assert "| policy (mpcmfrl) | test_error |" in (out / "data_source.md").read_text()
