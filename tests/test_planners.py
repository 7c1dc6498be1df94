"""
Unit tests of the planners (CEM, MPPI, iCEM, random shooting): optimisation of known objectives, bounds, the warm
start carried in the planner memory, forgetting done envs, planners as functions of their
arguments, iCEM's coloured noise and kept elites, proposals, and the validated settings objects.
"""

import dataclasses
from typing import Any

import pytest
import torch as th

from sb3_dvpmc.common.planners import (
    PLANNER_SETTINGS,
    PLANNERS,
    BasePlanner,
    CEMPlanner,
    CEMSettings,
    ICEMPlanner,
    ICEMSettings,
    MPPIPlanner,
    MPPISettings,
    PlannerSettings,
    RandomShootingPlanner,
    RandomShootingSettings,
    coloured_noise,
    make_planner,
    planner_settings,
)


def quadratic_score(target: th.Tensor):
    """``-||actions - target||^2`` summed over the horizon; ``target`` is ``(action_dim,)`` or ``(horizon, action_dim)``."""

    def score_fn(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return -((actions - target) ** 2).sum(dim=(-1, -2))

    return score_fn


def make_cem(action_dim: int = 2, horizon: int = 3, **kwargs) -> CEMPlanner:
    settings: dict[str, Any] = {"population_size": 300, "n_elites": 30, "n_iterations": 10, "init_std": 0.5}
    settings.update(kwargs)
    return CEMPlanner(action_dim, CEMSettings(horizon=horizon, **settings))


def seeded(seed: int = 0) -> th.Generator:
    return th.Generator().manual_seed(seed)


ALL_PLANNERS = ["cem", "mppi", "icem", "random"]


def small_planner(name: str, horizon: int = 3, population_size: int = 20, n_iterations: int = 2) -> BasePlanner:
    """A small planner of any kind (CEM and iCEM with 4 elites; random shooting has one round of samples)."""
    if name == "random":
        return make_planner(name, 2, horizon=horizon, population_size=population_size)
    elites = {} if name == "mppi" else {"n_elites": 4}
    return make_planner(name, 2, horizon=horizon, population_size=population_size, n_iterations=n_iterations, **elites)


def test_cem_finds_interior_optimum():
    target = th.tensor([0.6, -0.3])
    planner = make_cem()
    action, memory = planner.plan(th.zeros(1, 4), quadratic_score(target), generator=seeded())
    assert action.shape == (1, 2)
    assert set(memory) == {"plan", "action_std"} and memory["plan"].shape == (1, 3, 2)
    th.testing.assert_close(action[0], target, atol=0.05, rtol=0.0)


def test_cem_finds_optimum_of_each_horizon_step():
    # A different optimum at each step: the whole optimised sequence (visible as the warm start) matches it.
    targets = th.tensor([[0.5, -0.5], [-0.7, 0.2], [0.1, 0.8]])
    planner = make_cem()
    action, memory = planner.plan(th.zeros(1, 4), quadratic_score(targets), generator=seeded())
    th.testing.assert_close(action[0], targets[0], atol=0.05, rtol=0.0)
    warm = memory["plan"][0]
    th.testing.assert_close(warm[:-1], targets[1:], atol=0.05, rtol=0.0)


def test_random_shooting_executes_the_first_action_of_the_best_uniform_sample():
    seen = []

    def score_fn(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        seen.append(actions.clone())
        return -((actions - 0.3) ** 2).sum(dim=(-1, -2))

    planner = make_planner("random", 2, horizon=3, population_size=500)
    memory = {"plan": th.full((2, 3, 2), 0.3)}  # the optimum as warm start: random shooting has none
    action, new_memory = planner.plan(th.zeros(2, 1), score_fn, memory, generator=seeded(0))
    # One round of samples, uniform over the whole box (not around the warm start).
    assert len(seen) == 1 and seen[0].shape == (2, 500, 3, 2)
    samples = seen[0]
    assert samples.min() < -0.95 and samples.max() > 0.95 and abs(samples.mean().item()) < 0.05
    best = score_fn(th.zeros(2, 1), samples).argmax(dim=1)
    th.testing.assert_close(action, samples[th.arange(2), best, 0], atol=0.0, rtol=0.0)
    th.testing.assert_close(new_memory["plan"][:, :-1], samples[th.arange(2), best, 1:], atol=0.0, rtol=0.0)
    assert (action - 0.3).abs().max() < 0.3 and not th.allclose(action, th.full((2, 2), 0.3))


def test_random_shooting_settings_are_validated():
    with pytest.raises(ValueError, match="population_size=0: it must"):
        planner_settings("random", population_size=0)
    with pytest.raises(ValueError, match=r"unknown random planner settings \['n_elites'\]"):
        planner_settings("random", n_elites=3)


def test_cem_clips_outside_optimum_to_bounds():
    target = th.tensor([1.7, -3.0])
    planner = make_cem()
    action, _ = planner.plan(th.zeros(1, 4), quadratic_score(target), generator=seeded())
    th.testing.assert_close(action[0], th.tensor([1.0, -1.0]), atol=0.05, rtol=0.0)
    assert action.abs().max() <= 1.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cem_respects_bounds_always(seed):
    # A steep linear objective pushes everything out of the bounds, with a large initial std.
    th.manual_seed(seed)
    weights = 100.0 * th.randn(3, 4, 2)
    seen = []

    def score_fn(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        seen.append(actions.clone())
        return (actions * weights[:, None]).sum(dim=(-1, -2))

    planner = make_planner("cem", 2, horizon=4, population_size=20, n_elites=3, n_iterations=4, init_std=5.0, min_std=1.0)
    memory = None
    for _ in range(3):  # also through the warm start
        action, memory = planner.plan(th.zeros(3, 1), score_fn, memory, generator=seeded(seed))
        assert action.shape == (3, 2)
        assert th.all(action >= -1.0) and th.all(action <= 1.0)
    candidates = th.cat(seen)
    assert th.all(candidates >= -1.0) and th.all(candidates <= 1.0)
    warm = memory["plan"]
    assert warm.shape == (3, 4, 2)
    assert th.all(warm >= -1.0) and th.all(warm <= 1.0)


def test_cem_ignores_non_finite_scores():
    # Sequences with a NaN or +inf score must never become elites: here every action > 0 scores
    # NaN/inf while the finite part of the objective pulls towards +0.5.
    def score_fn(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        score = -((actions - 0.5) ** 2).sum(dim=(-1, -2))
        first = actions[..., 0, 0]
        score = th.where(first > 0.0, th.full_like(score, float("nan")), score)
        return th.where(first > 0.8, th.full_like(score, float("inf")), score)

    planner = make_cem(action_dim=1, horizon=1)
    action, _ = planner.plan(th.zeros(1, 1), score_fn, generator=seeded())
    assert th.isfinite(action).all()
    assert action.item() <= 0.05  # the best finite candidates lie at 0 from below


def test_cem_is_reproducible_with_seeded_generator():
    score = quadratic_score(th.tensor([0.2, 0.4]))

    def plan(seed: int):
        return make_cem(n_iterations=2, population_size=16, n_elites=4).plan(th.zeros(2, 3), score, generator=seeded(seed))

    first, first_memory = plan(7)
    second, second_memory = plan(7)
    other, _ = plan(8)
    th.testing.assert_close(first, second, atol=0.0, rtol=0.0)
    th.testing.assert_close(first_memory["plan"], second_memory["plan"], atol=0.0, rtol=0.0)
    assert not th.equal(first, other)


class SpyCEM(CEMPlanner):
    """Records the memory each optimisation starts from and the plan it returns."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.init_means: list[th.Tensor] = []
        self.results: list[th.Tensor] = []

    def _optimize(self, obs, memory, score_fn, generator, proposals):
        self.init_means.append(memory["plan"].clone())
        result, extra = super()._optimize(obs, memory, score_fn, generator, proposals)
        self.results.append(result.clone())
        return result, extra


def test_warm_start_is_plan_shifted_by_one_step():
    targets = th.tensor([[0.5, -0.5], [-0.7, 0.2], [0.1, 0.8], [0.3, 0.3]])
    planner = SpyCEM(2, CEMSettings(horizon=4, population_size=50, n_elites=5, n_iterations=3))
    obs = th.zeros(3, 5)
    score = quadratic_score(targets)

    action, memory = planner.plan(obs, score, generator=seeded())
    # No warm start yet: the first optimisation starts at the centre of the bounds.
    assert th.equal(planner.init_means[0], th.zeros(3, 4, 2))
    plan = planner.results[0].clamp(-1.0, 1.0)
    assert th.equal(action, plan[:, 0])
    warm = memory["plan"]
    assert warm.shape == (3, 4, 2)
    assert th.equal(warm[:, :-1], plan[:, 1:])
    assert th.equal(warm[:, -1], th.zeros(3, 2))

    # The next plan starts from the memory it is given: that shifted plan ...
    planner.plan(obs, score, memory, generator=seeded())
    assert th.equal(planner.init_means[1], warm)
    # ... and from zeros without one (the planner keeps nothing between calls).
    planner.plan(obs, score, generator=seeded())
    assert th.equal(planner.init_means[2], th.zeros(3, 4, 2))


def test_current_mean_is_always_a_candidate():
    planner = CEMPlanner(1, CEMSettings(horizon=2, population_size=8, n_elites=2, n_iterations=1))
    warm = th.tensor([[[0.3], [-0.4]], [[0.9], [0.1]]])
    seen = []

    def score_fn(obs, actions):
        seen.append(actions.clone())
        return -actions.pow(2).sum(dim=(-1, -2))

    planner.plan(th.zeros(2, 1), score_fn, {"plan": warm}, generator=seeded())
    assert th.equal(seen[0][:, 0], warm)


@pytest.mark.parametrize("name", ALL_PLANNERS)
def test_initial_memory_is_zero_and_is_the_start_without_memory(name):
    planner = small_planner(name, population_size=30)
    memory = planner.initial_memory(4)
    expected_keys = {"plan", "action_std", "elites"} if name == "icem" else {"plan", "action_std"}
    assert set(memory) == (expected_keys if planner.adapts_spread else {"plan"})
    assert planner.adapts_spread == (name in ("cem", "icem"))
    assert memory["plan"].shape == (4, 3, 2)
    if name == "icem":
        assert memory["elites"].shape == (4, planner.settings.n_keep, 3, 2)
    assert all(th.equal(value, th.zeros_like(value)) for value in memory.values())
    # Planning from the zero memory is planning without memory.
    score = per_env_quadratic(th.full((4, 3, 2), 0.4))
    fresh_action, fresh_memory = planner.plan(th.zeros(4, 1), score, None, generator=seeded(2))
    zero_action, zero_memory = planner.plan(th.zeros(4, 1), score, memory, generator=seeded(2))
    assert th.equal(fresh_action, zero_action)
    assert fresh_memory.keys() == zero_memory.keys() == memory.keys()
    assert all(th.equal(fresh_memory[key], zero_memory[key]) for key in memory)


@pytest.mark.parametrize("name", ALL_PLANNERS)
def test_planner_is_a_function_of_its_arguments(name):
    # Same observations, memory and seeded generator: the same action and memory, whatever was planned in between.
    planner = small_planner(name)
    score = per_env_quadratic(INSIDE_TARGETS)
    obs = th.zeros(2, 1)
    _, memory = planner.plan(obs, score, generator=seeded(0))
    passed = {key: value.clone() for key, value in memory.items()}
    action, new_memory = planner.plan(obs, score, memory, generator=seeded(1))
    # Other calls in between (another batch size, other memories) change nothing.
    planner.plan(th.zeros(5, 1), per_env_quadratic(th.zeros(5, 3, 2)), generator=seeded(3))
    planner.plan(obs, score, new_memory, generator=seeded(4))
    again, again_memory = planner.plan(obs, score, memory, generator=seeded(1))
    assert th.equal(action, again)
    assert new_memory.keys() == again_memory.keys() == memory.keys()
    assert all(th.equal(new_memory[key], again_memory[key]) for key in memory)
    # A second planner with the same settings gives the same answer: nothing is hidden in the instance.
    twin_action, twin_memory = make_planner(planner.settings, 2).plan(obs, score, memory, generator=seeded(1))
    assert th.equal(twin_action, action)
    assert all(th.equal(twin_memory[key], new_memory[key]) for key in memory)
    # The memory passed in is not modified, and the returned one is a new tensor.
    assert all(th.equal(memory[key], passed[key]) for key in memory)
    for key in memory:
        assert new_memory[key] is not memory[key]
        assert new_memory[key].data_ptr() != memory[key].data_ptr()
    # The memory matters (random shooting has no warm start: there it must not).
    other, _ = planner.plan(obs, score, planner.initial_memory(2), generator=seeded(1))
    assert th.equal(other, action) == (name == "random")


def test_memory_of_another_batch_size_is_rejected():
    planner = make_planner("cem", 2, horizon=3, population_size=10, n_elites=2, n_iterations=1)
    score = quadratic_score(th.tensor([0.5, 0.5]))
    _, memory = planner.plan(th.zeros(3, 1), score, generator=seeded())
    with pytest.raises(ValueError, match="memory is for 3 envs but 2 observations"):
        planner.plan(th.zeros(2, 1), score, memory, generator=seeded())


def test_memory_without_a_needed_entry_is_rejected():
    planner = make_planner("icem", 2, horizon=3, population_size=10, n_elites=4, n_iterations=1)
    with pytest.raises(ValueError, match="has no 'elites'"):
        planner.plan(th.zeros(2, 1), quadratic_score(th.zeros(2)), {"plan": th.zeros(2, 3, 2)}, generator=seeded())


@pytest.mark.parametrize("name", ALL_PLANNERS)
def test_memory_of_another_horizon_starts_afresh(name):
    long = small_planner(name, horizon=5)
    short = small_planner(name, horizon=3)
    score = per_env_quadratic(th.full((2, 1, 2), 0.6))
    _, long_memory = long.plan(th.zeros(2, 1), score, generator=seeded(0))
    assert long_memory["plan"].shape == (2, 5, 2) and long_memory["plan"].abs().sum() > 0.1
    action, memory = short.plan(th.zeros(2, 1), score, long_memory, generator=seeded(1))
    fresh_action, fresh_memory = short.plan(th.zeros(2, 1), score, None, generator=seeded(1))
    assert th.equal(action, fresh_action)
    assert memory["plan"].shape == (2, 3, 2)
    assert th.equal(memory["plan"], fresh_memory["plan"])


def test_forget_zeroes_the_rows_of_done_envs():
    planner = make_planner("cem", 2, horizon=3, population_size=10, n_elites=2, n_iterations=1)
    score = quadratic_score(th.tensor([0.8, -0.8]))
    _, memory = planner.plan(th.zeros(3, 1), score, generator=seeded())
    before = memory["plan"].clone()
    assert (before[:, :-1].abs().sum(dim=(1, 2)) > 0.1).all()  # every env has a non-trivial warm start

    after = BasePlanner.forget(memory, th.tensor([False, True, False]))
    assert th.equal(after["plan"][1], th.zeros(3, 2))
    assert th.equal(after["plan"][[0, 2]], before[[0, 2]])
    assert th.equal(memory["plan"], before)  # a new memory; the one passed in is unchanged

    nobody = BasePlanner.forget(memory, th.zeros(3, dtype=th.bool))
    assert th.equal(nobody["plan"], before)
    everybody = BasePlanner.forget(memory, th.ones(3, dtype=th.bool))
    assert th.equal(everybody["plan"], planner.initial_memory(3)["plan"])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"horizon": 0}, "horizon=0"),
        ({"population_size": 0}, "population_size=0"),
        ({"population_size": 4, "n_elites": 5}, "n_elites=5"),
        ({"n_elites": 0}, "n_elites=0"),
        ({"n_iterations": 0}, "n_iterations=0"),
        ({"smoothing": 1.0}, r"smoothing=1\.0"),
        ({"init_std": 0.0}, r"init_std=0\.0"),
        ({"init_std": float("inf")}, "init_std=inf"),
        ({"min_std": 2.0}, r"min_std=2\.0"),
        ({"noise_beta": -1.0}, r"noise_beta=-1\.0"),
        ({"noise_beta": float("nan")}, "noise_beta=nan"),
    ],
)
def test_cem_rejects_bad_settings(kwargs, match):
    # "name=value: requirement", whichever way the settings are made.
    with pytest.raises(ValueError, match=f"^{match}: it must"):
        CEMSettings(**kwargs)
    with pytest.raises(ValueError, match=f"^{match}: it must"):
        planner_settings("cem", **kwargs)
    with pytest.raises(ValueError, match=f"^{match}: it must"):
        make_planner("cem", 2, **kwargs)


def test_make_planner():
    assert "cem" in PLANNERS
    planner = make_planner("cem", 3, horizon=4, population_size=12, n_elites=3)
    assert isinstance(planner, CEMPlanner)
    assert isinstance(planner.settings, CEMSettings)
    assert planner.settings.horizon == 4 and planner.settings.population_size == 12 and planner.action_dim == 3
    assert planner.horizon == 4
    # From a settings object, optionally with some settings replaced (validated again).
    settings = planner_settings("cem", horizon=4, population_size=12, n_elites=3)
    assert make_planner(settings, 3).settings == settings
    replaced = make_planner(settings, 3, horizon=6)
    assert replaced.settings.horizon == 6 and replaced.settings.population_size == 12
    assert settings.horizon == 4  # the settings object itself is unchanged
    with pytest.raises(ValueError, match="n_elites=13"):
        make_planner(settings, 3, n_elites=13)
    with pytest.raises(ValueError, match="planner='pets'"):
        make_planner("pets", 3)


# ------------------------------------------------------------------------- MPPI and iCEM

#: Per env (2 envs), a different target at every horizon step (3 steps, 2 action dims).
INSIDE_TARGETS = th.tensor([[[0.5, -0.5], [-0.7, 0.2], [0.1, 0.8]], [[-0.3, 0.9], [0.6, 0.6], [-0.9, -0.1]]])
#: Targets with coordinates outside [-1, 1]: the optimum of the clipped problem lies on the bounds.
OUTSIDE_TARGETS = th.tensor([[[1.7, -3.0], [1.5, -1.2], [-2.0, 2.0]], [[-1.5, 1.3], [2.0, 2.0], [-3.0, -1.1]]])


def per_env_quadratic(targets: th.Tensor):
    """``-||actions - targets[env]||^2`` for targets ``(n_envs, horizon, action_dim)``."""

    def score_fn(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return -((actions - targets[:, None]) ** 2).sum(dim=(-1, -2))

    return score_fn


def make_mppi(action_dim: int = 2, horizon: int = 3, **kwargs) -> MPPIPlanner:
    settings: dict[str, Any] = {"population_size": 500, "n_iterations": 15, "temperature": 0.01, "noise_std": 0.2}
    settings.update(kwargs)
    return MPPIPlanner(action_dim, MPPISettings(horizon=horizon, **settings))


def make_icem(action_dim: int = 2, horizon: int = 3, **kwargs) -> ICEMPlanner:
    settings: dict[str, Any] = {"population_size": 500, "n_elites": 50, "n_iterations": 15, "decay": 1.1, "min_std": 0.02}
    settings.update(kwargs)
    return ICEMPlanner(action_dim, ICEMSettings(horizon=horizon, **settings))


SAMPLING_PLANNERS = {"mppi": make_mppi, "icem": make_icem}
#: Largest error of the whole optimised sequence: MPPI's weighted mean keeps some sampling noise.
TOLERANCE = {"mppi": 0.06, "icem": 0.03}


def whole_plan(action: th.Tensor, memory: dict[str, th.Tensor]) -> th.Tensor:
    """The executed first action and the rest of the plan (kept, shifted, as the warm start)."""
    return th.cat([action[:, None], memory["plan"][:, :-1]], dim=1)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("targets", [INSIDE_TARGETS, OUTSIDE_TARGETS], ids=["inside", "outside"])
@pytest.mark.parametrize("name", sorted(SAMPLING_PLANNERS))
def test_planner_finds_the_optimum_of_each_env(name, targets, seed):
    planner = SAMPLING_PLANNERS[name]()
    action, memory = planner.plan(th.zeros(2, 4), per_env_quadratic(targets), generator=seeded(seed))
    assert action.shape == (2, 2)
    assert th.all(action.abs() <= 1.0)
    expected = targets.clamp(-1.0, 1.0)
    th.testing.assert_close(whole_plan(action, memory), expected, atol=TOLERANCE[name], rtol=0.0)


@pytest.mark.parametrize("name", sorted(SAMPLING_PLANNERS))
def test_planner_respects_bounds_always(name):
    th.manual_seed(0)
    weights = 100.0 * th.randn(3, 4, 2)
    seen = []

    def score_fn(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        seen.append(actions.clone())
        return (actions * weights[:, None]).sum(dim=(-1, -2))

    if name == "mppi":
        planner: MPPIPlanner | ICEMPlanner = MPPIPlanner(
            2, MPPISettings(horizon=4, population_size=20, n_iterations=3, noise_std=5.0)
        )
    else:
        planner = ICEMPlanner(
            2, ICEMSettings(horizon=4, population_size=20, n_elites=3, n_iterations=3, init_std=5.0, min_std=1.0)
        )
    proposals = 3.0 * th.randn(3, 2, 4, 2)  # out of bounds: clamped
    memory = None
    for _ in range(3):
        action, memory = planner.plan(th.zeros(3, 1), score_fn, memory, generator=seeded(0), proposals=proposals)
        assert action.shape == (3, 2)
        assert th.all(action >= -1.0) and th.all(action <= 1.0)
    candidates = th.cat([population.flatten() for population in seen])  # iCEM's populations shrink
    assert th.all(candidates >= -1.0) and th.all(candidates <= 1.0)
    assert set(memory) == ({"plan", "action_std", "elites"} if name == "icem" else {"plan"})
    for key in ("plan", "elites") if name == "icem" else ("plan",):  # action sequences; action_std is a spread
        assert th.all(memory[key] >= -1.0) and th.all(memory[key] <= 1.0)


@pytest.mark.parametrize("name", sorted(SAMPLING_PLANNERS))
def test_planner_is_reproducible_with_seeded_generator(name):
    score = per_env_quadratic(INSIDE_TARGETS)
    settings = {"n_iterations": 2, "population_size": 16, **({"n_elites": 4} if name == "icem" else {})}
    make = SAMPLING_PLANNERS[name]
    first, first_memory = make(**settings).plan(th.zeros(2, 3), score, generator=seeded(7))
    second, second_memory = make(**settings).plan(th.zeros(2, 3), score, generator=seeded(7))
    other, _ = make(**settings).plan(th.zeros(2, 3), score, generator=seeded(8))
    th.testing.assert_close(first, second, atol=0.0, rtol=0.0)
    assert all(th.equal(first_memory[key], second_memory[key]) for key in first_memory)
    assert not th.equal(first, other)


@pytest.mark.parametrize("name", ["cem", "mppi", "icem"])
def test_optimal_warm_start_is_kept(name):
    # The warm start already is the optimum: the mean is a candidate, so it is not lost.
    targets = INSIDE_TARGETS
    kwargs = {"population_size": 8, "n_iterations": 2}
    if name == "cem":
        planner: BasePlanner = CEMPlanner(2, CEMSettings(horizon=3, n_elites=1, smoothing=0.0, **kwargs))
    elif name == "mppi":
        planner = MPPIPlanner(2, MPPISettings(horizon=3, temperature=1e-4, **kwargs))
    else:
        planner = ICEMPlanner(2, ICEMSettings(horizon=3, n_elites=1, **kwargs))
    memory = {**planner.initial_memory(2), "plan": targets.clone()}
    action, _ = planner.plan(th.zeros(2, 1), per_env_quadratic(targets), memory, generator=seeded())
    th.testing.assert_close(action, targets[:, 0], atol=1e-5, rtol=0.0)
    # Without the warm start the same few samples do not find it.
    cold, _ = planner.plan(th.zeros(2, 1), per_env_quadratic(targets), generator=seeded())
    assert (cold - targets[:, 0]).abs().max() > 0.05


def test_mppi_weights_are_a_stable_softmax_without_non_finite_scores():
    scores = th.tensor([[1.0, 2.0, 3.0, float("nan")], [1e6, 1e6 - 1.0, float("inf"), -float("inf")]])
    weights = MPPIPlanner.weights(scores, temperature=2.0)
    assert th.isfinite(weights).all()
    th.testing.assert_close(weights.sum(dim=1), th.ones(2))
    expected = th.softmax(th.tensor([1.0, 2.0, 3.0]) / 2.0, dim=0)
    th.testing.assert_close(weights[0, :3], expected)
    assert weights[0, 3] == 0.0
    # Huge scores do not overflow; +inf and -inf get no weight.
    th.testing.assert_close(weights[1, :2], th.softmax(th.tensor([0.0, -0.5]), dim=0))
    assert weights[1, 2] == 0.0 and weights[1, 3] == 0.0
    # No finite score at all: all weight on candidate 0 (the current mean).
    none = MPPIPlanner.weights(th.tensor([[float("nan"), float("inf"), -float("inf")]]), temperature=1.0)
    assert none.tolist() == [[1.0, 0.0, 0.0]]


def test_mppi_update_is_the_score_weighted_mean():
    planner = MPPIPlanner(1, MPPISettings(horizon=2, population_size=6, n_iterations=1, temperature=0.5, noise_std=[0.4]))
    seen = []

    def score_fn(obs, actions):
        seen.append(actions.clone())
        return -((actions - 0.3) ** 2).sum(dim=(-1, -2))

    action, memory = planner.plan(th.zeros(1, 1), score_fn, generator=seeded())
    samples = seen[0]
    weights = th.softmax(score_fn(None, samples) / 0.5, dim=1)
    expected = (weights[:, :, None, None] * samples).sum(dim=1)
    th.testing.assert_close(action, expected[:, 0])
    th.testing.assert_close(memory["plan"][:, :-1], expected[:, 1:])
    # Candidate 0 is the mean itself (zero without a warm start).
    assert th.equal(samples[:, 0], th.zeros(1, 2, 1))


def test_mppi_ignores_non_finite_scores():
    def score_fn(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        score = -((actions - 0.5) ** 2).sum(dim=(-1, -2))
        return th.where(actions[..., 0, 0] > 0.0, th.full_like(score, float("nan")), score)

    planner = make_mppi(action_dim=1, horizon=1, temperature=0.01)
    action, _ = planner.plan(th.zeros(1, 1), score_fn, generator=seeded())
    assert th.isfinite(action).all()
    assert -0.05 <= action.item() <= 0.0  # the best finite candidates lie at 0 from below


@pytest.mark.parametrize("beta", [0.0, 1.0, 2.0])
def test_coloured_noise_has_the_requested_spectral_exponent(beta):
    n = 256
    noise = coloured_noise(beta, (4000, n), generator=seeded())
    assert noise.shape == (4000, n) and noise.dtype == th.float32
    # Unit variance, zero mean.
    assert abs(noise.var().item() - 1.0) < 0.05
    assert abs(noise.mean().item()) < 0.05
    # The averaged periodogram falls as f^-beta: fit the slope of log PSD against log f.
    psd = (th.fft.rfft(noise.double(), dim=-1).abs() ** 2).mean(dim=0)[1:-1]  # without f = 0 and Nyquist
    log_f = th.log(th.arange(1, n // 2, dtype=th.float64) / n)
    log_p = th.log(psd)
    slope = ((log_f - log_f.mean()) * (log_p - log_p.mean())).sum() / ((log_f - log_f.mean()) ** 2).sum()
    assert abs(slope.item() + beta) < 0.1, slope.item()


@pytest.mark.parametrize("n", [1, 2, 3, 10])
def test_coloured_noise_short_horizons_have_unit_variance(n):
    noise = coloured_noise(2.0, (20000, n), generator=seeded())
    assert noise.shape == (20000, n)
    th.testing.assert_close(noise.var(dim=0), th.ones(n), atol=0.05, rtol=0.0)
    assert coloured_noise(2.0, (0, 3, n)).shape == (0, 3, n)


@pytest.mark.parametrize("name", ["cem", "icem"])
@pytest.mark.parametrize("beta, low, high", [(0.0, -0.1, 0.1), (1.0, 0.3, 0.6), (2.0, 0.65, 1.0)])
def test_samples_are_coloured_along_the_horizon(name, beta, low, high):
    seen = []

    def score_fn(obs, actions):
        seen.append(actions.clone())
        return th.zeros(actions.shape[:2])

    kwargs = {"horizon": 32, "population_size": 400, "n_elites": 10, "n_iterations": 1, "init_std": 0.2}
    settings = planner_settings(name, noise_beta=beta, **kwargs)
    planner = make_planner(settings, 2)
    planner.plan(th.zeros(3, 1), score_fn, generator=seeded())
    # Without the mean (candidate 0) and, for iCEM, the zero kept elites of a fresh start.
    n_fixed = 1 + (settings.n_keep if isinstance(settings, ICEMSettings) else 0)
    samples = seen[0][:, n_fixed:]
    # Lag-1 autocorrelation along the time axis (dim 2), per action dimension.
    x = samples - samples.mean(dim=2, keepdim=True)
    lag1 = (x[:, :, 1:] * x[:, :, :-1]).sum(dim=2) / (x**2).sum(dim=2)
    assert low < lag1.mean().item() < high


def test_icem_population_decays_to_its_floor():
    sizes = []

    def score_fn(obs, actions):
        sizes.append(actions.shape[1])
        return -actions.pow(2).sum(dim=(-1, -2))

    planner = ICEMPlanner(1, ICEMSettings(horizon=2, population_size=100, n_elites=10, n_iterations=5, decay=2.0))
    assert [planner.settings.population(i) for i in range(5)] == [100, 50, 25, 20, 20]
    planner.plan(th.zeros(2, 1), score_fn, generator=seeded())
    assert sizes == [100, 50, 25, 20, 20]
    assert planner.settings.max_proposals() == 19
    # The floor never exceeds the first population.
    assert ICEMSettings(population_size=5, n_elites=4, n_iterations=3).population(2) == 5


class RecordingScore:
    """A per-env quadratic score that records every population it scores."""

    def __init__(self, targets: th.Tensor) -> None:
        self.score = per_env_quadratic(targets)
        self.seen: list[tuple[th.Tensor, th.Tensor]] = []

    def __call__(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        scores = self.score(obs, actions)
        self.seen.append((actions.clone(), scores.clone()))
        return scores


def contains_sequence(population: th.Tensor, sequence: th.Tensor) -> bool:
    """Whether ``sequence`` ``(horizon, action_dim)`` is one of ``population`` ``(P, horizon, action_dim)``."""
    return bool((population == sequence).flatten(1).all(dim=1).any())


def test_icem_keeps_elites_within_and_across_env_steps():
    planner = ICEMPlanner(2, ICEMSettings(horizon=3, population_size=40, n_elites=10, n_iterations=3, keep_elites=0.3))
    assert planner.settings.n_keep == 3
    score = RecordingScore(INSIDE_TARGETS)
    _, memory = planner.plan(th.zeros(2, 1), score, generator=seeded())
    # Within the step: the best n_keep of every iteration are candidates of the next one.
    for (samples, scores), (next_samples, _) in zip(score.seen[:-1], score.seen[1:], strict=True):
        best = th.gather(samples, 1, scores.topk(3, dim=1).indices[:, :, None, None].expand(-1, -1, 3, 2))
        for env in range(2):
            for k in range(3):
                assert contains_sequence(next_samples[env], best[env, k])
    # Across steps: the last iteration's best n_keep, shifted by one step, are in the memory ...
    samples, scores = score.seen[-1]
    best = th.gather(samples, 1, scores.topk(3, dim=1).indices[:, :, None, None].expand(-1, -1, 3, 2))
    shifted = th.cat([best[:, :, 1:], th.zeros(2, 3, 1, 2)], dim=2)
    assert set(memory) == {"plan", "action_std", "elites"}
    assert th.equal(memory["elites"], shifted)
    # ... and are candidates of the first iteration of the next step.
    score.seen.clear()
    planner.plan(th.zeros(2, 1), score, memory, generator=seeded())
    first_population = score.seen[0][0]
    for env in range(2):
        for k in range(3):
            assert contains_sequence(first_population[env], shifted[env, k])


def test_icem_memory_continues_exactly():
    score = per_env_quadratic(INSIDE_TARGETS)
    settings = ICEMSettings(horizon=3, population_size=30, n_elites=6, n_iterations=2, keep_elites=0.5)
    planner = ICEMPlanner(2, settings)
    _, memory = planner.plan(th.zeros(2, 1), score, generator=seeded(0))
    expected, expected_memory = planner.plan(th.zeros(2, 1), score, memory, generator=seeded(1))

    # The memory, copied (as SB3's state does, through numpy) to another planner, continues exactly.
    copied = {key: th.as_tensor(value.numpy().copy()) for key, value in memory.items()}
    restored = ICEMPlanner(2, settings)
    action, after = restored.plan(th.zeros(2, 1), score, copied, generator=seeded(1))
    assert th.equal(action, expected)
    assert after.keys() == expected_memory.keys()
    assert all(th.equal(after[key], expected_memory[key]) for key in after)

    # Without the kept elites the next plan differs: they are part of the memory that matters.
    without = {"plan": memory["plan"], "elites": th.zeros_like(memory["elites"])}
    assert not th.equal(restored.plan(th.zeros(2, 1), score, without, generator=seeded(1))[0], expected)


def test_icem_forget_drops_kept_elites_of_done_envs():
    planner = ICEMPlanner(2, ICEMSettings(horizon=3, population_size=30, n_elites=6, n_iterations=2))
    _, before = planner.plan(th.zeros(3, 1), per_env_quadratic(th.full((3, 3, 2), 0.7)), generator=seeded())
    assert (before["elites"][:, :, :-1].abs().sum(dim=(1, 2, 3)) > 0.1).all()  # every env has elites
    after = BasePlanner.forget(before, th.tensor([False, True, False]))
    assert after.keys() == before.keys()
    assert th.equal(after["elites"][1], th.zeros(planner.settings.n_keep, 3, 2))
    assert th.equal(after["elites"][[0, 2]], before["elites"][[0, 2]])
    assert th.equal(after["plan"][1], th.zeros(3, 2))
    assert th.equal(after["plan"][[0, 2]], before["plan"][[0, 2]])
    everybody = BasePlanner.forget(before, th.ones(3, dtype=th.bool))
    initial = planner.initial_memory(3)
    assert all(th.equal(everybody[key], initial[key]) for key in initial)


# ------------------------------------------------------------------------------ proposals


def tiny_planner(name: str) -> BasePlanner:
    """Population 2 (the mean and one more; random shooting: two uniform samples) and a single iteration."""
    if name == "random":
        return RandomShootingPlanner(2, RandomShootingSettings(horizon=3, population_size=2))
    if name == "cem":
        return CEMPlanner(2, CEMSettings(horizon=3, population_size=2, n_elites=1, n_iterations=1, smoothing=0.0))
    if name == "mppi":
        return MPPIPlanner(2, MPPISettings(horizon=3, population_size=2, n_iterations=1, temperature=1e-4))
    return ICEMPlanner(2, ICEMSettings(horizon=3, population_size=2, n_elites=1, n_iterations=1))


@pytest.mark.parametrize("name", ALL_PLANNERS)
def test_a_proposal_at_the_optimum_is_found_with_population_two(name):
    planner = tiny_planner(name)
    assert planner.settings.max_proposals() == 1
    score = RecordingScore(INSIDE_TARGETS)
    action, memory = planner.plan(th.zeros(2, 1), score, generator=seeded(), proposals=INSIDE_TARGETS[:, None].clone())
    th.testing.assert_close(action, INSIDE_TARGETS[:, 0], atol=1e-4, rtol=0.0)
    th.testing.assert_close(memory["plan"][:, :-1], INSIDE_TARGETS[:, 1:], atol=1e-4, rtol=0.0)
    # Without the proposal, two candidates cannot find it.
    other, _ = tiny_planner(name).plan(th.zeros(2, 1), per_env_quadratic(INSIDE_TARGETS), generator=seeded())
    assert (other - INSIDE_TARGETS[:, 0]).abs().max() > 0.1


@pytest.mark.parametrize("name", ["cem", "mppi", "icem"])
def test_proposals_are_candidates_of_every_iteration_at_the_same_cost(name):
    kwargs = {"population_size": 12, "n_iterations": 3}
    if name != "mppi":
        kwargs["n_elites"] = 3
    planner = make_planner(name, 2, horizon=3, **kwargs)
    proposals = th.stack([INSIDE_TARGETS, -INSIDE_TARGETS], dim=1) * 1.5  # partly out of bounds
    score = RecordingScore(INSIDE_TARGETS)
    planner.plan(th.zeros(2, 1), score, generator=seeded(), proposals=proposals)
    assert len(score.seen) == 3
    sizes = [samples.shape[1] for samples, _ in score.seen]
    if name == "icem":
        assert sizes == [planner.settings.population(i) for i in range(3)]  # type: ignore[attr-defined]
    else:
        assert sizes == [12, 12, 12]
    for samples, _ in score.seen:
        for env in range(2):
            for k in range(2):
                assert contains_sequence(samples[env], proposals[env, k].clamp(-1.0, 1.0))


@pytest.mark.parametrize("name", ALL_PLANNERS)
def test_bad_proposals_are_rejected(name):
    planner = tiny_planner(name)
    score = per_env_quadratic(INSIDE_TARGETS)
    obs = th.zeros(2, 1)
    with pytest.raises(ValueError, match=r"proposals=.*K=2 proposals must be fewer than the population.*at most 1"):
        planner.plan(obs, score, proposals=th.zeros(2, 2, 3, 2))
    with pytest.raises(ValueError, match=r"proposals=<tensor of shape \(2, 1, 4, 2\)>.*horizon=3"):
        planner.plan(obs, score, proposals=th.zeros(2, 1, 4, 2))
    with pytest.raises(ValueError, match=r"proposals=<tensor of shape \(1, 1, 3, 2\)>.*n_envs=2"):
        planner.plan(obs, score, proposals=th.zeros(1, 1, 3, 2))
    with pytest.raises(ValueError, match=r"proposals=list"):
        planner.plan(obs, score, proposals=[[0.0]])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"proposals=.*NaN"):
        planner.plan(obs, score, proposals=th.full((2, 1, 3, 2), float("nan")))
    # No proposals (K = 0) is the plain planner.
    empty, empty_memory = planner.plan(obs, score, generator=seeded(), proposals=th.zeros(2, 0, 3, 2))
    plain, plain_memory = planner.plan(obs, score, generator=seeded())
    th.testing.assert_close(empty, plain, atol=0.0, rtol=0.0)
    assert all(th.equal(empty_memory[key], plain_memory[key]) for key in plain_memory)


def test_proposals_leave_the_plain_cem_untouched():
    # Without proposals CEM draws the same random numbers and gives the same plan as before the hook.
    score = quadratic_score(th.tensor([0.2, 0.4]))
    generator = seeded(3)
    planner = CEMPlanner(2, CEMSettings(horizon=3, population_size=16, n_elites=4, n_iterations=2))
    action, memory = planner.plan(th.zeros(2, 3), score, generator=generator)
    reference = th.Generator().manual_seed(3)
    mean, std = th.zeros(2, 3, 2), th.full((2, 3, 2), 0.25)
    for _ in range(2):
        samples = (mean[:, None] + std[:, None] * th.randn((2, 16, 3, 2), generator=reference)).clamp(-1.0, 1.0)
        samples[:, 0] = mean
        elite_idx = score(None, samples).topk(4, dim=1).indices
        elites = th.gather(samples, 1, elite_idx[:, :, None, None].expand(-1, -1, 3, 2))
        mean = 0.1 * mean + 0.9 * elites.mean(dim=1)
        std = (0.1 * std + 0.9 * elites.std(dim=1, unbiased=False)).clamp(min=0.05)
    plan = mean.clamp(-1.0, 1.0)
    assert th.equal(action, plan[:, 0])
    assert th.equal(memory["plan"], th.cat([plan[:, 1:], th.zeros(2, 1, 2)], dim=1))


# ------------------------------------------------------------------------ settings, registry


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"horizon": 0}, "horizon=0"),
        ({"population_size": 0}, "population_size=0"),
        ({"population_size": 2.5}, r"population_size=2\.5"),
        ({"n_iterations": 0}, "n_iterations=0"),
        ({"temperature": 0.0}, r"temperature=0\.0"),
        ({"temperature": -1.0}, r"temperature=-1\.0"),
        ({"temperature": float("inf")}, "temperature=inf"),
        ({"noise_std": 0.0}, r"noise_std=0\.0"),
        ({"noise_std": -0.3}, r"noise_std=-0\.3"),
        ({"noise_std": [0.3]}, r"noise_std=\[0\.3\]: .*action_dim=2"),
        ({"noise_std": [0.3, 0.0]}, r"noise_std=\[0\.3, 0\.0\]"),
        ({"noise_std": "0.3"}, r"noise_std='0\.3'"),
        ({"smoothing": 1.0}, r"smoothing=1\.0"),
        ({"smoothing": -0.1}, r"smoothing=-0\.1"),
    ],
)
def test_mppi_rejects_bad_settings(kwargs, match):
    # The per-dimension noise_std=[0.3] only fails once the action size (2) is known: make_planner checks both.
    with pytest.raises(ValueError, match=f"^{match}"):
        make_planner("mppi", 2, **kwargs)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"horizon": 0}, "horizon=0"),
        ({"population_size": 0}, "population_size=0"),
        ({"population_size": 4, "n_elites": 5}, "n_elites=5"),
        ({"n_elites": 0}, "n_elites=0"),
        ({"n_iterations": 0}, "n_iterations=0"),
        ({"decay": 0.9}, r"decay=0\.9"),
        ({"keep_elites": 1.5}, r"keep_elites=1\.5"),
        ({"keep_elites": -0.1}, r"keep_elites=-0\.1"),
        ({"noise_beta": -1.0}, r"noise_beta=-1\.0"),
        ({"noise_beta": float("nan")}, "noise_beta=nan"),
        ({"smoothing": 1.0}, r"smoothing=1\.0"),
        ({"init_std": 0.0}, r"init_std=0\.0"),
        ({"min_std": 2.0}, r"min_std=2\.0"),
    ],
)
def test_icem_rejects_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=f"^{match}: it must"):
        ICEMSettings(**kwargs)
    with pytest.raises(ValueError, match=f"^{match}: it must"):
        planner_settings("icem", **kwargs)


def test_mppi_noise_std_per_action_dimension():
    planner = MPPIPlanner(2, MPPISettings(horizon=40, population_size=2000, n_iterations=1, noise_std=[0.05, 0.2]))
    seen = []

    def score_fn(obs, actions):
        seen.append(actions.clone())
        return th.zeros(actions.shape[:2])

    planner.plan(th.zeros(1, 1), score_fn, generator=seeded())
    stds = seen[0][:, 1:].std(dim=(0, 1, 2))
    th.testing.assert_close(stds, th.tensor([0.05, 0.2]), atol=0.005, rtol=0.0)


@pytest.mark.parametrize("name", ALL_PLANNERS)
def test_registry_and_settings_round_trip(name):
    assert set(PLANNERS) == set(PLANNER_SETTINGS) == set(ALL_PLANNERS)
    planner = make_planner(name, 3, horizon=4, population_size=30)
    assert isinstance(planner, PLANNERS[name])
    settings = planner.settings
    assert isinstance(settings, PLANNER_SETTINGS[name]) and isinstance(settings, PlannerSettings)
    assert settings.name == name
    assert settings.horizon == 4 and settings.population_size == 30
    as_dict = settings.as_dict()
    assert as_dict["horizon"] == 4 and as_dict["population_size"] == 30
    # The fields are the accepted keys, and the dict round-trips to equal settings.
    assert list(as_dict) == PLANNER_SETTINGS[name].keys()
    keys = PLANNER_SETTINGS[name].keys()
    assert "horizon" in keys and "name" not in keys
    assert planner_settings(name, **as_dict) == settings
    assert PLANNERS[name](3, PLANNER_SETTINGS[name](**as_dict)).settings == settings
    # Defaults are the planner's own.
    assert planner_settings(name) == PLANNER_SETTINGS[name]()
    # Frozen: a change is a new, validated object.
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.horizon = 7
    changed = settings.replace(horizon=7)
    assert changed.horizon == 7 and settings.horizon == 4 and changed != settings
    with pytest.raises(ValueError, match="horizon=0"):
        settings.replace(horizon=0)


@pytest.mark.parametrize("name", ["cem", "mppi", "icem"])
def test_unknown_settings_are_rejected_with_the_accepted_keys(name):
    with pytest.raises(ValueError, match=r"unknown .*\['horizn'\].*accepts.*'horizon'"):
        planner_settings(name, horizn=3)
    with pytest.raises(ValueError, match=r"\['horizn'\]"):
        make_planner(name, 2, horizn=3)
    other = "temperature" if name != "mppi" else "n_elites"  # a key of another planner
    with pytest.raises(ValueError, match=f"'{other}'"):
        planner_settings(name, **{other: 1})


def test_planner_settings_fit_per_dimension_settings():
    settings = planner_settings("mppi", noise_std=[0.1, 0.2, 0.3])  # any action size fits before the env is known
    assert settings.noise_std == (0.1, 0.2, 0.3)  # stored as a tuple: hashable and frozen
    assert hash(settings) == hash(planner_settings("mppi", noise_std=(0.1, 0.2, 0.3)))
    assert make_planner(settings, 3).settings == settings
    with pytest.raises(ValueError, match=r"noise_std=\[0\.1, 0\.2, 0\.3\]: .*action_dim=2"):
        make_planner(settings, 2)
    with pytest.raises(ValueError, match=r"noise_std=\[0\.1, -0\.2\]"):
        planner_settings("mppi", noise_std=[0.1, -0.2])
    with pytest.raises(ValueError, match="planner='pets'"):
        planner_settings("pets")
    assert ICEMSettings().noise_beta == 2.0
    assert planner_settings("icem").noise_beta == 2.0
    assert CEMSettings().noise_beta == 0.0  # CEM's white noise, drawn as before the setting existed


@pytest.mark.parametrize("name", ["cem", "icem"])
def test_action_std_is_the_final_refitted_spread_of_the_first_action(name):
    # Replay the refits from the scored populations: the memory's spread is the last one, first step.
    if name == "cem":
        planner: CEMPlanner | ICEMPlanner = make_cem(n_iterations=3, smoothing=0.3, min_std=0.05)
    else:
        planner = ICEMPlanner(2, ICEMSettings(horizon=3, population_size=40, n_elites=6, n_iterations=3, smoothing=0.3))
    score = RecordingScore(INSIDE_TARGETS)
    _, memory = planner.plan(th.zeros(2, 1), score, generator=seeded())
    s = planner.settings
    std = th.full((2, 3, 2), s.init_std)
    for samples, scores in score.seen:
        elites = th.gather(samples, 1, scores.topk(s.n_elites, dim=1).indices[:, :, None, None].expand(-1, -1, 3, 2))
        std = (s.smoothing * std + (1.0 - s.smoothing) * elites.std(dim=1, unbiased=False)).clamp(min=s.min_std)
    assert memory["action_std"].shape == (2, 2)
    th.testing.assert_close(memory["action_std"], std[:, 0], atol=1e-6, rtol=0.0)
    # A sharp optimum narrows the spread; scores that ignore the actions leave the samples' own spread.
    noise = seeded(5)

    def blind_score(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return th.rand(actions.shape[:2], generator=noise)

    _, blind = planner.plan(th.zeros(2, 1), blind_score, generator=seeded())
    assert th.all(memory["action_std"] < blind["action_std"])


@pytest.mark.parametrize("name", ["cem", "icem"])
def test_a_memory_without_action_std_plans_as_one_with_any(name):
    # The spread is an output: whatever is passed in for it changes nothing, and it may be left out.
    planner = small_planner(name)
    score = per_env_quadratic(INSIDE_TARGETS)
    _, memory = planner.plan(th.zeros(2, 1), score, generator=seeded(0))
    without = {key: value for key, value in memory.items() if key != "action_std"}
    odd = dict(memory, action_std=th.full_like(memory["action_std"], 7.0))
    action, new = planner.plan(th.zeros(2, 1), score, without, generator=seeded(1))
    other, other_new = planner.plan(th.zeros(2, 1), score, odd, generator=seeded(1))
    assert th.equal(action, other)
    assert all(th.equal(new[key], other_new[key]) for key in new)


class CountingScore:
    """A per-env quadratic score that counts the populations it scores (one call per planner iteration)."""

    def __init__(self, targets: th.Tensor) -> None:
        self.score = per_env_quadratic(targets)
        self.calls = 0

    def __call__(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        self.calls += 1
        return self.score(obs, actions)


@pytest.mark.parametrize("name", ALL_PLANNERS)
def test_replan_interval_executes_the_plan_open_loop_between_plans(name):
    horizon, interval = 4, 3
    planner = make_planner(small_planner(name, horizon=horizon).settings.replace(replan_interval=interval), 2)
    every_step = small_planner(name, horizon=horizon)
    score = CountingScore(th.rand(2, horizon, 2, generator=seeded(5)) * 1.6 - 0.8)
    obs = th.zeros(2, 1)
    memory = None
    plans = []
    actions = []
    for step in range(2 * interval + 1):
        calls = score.calls
        action, memory = planner.plan(obs, score, memory, generator=seeded(step))
        actions.append(action)
        planned = score.calls > calls
        # A plan on steps 0, k, 2k only; none in between.
        assert planned == (step % interval == 0)
        assert th.equal(memory["steps_left"], th.full((2,), float(interval - 1 - step % interval)))
        if planned:
            plans.append(memory["plan"])
    # The first plan is the one an every-step planner makes from the same arguments ...
    first, first_memory = every_step.plan(obs, score, None, generator=seeded(0))
    th.testing.assert_close(actions[0], first, atol=0.0, rtol=0.0)
    # ... and the next actions are its next actions, one per step.
    for step in (1, 2):
        th.testing.assert_close(actions[step], first_memory["plan"][:, step - 1], atol=0.0, rtol=0.0)
    # The next plan starts from what is left of the last one (for the planners with a warm start).
    if name != "random":
        spy = SpyCEM(2, CEMSettings(horizon=horizon, population_size=20, n_elites=4, replan_interval=interval))
        memory = None
        for step in range(interval + 1):
            _, memory = spy.plan(obs, score, memory, generator=seeded(step))
        assert len(spy.init_means) == 2
        left = spy.results[0].clamp(-1.0, 1.0)[:, interval:]
        th.testing.assert_close(spy.init_means[1][:, : horizon - interval], left, atol=0.0, rtol=0.0)
        assert th.equal(spy.init_means[1][:, horizon - interval :], th.zeros(2, interval, 2))


def test_replan_interval_keeps_each_envs_own_count():
    # Env 1 resets after two steps: it plans at once and then keeps its own rhythm, and env 0 its own.
    planner = make_planner("cem", 2, horizon=4, population_size=20, n_elites=4, n_iterations=1, replan_interval=3)
    score = CountingScore(th.full((2, 4, 2), 0.5))
    obs = th.zeros(2, 1)
    _, memory = planner.plan(obs, score, None, generator=seeded(0))
    _, memory = planner.plan(obs, score, memory, generator=seeded(1))
    before = {key: value.clone() for key, value in memory.items()}
    memory = planner.forget(memory, th.tensor([False, True]))
    calls = score.calls
    action, after = planner.plan(obs, score, memory, generator=seeded(2))
    assert score.calls == calls + 1  # env 1 plans, in one batched call for both envs
    assert th.equal(after["steps_left"], th.tensor([0.0, 2.0]))
    # Env 0 executes its stored plan's next action and moves its memory on, as if nothing else had happened.
    assert th.equal(action[0], before["plan"][0, 0])
    assert th.equal(after["plan"][0, :-1], before["plan"][0, 1:])
    assert th.equal(after["plan"][0, -1], th.zeros(2))
    assert not th.equal(after["plan"][1], before["plan"][1])
    # Next step: env 0 is due, env 1 is not.
    action, again = planner.plan(obs, score, after, generator=seeded(3))
    assert th.equal(again["steps_left"], th.tensor([2.0, 1.0]))
    assert th.equal(action[1], after["plan"][1, 0])
    assert list(again) == list(planner.initial_memory(1))


def test_icem_kept_elites_move_on_between_plans():
    settings = ICEMSettings(horizon=3, population_size=30, n_elites=6, n_iterations=2, replan_interval=2)
    planner = ICEMPlanner(2, settings)
    _, memory = planner.plan(th.zeros(2, 1), per_env_quadratic(INSIDE_TARGETS), generator=seeded())
    assert memory["elites"][:, :, 1:].abs().sum() > 0.1 and memory["action_std"].abs().sum() > 0.01
    _, between = planner.plan(th.zeros(2, 1), per_env_quadratic(INSIDE_TARGETS), memory, generator=seeded())
    assert th.equal(between["elites"][:, :, :-1], memory["elites"][:, :, 1:])
    assert th.equal(between["elites"][:, :, -1], th.zeros(2, settings.n_keep, 2))
    assert th.equal(between["action_std"], memory["action_std"])


@pytest.mark.parametrize("interval", [0, 5, 1.5, True])
def test_replan_interval_must_fit_the_horizon(interval):
    with pytest.raises(ValueError, match=r"replan_interval=.*between 1 and horizon=4"):
        planner_settings("cem", horizon=4, replan_interval=interval)
