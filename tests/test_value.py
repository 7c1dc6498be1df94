"""The TD(0) value learner of DVPMC, driven through ``DVPMC.train()`` on hand-filled replay buffers."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import Logger

from sb3_dvpmc import DVPMC
from sb3_dvpmc.common.buffer_utils import sample_action_sequences
from sb3_dvpmc.common.models import expectile_loss

GAMMA = 0.8
A, B, C = 0, 1, 2


def one_hot(i: int) -> np.ndarray:
    return np.eye(3, dtype=np.float32)[i]


class ChainEnv(gym.Env):
    """
    A -> B -> C: reward 1 for A -> B, reward 2 for B -> C, which terminates; C loops on itself with
    reward 1 until the time limit. Observations are one-hot, the action is ignored.

    Closed form (termination targets 0, truncation bootstraps): V(C) = 1 / (1 - gamma),
    V(B) = 2, V(A) = 1 + 2 gamma.
    """

    observation_space = spaces.Box(0.0, 1.0, (3,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self) -> None:
        self.state = A

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = A
        return one_hot(A), {}

    def step(self, action):
        if self.state == A:
            self.state = B
            return one_hot(B), 1.0, False, False, {}
        if self.state == B:
            self.state = C
            return one_hot(C), 2.0, True, False, {}
        return one_hot(C), 1.0, False, False, {}


TRANSITIONS = [
    # (state, next state, reward, done, time-limit truncated)
    (A, B, 1.0, False, False),
    (B, C, 2.0, True, False),
    (C, C, 1.0, True, True),
]
CLOSED_FORM = {A: 1.0 + 2.0 * GAMMA, B: 2.0, C: 1.0 / (1.0 - GAMMA)}


def make_model(env: gym.Env | None = None, **kwargs) -> DVPMC:
    settings = {
        "gamma": GAMMA,
        "learning_starts": 0,
        "model_gradient_steps": 1,
        "model_batch_size": 8,
        "horizon": 1,
        "population_size": 4,
        "n_elites": 2,
        "seed": 0,
        "policy_kwargs": {
            "dynamics_net_arch": [8],
            "reward_net_arch": [8],
            "termination_net_arch": [4],
            "value_net_arch": [64, 64],
        },
    }
    settings.update(kwargs)
    model = DVPMC("MlpPolicy", env if env is not None else ChainEnv(), **settings)
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def fill(model: DVPMC, transitions, copies: int, transform=lambda obs: obs) -> None:
    rng = np.random.default_rng(0)
    for _ in range(copies):
        for s, s_next, r, done, truncated in transitions:
            model.replay_buffer.add(
                transform(one_hot(s))[None],
                transform(one_hot(s_next))[None],
                rng.uniform(-1, 1, size=(1, 1)).astype(np.float32),
                np.array([r], dtype=np.float32),
                np.array([done]),
                [{"TimeLimit.truncated": truncated}],
            )


def values(model: DVPMC) -> np.ndarray:
    with th.no_grad():
        return model.policy.value(th.as_tensor(np.eye(3, dtype=np.float32))).numpy()


def test_value_learner_converges_to_closed_form_values_of_chain():
    model = make_model(learning_rate=3e-3, tau=0.05)
    fill(model, TRANSITIONS, copies=20)
    model.train(gradient_steps=2000, batch_size=32)
    v = values(model)
    np.testing.assert_allclose(v, [CLOSED_FORM[A], CLOSED_FORM[B], CLOSED_FORM[C]], atol=0.25)
    # Margins against the wrong semantics: truncation treated as termination gives V(C) = 1,
    # termination ignored gives V(B) = 2 + gamma V(C) = 6.
    assert v[C] > 3.0
    assert v[B] < 4.0
    assert model._n_updates == 2000
    assert "train/value_loss" in model.logger.name_to_value


def constant_value_model(model: DVPMC, v: float, v_target: float) -> None:
    """Make V(s) = v and V_target(s) = v_target everywhere (zero last-layer weights)."""
    with th.no_grad():
        for net, bias in ((model.policy.value.net, v), (model.policy.value_target.net, v_target)):
            net[-1].weight.zero_()
            net[-1].bias.fill_(bias)


@pytest.mark.parametrize(
    "done, truncated, expected_target",
    [
        (True, False, 2.0),  # termination: r
        (True, True, 2.0 + GAMMA * 10.0),  # time-limit truncation: r + gamma V_target(s')
        (False, False, 2.0 + GAMMA * 10.0),  # ordinary step: r + gamma V_target(s')
    ],
)
def test_td_target_bootstraps_on_truncation_but_not_on_termination(done, truncated, expected_target):
    model = make_model(learning_rate=1e-3)
    fill(model, [(A, B, 2.0, done, truncated)], copies=4)
    constant_value_model(model, v=0.5, v_target=10.0)
    model.train(gradient_steps=1, batch_size=8)
    # One update: the logged loss is the squared TD error before the update.
    assert model.logger.name_to_value["train/value_loss"] == pytest.approx((0.5 - expected_target) ** 2, rel=1e-5)


def test_target_network_follows_with_polyak_tau():
    model = make_model(learning_rate=1e-3, tau=0.25)
    fill(model, TRANSITIONS, copies=2)
    constant_value_model(model, v=0.0, v_target=0.0)
    before = [p.clone() for p in model.policy.value_target.parameters()]
    model.train(gradient_steps=1, batch_size=8)
    after_online = list(model.policy.value.parameters())
    for old, new, online in zip(before, model.policy.value_target.parameters(), after_online, strict=True):
        th.testing.assert_close(new, 0.75 * old + 0.25 * online)
    assert any(not th.equal(old, new) for old, new in zip(before, model.policy.value_target.parameters(), strict=True))


def test_train_fits_models_when_due_only():
    model = make_model(model_train_freq=100)
    fill(model, TRANSITIONS, copies=4)
    model.train(gradient_steps=1, batch_size=4)
    assert model._n_model_fits == 1
    assert model.policy.termination_seen  # the B -> C termination was seen (the truncation is not one)
    model.train(gradient_steps=1, batch_size=4)
    assert model._n_model_fits == 1  # no env step since the last fit
    model.num_timesteps += 100
    model.train(gradient_steps=1, batch_size=4)
    assert model._n_model_fits == 2


def test_truncations_alone_do_not_enable_termination_model():
    model = make_model()
    fill(model, [(A, B, 1.0, False, False), (C, C, 1.0, True, True)], copies=4)
    model.train(gradient_steps=1, batch_size=4)
    assert not model.policy.termination_seen
    assert "model/termination_loss" not in model.logger.name_to_value


@pytest.mark.parametrize("n_steps", [1, 3])
def test_n_step_targets_converge_to_the_discounted_value(n_steps):
    """
    C loops on itself with reward 1, truncated every 10 steps: V(C) = 1 / (1 - gamma) = 5 for any n.
    A 3-step return bootstrapped with gamma instead of gamma**3 would settle near
    (1 + gamma + gamma**2) / (1 - gamma) = 12.2.
    """
    model = make_model(learning_rate=3e-3, tau=0.05, n_steps=n_steps)
    assert model.replay_buffer.__class__.__name__ == ("NStepReplayBuffer" if n_steps > 1 else "ReplayBuffer")
    episode = [(C, C, 1.0, False, False)] * 9 + [(C, C, 1.0, True, True)]
    fill(model, episode, copies=10)
    model.train(gradient_steps=1500, batch_size=32)
    assert values(model)[C] == pytest.approx(CLOSED_FORM[C], abs=0.4)


# ------------------------------------------------------------------------------- value heads


def constant_heads(value_model, biases) -> None:
    """Make head k of a multi-head value model return ``biases[k]`` everywhere."""
    with th.no_grad():
        value_model.net[-1].weight.zero_()
        value_model.net[-1].bias.copy_(th.tensor(biases, dtype=th.float32).reshape(-1, 1, 1))


@pytest.mark.parametrize("penalty", [0.0, 2.0])
def test_value_heads_combine_into_their_lower_confidence_bound(penalty):
    from sb3_dvpmc.common.models import ValueModel

    model = ValueModel(3, [8], n_heads=2, penalty=penalty)
    constant_heads(model, [1.0, 3.0])
    obs = th.randn(5, 3)
    assert model.heads(obs).shape == (2, 5)
    # mean 2, population standard deviation 1
    np.testing.assert_allclose(model(obs).detach().numpy(), 2.0 - penalty, rtol=1e-6)
    assert model(obs.reshape(1, 5, 3)).shape == (1, 5)


@pytest.mark.parametrize("penalty", [0.0, 1.0])
def test_td_target_of_value_heads_is_their_pessimistic_bound(penalty):
    model = make_model(learning_rate=1e-3, n_values=2, value_penalty=penalty)
    fill(model, [(A, B, 2.0, False, False)], copies=4)
    constant_heads(model.policy.value, [0.5, 0.5])
    constant_heads(model.policy.value_target, [9.0, 11.0])
    model.train(gradient_steps=1, batch_size=8)
    # Both heads regress on r + gamma (mean - penalty * std) of the target heads: 2 + gamma (10 - penalty).
    expected_target = 2.0 + GAMMA * (10.0 - penalty)
    assert model.logger.name_to_value["train/value_loss"] == pytest.approx((0.5 - expected_target) ** 2, rel=1e-5)
    assert model.logger.name_to_value["train/value_head_std"] == pytest.approx(0.0, abs=1e-6)


def test_value_heads_agree_on_the_data_and_disagree_away_from_it():
    model = make_model(learning_rate=3e-3, tau=0.05, n_values=3)
    fill(model, TRANSITIONS, copies=20)
    model.train(gradient_steps=2000, batch_size=32)
    with th.no_grad():
        on_data = model.policy.value.heads(th.as_tensor(np.eye(3, dtype=np.float32))).numpy()
        away = model.policy.value.heads(th.full((1, 3), 4.0)).numpy()
    # every head learned the closed form on the chain's states ...
    for head in on_data:
        np.testing.assert_allclose(head, [CLOSED_FORM[A], CLOSED_FORM[B], CLOSED_FORM[C]], atol=0.3)
    # ... and they differ where there are no data (independently initialised heads)
    assert on_data.std(axis=0).max() < 0.2
    assert away.std(axis=0).max() > 1.0


def test_value_heads_travel_with_save_and_load(tmp_path):
    model = make_model(n_values=3, value_penalty=0.5)
    fill(model, TRANSITIONS, copies=4)
    model.train(gradient_steps=20, batch_size=8)
    model.save(tmp_path / "heads.zip")
    loaded = DVPMC.load(tmp_path / "heads.zip", env=ChainEnv())
    assert (loaded.n_values, loaded.value_penalty) == (3, 0.5)
    assert (loaded.policy.value.n_heads, loaded.policy.value.penalty) == (3, 0.5)
    obs = th.as_tensor(np.eye(3, dtype=np.float32))
    with th.no_grad():
        assert th.equal(loaded.policy.value(obs), model.policy.value(obs))


def test_one_value_head_keeps_the_single_network_layout():
    # Agents saved before value heads existed hold "value.net.<i>.*" of one MLP; they load unchanged.
    model = make_model()
    keys = [key for key in model.policy.state_dict() if key.startswith("value.")]
    assert keys == [
        "value.net.0.weight",
        "value.net.0.bias",
        "value.net.2.weight",
        "value.net.2.bias",
        "value.net.4.weight",
        "value.net.4.bias",
    ]
    assert model.policy.value.n_heads == 1


# --------------------------------------------------------------------------- layer normalisation


@pytest.mark.parametrize("n_heads", [1, 3])
def test_value_layer_norm_makes_the_value_blind_to_the_scale_of_its_first_layer(n_heads):
    from sb3_dvpmc.common.models import ValueModel

    obs = th.randn(6, 3)
    for layer_norm in (False, True):
        th.manual_seed(0)
        model = ValueModel(3, [16, 16], n_heads=n_heads, layer_norm=layer_norm)
        with th.no_grad():
            before = model.heads(obs).clone()
            model.net[0].weight.mul_(10.0)
            model.net[0].bias.mul_(10.0)
            after = model.heads(obs)
        # normalised features are invariant to scaling the layer before them; plain ReLU features are not
        assert th.allclose(before, after, atol=1e-4) == layer_norm


def test_ensemble_layer_norm_normalises_each_member_with_its_own_parameters():
    from sb3_dvpmc.common.models import EnsembleLayerNorm

    norm = EnsembleLayerNorm(3, 5)
    with th.no_grad():
        norm.weight.copy_(th.randn(3, 1, 5))
        norm.bias.copy_(th.randn(3, 1, 5))
    x = 4.0 * th.randn(3, 7, 5) + 2.0
    out = norm(x)
    for k in range(3):
        expected = th.nn.functional.layer_norm(x[k], (5,), norm.weight[k, 0], norm.bias[k, 0])
        assert th.allclose(out[k], expected, atol=1e-5)


def test_value_layer_norm_learns_the_chain_and_travels_with_save_and_load(tmp_path):
    kwargs = {"dynamics_net_arch": [8], "reward_net_arch": [8], "termination_net_arch": [4], "value_net_arch": [64, 64]}
    model = make_model(learning_rate=3e-3, tau=0.05, policy_kwargs={**kwargs, "value_layer_norm": True})
    assert any(isinstance(layer, th.nn.LayerNorm) for layer in model.policy.value.net)
    assert any(isinstance(layer, th.nn.LayerNorm) for layer in model.policy.value_target.net)
    fill(model, TRANSITIONS, copies=20)
    model.train(gradient_steps=2000, batch_size=32)
    np.testing.assert_allclose(values(model), [CLOSED_FORM[A], CLOSED_FORM[B], CLOSED_FORM[C]], atol=0.25)
    model.save(tmp_path / "layer_norm.zip")
    loaded = DVPMC.load(tmp_path / "layer_norm.zip", env=ChainEnv())
    assert loaded.policy.value_layer_norm
    obs = th.as_tensor(np.eye(3, dtype=np.float32))
    with th.no_grad():
        assert th.equal(loaded.policy.value(obs), model.policy.value(obs))


class AffineChainEnv(ChainEnv):
    """The chain with observations 100 * one-hot + 50: the same task in other units."""

    observation_space = spaces.Box(-np.inf, np.inf, (3,), np.float32)

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        return affine(obs), info

    def step(self, action):
        obs, *rest = super().step(action)
        return affine(obs), *rest


def affine(obs: np.ndarray) -> np.ndarray:
    return (100.0 * obs + 50.0).astype(np.float32)


def train_chain_value(env: gym.Env, transform, normalize_input: bool | None) -> DVPMC:
    kwargs = {"dynamics_net_arch": [8], "reward_net_arch": [8], "termination_net_arch": [4], "value_net_arch": [64, 64]}
    model = make_model(env, learning_rate=3e-3, tau=0.05, policy_kwargs={**kwargs, "value_normalize_input": normalize_input})
    fill(model, TRANSITIONS, copies=20, transform=transform)
    model.fit_models()  # sets the value's input statistics
    model.train(gradient_steps=500, batch_size=32)
    return model


def chain_values(model: DVPMC, transform) -> np.ndarray:
    with th.no_grad():
        return model.policy.value(th.as_tensor(transform(np.eye(3, dtype=np.float32)))).numpy()


def test_value_input_normalisation_is_off_on_box_observations_unless_asked_for():
    assert make_model().policy.value.obs_normalizer is None
    model = make_model(policy_kwargs={"value_normalize_input": True})
    for value_model in (model.policy.value, model.policy.value_target):
        assert value_model.obs_normalizer is not None
    fill(model, TRANSITIONS, copies=4)
    model.fit_models()
    stored = model.replay_buffer.observations[: model.replay_buffer.size(), 0]
    for value_model in (model.policy.value, model.policy.value_target):
        # statistics of the training split of the stored observations, about those of all of them
        np.testing.assert_allclose(value_model.obs_normalizer.mean.numpy(), stored.mean(axis=0), atol=0.15)
        assert not th.allclose(value_model.obs_normalizer.std, th.ones(3))


@pytest.mark.parametrize("normalize_input", [False, True])
def test_value_input_normalisation_makes_the_value_blind_to_the_units_of_the_observation(normalize_input):
    plain = train_chain_value(ChainEnv(), lambda obs: obs, normalize_input)
    scaled = train_chain_value(AffineChainEnv(), affine, normalize_input)
    v_plain, v_scaled = chain_values(plain, lambda obs: obs), chain_values(scaled, affine)
    # standardised inputs are the same numbers in both units, so are the weights and values
    assert np.allclose(v_plain, v_scaled, atol=1e-3) == normalize_input
    if normalize_input:
        np.testing.assert_allclose(v_scaled, [CLOSED_FORM[A], CLOSED_FORM[B], CLOSED_FORM[C]], atol=0.5)


def test_value_input_normalisation_travels_with_save_and_load(tmp_path):
    model = train_chain_value(AffineChainEnv(), affine, True)
    model.save(tmp_path / "normalised.zip")
    loaded = DVPMC.load(tmp_path / "normalised.zip", env=AffineChainEnv())
    assert loaded.policy.value_normalize_input
    obs = th.as_tensor(affine(np.eye(3, dtype=np.float32)))
    with th.no_grad():
        assert th.equal(loaded.policy.value(obs), model.policy.value(obs))


def test_a_network_takes_one_kind_of_normalisation():
    from sb3_dvpmc.common.models import build_mlp

    with pytest.raises(ValueError, match="batch_norm=True or layer_norm=True, not both"):
        build_mlp(3, 1, [8], batch_norm=True, layer_norm=True)


# --------------------------------------------------------------------------- value expansion


def imagined_bootstrap(model: DVPMC, obs: th.Tensor, horizon: int, v_target: float) -> th.Tensor:
    """By hand: the prior acts for ``horizon`` steps through the fitted models from ``obs``, and the
    discounted predicted rewards, cut by the predicted terminations once the classifier has seen
    one, end with the target value."""
    policy = model.policy
    state, alive, total = obs, th.ones(len(obs)), th.zeros(len(obs))
    with th.no_grad():
        for k in range(horizon):
            action = policy.prior(state)
            next_state = policy.dynamics(state, action)
            total = total + GAMMA**k * alive * policy.reward_model(state, action, next_state)
            if policy.termination_seen:
                alive = alive * (1.0 - policy.termination_model(next_state))
            state = next_state
    return total + GAMMA**horizon * alive * v_target


def test_value_expansion_bootstraps_with_the_priors_imagined_return():
    model = make_model(prior_fraction=0.5, value_expansion=2, model_gradient_steps=50)
    fill(model, TRANSITIONS, copies=4)
    obs = th.as_tensor(np.eye(3, dtype=np.float32))
    constant_value_model(model, v=0.5, v_target=10.0)
    # TD(0) until the prior was fitted: it has nothing to imagine with.
    th.testing.assert_close(model._bootstrap(obs), th.full((3,), 10.0))
    model.fit_models()
    assert model.policy.prior_fitted and model.policy.termination_seen
    expected = imagined_bootstrap(model, obs, horizon=2, v_target=10.0)
    th.testing.assert_close(model._bootstrap(obs), expected)
    # Not the plain target, and not a rollout that ignored the terminations (B -> C terminates).
    assert (expected - 10.0).abs().max() > 0.1
    model.policy.termination_seen.fill_(False)
    assert (model._bootstrap(obs) - expected).abs().max() > 1e-3


def test_value_expansion_enters_the_td_target():
    model = make_model(prior_fraction=0.5, value_expansion=3, learning_rate=1e-3, model_gradient_steps=50)
    fill(model, [(A, B, 2.0, False, False)], copies=4)
    model.fit_models()  # fitted now, so train() does not refit before its update
    constant_value_model(model, v=0.5, v_target=10.0)
    expanded = imagined_bootstrap(model, th.as_tensor(one_hot(B))[None], horizon=3, v_target=10.0).item()
    model.train(gradient_steps=1, batch_size=8)
    expected_target = 2.0 + GAMMA * expanded
    assert model.logger.name_to_value["train/value_loss"] == pytest.approx((0.5 - expected_target) ** 2, rel=1e-4)


def test_value_expansion_travels_with_save_and_load(tmp_path):
    model = make_model(prior_fraction=0.5, value_expansion=3, model_gradient_steps=20)
    fill(model, TRANSITIONS, copies=4)
    model.fit_models()
    model.save(tmp_path / "mve.zip")
    loaded = DVPMC.load(tmp_path / "mve.zip", env=ChainEnv())
    assert loaded.value_expansion == 3 and loaded.policy.prior_fitted
    obs = th.as_tensor(np.eye(3, dtype=np.float32))
    with th.no_grad():
        th.testing.assert_close(loaded._bootstrap(obs), model._bootstrap(obs))


# --------------------------------------------------------------------------- value rollouts


def test_action_sequences_follow_the_stored_episodes():
    size, steps = 7, 3
    # SB3 splits buffer_size over the envs: 7 positions of 2 envs.
    buffer = ReplayBuffer(2 * size, spaces.Box(-100, 100, (1,)), spaces.Box(-1, 1, (1,)), n_envs=2)
    assert buffer.buffer_size == size
    # obs and action name the env and the position; env 0 ends an episode at position 2, env 1 at 4.
    for pos in range(5):
        obs = np.array([[pos], [10 + pos]], dtype=np.float32)
        dones = np.array([pos == 2, pos == 4])
        buffer.add(obs, obs + 1, obs / 100, np.zeros(2), dones, [{}, {}])

    def expected_valid(start: int, newest: int, ends: set) -> list:
        valid, alive = [], True
        for j in range(steps):
            position = (start + j) % size
            offset = (newest - start) % size
            valid.append(alive and j <= offset)
            alive = alive and position not in ends
        return valid

    np.random.seed(0)
    obs, actions, valid = sample_action_sequences(buffer, 300, steps)
    assert obs.shape == (300, 1) and actions.shape == (300, steps, 1) and valid.shape == (300, steps)
    env = (obs[:, 0] >= 10).astype(int)
    start = (obs[:, 0] - 10 * env).astype(int)
    assert set(start) == set(range(5))  # only stored positions start
    for i in range(300):
        ends = {2} if env[i] == 0 else {4}
        assert valid[i].tolist() == expected_valid(start[i], newest=4, ends=ends)
        for j in np.flatnonzero(valid[i]):
            assert actions[i, j, 0] == pytest.approx((10 * env[i] + start[i] + j) / 100)

    # Wrapped: 9 adds into 7 positions, the newest at position 1, the oldest at 2; no episode ends.
    for pos in range(5, 9):
        obs_now = np.array([[pos], [10 + pos]], dtype=np.float32)
        buffer.add(obs_now, obs_now + 1, obs_now / 100, np.zeros(2), np.array([False, False]), [{}, {}])
    buffer.dones[:] = 0
    obs, actions, valid = sample_action_sequences(buffer, 300, steps)
    env = (obs[:, 0] >= 10).astype(int)
    index = (obs[:, 0] - 10 * env).astype(int)  # the add that wrote the start
    for i in range(300):
        # Steps count while they stay within the stored adds: add index + j <= 8.
        assert valid[i].tolist() == [index[i] + j <= 8 for j in range(steps)]
        for j in np.flatnonzero(valid[i]):
            assert actions[i, j, 0] == pytest.approx((10 * env[i] + index[i] + j) / 100)


def imagined_value_loss(
    model: DVPMC, obs: np.ndarray, actions: np.ndarray, valid: np.ndarray, v: float, v_target: float
) -> float:
    """By hand: every start's stored actions through the fitted models, each imagined state's target
    r + gamma (1 - p') v_target, weighted by the survival to that state and the valid mask."""
    policy = model.policy
    total, weight_sum = 0.0, 0.0
    with th.no_grad():
        for i in range(len(obs)):
            state, alive = th.as_tensor(obs[i : i + 1]), 1.0
            for j in range(actions.shape[1]):
                action = th.as_tensor(actions[i : i + 1, j])
                next_state = policy.dynamics(state, action)
                reward = policy.reward_model(state, action, next_state).item()
                p = policy.termination_model(next_state).item() if policy.termination_seen else 0.0
                weight = alive * float(valid[i, j])
                total += weight * (v - (reward + GAMMA * (1.0 - p) * v_target)) ** 2
                weight_sum += weight
                alive *= 1.0 - p
                state = next_state
    return total / weight_sum


def test_imagined_value_loss_matches_the_rollout_by_hand():
    model = make_model(value_rollout_steps=2, value_rollout_noise=0.0, model_gradient_steps=50)
    fill(model, TRANSITIONS, copies=4)
    model.fit_models()
    assert model.policy.termination_seen
    constant_value_model(model, v=0.5, v_target=10.0)
    np.random.seed(3)
    obs, actions, valid = sample_action_sequences(model.replay_buffer, 4, 2)  # ceil(8 / 2) starts
    expected = imagined_value_loss(model, obs, actions, valid, v=0.5, v_target=10.0)
    np.random.seed(3)
    assert model._imagined_value_loss(8).item() == pytest.approx(expected, rel=1e-4)
    # Not a loss that ignored the predicted terminations (B -> C terminates).
    model.policy.termination_seen.fill_(False)
    np.random.seed(3)
    assert abs(model._imagined_value_loss(8).item() - expected) > 1e-2


def test_value_rollouts_add_their_loss_to_the_td_update():
    base = make_model(learning_rate=1e-3)
    rolled = make_model(learning_rate=1e-3, value_rollout_steps=3)
    for model in (base, rolled):
        fill(model, TRANSITIONS, copies=4)
        model.fit_models()
    rolled.policy.load_state_dict(base.policy.state_dict())
    for model in (base, rolled):
        np.random.seed(5)
        th.manual_seed(5)
        model.train(gradient_steps=1, batch_size=8)
    logged = rolled.logger.name_to_value
    # The real minibatch is the same, and its loss is logged alone.
    assert logged["train/value_loss"] == pytest.approx(base.logger.name_to_value["train/value_loss"])
    assert logged["train/imagined_value_loss"] > 0.0
    assert "train/imagined_value_loss" not in base.logger.name_to_value
    # The update's gradient is that of the real loss plus the imagined loss.
    base_grads = [p.grad for p in base.policy.value.parameters()]
    rolled_grads = [p.grad for p in rolled.policy.value.parameters()]
    assert all(g is not None for g in base_grads + rolled_grads)
    assert max((a - b).abs().max().item() for a, b in zip(rolled_grads, base_grads, strict=True)) > 1e-3


def test_value_rollouts_travel_with_save_and_load(tmp_path):
    model = make_model(value_rollout_steps=4, value_rollout_noise=0.1)
    model.save(tmp_path / "rollouts.zip")
    loaded = DVPMC.load(tmp_path / "rollouts.zip", env=ChainEnv())
    assert (loaded.value_rollout_steps, loaded.value_rollout_noise) == (4, 0.1)


def reference_expectile(samples: np.ndarray, expectile: float) -> float:
    """The expectile by bisection on its first-order condition: tau E[(x - m)+] = (1 - tau) E[(m - x)+]."""
    low, high = float(samples.min()), float(samples.max())
    for _ in range(100):
        m = 0.5 * (low + high)
        above = expectile * np.clip(samples - m, 0.0, None).mean()
        below = (1.0 - expectile) * np.clip(m - samples, 0.0, None).mean()
        low, high = (m, high) if above > below else (low, m)
    return 0.5 * (low + high)


def test_expectile_loss_is_the_mse_at_one_half_and_asymmetric_above():
    rng = np.random.default_rng(0)
    predictions = th.as_tensor(rng.normal(size=(2, 50)))
    target = th.as_tensor(rng.normal(size=50))
    errors = target - predictions
    assert expectile_loss(predictions, target, 0.5).item() == pytest.approx(th.mean(errors**2).item())
    # tau 0.8: errors above the prediction weigh 1.6, those below 0.4.
    by_hand = th.where(errors > 0, 1.6, 0.4) * errors**2
    assert expectile_loss(predictions, target, 0.8).item() == pytest.approx(by_hand.mean().item())
    weights = th.as_tensor(rng.uniform(size=50))
    weighted = (by_hand * weights).sum(dim=-1).mean() / weights.sum()
    assert expectile_loss(predictions, target, 0.8, weights).item() == pytest.approx(weighted.item())


@pytest.mark.parametrize("expectile", [0.2, 0.5, 0.9])
def test_expectile_loss_is_minimised_by_the_expectile(expectile):
    samples = np.random.default_rng(1).exponential(size=200)
    m = th.zeros(1, requires_grad=True)
    optimizer = th.optim.Adam([m], lr=0.05)
    for _ in range(1500):
        optimizer.zero_grad()
        expectile_loss(m, th.as_tensor(samples, dtype=th.float32), expectile).backward()
        optimizer.step()
    assert m.item() == pytest.approx(reference_expectile(samples, expectile), abs=0.02)


def test_value_expectile_leans_the_value_towards_the_better_transitions():
    # From A, half the stored transitions end with reward 1, half with reward 3 (both terminal):
    # the mean squared error fits V(A) = 2, expectile 0.9 fits 0.9 (3 - V) = 0.1 (V - 1), V = 2.8.
    fork = [(A, B, 1.0, True, False), (A, B, 3.0, True, False)]
    fitted = {}
    for expectile in (0.5, 0.9):
        model = make_model(learning_rate=3e-3, value_expectile=expectile)
        fill(model, fork, copies=20)
        model.train(gradient_steps=1500, batch_size=32)
        fitted[expectile] = values(model)[A]
    assert fitted[0.5] == pytest.approx(2.0, abs=0.15)
    assert fitted[0.9] == pytest.approx(2.8, abs=0.15)


def test_value_expectile_applies_to_the_imagined_value_loss():
    model = make_model(value_rollout_steps=2, value_rollout_noise=0.0, model_gradient_steps=50)
    fill(model, TRANSITIONS, copies=4)
    model.fit_models()
    # V = 0.5 lies below every imagined target (rewards of 1 and 2, V_target = 10): all errors are
    # positive, so expectile 0.8 weighs the whole loss by 2 * 0.8.
    constant_value_model(model, v=0.5, v_target=10.0)
    np.random.seed(3)
    mse = model._imagined_value_loss(8).item()
    model.value_expectile = 0.8
    np.random.seed(3)
    assert model._imagined_value_loss(8).item() == pytest.approx(1.6 * mse, rel=1e-5)


def test_value_expectile_travels_with_save_and_load(tmp_path):
    model = make_model(value_expectile=0.7)
    model.save(tmp_path / "expectile.zip")
    assert DVPMC.load(tmp_path / "expectile.zip", env=ChainEnv()).value_expectile == 0.7


def test_value_improvement_is_the_models_best_one_step_gain_over_the_stored_action():
    model = make_model(value_improvement_samples=8, value_improvement_noise=0.5, model_gradient_steps=50)
    fill(model, [(A, B, 1.0, False, False), (B, C, 2.0, False, False)], copies=4)
    model.fit_models()
    policy = model.policy
    obs = th.as_tensor(np.stack([one_hot(A), one_hot(B), one_hot(A)]))
    actions = th.tensor([[-1.0], [0.3], [0.9]])

    def q(state: th.Tensor, action: th.Tensor) -> th.Tensor:  # r^(s, u, s') + gamma V_target(s'), by hand
        next_state = policy.dynamics(state, action)
        return policy.reward_model(state, action, next_state) + GAMMA * policy.value_target(next_state)

    th.manual_seed(7)
    noise = 0.5 * th.randn(3, 8, 1)
    with th.no_grad():
        expected = np.array(
            [
                max(0.0, max(q(obs[i : i + 1], (actions[i] + noise[i, k]).clamp(-1, 1)[None]).item() for k in range(8))
                - q(obs[i : i + 1], actions[i : i + 1]).item())
                for i in range(3)
            ]
        )
        th.manual_seed(7)
        improvement = model._improvement(obs, actions)
    np.testing.assert_allclose(improvement.numpy(), expected, rtol=1e-4, atol=1e-5)
    assert (improvement > 0).any()  # not a gain that is always clamped away
    # Without noise every candidate is the stored action: nothing to gain, up to rounding (on some
    # processors rows of one batched matrix product round differently in the last bits).
    model.value_improvement_noise = 0.0
    with th.no_grad():
        assert model._improvement(obs, actions).abs().max().item() <= 1e-5


def test_value_improvement_lifts_the_td_value_above_the_stored_actions():
    # From A the stored action -1 earns 1 and ends the episode; the known reward 2 + u says larger
    # actions earn more, and the known termination ends every step, so q(A, u) = 2 + u and the
    # target is 1 + E[max_k clip(eps_k, 0, 2)] over 8 standard normal draws (noise 1).
    rng = np.random.default_rng(0)
    gain = np.clip(rng.standard_normal((200_000, 8)), 0.0, 2.0).max(axis=1).mean()
    fitted, logged = {}, {}
    for samples in (0, 8):
        model = make_model(
            learning_rate=3e-3,
            value_improvement_samples=samples,
            value_improvement_noise=1.0,
            reward_fn=lambda obs, action, next_obs: 2.0 + action[:, 0],
            termination_fn=lambda obs, action, next_obs: th.ones(len(obs)),
        )
        for _ in range(20):
            model.replay_buffer.add(
                one_hot(A)[None], one_hot(B)[None], np.array([[-1.0]], dtype=np.float32), np.array([1.0], dtype=np.float32),
                np.array([True]), [{"TimeLimit.truncated": False}],
            )
        model.train(gradient_steps=1500, batch_size=32)
        fitted[samples] = values(model)[A]
        logged[samples] = model.logger.name_to_value.get("train/value_improvement")
    assert logged[0] is None
    assert logged[8] == pytest.approx(gain, abs=0.2)  # the mean gain of the last round's minibatches
    assert fitted[0] == pytest.approx(1.0, abs=0.15)
    assert fitted[8] == pytest.approx(1.0 + gain, abs=0.15)


def test_value_improvement_travels_with_save_and_load(tmp_path):
    model = make_model(value_improvement_samples=4, value_improvement_noise=0.1)
    model.save(tmp_path / "improvement.zip")
    loaded = DVPMC.load(tmp_path / "improvement.zip", env=ChainEnv())
    assert (loaded.value_improvement_samples, loaded.value_improvement_noise) == (4, 0.1)
