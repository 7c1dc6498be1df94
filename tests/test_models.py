"""Unit tests of the learned models, the normalisers and the replay-buffer reader."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from torch import nn

from sb3_dvpmc.common.buffer_utils import buffer_transitions
from sb3_dvpmc.common.ensemble import ProbabilisticEnsemble
from sb3_dvpmc.common.model_fitting import fit_transition_models, validation_split
from sb3_dvpmc.common.models import PredictiveModel, RewardModel, TerminationModel, ValueModel, build_mlp
from sb3_dvpmc.common.normalization import Normalizer

from .helpers import ToyEnv

# ------------------------------------------------------------------------------------ normaliser


def test_normalizer_statistics_and_inverse():
    rng = np.random.default_rng(0)
    data = rng.normal(loc=[3.0, -2.0, 0.5], scale=[2.0, 0.1, 5.0], size=(5000, 3)).astype(np.float32)
    norm = Normalizer((3,))
    norm.set_from_data(data)
    np.testing.assert_allclose(norm.mean.numpy(), data.mean(axis=0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(norm.var.numpy(), data.var(axis=0), rtol=1e-3)
    z = norm.normalize(th.as_tensor(data))
    np.testing.assert_allclose(z.mean(dim=0).numpy(), 0.0, atol=1e-3)
    np.testing.assert_allclose(z.std(dim=0).numpy(), 1.0, atol=1e-3)
    th.testing.assert_close(norm.unnormalize(z), th.as_tensor(data), atol=1e-4, rtol=1e-4)


def test_normalizer_loaded_from_a_state_dict_uses_the_loaded_statistics():
    saved = Normalizer((2,))
    saved.set_statistics(th.tensor([1.0, -1.0]), th.tensor([4.0, 0.25]))
    assert set(saved.state_dict()) == {"mean", "var"}  # what save() writes, as before the std was kept
    loaded = Normalizer((2,))
    loaded.load_state_dict(saved.state_dict())
    x = th.tensor([[3.0, 0.0]])
    th.testing.assert_close(loaded.normalize(x), th.tensor([[1.0, 2.0]]))
    th.testing.assert_close(loaded.unnormalize(loaded.normalize(x)), x)


def test_normalizer_ignores_empty_and_rejects_non_finite():
    norm = Normalizer((2,))
    norm.set_from_data(np.zeros((0, 2)))
    assert th.equal(norm.mean, th.zeros(2)) and th.equal(norm.var, th.ones(2))
    with pytest.raises(ValueError, match="NaN or inf"):
        norm.set_from_data(np.array([[1.0, np.nan], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="NaN or inf"):
        norm.set_from_data(np.array([[1.0, np.inf]]))


def test_normalizer_constant_data_is_finite():
    norm = Normalizer(())
    norm.set_from_data(np.full(10, 4.0))
    x = th.tensor([4.0, 5.0])
    out = norm.normalize(x)
    assert th.isfinite(out).all() and abs(out[0]) < abs(out[1])
    th.testing.assert_close(norm.unnormalize(out), x)


def test_normalizer_statistics_travel_with_state_dict():
    norm = Normalizer((2,))
    norm.set_from_data(np.array([[1.0, 2.0], [3.0, 6.0]]))
    other = Normalizer((2,))
    other.load_state_dict(norm.state_dict())
    assert th.equal(other.mean, norm.mean) and th.equal(other.var, norm.var)


# ------------------------------------------------------------------------------------- networks


def test_build_mlp_layers():
    net = build_mlp(5, 3, [8, 4], nn.Tanh, batch_norm=True)
    linears = [m for m in net if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(5, 8), (8, 4), (4, 3)]
    assert sum(isinstance(m, nn.BatchNorm1d) for m in net) == 2
    assert sum(isinstance(m, nn.Tanh) for m in net) == 2
    assert isinstance(net[-1], nn.Linear)
    assert not any(isinstance(m, nn.BatchNorm1d) for m in build_mlp(5, 3, [8], nn.ReLU))
    assert net(th.zeros(7, 5)).shape == (7, 3)


@pytest.mark.parametrize("net_arch", [[], [8], [16, 8, 4]])
@pytest.mark.parametrize("mode", ["no_grad", "inference_mode"])
def test_mlp_without_autograd_gives_the_layer_by_layer_results_and_leaves_its_input(net_arch, mode):
    th.manual_seed(0)
    net = build_mlp(5, 3, net_arch, nn.ReLU)
    assert net.plain_relu
    x = th.randn(64, 5)
    kept = x.clone()
    reference = nn.Sequential.forward(net, x)
    with th.no_grad() if mode == "no_grad" else th.inference_mode():
        fast = net(x)
    assert th.equal(fast, reference)
    assert th.equal(x, kept)
    # With autograd the layers run as modules, so gradients flow as usual.
    net(x).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())


def test_mlp_with_other_layers_runs_them_as_modules():
    for net in (build_mlp(5, 3, [8], nn.Tanh), build_mlp(5, 3, [8], nn.ReLU, batch_norm=True)):
        assert not net.plain_relu
        net.eval()
        x = th.randn(4, 5)
        with th.no_grad():
            assert th.equal(net(x), nn.Sequential.forward(net, x))


def linear_system(seed: int, n: int, obs_dim: int = 4, action_dim: int = 2):
    rng = np.random.default_rng(seed)
    a_mat = np.eye(obs_dim) + 0.3 * rng.normal(size=(obs_dim, obs_dim))
    b_mat = rng.normal(size=(obs_dim, action_dim))

    def sample(count: int):
        s = rng.normal(size=(count, obs_dim)) * np.array([1.0, 2.0, 0.5, 3.0])[:obs_dim] + 1.0
        a = rng.uniform(-1.0, 1.0, size=(count, action_dim))
        return s.astype(np.float32), a.astype(np.float32), (s @ a_mat.T + a @ b_mat.T).astype(np.float32)

    return sample(n), sample(1000)


@pytest.mark.parametrize("batch_norm", [False, True])
def test_predictive_model_fits_linear_system(batch_norm):
    th.manual_seed(0)
    (s, a, s_next), (s_val, a_val, s_next_val) = linear_system(0, 4000)
    model = PredictiveModel(4, 2, [64, 64], batch_norm=batch_norm)
    model.obs_normalizer.set_from_data(s)
    model.delta_normalizer.set_from_data(s_next - s)
    s_t, a_t, n_t = map(th.as_tensor, (s, a, s_next))
    optimizer = th.optim.Adam(model.parameters(), lr=1e-3)
    gen = th.Generator().manual_seed(0)
    model.train()
    for _ in range(1500):
        idx = th.randint(len(s), (128,), generator=gen)
        loss = model.loss(s_t[idx], a_t[idx], n_t[idx])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    model.eval()
    with th.no_grad():
        pred = model(th.as_tensor(s_val), th.as_tensor(a_val)).numpy()
        val_loss = model.loss(th.as_tensor(s_val), th.as_tensor(a_val), th.as_tensor(s_next_val)).item()
    delta_var = np.var(s_next_val - s_val, axis=0)
    relative_error = np.mean((pred - s_next_val) ** 2, axis=0) / delta_var
    assert relative_error.max() < 0.02, relative_error
    assert val_loss < 0.02  # the loss is the MSE of the standardised deltas


def test_predictive_model_forward_adds_unnormalised_delta():
    th.manual_seed(0)
    model = PredictiveModel(3, 1, [8])
    model.obs_normalizer.set_from_data(np.random.default_rng(0).normal(size=(50, 3)))
    model.delta_normalizer.set_statistics(2.0, 9.0)
    obs, act = th.randn(5, 3), th.rand(5, 1) * 2 - 1
    with th.no_grad():
        expected = obs + 3.0 * model.predict_normalized(obs, act) + 2.0
        th.testing.assert_close(model(obs, act), expected, atol=1e-4, rtol=1e-4)
        # The loss is zero exactly for the predicted next observation.
        assert model.loss(obs, act, model(obs, act)).item() < 1e-8


def constant_delta_model(normalized_delta: float, delta_std: float) -> PredictiveModel:
    """A 2-d model whose prediction is the same standardised state difference everywhere."""
    model = PredictiveModel(2, 1, [4])
    with th.no_grad():
        for parameter in model.parameters():
            parameter.zero_()
        model.net[-1].bias.fill_(normalized_delta)
    model.delta_normalizer.set_statistics(0.0, delta_std**2)
    return model


def unit_steps(batch: int, steps: int) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """Starts ``s_0`` and the stored chain ``s_{k+1} = s_k + 1``: obs, actions and next_obs per step."""
    obs = th.randn(batch, 2)
    next_obs = th.stack([obs + k + 1.0 for k in range(steps)])
    return obs, th.zeros(steps, batch, 1), next_obs


@pytest.mark.parametrize("decay", [1.0, 0.5])
def test_multi_step_loss_feeds_the_models_own_predictions_back(decay):
    # The model moves every state by 2 * 1 = 2 a step, the data by 1, both entries: after k + 1 steps
    # the predicted state is off by k + 1, which is (k + 1) / 2 state-difference stds.
    model = constant_delta_model(1.0, delta_std=2.0)
    obs, actions, next_obs = unit_steps(6, 4)
    valid = th.ones(4, 6, dtype=th.bool)
    with th.no_grad():
        expected = sum(decay**k * ((k + 1) / 2.0) ** 2 for k in range(4)) / sum(decay**k for k in range(4))
        assert model.multi_step_loss(obs, actions, next_obs, valid, decay).item() == pytest.approx(expected)
        # One step is the one-step loss.
        one = model.multi_step_loss(obs, actions[:1], next_obs[:1], valid[:1], decay)
        assert one.item() == pytest.approx(model.loss(obs, actions[0], next_obs[0]).item()) and one.item() > 0
        # Invalid rows are ignored whatever they hold; a step with no valid row has no weight.
        valid[1:, 0] = False
        next_obs[1:, 0] = 1e6
        assert model.multi_step_loss(obs, actions, next_obs, valid, decay).item() == pytest.approx(expected)
        valid[2:] = False
        expected_two = (0.25 + decay * 1.0) / (1.0 + decay)
        assert model.multi_step_loss(obs, actions, next_obs, valid, decay).item() == pytest.approx(expected_two)


def test_multi_step_loss_runs_the_network_once_per_step():
    # The predicted difference that is scored also moves the state on: k steps, k passes.
    model = constant_delta_model(1.0, delta_std=2.0)
    obs, actions, next_obs = unit_steps(6, 4)
    calls = []
    model.net.register_forward_hook(lambda module, inputs, output: calls.append(inputs[0].shape))
    model.multi_step_loss(obs, actions, next_obs, th.ones(4, 6, dtype=th.bool), 0.5)
    assert len(calls) == 4


def test_multi_step_loss_trains_through_the_predicted_states():
    # A model that fits every one-step transition exactly has no multi-step error; one whose step
    # error is small but compounds has a multi-step gradient larger than its one-step gradient.
    exact = constant_delta_model(0.5, delta_std=2.0)
    obs, actions, next_obs = unit_steps(6, 3)
    valid = th.ones(3, 6, dtype=th.bool)
    assert exact.multi_step_loss(obs, actions, next_obs, valid, 1.0).item() == pytest.approx(0.0, abs=1e-10)
    biased = constant_delta_model(0.6, delta_std=2.0)
    bias = biased.net[-1].bias
    (one_step,) = th.autograd.grad(biased.loss(obs, actions[0], next_obs[0]), bias)
    (multi,) = th.autograd.grad(biased.multi_step_loss(obs, actions, next_obs, valid, 1.0), bias)
    # The step-k error is (k + 1)(b - 0.5) stds in each of the 2 entries: the gradient of its squared
    # mean is (k + 1)^2 (b - 0.5) per entry; with the predicted states detached it would be b - 0.5.
    th.testing.assert_close(one_step, th.full((2,), 0.1))
    th.testing.assert_close(multi, th.full((2,), 0.1 * (1 + 4 + 9) / 3))


class RecordingModel(PredictiveModel):
    """A predictive model that keeps the arguments of its multi-step loss calls."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.calls: list[tuple[th.Tensor, ...]] = []

    def multi_step_loss(self, obs, actions, next_obs, valid, decay):
        self.calls.append((obs.clone(), next_obs.clone(), valid.clone()))
        return super().multi_step_loss(obs, actions, next_obs, valid, decay)


def test_fit_rolls_the_multi_step_loss_along_stored_episodes_of_the_training_split():
    # One chain s -> s + 1, s = 0..59, with an episode end after every s % 10 == 9 (and the newest).
    n, steps = 60, 4
    s = np.arange(n, dtype=np.float32)
    data = {
        "obs": np.stack([s, np.zeros(n, np.float32)], axis=1),
        "actions": np.zeros((n, 1), np.float32),
        "next_obs": np.stack([s + 1, np.zeros(n, np.float32)], axis=1),
        "rewards": np.zeros(n, np.float32),
        "next_index": np.where((s % 10 == 9) | (s == n - 1), -1, np.arange(1, n + 1)),
    }
    model = RecordingModel(2, 1, [8])
    fit_transition_models(
        model, None, th.optim.Adam(model.parameters()), data, 5, 16, validation_fraction=0.3, loss_steps=steps, loss_decay=0.5
    )
    train_idx, _ = validation_split(n, 0.3)
    in_train = np.isin(np.arange(n), train_idx)
    assert len(model.calls) == 5
    for obs, next_obs, valid in model.calls:
        starts = obs[:, 0].long().numpy()
        assert in_train[starts].all()
        for k in range(steps):
            rows = starts + k
            # Valid while the k transitions after the start stay in its episode and in the training split.
            expected = np.array(
                [b + k < n and all(in_train[b + j] and (j == 0 or (b + j) % 10 != 0) for j in range(k + 1)) for b in starts]
            )
            np.testing.assert_array_equal(valid[k].numpy(), expected)
            np.testing.assert_array_equal(next_obs[k, valid[k], 0].numpy(), rows[valid[k].numpy()] + 1.0)


def test_fit_refuses_the_multi_step_loss_for_a_model_without_it():
    ensemble = ProbabilisticEnsemble(2, 1, [8], n_members=2)
    data = {key: np.zeros((4, 2 if "obs" in key else 1), np.float32) for key in ("obs", "actions", "next_obs")}
    data.update(rewards=np.zeros(4, np.float32), next_index=np.full(4, -1))
    with pytest.raises(ValueError, match=r"model_loss_steps=2 is not supported by the dynamics model ProbabilisticEnsemble"):
        fit_transition_models(ensemble, None, th.optim.Adam(ensemble.parameters()), data, 1, 2, loss_steps=2)


def test_reward_model_fits_known_reward():
    th.manual_seed(0)
    rng = np.random.default_rng(1)
    s = rng.normal(size=(3000, 2)).astype(np.float32)
    a = rng.uniform(-1, 1, size=(3000, 1)).astype(np.float32)
    s_next = (s + 0.1 * a).astype(np.float32)
    reward = (10.0 - s_next[:, 0] ** 2 - 0.5 * a[:, 0]).astype(np.float32)
    model = RewardModel(2, 1, [64, 64])
    model.obs_normalizer.set_from_data(s)
    model.reward_normalizer.set_from_data(reward)
    tensors = list(map(th.as_tensor, (s, a, s_next, reward)))
    optimizer = th.optim.Adam(model.parameters(), lr=1e-3)
    gen = th.Generator().manual_seed(0)
    for _ in range(1500):
        idx = th.randint(2500, (128,), generator=gen)
        loss = model.loss(*(t[idx] for t in tensors))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with th.no_grad():
        pred = model(*(t[2500:] for t in tensors[:3])).numpy()
    assert pred.shape == (500,)
    assert np.mean((pred - reward[2500:]) ** 2) < 0.05 * np.var(reward[2500:])


def test_termination_model_learns_rare_terminal_region():
    th.manual_seed(0)
    rng = np.random.default_rng(2)
    next_obs = rng.uniform(-1, 1, size=(4000, 2)).astype(np.float32)
    terminated = (next_obs[:, 0] > 0.8).astype(np.float32)  # about 10 % of the states
    model = TerminationModel(2, [32, 32])
    model.obs_normalizer.set_from_data(next_obs)
    n_pos = terminated.sum()
    pos_weight = th.tensor((len(terminated) - n_pos) / n_pos)
    x, y = th.as_tensor(next_obs), th.as_tensor(terminated)
    optimizer = th.optim.Adam(model.parameters(), lr=3e-3)
    gen = th.Generator().manual_seed(0)
    for _ in range(800):
        idx = th.randint(len(x), (256,), generator=gen)
        loss = model.loss(x[idx], y[idx], pos_weight)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with th.no_grad():
        p = model(th.tensor([[0.95, 0.0], [0.95, -0.5], [0.0, 0.0], [-0.9, 0.7], [0.5, 0.5]]))
    assert th.all((p >= 0) & (p <= 1))
    assert th.all(p[:2] > 0.8), p
    assert th.all(p[2:] < 0.2), p


def test_value_model_shape():
    assert ValueModel(4, [8])(th.zeros(6, 4)).shape == (6,)


# ------------------------------------------------------------------------------- buffer reading


def make_buffer(size: int, n_envs: int = 1, **kwargs) -> ReplayBuffer:
    return ReplayBuffer(
        size,
        spaces.Box(-np.inf, np.inf, (2,), np.float32),
        spaces.Box(-1, 1, (1,), np.float32),
        device="cpu",
        n_envs=n_envs,
        **kwargs,
    )


def add_chain(buffer: ReplayBuffer, steps: int, n_envs: int = 1, start: int = 0) -> None:
    """Transitions ``s -> s + 1`` (obs ``[s, -s]``), reward ``s``, with a termination every 4 steps and a
    time-limit truncation every 7."""
    for k in range(start, start + steps):
        s = np.array([[k + 100 * e, -(k + 100 * e)] for e in range(n_envs)], dtype=np.float32)
        done = np.array([(k % 4 == 3) or (k % 7 == 6)] * n_envs)
        infos = [{"TimeLimit.truncated": bool(k % 7 == 6 and k % 4 != 3)} for _ in range(n_envs)]
        buffer.add(s, s + 1.0, np.full((n_envs, 1), 0.5 * (k % 3) - 0.5), s[:, 0].copy(), done, infos)


@pytest.mark.parametrize("n_envs", [1, 2])
def test_buffer_transitions_flattens_and_separates_truncation(n_envs):
    buffer = make_buffer(40 * n_envs, n_envs=n_envs)  # SB3 splits buffer_size over the envs
    add_chain(buffer, 30, n_envs=n_envs)
    data = buffer_transitions(buffer)
    n = 30 * n_envs
    assert data["obs"].shape == (n, 2) and data["next_obs"].shape == (n, 2)
    assert data["actions"].shape == (n, 1) and data["rewards"].shape == (n,) and data["terminated"].shape == (n,)
    assert all(v.dtype == np.float32 for key, v in data.items() if key != "next_index")
    assert data["next_index"].dtype == np.int64 and data["next_index"].shape == (n,)
    np.testing.assert_array_equal(data["next_obs"] - data["obs"], np.ones((n, 2), dtype=np.float32))
    np.testing.assert_array_equal(data["rewards"], data["obs"][:, 0])
    k = data["obs"][:, 0] % 100
    np.testing.assert_array_equal(data["terminated"], (k % 4 == 3).astype(np.float32))
    np.testing.assert_array_equal(data["actions"][:, 0], 0.5 * (k % 3) - 0.5)


def test_buffer_transitions_of_full_buffer_keeps_newest():
    buffer = make_buffer(10)
    add_chain(buffer, 25)
    data = buffer_transitions(buffer)
    assert sorted(data["obs"][:, 0].tolist()) == list(range(15, 25))


def test_buffer_transitions_optimize_memory_usage_skips_invalid_transition():
    # With one shared observation array, the slot at ``pos`` of a full buffer holds no valid transition
    # (``buffer.sample()`` never draws it); every returned transition must be a true one, s' = s + 1.
    buffer = make_buffer(10, optimize_memory_usage=True, handle_timeout_termination=False)
    for k in range(23):
        s = np.array([[k, -k]], dtype=np.float32)
        buffer.add(s, s + 1.0, np.zeros((1, 1)), np.array([k], dtype=np.float32), np.array([False]), [{}])
    data = buffer_transitions(buffer)
    np.testing.assert_array_equal(data["next_obs"][:, 0] - data["obs"][:, 0], 1.0)
    assert sorted(data["obs"][:, 0].tolist()) == list(range(14, 23))
    np.testing.assert_array_equal(data["rewards"], data["obs"][:, 0])

    # Not full yet: every stored transition is valid.
    buffer = make_buffer(10, optimize_memory_usage=True, handle_timeout_termination=False)
    for k in range(6):
        s = np.array([[k, -k]], dtype=np.float32)
        buffer.add(s, s + 1.0, np.zeros((1, 1)), np.array([k], dtype=np.float32), np.array([False]), [{}])
    assert sorted(buffer_transitions(buffer)["obs"][:, 0].tolist()) == list(range(6))


def check_successors(data: dict[str, np.ndarray], newest: list[float]) -> None:
    """Each successor starts where its transition ended; a transition has none exactly after an
    episode's end (termination or truncation, ``k % 4 == 3 or k % 7 == 6`` in :func:`add_chain`) or
    when it is the newest of its env (first observation entry in ``newest``)."""
    nxt = data["next_index"]
    has = nxt >= 0
    # add_chain's next_obs is s + 1 in both entries, and its next obs [s + 1, -(s + 1)]: compare the first.
    np.testing.assert_array_equal(data["obs"][nxt[has], 0], data["next_obs"][has, 0])
    k = data["obs"][:, 0] % 100
    ended = (k % 4 == 3) | (k % 7 == 6)
    is_newest = np.isin(data["obs"][:, 0], newest)
    np.testing.assert_array_equal(~has, ended | is_newest)
    assert len(set(nxt[has].tolist())) == int(has.sum())  # no transition follows two others


@pytest.mark.parametrize("n_envs", [1, 2])
def test_buffer_transitions_name_each_transitions_successor_in_its_episode(n_envs):
    buffer = make_buffer(40 * n_envs, n_envs=n_envs)
    add_chain(buffer, 30, n_envs=n_envs)
    check_successors(buffer_transitions(buffer), newest=[29 + 100 * e for e in range(n_envs)])


@pytest.mark.parametrize("optimize_memory_usage", [False, True])
def test_buffer_transitions_successors_wrap_around_a_full_buffer(optimize_memory_usage):
    # Positions wrap (the oldest stored transition sits at ``pos``): the newest one has no
    # successor although the next position holds the oldest.
    kwargs = {"optimize_memory_usage": True, "handle_timeout_termination": False} if optimize_memory_usage else {}
    buffer = make_buffer(10, **kwargs)
    add_chain(buffer, 25)
    assert buffer.full and buffer.pos == 5
    data = buffer_transitions(buffer)
    if optimize_memory_usage:  # the slot at pos (the oldest, 15) holds no valid transition
        assert sorted(data["obs"][:, 0].tolist()) == list(range(16, 25))
    check_successors(data, newest=[24.0])
    assert (data["next_index"] >= 0).sum() > 0


def test_buffer_transitions_normalises_like_buffer_sample():
    venv = VecNormalize(DummyVecEnv([lambda: ToyEnv()]), norm_obs=True, norm_reward=True, gamma=0.9)
    venv.obs_rms.mean = np.array([3.0, -1.0])
    venv.obs_rms.var = np.array([4.0, 0.25])
    venv.ret_rms.var = np.array(16.0)
    buffer = make_buffer(20)
    add_chain(buffer, 12)
    data = buffer_transitions(buffer, venv)
    raw = buffer_transitions(buffer)
    np.testing.assert_allclose(data["obs"], venv.normalize_obs(raw["obs"]), rtol=1e-5)
    np.testing.assert_allclose(data["next_obs"], venv.normalize_obs(raw["next_obs"]), rtol=1e-5)
    np.testing.assert_allclose(data["obs"][:, 0], np.clip((raw["obs"][:, 0] - 3.0) / 2.0, -10, 10), rtol=1e-4)
    # The rewards are those the value model is trained on (buffer.sample() normalises them too).
    np.testing.assert_allclose(data["rewards"], np.clip(raw["rewards"] / 4.0, -10, 10), rtol=1e-4)
    sample = buffer.sample(200, env=venv)
    sampled_obs = sample.observations.numpy()
    for obs_row, reward in zip(sampled_obs, sample.rewards.numpy().ravel(), strict=True):
        match = np.flatnonzero(np.all(np.isclose(data["obs"], obs_row, rtol=1e-5), axis=1))
        assert len(match) == 1
        assert np.isclose(data["rewards"][match[0]], reward, rtol=1e-5)
