"""The benchmark package: statistics checked by hand, settings from hyperparams/*.yml, run files, tiny end-to-end runs."""

import csv
import importlib.metadata
import json
import math
import multiprocessing
import os
import shutil
from pathlib import Path
from typing import Any

import matplotlib.figure
import numpy as np
import pytest

from sb3_dvpmc.benchmark import protocol, runs, stats
from sb3_dvpmc.benchmark.__main__ import _cpuinfo, main, parse_args
from sb3_dvpmc.benchmark.report import plot, summarize

REPO_ROOT = Path(__file__).resolve().parents[1]


def rows(returns: list[float], step: int = 500) -> list[dict[str, float]]:
    return [
        {"timesteps": float(step * (i + 1)), "mean_return": r, "train_wall_s": 10.0 * (i + 1)} for i, r in enumerate(returns)
    ]


def table_rows(table: str) -> dict[str, dict[str, str]]:
    """A markdown table as {row name: {header: cell}}."""
    lines = [[cell.strip() for cell in line.strip("|").split("|")] for line in table.strip().splitlines()]
    return {cells[0]: dict(zip(lines[0], cells, strict=True)) for cells in lines[2:]}


# ----------------------------------------------------------------------------- statistics
def test_steps_to_threshold_is_the_first_evaluation_at_or_above_it():
    summary = stats.summarize_run(rows([10.0, 999.0, 1000.0, 20.0, 1000.0]), threshold=1000.0)
    assert summary["steps_to_threshold"] == 1500.0
    assert summary["train_wall_to_threshold_s"] == 30.0
    assert summary["final_return"] == 1000.0
    summary = stats.summarize_run(rows([10.0, 20.0]), threshold=1000.0)
    assert math.isinf(summary["steps_to_threshold"]) and math.isinf(summary["train_wall_to_threshold_s"])


def test_median_counts_unreached_seeds():
    assert stats.median_range([1000.0, 1500.0, float("inf")]) == "1500 [1000-1500]"
    assert stats.median_range([1000.0, float("inf"), float("inf")]) == "not reached [1000-1000]"
    assert stats.median_range([float("nan")]) == "-"


def test_median_range_separator_keeps_negative_values_readable():
    # The acting study's differences can be negative: "-5-+1" would be ambiguous, "-5, +1" is not.
    assert stats.median_range([-5.0, 1.0, -2.0], "{:+.1f}", sep=", ") == "-2.0 [-5.0, +1.0]"
    assert stats.median_range([-5.0, 1.0, float("nan")], "{:.0f}", sep=", ") == "-2 [-5, 1]"


def test_iqm_is_the_25_percent_trimmed_mean():
    assert stats.iqm([1.0, 2.0, 3.0, 4.0]) == 2.5  # 1 of 4 cut at each end: (2 + 3) / 2
    assert stats.iqm([4.0, 1.0, 3.0, 2.0]) == 2.5  # order does not matter
    assert stats.iqm([1.0, 2.0, 3.0, 4.0, 5.0]) == 3.0  # int(1.25) = 1 cut: (2 + 3 + 4) / 3
    assert stats.iqm([5.0, 10.0, 100.0, 1000.0, 1e6]) == 370.0  # (10 + 100 + 1000) / 3: the outlier is cut
    assert stats.iqm([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]) == 4.5  # 2 cut at each end: (3 + 4 + 5 + 6) / 4
    assert stats.iqm([1.0, 2.0, 6.0]) == 3.0  # fewer than 4 seeds: nothing to cut, the mean
    assert stats.iqm([7.0]) == 7.0


def test_iqm_matches_rliables_definition():
    """rliable's ``aggregate_iqm`` is ``scipy.stats.trim_mean(scores, proportiontocut=0.25, axis=None)``."""
    scipy_stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    for n in range(1, 12):
        values = rng.normal(size=n).tolist()
        assert stats.iqm(values) == pytest.approx(scipy_stats.trim_mean(values, 0.25))


def test_bootstrap_interval_of_three_seeds_by_hand():
    # Resamples of 3 seeds from {0, 1, 2}: IQM = mean (nothing is cut); the resample sums 0..6 have
    # probabilities 1, 3, 6, 7, 6, 3, 1 out of 27. The 2.5% and 97.5% quantiles lie inside the masses
    # of the sums 0 (3.7%) and 6, so the 95% interval is [0, 2]; the 25% and 75% quantiles lie in the
    # masses of the sums 2 (cumulative 14.8-37.0%) and 4 (63.0-85.2%), so the 50% interval is [2/3, 4/3].
    assert stats.iqm_interval([0.0, 1.0, 2.0]) == (0.0, 2.0)
    low, high = stats.iqm_interval([2.0, 0.0, 1.0], size=0.5)
    assert low == pytest.approx(2 / 3) and high == pytest.approx(4 / 3)
    assert stats.iqm_interval([5.0, 5.0, 5.0, 5.0]) == (5.0, 5.0)
    assert stats.iqm_interval([0.0, 1.0, 2.0, 3.0, 4.0]) == stats.iqm_interval([0.0, 1.0, 2.0, 3.0, 4.0])  # fixed seed


def test_iqm_cell_says_when_the_interval_is_degenerate():
    assert stats.iqm_ci([0.0, 1.0, 2.0]) == "1 [0-2]"
    assert stats.iqm_ci([0.0, 1.0, 2.0, float("nan")]) == "1 [0-2]"  # NaN: not measured
    assert stats.iqm_ci([3.0, 5.0], "{:.1f}") == "4.0 (no CI: 2 seeds)"
    assert stats.iqm_ci([3.0]) == "3 (no CI: 1 seed)"
    assert stats.iqm_ci([float("nan")]) == "-"


def test_value_at_takes_the_last_evaluation_at_or_before_the_step():
    run = rows([1.0, 2.0, 3.0], step=100)
    assert stats.value_at(run, 250) == 2.0
    assert stats.value_at(run, 300) == 3.0
    assert math.isnan(stats.value_at(run, 50))
    assert math.isnan(stats.value_at(run, 400))  # the run never got that far


def test_goal_runs_are_judged_by_success_rate():
    goal_rows = [{**row, "success_rate": s} for row, s in zip(rows([-50.0, -3.0, -2.0]), [0.1, 0.9, 0.95], strict=True)]
    summary = stats.summarize_run(goal_rows, threshold=0.95)
    assert summary["steps_to_threshold"] == 1500.0  # the returns never reach 0.95: judged by success
    assert summary["final_success_rate"] == 0.95 and summary["final_return"] == -2.0


# ----------------------------------------------------------------------------- run files and summaries
def test_partial_runs_are_read_only_on_request(tmp_path):
    (tmp_path / "runs").mkdir()
    header = ",".join(runs.RUN_FIELDS)
    (tmp_path / "runs" / "mpcmfrl_seed0.csv.partial").write_text(header + "\nmpcmfrl,0,100,5.0,0.0,1.0,1.0\n")
    assert runs.read_runs(str(tmp_path)) == {}
    assert [r["mean_return"] for r in runs.read_runs(str(tmp_path), include_partial=True)[("mpcmfrl", 0)]] == [5.0]


def test_a_row_with_one_evaluation_is_drawn(tmp_path, monkeypatch):
    # A row run to a shorter budget than the others may have one evaluation: a line through one
    # point draws nothing, so the plot must mark its points.
    (tmp_path / "runs").mkdir()
    header = ",".join(runs.RUN_FIELDS)
    (tmp_path / "runs" / "a_seed0.csv").write_text(header + "\na,0,100,1.0,0.0,1.0,1.0\na,0,200,2.0,0.0,2.0,1.0\n")
    (tmp_path / "runs" / "b_seed0.csv").write_text(header + "\nb,0,100,3.0,0.0,1.0,1.0\n")
    saved = []
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda fig, *args, **kwargs: saved.append(fig))
    plot(str(tmp_path), "Test-v0", None, ["a", "b"])
    (ax,) = saved[0].axes
    single = next(line for line in ax.get_lines() if line.get_label().startswith("b "))
    assert list(single.get_xdata()) == [100]
    assert single.get_marker() not in ("None", "", " ", None) and single.get_markersize() > 0


def test_checkpoint_headers_name_the_reference_row_only_where_the_folder_has_it(tmp_path):
    (tmp_path / "runs").mkdir()
    header = ",".join(runs.RUN_FIELDS)
    for algo, value in {"a": 2.0, "b": 4.0}.items():
        (tmp_path / "runs" / f"{algo}_seed0.csv").write_text(f"{header}\n{algo},0,100,{value},0.0,1.0,1.0\n")
    with_b = table_rows(summarize(str(tmp_path), None, ["a", "b"], checkpoints=[100], ratio_to="b"))["a"]
    assert with_b["return at 100, median [range] (x b)"] == "2.0 [2.0-2.0] (x0.50)"
    without = table_rows(summarize(str(tmp_path), None, ["a", "b"], checkpoints=[100], ratio_to="sac"))["a"]
    assert without["return at 100, median [range]"] == "2.0 [2.0-2.0]"


def test_a_claim_of_a_dead_process_is_taken_over(tmp_path):
    path = str(tmp_path / "runs" / "x_seed0.claim")
    assert runs.claim(path) and not runs.claim(path)  # this process holds it
    Path(path).write_text("999999999")  # no such process
    assert runs.claim(path)


def _claim_at_once(barrier: Any, path: str, results: Any) -> None:
    barrier.wait()  # all processes claim at the same moment
    results.put(runs.claim(path))


@pytest.mark.skipif("fork" not in multiprocessing.get_all_start_methods(), reason="needs fork")
def test_processes_claiming_a_run_at_once_get_it_once(tmp_path):
    # Before claims were linked into place with their owner written, a process could read a claim
    # created a moment before, still empty, take it for a dead process's and run the same seed too.
    ctx = multiprocessing.get_context("fork")
    for run in range(20):
        path = str(tmp_path / "runs" / f"x_seed{run}.claim")
        barrier, results = ctx.Barrier(4), ctx.Queue()
        procs = [ctx.Process(target=_claim_at_once, args=(barrier, path, results)) for _ in range(4)]
        for proc in procs:
            proc.start()
        owners = sum(results.get(timeout=30) for _ in procs)
        for proc in procs:
            proc.join()
        assert owners == 1, f"run {run} was claimed by {owners} processes"
    assert sorted(os.listdir(tmp_path / "runs")) == sorted(f"x_seed{run}.claim" for run in range(20))


def test_goal_checkpoints_report_the_success_rate(tmp_path):
    (tmp_path / "runs").mkdir()
    header = ",".join(runs.GOAL_RUN_FIELDS)
    # (timesteps, mean_return, success_rate) per evaluation; returns and success rates disagree on purpose
    for algo, evals in {"dvpmc": [(100, -40.0, 0.2), (200, -10.0, 0.8)], "sac": [(100, -2.0, 0.1), (200, -1.0, 0.4)]}.items():
        lines = [f"{algo},0,{t},{r},0.0,1.0,1.0,{s}" for t, r, s in evals]
        (tmp_path / "runs" / f"{algo}_seed0.csv").write_text("\n".join([header, *lines]) + "\n")
    table = summarize(str(tmp_path), 0.95, ["dvpmc", "sac"], checkpoints=[100, 200], ratio_to="sac")
    dvpmc = table_rows(table)["dvpmc"]
    assert dvpmc["success rate at 200, median [range] (x sac)"] == "0.80 [0.80-0.80] (x2.00)"
    assert dvpmc["success rate at 200, IQM [95% CI]"] == "0.80 (no CI: 1 seed)"
    assert dvpmc["final success rate, IQM [95% CI]"] == "0.80 (no CI: 1 seed)"
    with open(tmp_path / "summary.csv") as f:
        assert float({row["algo"]: row for row in csv.DictReader(f)}["sac"]["success_rate_at_200"]) == 0.4
    # A reference success rate of 0 gives no ratio (and no ZeroDivisionError).
    (tmp_path / "runs" / "sac_seed0.csv").write_text(f"{header}\nsac,0,100,-2.0,0.0,1.0,1.0,0.0\n")
    table = summarize(str(tmp_path), 0.95, ["dvpmc", "sac"], checkpoints=[100], ratio_to="sac")
    assert table_rows(table)["dvpmc"]["success rate at 100, median [range] (x sac)"] == "0.20 [0.20-0.20]"


def test_summary_gives_iqm_and_interval_over_seeds(tmp_path):
    (tmp_path / "runs").mkdir()
    header = ",".join(runs.RUN_FIELDS)
    for seed, final in enumerate([0.0, 10.0, 20.0, 1000.0]):
        (tmp_path / "runs" / f"td3_seed{seed}.csv").write_text(f"{header}\ntd3,{seed},100,{final},0.0,1.0,1.0\n")
    row = table_rows(summarize(str(tmp_path), None, ["td3"]))["td3"]
    assert row["final return, median [range]"] == "15.0 [0.0-1000.0]"
    low, high = stats.iqm_interval([0.0, 10.0, 20.0, 1000.0])
    assert row["final return, IQM [95% CI]"] == f"15.0 [{low:.1f}-{high:.1f}]"  # (10 + 20) / 2
    assert low <= 15.0 <= high


@pytest.mark.parametrize(
    ("folder", "argv"),
    [
        ("InvertedPendulum-v5", ["--algos", "dvpmc", "sac", "td3", "--threshold", "1000"]),
        # A goal env, checkpoints, and DVPMC seed 1 committed as .csv.partial.
        (
            "FetchPush-v4",
            ["--algos", "dvpmc", "sac", "--threshold", "0.95", "--include-partial", "--ratio-to", "sac"]
            + ["--checkpoints", "50000", "100000", "150000", "200000"],
        ),
    ],
)
def test_committed_run_files_still_summarise(folder: str, argv: list[str], tmp_path: Path) -> None:
    committed = REPO_ROOT / "benchmarks" / folder
    out = tmp_path / folder
    shutil.copytree(committed / "runs", out / "runs")  # a copy: the committed run files stay as they are
    main(["--env", folder, "--out", str(out), "--summarize-only", *argv])
    table = table_rows((out / "summary.md").read_text())
    # Every column of the committed summary is reproduced from the committed run files.
    for name, committed_row in table_rows((committed / "summary.md").read_text()).items():
        for header, cell in committed_row.items():
            assert table[name][header] == cell, (folder, name, header)
    if folder == "FetchPush-v4":
        assert table["dvpmc"]["final success rate, median [range]"] == "0.82 [0.75-0.90]"  # seed 1: its last (110k)
        assert table["dvpmc"]["final success rate, IQM [95% CI]"] == "0.82 (no CI: 2 seeds)"
    else:
        assert table["dvpmc"]["steps to threshold, median [range]"] == "1500 [1500-1500]"
        assert table["dvpmc"]["final return, IQM [95% CI]"] == "1000.0 [1000.0-1000.0]"
    assert (out / "learning_curve.png").stat().st_size > 0


# ----------------------------------------------------------------------------- settings from hyperparams/*.yml
def test_goal_envs_get_the_yml_settings():
    from stable_baselines3 import HerReplayBuffer
    from stable_baselines3.common.vec_env import VecNormalize

    assert protocol.is_goal_env("FetchReach-v4") and not protocol.is_goal_env("Pendulum-v1")
    for env_id in ("FetchReach-v4", "FetchPush-v4"):  # sac.yml: RL Zoo's FetchReach settings for both
        sac, _ = protocol.make_algo("sac", env_id, 0, {"buffer_size": 1000})
        assert isinstance(sac.replay_buffer, HerReplayBuffer) and isinstance(sac.get_env(), VecNormalize)
        assert sac.replay_buffer.n_sampled_goal == 4 and sac.replay_buffer.goal_selection_strategy.name == "FUTURE"
        assert (sac.gamma, sac.learning_rate(1.0), sac.batch_size, sac.learning_starts) == (0.95, 1e-3, 256, 1000)
        assert sac.policy.net_arch == [64, 64]
        assert sac.get_env().norm_obs and not sac.get_env().norm_reward and sac.get_env().gamma == 0.95
    dvpmc, _ = protocol.make_algo("dvpmc", "FetchReach-v4", 0, {"buffer_size": 1000})
    assert isinstance(dvpmc.replay_buffer, HerReplayBuffer) and dvpmc.policy.goal_based
    assert dvpmc.gamma == 0.95 and dvpmc.get_vec_normalize_env() is None  # dvpmc.yml, without --algo-kwargs
    dvpmc, _ = protocol.make_algo("dvpmc", "FetchReach-v4", 0, {"buffer_size": 1000, "gamma": 0.99})
    assert dvpmc.gamma == 0.99  # --algo-kwargs overrides


def test_a_rows_zoo_noise_keys_give_dvpmc_sb3s_action_noise():
    from stable_baselines3.common.noise import NormalActionNoise

    model, _ = protocol.make_algo("dvpmc-noise", "Hopper-v5", 0, {"noise_type": "normal", "noise_std": 0.1})
    assert isinstance(model.action_noise, NormalActionNoise)
    np.testing.assert_array_equal(model.action_noise._sigma, np.full(3, 0.1))  # one std per action dimension
    assert protocol.make_algo("dvpmc", "Hopper-v5", 0, {})[0].action_noise is None  # off without the keys


def test_mpcmfrl_gets_rl_zoos_mujoco_settings_from_its_yml():
    from stable_baselines3.common.vec_env import VecNormalize

    trpo, _ = protocol.make_algo("mpcmfrl", "HalfCheetah-v5", 0, {})
    assert type(trpo.base).__name__ == "TRPO" and isinstance(trpo.get_env(), VecNormalize) and trpo.get_env().num_envs == 2
    assert (trpo.base.n_steps, trpo.base.batch_size, trpo.base.n_critic_updates, trpo.base.target_kl) == (1024, 128, 20, 0.04)
    ppo, _ = protocol.make_algo("mpcmfrl_ppo", "Reacher-v5", 0, {})  # mpcmfrl_ppo.yml's default entry
    assert type(ppo.base).__name__ == "PPO" and isinstance(ppo.get_env(), VecNormalize) and ppo.get_env().num_envs == 1
    assert ppo.base.n_steps == 2048  # PPO's default
    swimmer, _ = protocol.make_algo("mpcmfrl_ppo", "Swimmer-v5", 0, {})
    assert (swimmer.base.gamma, swimmer.get_env().gamma, swimmer.base.n_steps) == (0.9999, 0.9999, 1024)


def test_envs_without_an_entry_use_the_algorithms_defaults():
    td3, callbacks = protocol.make_algo("td3", "Pendulum-v1", 0, {})
    assert callbacks == [] and td3.get_vec_normalize_env() is None
    assert (td3.learning_starts, td3.batch_size, td3.action_noise) == (100, 256, None)  # SB3's TD3 defaults
    trpo, _ = protocol.make_algo("mpcmfrl", "Pendulum-v1", 0, {"n_steps": 64, "batch_size": 64})
    assert trpo.get_vec_normalize_env() is None and trpo.base.n_critic_updates == 10  # TRPO's default
    assert protocol.hyperparams("td3", "FetchReach-v4", {})[1] == {"policy": "MultiInputPolicy"}


def test_labelled_rows_build_their_algorithm_with_their_own_settings():
    model, _ = protocol.make_algo("dvpmc-short", "Pendulum-v1", 0, {"horizon": 3})
    assert type(model).__name__ == "DVPMC" and model.horizon == 3 and model.learning_starts == 500  # dvpmc.yml
    with pytest.raises(ValueError, match="supported"):
        protocol.base_algo("ppo-x")


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--algos", "ppo"], "Unknown algo 'ppo'"),
        (["--algos", "ppo-x"], "Unknown algo 'ppo-x'"),
        (["--algo-kwargs", '{"dvpmc": {horizon: 3}}'], "--algo-kwargs: not valid JSON"),
        (["--algo-kwargs", '{"dvpmc": 3}'], "must be a JSON object of objects"),
        (["--algos", "dvpmc", "--algo-kwargs", '{"sac": {"tau": 0.1}}'], "names ['sac'], which are not in --algos"),
        (["--algos", "dvpmc", "--algo-kwargs", '{"dvpmc": {"horizn": 3}}'], "['horizn'] given with --algo-kwargs"),
        (["--stop-at-threshold"], "--stop-at-threshold needs --threshold"),
        (["--seeds", "0"], "must be >= 1"),
        (["--first-seed", "-1"], "--first-seed must be >= 0, not -1"),
        (["--algos", "td3", "mpcmfrl", "--resumable"], "--resumable supports the rows of ['dvpmc', 'sac', 'td3']"),
        (
            ["--algos", "dvpmc", "--algo-kwargs", '{"dvpmc": {"planner_kwargs": {"noise_std": 0.3}}}'],
            "planner_kwargs={'noise_std': 0.3}: unknown keys ['noise_std']; 'cem' accepts",
        ),
    ],
)
def test_bad_arguments_are_refused_before_any_training(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--env", "Pendulum-v1", "--out", str(tmp_path), *argv])
    assert message in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_a_row_that_changes_the_planner_needs_its_own_planner_kwargs(tmp_path, capsys):
    # The HalfCheetah-v5 entry sets the CEM's init_std, which MPPI does not have.
    argv = ["--env", "HalfCheetah-v5", "--out", str(tmp_path), "--algos", "dvpmc-mppi", "--algo-kwargs"]
    with pytest.raises(SystemExit):
        main([*argv, '{"dvpmc-mppi": {"planner": "mppi"}}'])
    assert "unknown keys ['init_std']; 'mppi' accepts" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()
    given = parse_args([*argv, '{"dvpmc-mppi": {"planner": "mppi", "planner_kwargs": {"noise_std": 0.3}}}'])
    assert protocol.hyperparams("dvpmc-mppi", "HalfCheetah-v5", given.algo_kwargs["dvpmc-mppi"])[1]["planner_kwargs"] == {
        "noise_std": 0.3
    }


def test_a_row_that_switches_to_the_ensemble_needs_the_one_step_model_loss(tmp_path, capsys):
    # The Walker2d-v5 entry sets model_loss_steps 5, which trains the deterministic model only.
    argv = ["--env", "Walker2d-v5", "--out", str(tmp_path), "--algos", "dvpmc-ens", "--algo-kwargs"]
    with pytest.raises(SystemExit):
        main([*argv, '{"dvpmc-ens": {"dynamics_model": "ensemble"}}'])
    err = capsys.readouterr().err
    assert "model_loss_steps=5: the multi-step loss trains dynamics_model='deterministic' only" in err
    assert "a row that sets 'dynamics_model' gives model_loss_steps=1 too" in err
    assert not (tmp_path / "runs").exists()
    given = parse_args([*argv, '{"dvpmc-ens": {"dynamics_model": "ensemble", "model_loss_steps": 1}}'])
    settings = protocol.hyperparams("dvpmc-ens", "Walker2d-v5", given.algo_kwargs["dvpmc-ens"])[1]
    assert (settings["dynamics_model"], settings["model_loss_steps"]) == ("ensemble", 1)


# ----------------------------------------------------------------------------- tiny end-to-end runs
def test_tiny_benchmark_writes_csv_table_and_plot(tmp_path):
    out = tmp_path / "bench"
    argv = ["--env", "Pendulum-v1", "--algos", "dvpmc", "dvpmc-h3", "td3", "--seeds", "1", "--budget", "200"]
    argv += ["--eval-freq", "100", "--eval-episodes", "2", "--threshold", "-2000", "--workers", "1", "--out", str(out)]
    small = {"population_size": 32, "n_elites": 4, "n_iterations": 1}  # planning cost, not what is tested
    argv += ["--algo-kwargs", json.dumps({"dvpmc": small, "dvpmc-h3": {**small, "horizon": 3}}), "--ratio-to", "td3"]
    argv += ["--checkpoints", "200"]
    main(argv)
    for algo in ("dvpmc", "dvpmc-h3", "td3"):
        with open(out / "runs" / f"{algo}_seed0.csv") as f:
            assert [int(r["timesteps"]) for r in csv.DictReader(f)] == [100, 200]
    with open(out / "summary.csv") as f:
        summary = {r["algo"]: r for r in csv.DictReader(f)}
    assert set(summary) == {"dvpmc", "dvpmc-h3", "td3"}
    assert float(summary["dvpmc"]["act_ms_batch8"]) > 0
    # Planners report how much of their time the matrix products take; SAC/TD3 do not plan.
    assert 0 < float(summary["dvpmc"]["matmul_fraction_batch8"]) <= 1.5
    assert summary["td3"]["matmul_fraction_batch8"] == ""
    table = table_rows((out / "summary.md").read_text())
    assert table["dvpmc"]["seeds"] == "1" and "return at 200, median [range] (x td3)" in table["dvpmc"]
    assert (out / "learning_curve.png").stat().st_size > 0
    assert json.loads((out / "command.json").read_text())["args"]["algos"] == ["dvpmc", "dvpmc-h3", "td3"]


def test_each_run_records_its_own_command_and_the_folder_keeps_its_first(tmp_path, capsys):
    out = tmp_path / "bench"
    first = ["--env", "Pendulum-v1", "--algos", "td3", "--seeds", "1", "--budget", "100", "--eval-freq", "100"]
    first += ["--eval-episodes", "1", "--workers", "1", "--out", str(out)]
    main(first)
    claim = out / "runs" / "td3_seed1.claim"
    claim.write_text(str(os.getpid()))  # a live process runs seed 1
    main([*first, "--seeds", "2"])
    assert "skipped (finished, or run by another process): " + str(out / "runs" / "td3_seed1.csv") in capsys.readouterr().out
    assert not (out / "runs" / "td3_seed1.csv").exists()
    claim.unlink()
    second = [*first, "--seeds", "2", "--eval-episodes", "2"]
    main(second)
    assert "finished " + str(out / "runs" / "td3_seed1.csv") in capsys.readouterr().out

    def command(name: str) -> dict[str, Any]:
        return json.loads((out / name).read_text())

    assert command("command.json")["argv"] == first
    assert command("runs/td3_seed0.json")["command"]["argv"] == first
    assert command("runs/td3_seed1.json")["command"]["argv"] == second
    assert command("runs/td3_seed1.json")["command"]["args"]["eval_episodes"] == 2
    assert command("runs/td3_seed1.json")["act_ms_batch1"] > 0  # the latency is still there
    # Where it ran: the package versions that make its numbers, and the processor (its model, or at least the architecture).
    versions = command("runs/td3_seed1.json")["command"]["versions"]
    assert versions["torch"] == importlib.metadata.version("torch") and versions["gymnasium"] is not None
    assert command("command.json")["processor"]
    assert set(command("command.json")["processor_details"]) <= {"cpu family", "model", "stepping", "cpu MHz", "cache size"}
    # The settings it was built with, as the row's hyperparams/ entry (or the policy alone) gives them.
    built_with = command("runs/td3_seed1.json")["hyperparams"]
    assert built_with["policy"] == "MlpPolicy" and built_with == protocol.hyperparams("td3", "Pendulum-v1", {})[1]


def test_first_seed_runs_the_seeds_from_it_on(tmp_path):
    argv = ["--env", "Pendulum-v1", "--algos", "td3", "--seeds", "1", "--first-seed", "2", "--budget", "100"]
    main([*argv, "--eval-freq", "100", "--eval-episodes", "1", "--workers", "1", "--out", str(tmp_path)])
    assert sorted(p.name for p in (tmp_path / "runs").glob("*.csv")) == ["td3_seed2.csv"]
    with open(tmp_path / "runs" / "td3_seed2.csv") as f:
        assert [r["seed"] for r in csv.DictReader(f)] == ["2"]


def test_evaluation_envs_get_the_rows_env_kwargs(tmp_path):
    # Ant-v5 without contact forces observes 27 numbers instead of 105: evaluating on the default env would fail.
    kwargs = {"td3": {"env_kwargs": {"include_cfrc_ext_in_observation": False}, "learning_starts": 10}}
    argv = ["--env", "Ant-v5", "--algos", "td3", "--seeds", "1", "--budget", "20", "--eval-freq", "20"]
    main([*argv, "--eval-episodes", "1", "--workers", "1", "--out", str(tmp_path), "--algo-kwargs", json.dumps(kwargs)])
    with open(tmp_path / "runs" / "td3_seed0.csv") as f:
        assert [int(r["timesteps"]) for r in csv.DictReader(f)] == [20]
    assert protocol.env_kwargs("td3", "Ant-v5", kwargs["td3"]) == {"include_cfrc_ext_in_observation": False}


def test_a_run_can_stop_at_its_first_evaluation_at_the_threshold(tmp_path):
    argv = ["--env", "Pendulum-v1", "--algos", "td3", "--seeds", "1", "--budget", "300", "--eval-freq", "100"]
    main([*argv, "--eval-episodes", "1", "--threshold=-1e9", "--stop-at-threshold", "--workers", "1", "--out", str(tmp_path)])
    with open(tmp_path / "runs" / "td3_seed0.csv") as f:
        assert [int(r["timesteps"]) for r in csv.DictReader(f)] == [100]


class Interrupted(Exception):
    pass


def interrupt_after(monkeypatch: pytest.MonkeyPatch, step: int) -> None:
    """Stop the next run right after its evaluation (and checkpoint) at ``step``, as a killed process would."""
    on_step = protocol.PeriodicEval._on_step

    def stop(self: protocol.PeriodicEval) -> bool:
        go_on = on_step(self)
        if self.num_timesteps >= step:
            raise Interrupted
        return go_on

    monkeypatch.setattr(protocol.PeriodicEval, "_on_step", stop)


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path) as f:
        return list(csv.DictReader(f))


TINY_DVPMC = {"learning_starts": 50, "population_size": 16, "n_elites": 4, "n_iterations": 1, "model_gradient_steps": 5}


@pytest.mark.parametrize(("row", "kwargs"), [("td3", {"learning_starts": 50}), ("dvpmc", TINY_DVPMC)])
def test_an_interrupted_resumable_run_goes_on_from_its_last_checkpoint(row, kwargs, tmp_path, monkeypatch):
    def config(command: str) -> protocol.RunConfig:
        return protocol.RunConfig(row, 0, "Pendulum-v1", 300, 100, 1, str(tmp_path), kwargs, command={"argv": [command]},
                                  resumable=True)  # fmt: skip

    folder = tmp_path / "runs"
    interrupt_after(monkeypatch, 200)
    with pytest.raises(Interrupted):
        protocol.run_one(config("first"))
    monkeypatch.undo()
    point = json.loads((folder / f"{row}_seed0_resume.json").read_text())
    assert point["timesteps"] == 200 and point["command"] == {"argv": ["first"]}
    # Only the last checkpoint is kept: the one at 100 was deleted when the one at 200 was complete.
    assert sorted(p.name for p in folder.glob(f"{row}_seed0_resume_*")) == [
        f"{row}_seed0_resume_200.zip",
        f"{row}_seed0_resume_200_buffer.pkl",
    ]
    before = read_csv(folder / f"{row}_seed0.csv.partial")
    assert [int(r["timesteps"]) for r in before] == [100, 200]
    assert float(before[1]["train_wall_s"]) == pytest.approx(point["train_wall_s"], rel=0.5)
    runs.append_row(str(folder / f"{row}_seed0.csv"), {**before[1], "timesteps": 250})  # written after the checkpoint
    (folder / f"{row}_seed0.claim").unlink()  # its process died

    loaded: dict[str, int] = {}
    load_point = protocol.resume.load_point

    def spy(*args: Any) -> Any:
        model = load_point(*args)
        loaded.update(timesteps=model.num_timesteps, stored=model.replay_buffer.size())
        return model

    monkeypatch.setattr(protocol.resume, "load_point", spy)
    assert protocol.run_one(config("second")) == (str(folder / f"{row}_seed0.csv"), True)
    # The agent's counters and all its replay buffer held: SB3 stores a step's transition after the
    # step's callbacks, so the checkpoint at step 200 holds the 199 before it.
    assert loaded == {"timesteps": 200, "stored": 199}
    after = read_csv(folder / f"{row}_seed0.csv")
    assert after[:2] == before and [int(r["timesteps"]) for r in after] == [100, 200, 300]
    assert float(after[2]["train_wall_s"]) > float(after[1]["train_wall_s"])  # the clock carries on
    info = json.loads((folder / f"{row}_seed0.json").read_text())
    assert info["command"] == {"argv": ["first"]}
    assert info["resumed"] == [{"timesteps": 200, "command": {"argv": ["second"]}}]
    # The settings of the start, kept by the checkpoint: the row's --algo-kwargs among them.
    assert point["hyperparams"] == info["hyperparams"] and info["hyperparams"].items() >= kwargs.items()
    assert not list(folder.glob("*_resume*"))  # the run is complete: its checkpoint is gone


def test_a_checkpoint_is_resumed_only_with_the_settings_it_was_made_with(tmp_path, monkeypatch):
    cfg = protocol.RunConfig("td3", 0, "Pendulum-v1", 300, 100, 1, str(tmp_path), {"learning_starts": 50}, resumable=True)
    interrupt_after(monkeypatch, 100)
    with pytest.raises(Interrupted):
        protocol.run_one(cfg)
    (tmp_path / "runs" / "td3_seed0.claim").unlink()
    other = protocol.RunConfig("td3", 0, "Pendulum-v1", 400, 100, 1, str(tmp_path), {"learning_starts": 50})
    with pytest.raises(ValueError, match="other settings \\(budget: 300 there, 400 here\\)"):
        protocol.run_one(other)
    argv = ["--env", "Pendulum-v1", "--algos", "td3", "--seeds", "1", "--budget", "400", "--eval-freq", "100"]
    with pytest.raises(SystemExit, match="budget: 300 there, 400 here"):  # the command stops before any run trains
        main([*argv, "--eval-episodes", "1", "--workers", "1", "--out", str(tmp_path)])
    assert (tmp_path / "runs" / "td3_seed0_resume_100.zip").exists()  # nothing is lost
    assert [int(r["timesteps"]) for r in read_csv(tmp_path / "runs" / "td3_seed0.csv.partial")] == [100]


def test_latency_only_times_each_row(tmp_path):
    table = protocol.measure_latency("Pendulum-v1", ["td3"], str(tmp_path), {}, warmup_steps=50)
    row = table_rows(table)["td3"]
    assert float(row["ms per predict call, 8 envs"]) > 0 and row["matmul time / planning time, 8 envs"] == "-"
    assert (tmp_path / "latency.md").read_text().strip() == table


def test_acting_settings_change_through_set_acting_and_come_back():
    class Model:
        lookahead, sampler = True, "policy"
        calls: list[dict[str, Any]] = []

        def set_acting(self, **settings: Any) -> None:
            self.calls.append(settings)

        def acting_settings(self) -> dict[str, Any]:
            return {"lookahead": self.lookahead, "sampler": self.sampler}

    model = Model()
    with protocol.acting(model, {"lookahead": False, "sampler": "uniform"}):
        assert model.calls == [{"lookahead": False, "sampler": "uniform"}]
    assert model.calls[-1] == {"lookahead": True, "sampler": "policy"}
    with protocol.acting(model, {}):
        pass
    assert len(model.calls) == 2  # no settings: no call


def test_mpcmfrl_run_evaluates_every_ablation_on_one_training_run(tmp_path):
    from sb3_dvpmc import MPCMFRL

    tiny = {"n_steps": 64, "batch_size": 32, "n_critic_updates": 2, "n_samples": 8, "n_elites": 2, "horizon": 2}
    cfg = protocol.RunConfig("mpcmfrl", 0, "Reacher-v5", 256, 128, 1, str(tmp_path), {**tiny, "model_gradient_steps": 5}, True)
    protocol.run_one(cfg)
    for name, _, _ in protocol.VARIANTS["mpcmfrl"]:
        with open(tmp_path / "runs" / f"{name}_seed0.csv") as f:
            written = list(csv.DictReader(f))
        assert [int(r["timesteps"]) for r in written] == [128, 256] and {r["algo"] for r in written} == {name}
    loaded = MPCMFRL.load(tmp_path / "runs" / "mpcmfrl_seed0_256.zip")  # the ablation rows come from this agent
    assert loaded.num_timesteps == 256 and loaded.lookahead
    assert (tmp_path / "runs" / "mpcmfrl_seed0_256_vecnormalize.pkl").exists()  # mpcmfrl.yml: normalize
    assert "return at 256, IQM [95% CI]" in summarize(str(tmp_path), None, ["mpcmfrl"], checkpoints=[256])


def test_the_processor_details_are_the_first_processors_of_cpuinfo(tmp_path: Path) -> None:
    # A virtual machine may name very different processors just "AMD EPYC": its family and model tell them apart.
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(
        "processor\t: 0\nmodel name\t: AMD EPYC\ncpu family\t: 23\nmodel\t\t: 1\ncpu MHz\t\t: 1996.248\n\n"
        "processor\t: 1\nmodel name\t: other\ncpu family\t: 25\nmodel\t\t: 17\n\n"
    )
    fields = _cpuinfo(str(cpuinfo))
    first = (fields["model name"], fields["cpu family"], fields["model"], fields["cpu MHz"])
    assert first == ("AMD EPYC", "23", "1", "1996.248")
    assert _cpuinfo(str(tmp_path / "missing")) == {}
