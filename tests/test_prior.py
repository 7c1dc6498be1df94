"""The policy prior of DVPMC: behaviour cloning, the actor trained through the model, proposals, and planning."""

import numpy as np
import pytest
import torch as th

from sb3_dvpmc import DVPMC
from sb3_dvpmc.common.models import PredictiveModel
from sb3_dvpmc.common.prior import PolicyPrior, fit_prior, fit_prior_through_model
from sb3_dvpmc.common.rollout import ImaginedRollout


def test_behaviour_cloning_recovers_the_executed_policy():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(2000, 3)).astype(np.float32)
    actions = np.tanh(obs @ np.array([[0.8, -0.3], [0.1, 0.5], [-0.6, 0.2]], dtype=np.float32))
    th.manual_seed(0)
    prior = PolicyPrior(3, 2, [64, 64])
    optimizer = th.optim.Adam(prior.parameters(), lr=3e-3)
    untrained = prior.loss(th.as_tensor(obs), th.as_tensor(actions)).item()
    fit_prior(prior, optimizer, obs, actions, gradient_steps=600, batch_size=256)
    trained = prior.loss(th.as_tensor(obs), th.as_tensor(actions)).item()
    assert trained < 0.05 * untrained and trained < 2e-3


def _integrator_rollout(horizon_value: bool) -> tuple[ImaginedRollout, PredictiveModel]:
    # A learned model whose weights must stay untouched, and a known integrator s' = s + 0.5 a with
    # reward -s'^2 (and, with horizon_value, the terminal value -10 s^2): the best action is a = -2 s,
    # clipped to [-1, 1].
    model = PredictiveModel(1, 1, [8])

    def dynamics(obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        return model(obs, action) * 0.0 + obs + 0.5 * action  # through the model's graph, with no effect

    def reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        return -(next_obs[:, 0] ** 2)

    value = (lambda obs: -10.0 * obs[:, 0] ** 2) if horizon_value else None
    rollout = ImaginedRollout(model, value, reward, None, "reward_value", 0.9, dynamics_fn=dynamics)
    return rollout, model


@pytest.mark.parametrize("horizon", [1, 3])
def test_the_actor_trained_through_the_model_finds_the_best_action(horizon):
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1.5, 1.5, size=(2000, 1)).astype(np.float32)
    th.manual_seed(0)
    prior = PolicyPrior(1, 1, [64, 64])
    rollout, model = _integrator_rollout(horizon_value=True)
    before = [p.detach().clone() for p in model.parameters()]
    optimizer = th.optim.Adam(prior.parameters(), lr=3e-3)
    loss = fit_prior_through_model(prior, optimizer, obs, rollout, horizon, gradient_steps=500, batch_size=256)
    assert np.isfinite(loss)
    test = th.linspace(-1.2, 1.2, 25).unsqueeze(1)
    with th.no_grad():
        assert th.allclose(prior(test), (-2.0 * test).clamp(-1.0, 1.0), atol=0.1)
    # Only the prior learns: the model's weights are unchanged and got no gradients.
    assert all(th.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))
    assert all(p.grad is None for p in model.parameters())


def test_the_actor_sees_past_its_horizon_only_through_the_value():
    # A one-step actor without a terminal value would answer a = -2 s (towards s' = 0). With the
    # terminal value -10 (s - 1)^2 the best next state is s' = 0.9: the value must pull it there.
    rng = np.random.default_rng(1)
    obs = rng.uniform(-0.2, 0.2, size=(1000, 1)).astype(np.float32)
    rollout, _ = _integrator_rollout(horizon_value=False)
    rollout.value_fn = lambda o: -10.0 * (o[:, 0] - 1.0) ** 2
    th.manual_seed(0)
    prior = PolicyPrior(1, 1, [32])
    optimizer = th.optim.Adam(prior.parameters(), lr=3e-3)
    fit_prior_through_model(prior, optimizer, obs, rollout, 1, gradient_steps=400, batch_size=256)
    with th.no_grad():
        # max over a of -(s + a/2)^2 - 9 (s + a/2 - 1)^2: s + a/2 = 0.9, so a = 1.8 - 2 s, clipped to 1.
        assert prior(th.zeros(1, 1)).item() > 0.95


def test_proposals_follow_the_prior_through_the_model():
    prior = PolicyPrior(2, 1, [8], noise_std=0.3)
    # A prior that always answers +0.5, and a model that adds the action to the first state entry.
    with th.no_grad():
        for p in prior.net.parameters():
            p.zero_()
        prior.net[-1].bias.fill_(float(np.arctanh(0.5)))
    states: list[th.Tensor] = []

    def dynamics(obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        states.append(obs)
        return obs + th.cat([action, th.zeros_like(action)], dim=-1)

    obs = th.tensor([[0.0, 1.0], [5.0, 2.0], [9.0, 3.0]])
    gen = th.Generator().manual_seed(0)
    rollout = ImaginedRollout(PredictiveModel(2, 1, [4]), None, None, None, "reward_value", 1.0, dynamics_fn=dynamics)
    proposals = prior.propose(obs, rollout, n_proposals=16, horizon=4, generator=gen)
    assert proposals.shape == (3, 16, 4, 1)
    assert proposals.abs().max() <= 1.0
    # The first proposal of every env is the noise-free prior; the others are noisy around it.
    assert th.allclose(proposals[:, 0], th.full((3, 4, 1), 0.5), atol=1e-6)
    assert proposals[:, 1:].std() > 0.1 and abs(proposals[:, 1:].mean().item() - 0.5) < 0.15
    # One batched model call per step with every env's proposals, starting from its own state.
    assert len(states) == 4 and states[0].shape == (48, 2)
    assert th.equal(states[0].view(3, 16, 2)[:, 0], obs)
    expected = obs[:, 0, None, None] + proposals[..., 0].cumsum(dim=-1)[:, :, :-1]
    assert th.allclose(th.stack([s.view(3, 16, 2)[..., 0] for s in states[1:]], dim=-1), expected, atol=1e-5)


def test_the_prior_learns_from_planned_actions_only_and_proposes_in_planning():
    model = DVPMC("MlpPolicy", "Pendulum-v1", seed=0, learning_starts=120, population_size=16, n_elites=4, horizon=3,
                  n_iterations=1, model_train_freq=60, model_gradient_steps=20, prior_fraction=0.25)
    assert model.policy.n_proposals == 4
    # The warm-up actions (the first 120 transitions) are uniform random: the prior must skip them.
    model.learn(100)
    assert not bool(model.policy.prior_fitted)
    model.learn(200, reset_num_timesteps=False)
    assert bool(model.policy.prior_fitted)
    planned = model._planned_transitions(200)
    assert planned[0] == 120 and planned[-1] == 199

    calls = {}
    original = model.policy.planner.plan

    def spy(obs, score_fn, memory=None, generator=None, proposals=None):
        calls["proposals"] = proposals
        return original(obs, score_fn, memory, generator=generator, proposals=proposals)

    model.policy.planner.plan = spy  # type: ignore[method-assign]
    obs = np.zeros((1, 3), dtype=np.float32)
    obs[0, 0] = 1.0
    model.predict(obs, deterministic=True)
    assert calls["proposals"].shape == (1, 4, 3, 1)


def test_a_saved_prior_acts_the_same_after_load(tmp_path):
    model = DVPMC("MlpPolicy", "Pendulum-v1", seed=1, learning_starts=60, population_size=16, n_elites=4, horizon=3,
                  n_iterations=1, model_train_freq=60, model_gradient_steps=10, prior_fraction=0.5)
    model.learn(150)
    obs = np.array([[0.3, 0.9, -0.2]], dtype=np.float32)
    model.save(tmp_path / "m.zip")
    before = model.predict(obs, deterministic=True)[0]
    loaded = DVPMC.load(tmp_path / "m.zip")
    assert bool(loaded.policy.prior_fitted) and loaded.policy.n_proposals == 8
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], before, atol=1e-6)


@pytest.mark.parametrize("dynamics_model", ["deterministic", "ensemble"])
def test_dvpmc_trains_the_value_prior_from_all_states_and_keeps_it_after_load(dynamics_model, tmp_path):
    ensemble = {}
    if dynamics_model == "ensemble":
        ensemble = dict(ensemble_kwargs=dict(n_members=2, n_particles=2, uncertainty_penalty=0.5))
    model = DVPMC("MlpPolicy", "Pendulum-v1", seed=2, learning_starts=60, population_size=16, n_elites=4, horizon=3,
                  n_iterations=1, model_train_freq=60, model_gradient_steps=10, prior_fraction=0.25,
                  prior_objective="value", policy_kwargs=dict(prior_horizon=2), dynamics_model=dynamics_model, **ensemble)
    prior = model.policy.prior
    assert prior is not None and model.policy.prior_horizon == 2
    untrained = [p.detach().clone() for p in prior.parameters()]
    # The value objective needs no planned actions: the first fit, on warm-up data only, trains it.
    model.learn(61)
    assert bool(model.policy.prior_fitted)
    assert np.isfinite(model.logger.name_to_value["model/prior_loss"])
    assert not all(th.equal(a, b) for a, b in zip(untrained, prior.parameters(), strict=True))
    model.learn(100, reset_num_timesteps=False)
    model.save(tmp_path / "m.zip")
    loaded = DVPMC.load(tmp_path / "m.zip")
    assert loaded.prior_objective == "value" and loaded.policy.prior_objective == "value"
    assert loaded.policy.prior_horizon == 2
    obs = np.array([[0.3, 0.9, -0.2]], dtype=np.float32)
    before = model.predict(obs, deterministic=True)[0]
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], before, atol=1e-6)


def test_bad_prior_objective_or_horizon_is_refused_before_training():
    with pytest.raises(ValueError, match=r"prior_objective='bc'.*\['imitation', 'value', 'actor'\]"):
        DVPMC("MlpPolicy", "Pendulum-v1", prior_fraction=0.25, prior_objective="bc")
    with pytest.raises(ValueError, match=r"prior_objective='actor': the proposals come from the actor of value_learner='sac'"):
        DVPMC("MlpPolicy", "Pendulum-v1", prior_fraction=0.25, prior_objective="actor")
    with pytest.raises(ValueError, match="prior_horizon=0: it must be an integer >= 1"):
        DVPMC("MlpPolicy", "Pendulum-v1", prior_fraction=0.25, prior_objective="value", policy_kwargs=dict(prior_horizon=0))


@pytest.mark.parametrize("fraction", [-0.1, 1.0, 2])
def test_bad_prior_fraction_is_refused_before_training(fraction):
    with pytest.raises(ValueError, match="prior_fraction"):
        DVPMC("MlpPolicy", "Pendulum-v1", prior_fraction=fraction)
