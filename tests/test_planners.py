"""
Unit tests of the planners (CEM, MPPI, iCEM): optimisation of known objectives, bounds, warm start,
reset, iCEM's coloured noise and kept elites, proposals, and bad settings.
"""

import math

import pytest
import torch as th

from sb3_dvpmc.common.planners import (
    PLANNERS,
    CEMPlanner,
    ICEMPlanner,
    MPPIPlanner,
    check_planner_settings,
    coloured_noise,
    make_planner,
)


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
        ({"init_std": float("inf")}, "init_std=inf"),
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
    settings = {"population_size": 500, "n_iterations": 15, "temperature": 0.01, "noise_std": 0.2}
    settings.update(kwargs)
    return MPPIPlanner(action_dim, horizon=horizon, **settings)


def make_icem(action_dim: int = 2, horizon: int = 3, **kwargs) -> ICEMPlanner:
    settings = {"population_size": 500, "n_elites": 50, "n_iterations": 15, "decay": 1.1, "min_std": 0.02}
    settings.update(kwargs)
    return ICEMPlanner(action_dim, horizon=horizon, **settings)


SAMPLING_PLANNERS = {"mppi": make_mppi, "icem": make_icem}
#: Largest error of the whole optimised sequence: MPPI's weighted mean keeps some sampling noise.
TOLERANCE = {"mppi": 0.06, "icem": 0.03}


def whole_plan(planner, action: th.Tensor, n_envs: int) -> th.Tensor:
    """The executed first action and the rest of the plan (kept, shifted, as the warm start)."""
    return th.cat([action[:, None], planner.get_state()[str(n_envs)][:, :-1]], dim=1)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("targets", [INSIDE_TARGETS, OUTSIDE_TARGETS], ids=["inside", "outside"])
@pytest.mark.parametrize("name", sorted(SAMPLING_PLANNERS))
def test_planner_finds_the_optimum_of_each_env(name, targets, seed):
    planner = SAMPLING_PLANNERS[name]()
    action = planner.plan(th.zeros(2, 4), per_env_quadratic(targets), generator=seeded(seed))
    assert action.shape == (2, 2)
    assert th.all(action.abs() <= 1.0)
    expected = targets.clamp(-1.0, 1.0)
    th.testing.assert_close(whole_plan(planner, action, 2), expected, atol=TOLERANCE[name], rtol=0.0)


@pytest.mark.parametrize("name", sorted(SAMPLING_PLANNERS))
def test_planner_respects_bounds_always(name):
    th.manual_seed(0)
    weights = 100.0 * th.randn(3, 4, 2)
    seen = []

    def score_fn(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        seen.append(actions.clone())
        return (actions * weights[:, None]).sum(dim=(-1, -2))

    if name == "mppi":
        planner: MPPIPlanner | ICEMPlanner = MPPIPlanner(2, horizon=4, population_size=20, n_iterations=3, noise_std=5.0)
    else:
        planner = ICEMPlanner(2, horizon=4, population_size=20, n_elites=3, n_iterations=3, init_std=5.0, min_std=1.0)
    proposals = 3.0 * th.randn(3, 2, 4, 2)  # out of bounds: clamped
    for _ in range(3):
        action = planner.plan(th.zeros(3, 1), score_fn, generator=seeded(0), proposals=proposals)
        assert action.shape == (3, 2)
        assert th.all(action >= -1.0) and th.all(action <= 1.0)
    candidates = th.cat([population.flatten() for population in seen])  # iCEM's populations shrink
    assert th.all(candidates >= -1.0) and th.all(candidates <= 1.0)
    for value in planner.get_state().values():
        assert th.all(value >= -1.0) and th.all(value <= 1.0)


@pytest.mark.parametrize("name", sorted(SAMPLING_PLANNERS))
def test_planner_is_reproducible_with_seeded_generator(name):
    score = per_env_quadratic(INSIDE_TARGETS)
    settings = {"n_iterations": 2, "population_size": 16, **({"n_elites": 4} if name == "icem" else {})}
    make = SAMPLING_PLANNERS[name]
    first = make(**settings).plan(th.zeros(2, 3), score, generator=seeded(7))
    second = make(**settings).plan(th.zeros(2, 3), score, generator=seeded(7))
    other = make(**settings).plan(th.zeros(2, 3), score, generator=seeded(8))
    th.testing.assert_close(first, second, atol=0.0, rtol=0.0)
    assert not th.equal(first, other)


@pytest.mark.parametrize("name", ["cem", "mppi", "icem"])
def test_optimal_warm_start_is_kept(name):
    # The warm start already is the optimum: the mean is a candidate, so it is not lost.
    targets = INSIDE_TARGETS
    kwargs = {"population_size": 8, "n_iterations": 2}
    if name == "cem":
        planner = CEMPlanner(2, horizon=3, n_elites=1, smoothing=0.0, **kwargs)
    elif name == "mppi":
        planner = MPPIPlanner(2, horizon=3, temperature=1e-4, **kwargs)
    else:
        planner = ICEMPlanner(2, horizon=3, n_elites=1, **kwargs)
    planner.set_state({"2": targets.clone()})
    action = planner.plan(th.zeros(2, 1), per_env_quadratic(targets), generator=seeded())
    th.testing.assert_close(action, targets[:, 0], atol=1e-5, rtol=0.0)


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
    planner = MPPIPlanner(1, horizon=2, population_size=6, n_iterations=1, temperature=0.5, noise_std=[0.4])
    seen = []

    def score_fn(obs, actions):
        seen.append(actions.clone())
        return -((actions - 0.3) ** 2).sum(dim=(-1, -2))

    planner.plan(th.zeros(1, 1), score_fn, generator=seeded())
    samples = seen[0]
    weights = th.softmax(score_fn(None, samples) / 0.5, dim=1)
    expected = (weights[:, :, None, None] * samples).sum(dim=1)
    th.testing.assert_close(planner.get_state()["1"][:, :-1], expected[:, 1:])
    # The noise has the requested standard deviation (candidate 0 is the mean itself).
    assert th.equal(samples[:, 0], th.zeros(1, 2, 1))


def test_mppi_ignores_non_finite_scores():
    def score_fn(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        score = -((actions - 0.5) ** 2).sum(dim=(-1, -2))
        return th.where(actions[..., 0, 0] > 0.0, th.full_like(score, float("nan")), score)

    planner = make_mppi(action_dim=1, horizon=1, temperature=0.01)
    action = planner.plan(th.zeros(1, 1), score_fn, generator=seeded())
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


@pytest.mark.parametrize("beta, low, high", [(0.0, -0.1, 0.1), (1.0, 0.3, 0.6), (2.0, 0.65, 1.0)])
def test_icem_samples_are_coloured_along_the_horizon(beta, low, high):
    seen = []

    def score_fn(obs, actions):
        seen.append(actions.clone())
        return th.zeros(actions.shape[:2])

    planner = ICEMPlanner(2, horizon=32, population_size=400, n_elites=10, n_iterations=1, noise_beta=beta, init_std=0.2)
    planner.plan(th.zeros(3, 1), score_fn, generator=seeded())
    samples = seen[0][:, 1:]  # without the mean, which is a candidate of the first and last iterations
    # Lag-1 autocorrelation along the time axis (dim 2), per action dimension.
    x = samples - samples.mean(dim=2, keepdim=True)
    lag1 = (x[:, :, 1:] * x[:, :, :-1]).sum(dim=2) / (x**2).sum(dim=2)
    assert low < lag1.mean().item() < high


def test_icem_population_decays_to_its_floor():
    sizes = []

    def score_fn(obs, actions):
        sizes.append(actions.shape[1])
        return -actions.pow(2).sum(dim=(-1, -2))

    planner = ICEMPlanner(1, horizon=2, population_size=100, n_elites=10, n_iterations=5, decay=2.0)
    assert [planner.population(i) for i in range(5)] == [100, 50, 25, 20, 20]
    planner.plan(th.zeros(2, 1), score_fn, generator=seeded())
    assert sizes == [100, 50, 25, 20, 20]
    assert planner.max_proposals() == 19
    # The floor never exceeds the first population.
    assert ICEMPlanner(1, population_size=5, n_elites=4, n_iterations=3).population(2) == 5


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
    planner = ICEMPlanner(2, horizon=3, population_size=40, n_elites=10, n_iterations=3, keep_elites=0.3)
    assert planner.n_keep == 3
    score = RecordingScore(INSIDE_TARGETS)
    planner.plan(th.zeros(2, 1), score, generator=seeded())
    # Within the step: the best n_keep of every iteration are candidates of the next one.
    for (samples, scores), (next_samples, _) in zip(score.seen[:-1], score.seen[1:], strict=True):
        best = th.gather(samples, 1, scores.topk(3, dim=1).indices[:, :, None, None].expand(-1, -1, 3, 2))
        for env in range(2):
            for k in range(3):
                assert contains_sequence(next_samples[env], best[env, k])
    # Across steps: the last iteration's best n_keep, shifted by one step, are stored ...
    samples, scores = score.seen[-1]
    best = th.gather(samples, 1, scores.topk(3, dim=1).indices[:, :, None, None].expand(-1, -1, 3, 2))
    shifted = th.cat([best[:, :, 1:], th.zeros(2, 3, 1, 2)], dim=2)
    state = planner.get_state()
    assert set(state) == {"2", "elites/2"}
    assert th.equal(state["elites/2"], shifted)
    # ... and are candidates of the first iteration of the next step.
    score.seen.clear()
    planner.plan(th.zeros(2, 1), score, generator=seeded())
    first_population = score.seen[0][0]
    for env in range(2):
        for k in range(3):
            assert contains_sequence(first_population[env], shifted[env, k])


def test_icem_state_round_trip_continues_exactly():
    score = per_env_quadratic(INSIDE_TARGETS)
    planner = ICEMPlanner(2, horizon=3, population_size=30, n_elites=6, n_iterations=2, keep_elites=0.5)
    planner.plan(th.zeros(2, 1), score, generator=seeded(0))
    state = planner.get_state()
    expected = planner.plan(th.zeros(2, 1), score, generator=seeded(1))
    expected_state = planner.get_state()

    restored = ICEMPlanner(2, horizon=3, population_size=30, n_elites=6, n_iterations=2, keep_elites=0.5)
    restored.set_state(state)
    assert th.equal(restored.plan(th.zeros(2, 1), score, generator=seeded(1)), expected)
    after = restored.get_state()
    assert after.keys() == expected_state.keys()
    assert all(th.equal(after[key], expected_state[key]) for key in after)

    # Without the kept elites the next plan differs: they are part of the state that matters.
    without = ICEMPlanner(2, horizon=3, population_size=30, n_elites=6, n_iterations=2, keep_elites=0.5)
    without.set_state({"2": state["2"]})
    assert not th.equal(without.plan(th.zeros(2, 1), score, generator=seeded(1)), expected)


def test_icem_reset_drops_kept_elites_of_some_envs_and_all():
    planner = ICEMPlanner(2, horizon=3, population_size=30, n_elites=6, n_iterations=2)
    planner.plan(th.zeros(3, 1), per_env_quadratic(th.full((3, 3, 2), 0.7)), generator=seeded())
    before = planner.get_state()
    assert (before["elites/3"][:, :, :-1].abs().sum(dim=(1, 2, 3)) > 0.1).all()  # every env has elites
    planner.reset([1], n_envs=3)
    after = planner.get_state()
    assert th.equal(after["elites/3"][1], th.zeros(1, 3, 2))
    assert th.equal(after["elites/3"][[0, 2]], before["elites/3"][[0, 2]])
    assert th.equal(after["3"][1], th.zeros(3, 2))
    planner.reset()
    assert planner.get_state() == {}


# ------------------------------------------------------------------------------ proposals


def tiny_planner(name: str) -> CEMPlanner | MPPIPlanner | ICEMPlanner:
    """Population 2 (the mean and one more) and a single iteration."""
    if name == "cem":
        return CEMPlanner(2, horizon=3, population_size=2, n_elites=1, n_iterations=1, smoothing=0.0)
    if name == "mppi":
        return MPPIPlanner(2, horizon=3, population_size=2, n_iterations=1, temperature=1e-4)
    return ICEMPlanner(2, horizon=3, population_size=2, n_elites=1, n_iterations=1)


@pytest.mark.parametrize("name", ["cem", "mppi", "icem"])
def test_a_proposal_at_the_optimum_is_found_with_population_two(name):
    planner = tiny_planner(name)
    assert planner.max_proposals() == 1
    score = RecordingScore(INSIDE_TARGETS)
    action = planner.plan(th.zeros(2, 1), score, generator=seeded(), proposals=INSIDE_TARGETS[:, None].clone())
    th.testing.assert_close(action, INSIDE_TARGETS[:, 0], atol=1e-4, rtol=0.0)
    th.testing.assert_close(planner.get_state()["2"][:, :-1], INSIDE_TARGETS[:, 1:], atol=1e-4, rtol=0.0)
    # Without the proposal, two candidates cannot find it.
    other = tiny_planner(name).plan(th.zeros(2, 1), per_env_quadratic(INSIDE_TARGETS), generator=seeded())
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
        assert sizes == [planner.population(i) for i in range(3)]  # type: ignore[attr-defined]
    else:
        assert sizes == [12, 12, 12]
    for samples, _ in score.seen:
        for env in range(2):
            for k in range(2):
                assert contains_sequence(samples[env], proposals[env, k].clamp(-1.0, 1.0))


@pytest.mark.parametrize("name", ["cem", "mppi", "icem"])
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
    empty = planner.plan(obs, score, generator=seeded(), proposals=th.zeros(2, 0, 3, 2))
    planner.reset()
    th.testing.assert_close(empty, planner.plan(obs, score, generator=seeded()), atol=0.0, rtol=0.0)


def test_proposals_leave_the_plain_cem_untouched():
    # Without proposals CEM draws the same random numbers and gives the same plan as before the hook.
    score = quadratic_score(th.tensor([0.2, 0.4]))
    generator = seeded(3)
    planner = CEMPlanner(2, horizon=3, population_size=16, n_elites=4, n_iterations=2)
    action = planner.plan(th.zeros(2, 3), score, generator=generator)
    reference = th.Generator().manual_seed(3)
    mean, std = th.zeros(2, 3, 2), th.full((2, 3, 2), 0.25)
    for _ in range(2):
        samples = (mean[:, None] + std[:, None] * th.randn((2, 16, 3, 2), generator=reference)).clamp(-1.0, 1.0)
        samples[:, 0] = mean
        elite_idx = score(None, samples).topk(4, dim=1).indices
        elites = th.gather(samples, 1, elite_idx[:, :, None, None].expand(-1, -1, 3, 2))
        mean = 0.1 * mean + 0.9 * elites.mean(dim=1)
        std = (0.1 * std + 0.9 * elites.std(dim=1, unbiased=False)).clamp(min=0.05)
    assert th.equal(action, mean[:, 0].clamp(-1.0, 1.0))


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
        ({"noise_std": [0.3]}, r"noise_std=\[0\.3\].*action_dim=2"),
        ({"noise_std": [0.3, 0.0]}, r"noise_std=\[0\.3, 0\.0\]"),
        ({"noise_std": "0.3"}, r"noise_std='0\.3'"),
        ({"smoothing": 1.0}, r"smoothing=1\.0"),
        ({"smoothing": -0.1}, r"smoothing=-0\.1"),
    ],
)
def test_mppi_rejects_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MPPIPlanner(2, **kwargs)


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
    with pytest.raises(ValueError, match=match):
        ICEMPlanner(2, **kwargs)


def test_mppi_noise_std_per_action_dimension():
    planner = MPPIPlanner(2, horizon=40, population_size=2000, n_iterations=1, noise_std=[0.05, 0.2])
    seen = []

    def score_fn(obs, actions):
        seen.append(actions.clone())
        return th.zeros(actions.shape[:2])

    planner.plan(th.zeros(1, 1), score_fn, generator=seeded())
    stds = seen[0][:, 1:].std(dim=(0, 1, 2))
    th.testing.assert_close(stds, th.tensor([0.05, 0.2]), atol=0.005, rtol=0.0)


@pytest.mark.parametrize("name", ["cem", "mppi", "icem"])
def test_registry_and_settings_round_trip(name):
    assert set(PLANNERS) == {"cem", "mppi", "icem"}
    planner = make_planner(name, 3, horizon=4, population_size=30)
    assert isinstance(planner, PLANNERS[name])
    settings = planner.settings()
    assert settings["horizon"] == 4 and settings["population_size"] == 30
    assert PLANNERS[name](3, **settings).settings() == settings
    check_planner_settings(name, **settings)


def test_check_planner_settings_fits_per_dimension_settings():
    check_planner_settings("mppi", noise_std=[0.1, 0.2, 0.3])  # any action size fits before the env is known
    with pytest.raises(ValueError, match=r"noise_std=\[0\.1, -0\.2\]"):
        check_planner_settings("mppi", noise_std=[0.1, -0.2])
    with pytest.raises(ValueError, match="planner='pets'"):
        check_planner_settings("pets")
    assert math.isclose(ICEMPlanner(1).settings()["noise_beta"], 2.0)
