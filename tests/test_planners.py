"""Unit tests of the CEM planner: optimisation of known objectives, bounds, warm start and reset."""

import pytest
import torch as th

from sb3_dvpmc.common.planners import PLANNERS, CEMPlanner, make_planner


def quadratic_score(target: th.Tensor):
    """``-||actions - target||^2`` summed over the horizon; ``target`` is ``(action_dim,)`` or ``(horizon, action_dim)``."""

    def score_fn(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return -((actions - target) ** 2).sum(dim=(-1, -2))

    return score_fn


def make_cem(action_dim: int = 2, horizon: int = 3, **kwargs) -> CEMPlanner:
    settings = {"population_size": 300, "n_elites": 30, "n_iterations": 10, "init_std": 0.5}
    settings.update(kwargs)
    return CEMPlanner(action_dim, horizon=horizon, **settings)


def seeded(seed: int = 0) -> th.Generator:
    return th.Generator().manual_seed(seed)


def test_cem_finds_interior_optimum():
    target = th.tensor([0.6, -0.3])
    planner = make_cem()
    action = planner.plan(th.zeros(1, 4), quadratic_score(target), generator=seeded())
    assert action.shape == (1, 2)
    th.testing.assert_close(action[0], target, atol=0.05, rtol=0.0)


def test_cem_finds_optimum_of_each_horizon_step():
    # A different optimum at each step: the whole optimised sequence (visible as the warm start) matches it.
    targets = th.tensor([[0.5, -0.5], [-0.7, 0.2], [0.1, 0.8]])
    planner = make_cem()
    action = planner.plan(th.zeros(1, 4), quadratic_score(targets), generator=seeded())
    th.testing.assert_close(action[0], targets[0], atol=0.05, rtol=0.0)
    warm = planner.get_state()["1"][0]
    th.testing.assert_close(warm[:-1], targets[1:], atol=0.05, rtol=0.0)


def test_cem_clips_outside_optimum_to_bounds():
    target = th.tensor([1.7, -3.0])
    planner = make_cem()
    action = planner.plan(th.zeros(1, 4), quadratic_score(target), generator=seeded())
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

    planner = CEMPlanner(2, horizon=4, population_size=20, n_elites=3, n_iterations=4, init_std=5.0, min_std=1.0)
    for _ in range(3):  # also through the warm start
        action = planner.plan(th.zeros(3, 1), score_fn, generator=seeded(seed))
        assert action.shape == (3, 2)
        assert th.all(action >= -1.0) and th.all(action <= 1.0)
    candidates = th.cat(seen)
    assert th.all(candidates >= -1.0) and th.all(candidates <= 1.0)
    warm = planner.get_state()["3"]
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
    action = planner.plan(th.zeros(1, 1), score_fn, generator=seeded())
    assert th.isfinite(action).all()
    assert action.item() <= 0.05  # the best finite candidates lie at 0 from below


def test_cem_is_reproducible_with_seeded_generator():
    score = quadratic_score(th.tensor([0.2, 0.4]))
    first = make_cem(n_iterations=2, population_size=16, n_elites=4).plan(th.zeros(2, 3), score, generator=seeded(7))
    second = make_cem(n_iterations=2, population_size=16, n_elites=4).plan(th.zeros(2, 3), score, generator=seeded(7))
    other = make_cem(n_iterations=2, population_size=16, n_elites=4).plan(th.zeros(2, 3), score, generator=seeded(8))
    th.testing.assert_close(first, second, atol=0.0, rtol=0.0)
    assert not th.equal(first, other)


class SpyCEM(CEMPlanner):
    """Records the initial mean and the optimised mean of every optimisation."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.init_means: list[th.Tensor] = []
        self.results: list[th.Tensor] = []

    def _optimize(self, obs, init_mean, score_fn, generator):
        self.init_means.append(init_mean.clone())
        result = super()._optimize(obs, init_mean, score_fn, generator)
        self.results.append(result.clone())
        return result


def test_warm_start_is_plan_shifted_by_one_step():
    targets = th.tensor([[0.5, -0.5], [-0.7, 0.2], [0.1, 0.8], [0.3, 0.3]])
    planner = SpyCEM(2, horizon=4, population_size=50, n_elites=5, n_iterations=3)
    obs = th.zeros(3, 5)
    score = quadratic_score(targets)

    action = planner.plan(obs, score, generator=seeded())
    # No warm start yet: the first optimisation starts at the centre of the bounds.
    assert th.equal(planner.init_means[0], th.zeros(3, 4, 2))
    plan = planner.results[0].clamp(-1.0, 1.0)
    assert th.equal(action, plan[:, 0])
    warm = planner.get_state()["3"]
    assert warm.shape == (3, 4, 2)
    assert th.equal(warm[:, :-1], plan[:, 1:])
    assert th.equal(warm[:, -1], th.zeros(3, 2))

    # The next plan of the same batch size starts from that shifted plan ...
    planner.plan(obs, score, generator=seeded())
    assert th.equal(planner.init_means[1], warm)
    # ... and a batch of another size starts from zeros and does not touch it.
    planner.plan(th.zeros(2, 5), score, generator=seeded())
    assert th.equal(planner.init_means[2], th.zeros(2, 4, 2))
    assert set(planner.get_state()) == {"2", "3"}


def test_current_mean_is_always_a_candidate():
    planner = CEMPlanner(1, horizon=2, population_size=8, n_elites=2, n_iterations=1)
    planner.set_state({"2": th.tensor([[[0.3], [-0.4]], [[0.9], [0.1]]])})
    seen = []

    def score_fn(obs, actions):
        seen.append(actions.clone())
        return -actions.pow(2).sum(dim=(-1, -2))

    planner.plan(th.zeros(2, 1), score_fn, generator=seeded())
    assert th.equal(seen[0][:, 0], th.tensor([[[0.3], [-0.4]], [[0.9], [0.1]]]))


def test_reset_some_envs_and_all():
    planner = CEMPlanner(2, horizon=3, population_size=10, n_elites=2, n_iterations=1)
    score = quadratic_score(th.tensor([0.8, -0.8]))
    planner.plan(th.zeros(3, 1), score, generator=seeded())
    planner.plan(th.zeros(1, 1), score, generator=seeded())
    before = planner.get_state()
    assert (before["3"][:, :-1].abs().sum(dim=(1, 2)) > 0.1).all()  # every env has a non-trivial warm start

    planner.reset([1], n_envs=3)
    after = planner.get_state()
    assert th.equal(after["3"][1], th.zeros(3, 2))
    assert th.equal(after["3"][[0, 2]], before["3"][[0, 2]])
    assert th.equal(after["1"], before["1"])  # other batch sizes are untouched

    planner.reset([0], n_envs=5)  # an unknown batch size is a no-op
    assert th.equal(planner.get_state()["3"], after["3"])

    planner.reset()
    assert planner.get_state() == {}


def test_state_round_trip():
    planner = CEMPlanner(2, horizon=3, population_size=10, n_elites=2, n_iterations=1)
    planner.plan(th.zeros(2, 1), quadratic_score(th.tensor([0.5, 0.5])), generator=seeded())
    state = planner.get_state()
    other = CEMPlanner(2, horizon=3, population_size=10, n_elites=2, n_iterations=1)
    other.set_state(state)
    assert th.equal(other.get_state()["2"], state["2"])
    # The stored state is a copy: planning again does not change it.
    planner.plan(th.zeros(2, 1), quadratic_score(th.tensor([-0.5, -0.5])), generator=seeded())
    assert not th.equal(planner.get_state()["2"], state["2"])
    assert th.equal(other.get_state()["2"], state["2"])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"horizon": 0}, "horizon=0"),
        ({"population_size": 0}, "population_size=0"),
        ({"population_size": 4, "n_elites": 5}, "n_elites=5"),
        ({"n_elites": 0}, "n_elites=0"),
        ({"n_iterations": 0}, "n_iterations=0"),
        ({"smoothing": 1.0}, "smoothing=1.0"),
        ({"init_std": 0.0}, "init_std=0.0"),
        ({"min_std": 2.0}, "min_std=2.0"),
    ],
)
def test_cem_rejects_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CEMPlanner(2, **kwargs)


def test_make_planner():
    assert "cem" in PLANNERS
    planner = make_planner("cem", 3, horizon=4, population_size=12, n_elites=3)
    assert isinstance(planner, CEMPlanner)
    assert planner.settings()["horizon"] == 4 and planner.population_size == 12 and planner.action_dim == 3
    with pytest.raises(ValueError, match="planner='mppi'"):
        make_planner("mppi", 3)
