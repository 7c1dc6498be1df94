"""Trajectory scoring: closed-form objectives, terminations, and batches of envs planned together."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_dvpmc.common.scoring import TrajectoryScorer
from sb3_dvpmc.dvpmc.policies import DVPMCPolicy

GAMMA = 0.9


# Hand-made 1-D models: s' = s + a, r(s, a, s') = s + 2 a + s' ** 2 / 10, V(s) = 3 s - 1.
def dynamics(obs, action):
    return obs + action


def reward(obs, action, next_obs):
    return obs[:, 0] + 2.0 * action[:, 0] + next_obs[:, 0] ** 2 / 10.0


def value(obs):
    return 3.0 * obs[:, 0] - 1.0


def rollout(s0: float, actions: list[float]):
    """Imagined states s_0..s_H and rewards r_0..r_{H-1} of the hand-made models, in plain Python."""
    states, rewards = [s0], []
    for a in actions:
        s_next = states[-1] + a
        rewards.append(states[-1] + 2.0 * a + s_next**2 / 10.0)
        states.append(s_next)
    return states, rewards


def score(scorer: TrajectoryScorer, s0: float, actions: list[float]) -> float:
    obs = th.tensor([[s0]])
    acts = th.tensor(actions, dtype=th.float32).reshape(1, 1, len(actions), 1)
    out = scorer(obs, acts)
    assert out.shape == (1, 1)
    return out.item()


@pytest.mark.parametrize("actions", [[0.5, -0.2, 1.0, 0.3], [-1.0, -1.0], [0.7]])
def test_reward_value_is_discounted_return_plus_terminal_value(actions):
    scorer = TrajectoryScorer(dynamics, value, reward, None, "reward_value", GAMMA)
    states, rewards = rollout(0.4, actions)
    horizon = len(actions)
    expected = sum(GAMMA**t * r for t, r in enumerate(rewards)) + GAMMA**horizon * (3.0 * states[-1] - 1.0)
    assert score(scorer, 0.4, actions) == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("actions", [[0.5, -0.2, 1.0, 0.3], [-1.0, -1.0], [0.7]])
def test_value_objective_is_discounted_sum_of_values(actions):
    scorer = TrajectoryScorer(dynamics, value, None, None, "value", GAMMA)
    states, _ = rollout(0.4, actions)
    expected = sum(GAMMA ** (t - 1) * (3.0 * states[t] - 1.0) for t in range(1, len(actions) + 1))
    assert score(scorer, 0.4, actions) == pytest.approx(expected, rel=1e-5)


def terminate_at_or_above(threshold: float):
    def termination(obs, action, next_obs):
        return next_obs[:, 0] >= threshold  # booleans, as a user-given termination function may return

    return termination


@pytest.mark.parametrize("k", [1, 2, 3])
def test_certain_termination_at_step_k_zeroes_everything_after(k):
    # Actions of 1 from s_0 = 0 reach s_t = t, so reaching s_k terminates with probability 1.
    horizon = 5
    scorer = TrajectoryScorer(dynamics, value, reward, terminate_at_or_above(k - 0.5), "reward_value", GAMMA)
    actions = [1.0] * horizon
    states, rewards = rollout(0.0, actions)
    # The reward of the terminating transition counts; later rewards and the terminal value do not.
    expected = sum(GAMMA**t * rewards[t] for t in range(k))
    assert score(scorer, 0.0, actions) == pytest.approx(expected, rel=1e-5)
    # Whatever happens after the termination (even moving back out of the terminal region) is ignored.
    for tail in ([-1.0] * (horizon - k), [0.3] * (horizon - k)):
        assert score(scorer, 0.0, actions[:k] + tail) == pytest.approx(expected, rel=1e-5)
    # Without the termination the same trajectory scores differently.
    plain = TrajectoryScorer(dynamics, value, reward, None, "reward_value", GAMMA)
    assert abs(score(plain, 0.0, actions) - expected) > 1.0

    value_scorer = TrajectoryScorer(dynamics, value, None, terminate_at_or_above(k - 0.5), "value", GAMMA)
    expected_value = sum(GAMMA ** (t - 1) * (3.0 * states[t] - 1.0) for t in range(1, k))
    assert score(value_scorer, 0.0, actions) == pytest.approx(expected_value, rel=1e-5, abs=1e-6)


def test_termination_probabilities_discount_survival():
    p = 0.25

    def termination(obs, action, next_obs):
        return th.full((obs.shape[0],), p)

    actions = [0.5, -0.3, 0.8]
    states, rewards = rollout(0.2, actions)
    alive = [(1.0 - p) ** t for t in range(len(actions) + 1)]
    scorer = TrajectoryScorer(dynamics, value, reward, termination, "reward_value", GAMMA)
    expected = sum(GAMMA**t * alive[t] * rewards[t] for t in range(3)) + GAMMA**3 * alive[3] * (3.0 * states[3] - 1.0)
    assert score(scorer, 0.2, actions) == pytest.approx(expected, rel=1e-5)
    scorer = TrajectoryScorer(dynamics, value, None, termination, "value", GAMMA)
    expected = sum(GAMMA ** (t - 1) * alive[t] * (3.0 * states[t] - 1.0) for t in range(1, 4))
    assert score(scorer, 0.2, actions) == pytest.approx(expected, rel=1e-5)


def test_scorer_rejects_bad_objectives():
    with pytest.raises(ValueError, match="objective='return'"):
        TrajectoryScorer(dynamics, value, reward, None, "return", GAMMA)
    with pytest.raises(ValueError, match="reward_value"):
        TrajectoryScorer(dynamics, value, None, None, "reward_value", GAMMA)


# ------------------------------------------------------------------ batches of envs vs one env alone


def make_policy(objective: str = "reward_value", **kwargs) -> DVPMCPolicy:
    th.manual_seed(0)
    return DVPMCPolicy(
        spaces.Box(-5.0, 5.0, (3,), np.float32),
        spaces.Box(-2.0, 2.0, (2,), np.float32),
        lambda _: 1e-3,
        objective=objective,
        dynamics_net_arch=[16, 16],
        value_net_arch=[16, 16],
        reward_net_arch=[16, 16],
        termination_net_arch=[8],
        **kwargs,
    )


@pytest.mark.parametrize("objective", ["reward_value", "value"])
@pytest.mark.parametrize("with_termination", [False, True])
def test_scores_of_a_batch_equal_scores_of_each_env_alone(objective, with_termination):
    policy = make_policy(objective, planner_kwargs={"horizon": 4})
    policy.set_training_mode(False)
    rng = np.random.default_rng(0)
    policy.dynamics.obs_normalizer.set_from_data(rng.normal(size=(100, 3)))
    policy.dynamics.delta_normalizer.set_from_data(0.1 * rng.normal(size=(100, 3)))
    if with_termination:
        policy.termination_seen.fill_(True)
    scorer = policy.make_scorer()
    assert (scorer.termination_fn is not None) == with_termination
    gen = th.Generator().manual_seed(1)
    obs = th.randn(3, 3, generator=gen)
    actions = th.rand(3, 20, 4, 2, generator=gen) * 2 - 1
    with th.no_grad():
        batch = scorer(obs, actions)
        alone = th.cat([scorer(obs[i : i + 1], actions[i : i + 1]) for i in range(3)])
    assert batch.shape == (3, 20)
    th.testing.assert_close(batch, alone, atol=1e-5, rtol=1e-5)
    # The envs really differ: scoring env 0's sequences from env 1's state changes the scores.
    with th.no_grad():
        swapped = scorer(obs[1:2], actions[0:1])
    assert not th.allclose(swapped, batch[0:1], atol=1e-3)


def target_of(obs: th.Tensor) -> th.Tensor:
    """A different optimal env-scale action for every observation, inside the bounds [-2, 2]."""
    return 1.5 * th.tanh(th.stack([obs[:, 0] - obs[:, 1], obs[:, 2]], dim=-1))


def test_planning_a_batch_gives_each_env_its_own_plan():
    # Known reward -||u - target(s)||^2 and a constant value: the optimal first action is target(s_0).
    def reward_fn(obs, action, next_obs):
        return -10.0 * ((action - target_of(obs)) ** 2).sum(dim=-1)

    policy = make_policy(
        "reward_value",
        reward_fn=reward_fn,
        learn_termination=False,
        planner_kwargs={"horizon": 2, "population_size": 400, "n_elites": 40, "n_iterations": 8},
    )
    with th.no_grad():
        policy.value.net[-1].weight.zero_()
    policy.set_training_mode(False)
    obs = np.array([[1.0, -0.5, 0.3], [-1.2, 0.4, -2.0], [0.1, 0.2, 1.5]], dtype=np.float32)
    targets = target_of(th.as_tensor(obs)).numpy()
    assert np.abs(targets[:, None] - targets[None]).max() > 1.0  # the envs want different actions

    batch_actions, _ = policy.predict(obs, deterministic=True)
    assert batch_actions.shape == (3, 2)
    alone = []
    for i in range(3):
        policy.planner.reset()  # each env alone starts without a warm start, as the batch did
        action, _ = policy.predict(obs[i : i + 1], deterministic=True)
        alone.append(action[0])
    alone_actions = np.stack(alone)
    np.testing.assert_allclose(batch_actions, targets, atol=0.1)
    np.testing.assert_allclose(alone_actions, targets, atol=0.1)
    np.testing.assert_allclose(batch_actions, alone_actions, atol=0.1)


def test_known_termination_fn_gets_env_scale_actions():
    seen = []

    def termination_fn(obs, action, next_obs):
        seen.append(action.clone())
        return th.zeros(obs.shape[0], dtype=th.bool)

    policy = make_policy("value", termination_fn=termination_fn, planner_kwargs={"horizon": 1})
    assert policy.termination_model is None
    scorer = policy.make_scorer()
    scaled = th.tensor([[[[-1.0, 1.0]], [[0.0, 0.5]]]])  # (1 env, 2 sequences, horizon 1, 2)
    with th.no_grad():
        scorer(th.zeros(1, 3), scaled)
    th.testing.assert_close(seen[0], th.tensor([[-2.0, 2.0], [0.0, 1.0]]))


def test_untrained_termination_model_is_not_used():
    policy = make_policy()
    assert policy.termination_model is not None
    assert policy.make_scorer().termination_fn is None
    policy.termination_seen.fill_(True)
    assert policy.make_scorer().termination_fn is not None


def test_deterministic_planning_uses_planner_seed_not_global_rng():
    policy = make_policy(planner_kwargs={"horizon": 3, "population_size": 16, "n_elites": 4})
    policy.set_training_mode(False)
    obs = np.array([[0.5, -1.0, 2.0], [1.0, 1.0, -1.0]], dtype=np.float32)

    def plan(seed: int, global_seed: int) -> np.ndarray:
        policy.planner.reset()
        policy.planner_seed = seed
        th.manual_seed(global_seed)
        return policy.predict(obs, deterministic=True)[0]

    np.testing.assert_array_equal(plan(3, global_seed=0), plan(3, global_seed=1))
    assert not np.allclose(plan(3, global_seed=0), plan(4, global_seed=0))
    # Stochastic planning draws from the global generator instead.
    policy.planner.reset()
    th.manual_seed(5)
    first = policy.predict(obs)[0]
    policy.planner.reset()
    th.manual_seed(5)
    np.testing.assert_array_equal(first, policy.predict(obs)[0])
    policy.planner.reset()
    assert not np.allclose(first, policy.predict(obs)[0])


# ------------------------------------------------------------------ particles and the uncertainty penalty


def legacy_score(scorer: TrajectoryScorer, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """The single-trajectory scorer as it was before particles existed, step for step."""
    n_envs, population, horizon, action_dim = actions.shape
    batch = n_envs * population
    state = obs.unsqueeze(1).expand(n_envs, population, obs.shape[-1]).reshape(batch, obs.shape[-1])
    actions = actions.reshape(batch, horizon, action_dim)
    alive = th.ones(batch)
    score = th.zeros(batch)
    discount = 1.0
    for t in range(horizon):
        action = actions[:, t]
        next_state = scorer.dynamics_fn(state, action)
        if scorer.objective == "reward_value":
            score = score + discount * alive * scorer.reward_fn(state, action, next_state)
        if scorer.termination_fn is not None:
            alive = alive * (1.0 - scorer.termination_fn(state, action, next_state).float().clamp(0.0, 1.0))
        if scorer.objective == "value":
            score = score + discount * alive * scorer.value_fn(next_state)
        discount *= scorer.gamma
        state = next_state
    if scorer.objective == "reward_value":
        score = score + discount * alive * scorer.value_fn(state)
    return score.reshape(n_envs, population)


@pytest.mark.parametrize("objective", ["reward_value", "value"])
def test_one_particle_without_penalty_is_bit_identical_to_the_old_scorer(objective):
    policy = make_policy(objective, planner_kwargs={"horizon": 4})
    policy.set_training_mode(False)
    rng = np.random.default_rng(0)
    policy.dynamics.obs_normalizer.set_from_data(rng.normal(size=(100, 3)))
    policy.dynamics.delta_normalizer.set_from_data(0.1 * rng.normal(size=(100, 3)))
    policy.termination_seen.fill_(True)
    scorer = policy.make_scorer()
    assert scorer.n_particles == 1 and scorer.uncertainty_penalty == 0.0 and scorer.propagator is None
    gen = th.Generator().manual_seed(1)
    obs, actions = th.randn(2, 3, generator=gen), th.rand(2, 16, 4, 2, generator=gen) * 2 - 1
    with th.no_grad():
        assert th.equal(scorer(obs, actions), legacy_score(scorer, obs, actions))
        # Identical particles of a deterministic model: the mean is the single score, the std zero.
        many = TrajectoryScorer(
            scorer.dynamics_fn, scorer.value_fn, scorer.reward_fn, scorer.termination_fn, objective, scorer.gamma, 5, 2.0
        )
        th.testing.assert_close(many(obs, actions), scorer(obs, actions))


def spread_propagator(n_particles: int):
    """s' = s + a + a * offset_k for particle k: particles agree when a = 0 and disagree otherwise."""
    offsets = th.linspace(-1.0, 1.0, n_particles)

    def factory(batch_size: int):
        particle = th.arange(batch_size) % n_particles  # rows are env, then sequence, then particle

        def fn(obs, action):
            return obs + action + action * offsets[particle].unsqueeze(-1)

        return fn

    return factory


def test_penalty_lowers_sequences_whose_particles_disagree():
    n_particles, penalty = 4, 0.7

    def reward_of_state(obs, action, next_obs):
        return next_obs[:, 0]

    def zero_value(obs):
        return th.zeros(obs.shape[0])

    def make(lam: float) -> TrajectoryScorer:
        return TrajectoryScorer(
            dynamics, zero_value, reward_of_state, None, "reward_value", 1.0, n_particles, lam, spread_propagator(n_particles)
        )

    # Sequence 0 moves (particles spread out), sequence 1 stays (particles agree); both from s = 0.
    actions = th.tensor([[[[1.0], [1.0]], [[0.0], [0.0]]]])
    obs = th.zeros(1, 1)
    offsets = th.linspace(-1.0, 1.0, n_particles)
    returns = (1.0 + offsets) + 2.0 * (1.0 + offsets)  # s_1 + s_2 per particle
    with th.no_grad():
        plain, penalised = make(0.0)(obs, actions), make(penalty)(obs, actions)
    assert plain.shape == penalised.shape == (1, 2)
    th.testing.assert_close(plain[0], th.stack([returns.mean(), th.tensor(0.0)]))
    expected = returns.mean() - penalty * returns.std(correction=0)
    th.testing.assert_close(penalised[0, 0], expected)
    th.testing.assert_close(penalised[0, 1], th.tensor(0.0))
    assert penalised[0, 0] < plain[0, 0]


def test_termination_is_weighted_per_particle():
    # Particle 0 of every sequence reaches s >= 0.5 and terminates; particle 1 goes the other way.
    def factory(batch_size: int):
        sign = 1.0 - 2.0 * (th.arange(batch_size) % 2).float()

        def fn(obs, action):
            return obs + sign.unsqueeze(-1) * action

        return fn

    actions = [1.0, 1.0, 1.0]
    scorer = TrajectoryScorer(
        dynamics, value, reward, terminate_at_or_above(0.5), "reward_value", GAMMA, n_particles=2, propagator=factory
    )
    _, rewards_up = rollout(0.0, actions)
    # The falling particle moves by -a but its reward still sees the action a = 1.
    states_down = [0.0, -1.0, -2.0, -3.0]
    rewards_down = [states_down[t] + 2.0 + states_down[t + 1] ** 2 / 10.0 for t in range(3)]
    up = rewards_up[0]  # terminates on its first transition
    down = sum(GAMMA**t * r for t, r in enumerate(rewards_down)) + GAMMA**3 * (3.0 * states_down[-1] - 1.0)
    assert score(scorer, 0.0, actions) == pytest.approx((up + down) / 2.0, rel=1e-5)


def test_scorer_rejects_bad_particle_settings():
    with pytest.raises(ValueError, match="n_particles=0"):
        TrajectoryScorer(dynamics, value, reward, None, "reward_value", GAMMA, n_particles=0)
    with pytest.raises(ValueError, match="uncertainty_penalty=-1"):
        TrajectoryScorer(dynamics, value, reward, None, "reward_value", GAMMA, uncertainty_penalty=-1.0)


@pytest.mark.parametrize("propagation", ["ts1", "tsinf", "mean"])
def test_ensemble_scorer_is_batched_and_reproducible_with_a_generator(propagation):
    policy = make_policy(
        planner_kwargs={"horizon": 3},
        dynamics_model="ensemble",
        ensemble_kwargs={"n_members": 3, "n_particles": 6, "propagation": propagation, "uncertainty_penalty": 0.5},
    )
    policy.set_training_mode(False)
    calls = []
    original = policy.dynamics.member_forward

    def counting(obs, action):
        calls.append(obs.shape)
        return original(obs, action)

    policy.dynamics.member_forward = counting
    obs = th.randn(2, 3)
    actions = th.rand(2, 10, 3, 2) * 2 - 1
    with th.no_grad():
        first = policy.make_scorer(generator=th.Generator().manual_seed(0))(obs, actions)
        second = policy.make_scorer(generator=th.Generator().manual_seed(0))(obs, actions)
        other = policy.make_scorer(generator=th.Generator().manual_seed(1))(obs, actions)
    assert first.shape == (2, 10) and th.isfinite(first).all()
    assert len(calls) == 3 * 3  # one batched model call per horizon step
    rows = 2 * 10 * 6
    expected_shape = (3, rows) if propagation == "mean" else (3, rows // 3)
    assert all(tuple(shape[:2]) == expected_shape for shape in calls)
    th.testing.assert_close(first, second)
    assert th.allclose(first, other) == (propagation == "mean")
