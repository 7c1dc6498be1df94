"""
The probabilistic ensemble behind the dynamics-model interface: bootstrapping, validation logs,
calibrated variances, soft bounds, TS-1 and TS-inf, and the settings that build it.
"""

import numpy as np
import pytest
import torch as th

from sb3_dvpmc.common.ensemble import ProbabilisticEnsemble, check_ensemble_settings, make_dynamics
from sb3_dvpmc.common.model_fitting import fit_transition_models, validation_split
from sb3_dvpmc.common.models import DynamicsModel, PredictiveModel


def transitions(n: int, obs_dim: int = 3, action_dim: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    """A smooth deterministic system s' = s + 0.1 * tanh(W [s, a])."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(n, action_dim)).astype(np.float32)
    w = np.random.default_rng(99).normal(size=(obs_dim + action_dim, obs_dim))
    next_obs = (obs + 0.1 * np.tanh(np.concatenate([obs, actions], axis=1) @ w)).astype(np.float32)
    return {"obs": obs, "actions": actions, "next_obs": next_obs, "rewards": np.zeros(n, dtype=np.float32)}


def fit(ensemble: ProbabilisticEnsemble, data: dict[str, np.ndarray], steps: int, lr: float = 3e-3) -> dict[str, float]:
    optimizer = th.optim.Adam(ensemble.parameters(), lr=lr)
    return fit_transition_models(ensemble, None, optimizer, data, gradient_steps=steps, batch_size=128)


def test_all_members_run_in_one_batched_matmul_per_layer():
    ensemble = ProbabilisticEnsemble(3, 2, [16, 16], n_members=4)
    layers = [ensemble.hidden[0], ensemble.hidden[2], ensemble.head]
    assert [tuple(layer.weight.shape) for layer in layers] == [(4, 5, 16), (4, 16, 16), (4, 16, 6)]
    calls = []
    original = th.baddbmm

    def counting(*args, **kwargs):
        calls.append(args[1].shape)
        return original(*args, **kwargs)

    th.baddbmm = counting
    try:
        mean, logvar = ensemble.member_forward(th.randn(4, 7, 3), th.randn(4, 7, 2))
    finally:
        th.baddbmm = original
    assert len(calls) == 3 and all(shape[0] == 4 for shape in calls)
    assert mean.shape == logvar.shape == (4, 7, 3)


def test_member_forward_is_each_member_on_its_own_rows():
    ensemble = ProbabilisticEnsemble(3, 2, [8], n_members=3)
    obs, action = th.randn(3, 5, 3), th.randn(3, 5, 2)
    mean, logvar = ensemble.member_forward(obs, action)
    for m in range(3):
        # Member m alone: the same rows shown to all members, read back at member m.
        alone_mean, alone_logvar = ensemble.member_forward(obs[m].expand(3, 5, 3), action[m].expand(3, 5, 2))
        th.testing.assert_close(mean[m], alone_mean[m])
        th.testing.assert_close(logvar[m], alone_logvar[m])


def test_forward_is_mean_of_member_means_and_holds_fixed_dims():
    ensemble = ProbabilisticEnsemble(4, 2, [8], fixed_dim=1, n_members=3)
    rng = np.random.default_rng(0)
    ensemble.set_normalizers(rng.normal(size=(50, 4)), rng.normal(size=(50, 4)))
    obs, action = th.randn(6, 4), th.randn(6, 2)
    mean, _ = ensemble.member_forward(obs.expand(3, 6, 4), action.expand(3, 6, 2))
    expected = obs[:, :3] + ensemble.delta_normalizer.unnormalize(mean.mean(dim=0))
    out = ensemble(obs, action)
    th.testing.assert_close(out[:, :3], expected)
    th.testing.assert_close(out[:, 3], obs[:, 3])


def test_members_differ_at_init_and_bootstrap_makes_identical_members_differ():
    data = transitions(400)
    ensemble = ProbabilisticEnsemble(3, 2, [32], n_members=3)
    weights = ensemble.hidden[0].weight
    assert not th.allclose(weights[0], weights[1])
    # Identical members (member 0 copied everywhere) and identical data: only the bootstrap separates them.
    with th.no_grad():
        for param in (ensemble.hidden[0].weight, ensemble.hidden[0].bias, ensemble.head.weight, ensemble.head.bias):
            param.copy_(param[:1].expand_as(param))
    obs, action = th.as_tensor(data["obs"][:50]), th.as_tensor(data["actions"][:50])
    assert ensemble.spread(obs, action).item() == 0.0
    th.manual_seed(0)
    logs = fit(ensemble, data, steps=60)
    assert logs["model/ensemble_spread"] > 0.0
    mean, _ = ensemble.member_forward(obs.expand(3, 50, 3), action.expand(3, 50, 2))
    assert (mean[0] - mean[1]).abs().max() > 1e-3
    for key in ("model/dynamics_loss", "model/dynamics_val_loss", "model/dynamics_val_nll", "model/ensemble_spread"):
        assert np.isfinite(logs[key])


def test_bootstrap_resamples_are_with_replacement_and_per_member():
    th.manual_seed(0)
    ensemble = ProbabilisticEnsemble(3, 2, [8], n_members=4)
    train_idx = th.arange(10, 210)
    ensemble.begin_fit(train_idx)
    boot = ensemble._bootstrap
    assert boot.shape == (4, 200)
    assert th.isin(boot, train_idx).all()
    for row in boot:
        n_unique = len(th.unique(row))
        assert 100 < n_unique < 160  # about 63% of the points appear in a bootstrap resample
    assert not th.equal(boot[0], boot[1])
    shared = train_idx[th.randint(200, (64,))]
    picks = ensemble.minibatch(train_idx, shared)
    assert picks.shape == (4, 64)
    for m in range(4):
        assert th.isin(picks[m], boot[m]).all()
    # Members draw from their own resamples, not the shared draw the reward and termination models train on.
    assert not all(th.equal(picks[m], shared) for m in range(4))
    assert not th.equal(picks[0], picks[1])
    # Every fit draws a new resample.
    ensemble.begin_fit(train_idx)
    assert not th.equal(ensemble._bootstrap, boot)


def test_minibatch_without_begin_fit_draws_a_bootstrap():
    ensemble = ProbabilisticEnsemble(3, 2, [8], n_members=3)
    assert ensemble._bootstrap is None
    train_idx = th.arange(50, 100)
    picks = ensemble.minibatch(train_idx, train_idx[:16])
    assert picks.shape == (3, 16) and th.isin(picks, train_idx).all()
    assert ensemble._bootstrap is not None and ensemble._bootstrap.shape == (3, 50)


def test_fit_trains_every_member_on_its_own_bootstrap_of_the_training_split():
    data = transitions(300)
    ensemble = ProbabilisticEnsemble(3, 2, [16], n_members=3)
    seen = []
    original = ensemble.loss

    def recording(obs, action, next_obs):
        seen.append(obs.shape)
        return original(obs, action, next_obs)

    ensemble.loss = recording  # type: ignore[method-assign]
    th.manual_seed(0)
    fit(ensemble, data, steps=5)
    train_idx, _ = validation_split(300, 0.1)
    boot = ensemble._bootstrap
    assert boot.shape == (3, len(train_idx))
    assert th.isin(boot, th.as_tensor(train_idx)).all()  # drawn from the training split only
    # The training steps see (n_members, batch, obs_dim) minibatches; validation sees one shared batch.
    assert seen[:5] == [th.Size([3, 128, 3])] * 5
    first = boot.clone()
    fit(ensemble, data, steps=1)
    assert not th.equal(ensemble._bootstrap, first)


def test_fitting_lowers_validation_error_of_the_mean():
    data = transitions(1000)
    th.manual_seed(0)
    ensemble = ProbabilisticEnsemble(3, 2, [32, 32], n_members=3)
    before = fit(ensemble, data, steps=1)["model/dynamics_val_loss"]
    after = fit(ensemble, data, steps=300)["model/dynamics_val_loss"]
    assert after < 0.25 * before


def test_ensemble_is_a_dynamics_model_with_its_own_validation_logs():
    data = transitions(200)
    ensemble = ProbabilisticEnsemble(3, 2, [16], n_members=3)
    assert isinstance(ensemble, DynamicsModel)
    ensemble.set_normalizers(data["obs"], data["next_obs"])
    obs, action, next_obs = (th.as_tensor(data[key][:60]) for key in ("obs", "actions", "next_obs"))
    with th.no_grad():
        logs = ensemble.validation_logs(obs, action, next_obs)
        assert set(logs) == {"model/dynamics_val_loss", "model/dynamics_val_nll", "model/ensemble_spread"}
        # The MSE of the ensemble mean (comparable with the deterministic model's), the members' NLL, their spread.
        mean, _ = ensemble.member_forward(obs.expand(3, 60, 3), action.expand(3, 60, 2))
        target = ensemble.target(obs, next_obs)
        assert logs["model/dynamics_val_loss"] == pytest.approx(th.mean((mean.mean(dim=0) - target) ** 2).item(), rel=1e-5)
        assert logs["model/dynamics_val_loss"] == pytest.approx(ensemble.mean_mse(obs, action, next_obs).item(), rel=1e-6)
        assert logs["model/dynamics_val_nll"] == pytest.approx(ensemble.nll(obs, action, next_obs).mean().item(), rel=1e-6)
        assert logs["model/ensemble_spread"] == pytest.approx(mean.var(dim=0, unbiased=False).mean().item(), rel=1e-5)
        assert logs["model/ensemble_spread"] > 0.0
        # The deterministic prediction is the mean of the member means, in standardised and in model units.
        th.testing.assert_close(ensemble.predict_normalized(obs, action), mean.mean(dim=0))
        th.testing.assert_close(ensemble(obs, action), obs + ensemble.delta_normalizer.unnormalize(mean.mean(dim=0)))
    # The target is the standardised state difference.
    th.testing.assert_close(target, (next_obs - obs - ensemble.delta_normalizer.mean) / ensemble.delta_normalizer.std)


def test_predicted_variance_is_calibrated_on_heteroscedastic_data():
    # y = x + eps with std(eps) = 0.02 + 0.1 * (x + 1): an 11-fold range of noise levels.
    rng = np.random.default_rng(0)

    def noise_std(x: np.ndarray) -> np.ndarray:
        return 0.02 + 0.1 * (x + 1.0)

    def sample(n: int) -> dict[str, np.ndarray]:
        x = rng.uniform(-1, 1, size=(n, 1)).astype(np.float32)
        y = (x + noise_std(x) * rng.normal(size=(n, 1))).astype(np.float32)
        return {"obs": x, "actions": np.zeros((n, 1), np.float32), "next_obs": y, "rewards": np.zeros(n, np.float32)}

    th.manual_seed(0)
    ensemble = ProbabilisticEnsemble(1, 1, [32, 32], n_members=3)
    fit(ensemble, sample(4000), steps=1500, lr=5e-3)

    probe = np.array([[-0.8], [-0.4], [0.0], [0.4], [0.8]], dtype=np.float32)
    with th.no_grad():
        mean, logvar = ensemble.member_forward(th.as_tensor(probe).expand(3, 5, 1), th.zeros(3, 5, 1))
    predicted_std = (th.exp(0.5 * logvar) * ensemble.delta_normalizer.std).mean(dim=0).squeeze(-1).numpy()
    np.testing.assert_allclose(predicted_std, noise_std(probe[:, 0]), rtol=0.25)

    test = sample(3000)
    with th.no_grad():
        obs, next_obs = th.as_tensor(test["obs"]), th.as_tensor(test["next_obs"])
        mean, logvar = ensemble.member_forward(obs.expand(3, -1, -1), th.zeros(3, len(obs), 1))
        target = ensemble.delta_normalizer.normalize(next_obs - obs)
        z = (target - mean) * th.exp(-0.5 * logvar)  # one z-score per member and sample
    assert 0.8 < z.var().item() < 1.25


def test_soft_bounds_keep_logvar_within_learned_bounds():
    ensemble = ProbabilisticEnsemble(2, 1, [8], n_members=2)
    with th.no_grad():
        ensemble.max_logvar.fill_(0.3)
        ensemble.min_logvar.fill_(-4.0)
        for sign in (1.0, -1.0):
            ensemble.head.bias.fill_(sign * 1e4)  # raw log-variances far outside the bounds
            _, logvar = ensemble.member_forward(th.randn(2, 20, 2) * 100, th.randn(2, 20, 1))
            # The lower softplus may lift a value at the upper bound by at most log(1 + exp(-(max - min))).
            overshoot = float(np.log1p(np.exp(-4.3)))
            assert logvar.max().item() <= 0.3 + overshoot + 1e-6 and logvar.min().item() >= -4.0 - 1e-6
            assert logvar.mean().item() == pytest.approx(0.3 + overshoot if sign > 0 else -4.0, abs=1e-5)
        ensemble.head.bias.zero_()
        _, logvar = ensemble.member_forward(th.randn(2, 20, 2), th.randn(2, 20, 1))
        assert (logvar < 0.3).all() and (logvar > -4.0).all()


def test_loss_is_summed_member_nll_plus_bound_regulariser():
    ensemble = ProbabilisticEnsemble(2, 1, [8], n_members=3, bound_coef=0.01)
    obs, action, next_obs = th.randn(3, 10, 2), th.randn(3, 10, 1), th.randn(3, 10, 2)
    nll = ensemble.nll(obs, action, next_obs)
    assert nll.shape == (3,)
    bounds = 0.01 * (ensemble.max_logvar.sum() - ensemble.min_logvar.sum())
    th.testing.assert_close(ensemble.loss(obs, action, next_obs), nll.sum() + bounds)
    # Gaussian NLL by hand, member 1.
    mean, logvar = ensemble.member_forward(obs, action)
    target = next_obs[1] - obs[1]  # identity normalisers
    by_hand = 0.5 * (np.log(2 * np.pi) + logvar[1] + (target - mean[1]) ** 2 / logvar[1].exp())
    th.testing.assert_close(nll[1], by_hand.mean(), rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------ trajectory sampling


def member_adds_its_index(n_members: int, obs_dim: int = 2, fixed_dim: int = 0) -> ProbabilisticEnsemble:
    """An ensemble whose member m moves every (moving) state entry by exactly m, with a tiny variance."""
    ensemble = ProbabilisticEnsemble(obs_dim, 1, [], fixed_dim=fixed_dim, n_members=n_members)
    moving = obs_dim - fixed_dim
    with th.no_grad():
        ensemble.head.weight.zero_()
        ensemble.head.bias.zero_()
        ensemble.head.bias[:, 0, :moving] = th.arange(n_members, dtype=th.float32)[:, None]
        ensemble.head.bias[:, 0, moving:] = -30.0  # log-variance at the lower bound
    ensemble.delta_normalizer.set_statistics(0.0, 1.0 - ensemble.delta_normalizer.epsilon)  # std exactly 1
    return ensemble


def roll(ensemble: ProbabilisticEnsemble, batch: int, steps: int, propagation: str, **kwargs) -> th.Tensor:
    """Per-step increments ``(steps, batch)`` of the first state entry: the member of each row at each step."""
    fn = ensemble.make_propagator(batch, propagation, **kwargs)
    state = th.zeros(batch, ensemble.obs_dim)
    increments = []
    with th.no_grad():
        for _ in range(steps):
            next_state = fn(state, th.zeros(batch, 1))
            assert next_state.shape == (batch, ensemble.obs_dim)
            increments.append(next_state[:, 0] - state[:, 0])
            state = next_state
    return th.stack(increments)


@pytest.mark.parametrize("batch", [12, 13, 5])  # a multiple of n_members, and not
def test_tsinf_keeps_every_particle_on_member_i_mod_n(batch):
    members = roll(member_adds_its_index(4), batch, steps=6, propagation="tsinf", sample=False)
    expected = (th.arange(batch) % 4).float().expand(6, batch)
    th.testing.assert_close(members, expected)


@pytest.mark.parametrize("batch", [12, 13])
def test_ts1_redraws_members_every_step_and_uses_all(batch):
    gen = th.Generator().manual_seed(0)
    members = roll(member_adds_its_index(4), batch, steps=20, propagation="ts1", sample=False, generator=gen)
    assert th.allclose(members, members.round())
    members = members.round().long()
    assert ((members >= 0) & (members < 4)).all()
    for step in members:
        counts = th.bincount(step, minlength=4)
        assert counts.min() >= batch // 4 - 1 and counts.max() <= -(-batch // 4)  # balanced groups
        if batch % 4 == 0:
            assert (counts == batch // 4).all()
    changed = (members[1:] != members[:-1]).float().mean().item()
    assert changed > 0.5  # chance of keeping the member is 1/4
    for row in members.T:
        assert len(th.unique(row)) > 1
    # The same generator state gives the same draws.
    again = roll(member_adds_its_index(4), batch, 20, "ts1", sample=False, generator=th.Generator().manual_seed(0))
    th.testing.assert_close(again.round().long(), members)


def test_sampling_noise_follows_the_predicted_std_and_the_generator():
    ensemble = member_adds_its_index(2, obs_dim=1)
    with th.no_grad():
        ensemble.head.bias[:, 0, 1] = 2.0 * np.log(0.5)  # std 0.5 in normalised units
    ensemble.delta_normalizer.set_statistics(1.0, 4.0 - ensemble.delta_normalizer.epsilon)  # times 2 in raw units
    batch = 4000
    fn = ensemble.make_propagator(batch, "tsinf", generator=th.Generator().manual_seed(3))
    with th.no_grad():
        out = fn(th.zeros(batch, 1), th.zeros(batch, 1))[:, 0]
        _, logvar = ensemble.member_forward(th.zeros(2, 1, 1), th.zeros(2, 1, 1))
    raw_std = 2.0 * th.exp(0.5 * logvar[0, 0, 0]).item()  # the soft bounds move it a little below 2 * 0.5
    assert 0.8 < raw_std < 1.0
    member = th.arange(batch) % 2
    for m in (0, 1):
        rows = out[member == m]
        assert rows.mean().item() == pytest.approx(2.0 * m + 1.0, abs=0.06)
        assert rows.std().item() == pytest.approx(raw_std, rel=0.06)
    again = ensemble.make_propagator(batch, "tsinf", generator=th.Generator().manual_seed(3))
    with th.no_grad():
        th.testing.assert_close(again(th.zeros(batch, 1), th.zeros(batch, 1))[:, 0], out)


def test_propagators_hold_fixed_dims_and_mean_matches_forward():
    ensemble = member_adds_its_index(3, obs_dim=3, fixed_dim=1)
    state = th.randn(7, 3)
    with th.no_grad():
        for propagation in ("ts1", "tsinf", "mean"):
            out = ensemble.make_propagator(7, propagation)(state, th.zeros(7, 1))
            th.testing.assert_close(out[:, 2], state[:, 2])
        mean_out = ensemble.make_propagator(7, "mean")(state, th.zeros(7, 1))
        th.testing.assert_close(mean_out, ensemble(state, th.zeros(7, 1)))
        th.testing.assert_close(mean_out[:, :2], state[:, :2] + 1.0)  # mean of 0, 1, 2


def test_propagator_rejects_bad_settings():
    ensemble = member_adds_its_index(2)
    with pytest.raises(ValueError, match="propagation='ts2'"):
        ensemble.make_propagator(4, "ts2")
    fn = ensemble.make_propagator(4, "tsinf")
    with pytest.raises(ValueError, match="batch_size=4"):
        fn(th.zeros(5, 2), th.zeros(5, 1))
    with pytest.raises(ValueError, match="n_members"):
        ProbabilisticEnsemble(2, 1, [4], n_members=0)


@pytest.mark.parametrize(
    "model, kwargs, match",
    [
        ("bayesian", None, "dynamics_model='bayesian'.*'deterministic', 'ensemble'"),
        ("deterministic", {"n_members": 3}, "ensemble_kwargs.*only apply to dynamics_model='ensemble'"),
        ("ensemble", {"n_members": 0}, "n_members=0"),
        ("ensemble", {"n_members": 2.5}, "n_members=2.5"),
        ("ensemble", {"n_particles": 0}, "n_particles=0"),
        ("ensemble", {"propagation": "ts2"}, "propagation='ts2'.*'ts1', 'tsinf', 'mean'"),
        ("ensemble", {"uncertainty_penalty": -0.1}, "uncertainty_penalty=-0.1"),
        ("ensemble", {"uncertainty_penalty": float("nan")}, "uncertainty_penalty=nan"),
        ("ensemble", {"members": 3}, "Unknown ensemble_kwargs keys \\['members'\\]"),
    ],
)
def test_check_ensemble_settings_names_the_bad_parameter(model, kwargs, match):
    with pytest.raises(ValueError, match=match):
        check_ensemble_settings(model, kwargs)


def test_check_ensemble_settings_fills_defaults():
    assert check_ensemble_settings("deterministic", None) == {}
    settings = check_ensemble_settings("ensemble", {"n_particles": 10})
    assert settings == {"n_members": 5, "n_particles": 10, "propagation": "tsinf", "uncertainty_penalty": 0.0}


@pytest.mark.parametrize("batch", [12, 13])
def test_propagator_follows_the_propagation_the_ensemble_was_built_with(batch):
    state = th.zeros(batch, 2)
    for propagation in ("tsinf", "ts1", "mean"):
        ensemble = member_adds_its_index(4)
        ensemble.propagation = propagation
        with th.no_grad():
            # The same generator state, the same draws: the interface's propagator is make_propagator(propagation).
            out = ensemble.propagator(batch, th.Generator().manual_seed(5))(state, th.zeros(batch, 1))
            reference = ensemble.make_propagator(batch, propagation, th.Generator().manual_seed(5))(state, th.zeros(batch, 1))
        th.testing.assert_close(out, reference)
        if propagation == "tsinf":
            th.testing.assert_close(out[:, 0], (th.arange(batch) % 4).float(), atol=0.05, rtol=0.0)  # noise std ~0.007
        if propagation == "mean":
            th.testing.assert_close(out, th.full((batch, 2), 1.5))  # mean of 0, 1, 2, 3, without noise
    # The constructor's settings are what the rollout reads.
    ensemble = ProbabilisticEnsemble(2, 1, [4], n_members=2, n_particles=7, propagation="ts1", uncertainty_penalty=0.3)
    assert (ensemble.n_particles, ensemble.propagation, ensemble.uncertainty_penalty) == (7, "ts1", 0.3)
    defaults = ProbabilisticEnsemble(2, 1, [4])
    settings = (defaults.n_members, defaults.n_particles, defaults.propagation, defaults.uncertainty_penalty)
    assert settings == (5, 20, "tsinf", 0.0)


def test_make_dynamics_builds_either_model():
    deterministic = make_dynamics("deterministic", 4, 2, [8], batch_norm=True, fixed_dim=1)
    assert type(deterministic) is PredictiveModel and isinstance(deterministic, DynamicsModel)
    assert deterministic.fixed_dim == 1 and any(isinstance(m, th.nn.BatchNorm1d) for m in deterministic.modules())
    # The deterministic model: one particle, no penalty, every row moved by its prediction, the shared minibatch.
    assert deterministic.n_particles == 1 and deterministic.uncertainty_penalty == 0.0
    assert deterministic.propagator(10) is None
    shared = th.arange(5)
    assert deterministic.minibatch(th.arange(20), shared) is shared

    kwargs = {"n_members": 3, "n_particles": 6, "propagation": "ts1", "uncertainty_penalty": 1}
    ensemble = make_dynamics("ensemble", 4, 2, [8, 8], fixed_dim=1, ensemble_kwargs=kwargs)
    assert isinstance(ensemble, ProbabilisticEnsemble)
    assert (ensemble.n_members, ensemble.n_particles, ensemble.propagation) == (3, 6, "ts1")
    assert ensemble.uncertainty_penalty == 1.0 and isinstance(ensemble.uncertainty_penalty, float)
    assert ensemble.fixed_dim == 1 and ensemble.moving_dim == 3
    assert [tuple(layer.weight.shape) for layer in (ensemble.hidden[0], ensemble.hidden[2], ensemble.head)] == [
        (3, 5, 8),
        (3, 8, 8),
        (3, 8, 6),
    ]
    default = make_dynamics("ensemble", 4, 2, [8])
    assert (default.n_members, default.n_particles, default.propagation, default.uncertainty_penalty) == (5, 20, "tsinf", 0.0)
    with pytest.raises(ValueError, match="batch_norm=True is not supported with dynamics_model='ensemble'"):
        make_dynamics("ensemble", 4, 2, [8], batch_norm=True)
    with pytest.raises(ValueError, match="only apply to dynamics_model='ensemble'"):
        make_dynamics("deterministic", 4, 2, [8], ensemble_kwargs={"n_particles": 3})
    with pytest.raises(ValueError, match="n_particles=0"):
        make_dynamics("ensemble", 4, 2, [8], ensemble_kwargs={"n_particles": 0})
