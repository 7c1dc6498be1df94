"""The benchmark script: its summary statistics and one tiny end-to-end run."""

import csv
import json
import math

import pytest

from sb3_dvpmc import benchmark


def rows(returns: list[float], step: int = 500) -> list[dict[str, float]]:
    return [
        {"timesteps": float(step * (i + 1)), "mean_return": r, "train_wall_s": 10.0 * (i + 1)} for i, r in enumerate(returns)
    ]


def test_steps_to_threshold_is_the_first_evaluation_at_or_above_it():
    summary = benchmark.summarize_run(rows([10.0, 999.0, 1000.0, 20.0, 1000.0]), threshold=1000.0)
    assert summary["steps_to_threshold"] == 1500.0
    assert summary["train_wall_to_threshold_s"] == 30.0
    assert summary["final_return"] == 1000.0


def test_never_reaching_the_threshold_is_infinitely_late():
    summary = benchmark.summarize_run(rows([10.0, 20.0]), threshold=1000.0)
    assert math.isinf(summary["steps_to_threshold"]) and math.isinf(summary["train_wall_to_threshold_s"])


def test_median_counts_unreached_seeds():
    assert benchmark._median_range([1000.0, 1500.0, float("inf")]) == "1500 [1000-1500]"
    assert benchmark._median_range([1000.0, float("inf"), float("inf")]).startswith("not reached")


def test_tiny_benchmark_writes_csv_table_and_plot(tmp_path):
    out = tmp_path / "bench"
    argv = ["--env", "Pendulum-v1", "--algos", "dvpmc", "dvpmc-h3", "td3", "--seeds", "1", "--budget", "200"]
    argv += ["--eval-freq", "100", "--eval-episodes", "2", "--threshold", "-2000", "--workers", "1", "--out", str(out)]
    argv += ["--algo-kwargs", json.dumps({"dvpmc-h3": {"horizon": 3}}), "--ratio-to", "td3", "--checkpoints", "200"]
    benchmark.main(argv)
    for algo in ("dvpmc", "dvpmc-h3", "td3"):
        with open(out / "runs" / f"{algo}_seed0.csv") as f:
            written = list(csv.DictReader(f))
        assert [int(r["timesteps"]) for r in written] == [100, 200]
    with open(out / "summary.csv") as f:
        summary = {r["algo"]: r for r in csv.DictReader(f)}
    assert set(summary) == {"dvpmc", "dvpmc-h3", "td3"}
    assert float(summary["dvpmc"]["act_ms_batch8"]) > 0
    # Planners report how much of their time the matrix products take; SAC/TD3 do not plan.
    assert 0 < float(summary["dvpmc"]["matmul_fraction_batch8"]) <= 1.5
    assert summary["td3"]["matmul_fraction_batch8"] == ""
    assert "return at 200, median [range] (x td3)" in (out / "summary.md").read_text()
    assert (out / "learning_curve.png").stat().st_size > 0
    assert "| dvpmc | 1 |" in (out / "summary.md").read_text()


def test_a_run_can_stop_at_its_first_evaluation_at_the_threshold(tmp_path):
    out = tmp_path / "stop"
    argv = ["--env", "Pendulum-v1", "--algos", "td3", "--seeds", "1", "--budget", "300", "--eval-freq", "100"]
    argv += ["--eval-episodes", "1", "--threshold=-1e9", "--stop-at-threshold", "--workers", "1", "--out", str(out)]
    benchmark.main(argv)
    with open(out / "runs" / "td3_seed0.csv") as f:
        assert [int(r["timesteps"]) for r in csv.DictReader(f)] == [100]
    with pytest.raises(SystemExit):
        benchmark.main(["--env", "Pendulum-v1", "--stop-at-threshold", "--out", str(tmp_path)])


def test_labelled_rows_build_their_algorithm_with_their_own_settings():
    model = benchmark.make_algo("dvpmc-short", "Pendulum-v1", 0, {"horizon": 3})
    assert type(model).__name__ == "DVPMC" and model.horizon == 3
    with pytest.raises(ValueError, match="supported"):
        benchmark.base_algo("ppo-x")


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(SystemExit):
        benchmark.main(["--env", "Pendulum-v1", "--algos", "ppo", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        benchmark.main(["--env", "Pendulum-v1", "--algos", "ppo-x", "--out", str(tmp_path)])


def test_return_at_takes_the_last_evaluation_at_or_before_the_step():
    run = rows([1.0, 2.0, 3.0], step=100)
    assert benchmark.return_at(run, 250) == 2.0
    assert benchmark.return_at(run, 300) == 3.0
    assert math.isnan(benchmark.return_at(run, 50))
    assert math.isnan(benchmark.return_at(run, 400))  # the run never got that far


def test_mpcmfrl_run_evaluates_every_ablation_on_one_training_run(tmp_path):
    out = tmp_path / "bench"
    tiny = {"n_steps": 64, "batch_size": 32, "n_samples": 8, "n_elites": 2, "horizon": 2, "model_gradient_steps": 5}
    argv = ["--env", "Pendulum-v1", "--algos", "mpcmfrl", "--seeds", "1", "--budget", "256", "--eval-freq", "128"]
    argv += ["--eval-episodes", "1", "--workers", "1", "--out", str(out), "--save-models", "--checkpoints", "256"]
    argv += ["--algo-kwargs", json.dumps({"mpcmfrl": tiny})]
    benchmark.main(argv)
    for name, _, _ in benchmark.VARIANTS["mpcmfrl"]:
        with open(out / "runs" / f"{name}_seed0.csv") as f:
            written = list(csv.DictReader(f))
        assert [int(r["timesteps"]) for r in written] == [128, 256]
        assert {r["algo"] for r in written} == {name}
    # The ablation rows come from the same agent: the saved checkpoints load as MPCMFRL.
    from sb3_dvpmc import MPCMFRL

    loaded = MPCMFRL.load(out / "runs" / "mpcmfrl_seed0_256.zip")
    assert loaded.num_timesteps == 256
    assert (out / "runs" / "mpcmfrl_seed0_256_vecnormalize.pkl").exists()
    assert "return at 256" in (out / "summary.md").read_text()


def test_partial_runs_are_read_only_on_request(tmp_path):
    runs_dir = tmp_path / "runs"
    runs_dir.mkdir()
    header = ",".join(benchmark.RUN_FIELDS)
    (runs_dir / "mpcmfrl_seed0.csv.partial").write_text(header + "\nmpcmfrl,0,100,5.0,0.0,1.0,1.0\n")
    assert benchmark.read_runs(str(tmp_path)) == {}
    assert [r["mean_return"] for r in benchmark.read_runs(str(tmp_path), include_partial=True)[("mpcmfrl", 0)]] == [5.0]


def test_goal_runs_are_judged_by_success_rate():
    goal_rows = [{**row, "success_rate": s} for row, s in zip(rows([-50.0, -3.0, -2.0]), [0.1, 0.9, 0.95], strict=True)]
    summary = benchmark.summarize_run(goal_rows, threshold=0.95)
    assert summary["steps_to_threshold"] == 1500.0  # the returns never reach 0.95: judged by success
    assert summary["final_success_rate"] == 0.95 and summary["final_return"] == -2.0


def test_goal_checkpoints_report_the_success_rate(tmp_path):
    runs_dir = tmp_path / "runs"
    runs_dir.mkdir()
    header = ",".join(benchmark.GOAL_RUN_FIELDS)
    # (timesteps, mean_return, success_rate) per evaluation; returns and success rates disagree on purpose
    for algo, evals in {"dvpmc": [(100, -40.0, 0.2), (200, -10.0, 0.8)], "sac": [(100, -2.0, 0.1), (200, -1.0, 0.4)]}.items():
        lines = [f"{algo},0,{t},{r},0.0,1.0,1.0,{s}" for t, r, s in evals]
        (runs_dir / f"{algo}_seed0.csv").write_text("\n".join([header, *lines]) + "\n")
    table = benchmark.summarize(str(tmp_path), 0.95, ["dvpmc", "sac"], checkpoints=[100, 200], ratio_to="sac")
    assert "success rate at 200, median [range] (x sac)" in table
    dvpmc_row = next(line for line in table.splitlines() if line.startswith("| dvpmc "))
    assert dvpmc_row.endswith("| 0.20 [0.20-0.20] (x2.00) | 0.80 [0.80-0.80] (x2.00) |")
    with open(tmp_path / "summary.csv") as f:
        written = {row["algo"]: row for row in csv.DictReader(f)}
    assert float(written["sac"]["success_rate_at_200"]) == 0.4
    # A reference success rate of 0 gives no ratio (and no ZeroDivisionError).
    (runs_dir / "sac_seed0.csv").write_text(f"{header}\nsac,0,100,-2.0,0.0,1.0,1.0,0.0\n")
    table = benchmark.summarize(str(tmp_path), 0.95, ["dvpmc", "sac"], checkpoints=[100], ratio_to="sac")
    assert next(line for line in table.splitlines() if line.startswith("| dvpmc ")).endswith("| 0.20 [0.20-0.20] |")


def test_goal_env_gets_her_and_rl_zoo_sac_settings():
    from stable_baselines3 import HerReplayBuffer
    from stable_baselines3.common.vec_env import VecNormalize

    assert benchmark.is_goal_env("FetchReach-v4") and not benchmark.is_goal_env("Pendulum-v1")
    sac = benchmark.make_algo("sac", "FetchReach-v4", 0, {"buffer_size": 1000})
    assert isinstance(sac.replay_buffer, HerReplayBuffer) and isinstance(sac.get_env(), VecNormalize)
    assert sac.replay_buffer.n_sampled_goal == 4 and sac.replay_buffer.goal_selection_strategy.name == "FUTURE"
    assert (sac.gamma, sac.learning_rate, sac.batch_size, sac.learning_starts) == (0.95, 1e-3, 256, 1000)
    assert sac.policy.net_arch == [64, 64]
    assert sac.get_env().norm_obs and not sac.get_env().norm_reward
    dvpmc = benchmark.make_algo("dvpmc", "FetchReach-v4", 0, {"buffer_size": 1000})
    assert isinstance(dvpmc.replay_buffer, HerReplayBuffer) and dvpmc.policy.goal_based
    assert dvpmc.get_vec_normalize_env() is None
