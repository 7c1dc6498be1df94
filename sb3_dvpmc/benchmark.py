"""Benchmark DVPMC against SB3's SAC and TD3 on one env: same seeds, budget and evaluation protocol.

Example::

    python -m sb3_dvpmc.benchmark --env InvertedPendulum-v5 --algos dvpmc sac td3 --seeds 5 \
        --budget 6000 --threshold 1000 --out benchmarks/InvertedPendulum-v5

Goal-based envs (Dict observations with a ``desired_goal``, e.g. gymnasium-robotics' FetchReach-v4)
are detected: every algorithm gets SB3's ``HerReplayBuffer`` (future strategy, 4 goals), SAC gets
RL Zoo's FetchReach settings on every goal env (FetchPush-v4 too: see :data:`GOAL_ALGO_DEFAULTS`),
and the metric is the success rate (``info["is_success"]`` at the end of each evaluation episode),
so ``--threshold`` is a success rate there (e.g. 0.95)::

    python -m sb3_dvpmc.benchmark --env FetchReach-v4 --algos dvpmc sac --seeds 5 --budget 4000 \
        --eval-episodes 20 --threshold 0.95 --workers 1

Every run (algo, seed) is a separate process with one torch thread; several benchmark commands may
share one output folder (each run is claimed by one process), so workers can be added while it runs.
Every ``--eval-freq`` env steps the agent is evaluated on ``--eval-episodes`` deterministic episodes,
run side by side in a VecEnv (one episode per env). Each evaluation is appended to
``<out>/runs/<algo>_seed<k>.csv.partial`` as soon as it is done; the file loses its ``.partial``
suffix when the run is complete, so an interrupted benchmark resumes with the runs it has not
finished. Training wall-clock excludes evaluation time. The summary (``summary.csv``,
``summary.md``) and the learning-curve plot (``learning_curve.png``) are rebuilt from all run files.
"""

import argparse
import csv
import json
import os
import platform
import statistics
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

RUN_FIELDS = ["algo", "seed", "timesteps", "mean_return", "std_return", "train_wall_s", "eval_wall_s"]
GOAL_RUN_FIELDS = [*RUN_FIELDS, "success_rate"]
SUMMARY_FIELDS = [
    "algo",
    "seed",
    "steps_to_threshold",
    "train_wall_to_threshold_s",
    "final_return",
    "train_wall_s",
    "act_ms_batch1",
    "act_ms_batch8",
    "matmul_fraction_batch8",
    "final_success_rate",
]

#: HER settings of every algorithm on goal-based envs (RL Zoo's for FetchReach).
HER_KWARGS: dict[str, Any] = {"n_sampled_goal": 4, "goal_selection_strategy": "future"}
#: RL Zoo's SAC + HER hyperparameters for FetchReach (rl_zoo3 hyperparams/sac.yml, ``FetchReach-v1``),
#: with observation normalisation: ``normalize`` holds ``VecNormalize`` keyword arguments (the Zoo's
#: ``normalize: True`` would normalise rewards too; with them SAC stayed near 0 success in 4k steps).
#: They serve FetchPush-v4 as well: the Zoo has no SAC entry for it, and its TQC entry (net_arch
#: [512, 512, 512], batch_size 2048) took 0.6 s per gradient step on one CPU thread here (200k steps:
#: about 33 hours), against 7.5 ms with these settings.
GOAL_ALGO_DEFAULTS: dict[str, dict[str, Any]] = {
    "sac": {
        "buffer_size": 1_000_000,
        "ent_coef": "auto",
        "batch_size": 256,
        "gamma": 0.95,
        "learning_rate": 1e-3,
        "learning_starts": 1000,
        "policy_kwargs": {"net_arch": [64, 64]},
        "normalize": {"norm_obs": True, "norm_reward": False},
    },
    "td3": {},
    "dvpmc": {},
}


@dataclass
class RunConfig:
    """One benchmark run: algorithm, seed and the shared protocol."""

    algo: str
    seed: int
    env_id: str
    budget: int
    eval_freq: int
    eval_episodes: int
    out_dir: str
    algo_kwargs: dict[str, Any]
    save_models: bool = False
    #: Stop the run at the first evaluation whose metric reaches this value (``None``: run the budget).
    stop_at: float | None = None


# RL Zoo's MuJoCo hyperparameters of the base learners (rl_zoo3/hyperparams/trpo.yml and ppo.yml):
# normalised observations and rewards, and for TRPO 2 envs, n_steps 1024, batch 128, 20 critic updates.
ZOO_TRPO_MUJOCO: dict[str, Any] = dict(
    n_steps=1024,
    batch_size=128,
    gamma=0.99,
    gae_lambda=0.95,
    sub_sampling_factor=1,
    cg_max_steps=25,
    cg_damping=0.1,
    n_critic_updates=20,
    learning_rate=1e-3,
)
ZOO_TRPO_ENV: dict[str, dict[str, Any]] = {"HalfCheetah-v5": dict(target_kl=0.04), "Swimmer-v5": dict(gamma=0.9999)}
ZOO_PPO_ENV: dict[str, dict[str, Any]] = {
    "Swimmer-v5": dict(gamma=0.9999, n_steps=1024, batch_size=256, learning_rate=6e-4, gae_lambda=0.98)
}
N_ENVS = {"mpcmfrl": 2, "mpcmfrl_ppo": 1}
NORMALIZED = ("mpcmfrl", "mpcmfrl_ppo")

#: Rows evaluated on each run: (row name, acting settings applied before the evaluation, deterministic).
#: The MPCMFRL ablations only change how the trained agent acts (Sec. 4.5-4.7), so one training run
#: gives MPC-MFRL, MF(S), MF(D), Z = U and greedy selection side by side.
VARIANTS: dict[str, list[tuple[str, dict[str, Any], bool]]] = {
    "mpcmfrl": [
        ("mpcmfrl", dict(lookahead=True), True),
        ("mf_d", dict(lookahead=False), True),
        ("mf_s", dict(lookahead=False), False),
        ("mpcmfrl_uniform", dict(lookahead=True, sampler="uniform"), True),
        ("mpcmfrl_greedy", dict(lookahead=True, selection="greedy"), True),
    ],
    "mpcmfrl_ppo": [("mpcmfrl_ppo", dict(lookahead=True), True), ("ppo_d", dict(lookahead=False), True)],
}
ALGOS = ("dvpmc", "sac", "td3", "mpcmfrl", "mpcmfrl_ppo")


def base_algo(algo: str) -> str:
    """
    The algorithm of a row name: ``"<algo>-<label>"`` (e.g. ``dvpmc-mppi-ensemble``) is ``<algo>`` with
    the ``--algo-kwargs`` given for the full name, so several settings of one algorithm can run side
    by side in one benchmark folder.
    """
    name = algo.split("-", 1)[0]
    if name not in ALGOS:
        raise ValueError(f"Unknown algo={algo!r}; supported: {sorted(ALGOS)}, optionally followed by '-<label>'")
    return name


def is_goal_env(env_id: str) -> bool:
    """Whether ``env_id`` is goal-based (Dict observations with a ``desired_goal``); registers gymnasium-robotics."""
    import gymnasium as gym

    try:
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    except ImportError:
        pass
    env = gym.make(env_id)
    space = env.observation_space
    env.close()
    return isinstance(space, gym.spaces.Dict) and "desired_goal" in space.spaces


def make_algo(algo: str, env_id: str | Any, seed: int, algo_kwargs: dict[str, Any]) -> Any:
    """
    Build an algorithm with its defaults (SB3 defaults for SAC and TD3, RL Zoo's MuJoCo settings
    for the base learners of MPCMFRL) plus ``algo_kwargs``.
    """
    from stable_baselines3 import SAC, TD3

    from sb3_dvpmc import DVPMC, MPCMFRL

    algo = base_algo(algo)
    if algo == "mpcmfrl":
        kwargs = {**ZOO_TRPO_MUJOCO, **ZOO_TRPO_ENV.get(str(env_id), {}), **algo_kwargs}
        return MPCMFRL("MlpPolicy", env_id, base_algo="trpo", seed=seed, verbose=0, **kwargs)
    if algo == "mpcmfrl_ppo":
        kwargs = {**ZOO_PPO_ENV.get(str(env_id), {}), **algo_kwargs}
        return MPCMFRL("MlpPolicy", env_id, base_algo="ppo", seed=seed, verbose=0, **kwargs)
    classes = {"dvpmc": DVPMC, "sac": SAC, "td3": TD3}
    if isinstance(env_id, str) and is_goal_env(env_id):
        return make_goal_algo(classes[algo], algo, env_id, seed, algo_kwargs)
    return classes[algo]("MlpPolicy", env_id, seed=seed, verbose=0, **algo_kwargs)


def make_train_env(algo: str, env_id: str, seed: int) -> Any:
    """The training env: the env id itself, or RL Zoo's VecNormalize setup for the MPCMFRL learners."""
    algo = base_algo(algo)
    if algo not in NORMALIZED:
        return env_id
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    gamma = {**ZOO_TRPO_ENV, **ZOO_PPO_ENV}.get(env_id, {}).get("gamma", 0.99)
    return VecNormalize(make_vec_env(env_id, n_envs=N_ENVS[algo], seed=seed), gamma=gamma)


def make_goal_algo(algo_class: type, algo: str, env_id: str, seed: int, algo_kwargs: dict[str, Any]) -> Any:
    """
    An algorithm with ``HerReplayBuffer`` on a goal-based env: :data:`GOAL_ALGO_DEFAULTS` updated by
    ``algo_kwargs``; the key ``normalize`` (``True`` or ``VecNormalize`` keyword arguments) wraps the
    training env in ``VecNormalize``.
    """
    from stable_baselines3 import HerReplayBuffer
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    kwargs = {**GOAL_ALGO_DEFAULTS[algo], **algo_kwargs}
    normalize = kwargs.pop("normalize", False)
    env = make_vec_env(env_id, n_envs=1, seed=seed)
    if normalize:
        env = VecNormalize(env, gamma=kwargs.get("gamma", 0.99), **(normalize if isinstance(normalize, dict) else {}))
    kwargs.setdefault("replay_buffer_class", HerReplayBuffer)
    kwargs.setdefault("replay_buffer_kwargs", dict(HER_KWARGS))
    return algo_class("MultiInputPolicy", env, seed=seed, verbose=0, **kwargs)


def make_eval_env(env_id: str, n_envs: int, seed: int, model: Any) -> Any:
    """Evaluation VecEnv; a ``VecNormalize`` (frozen, raw rewards) when the model trains on one."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    eval_env = make_vec_env(env_id, n_envs=n_envs, seed=seed)
    if model.get_vec_normalize_env() is not None:
        eval_env = VecNormalize(eval_env, training=False, norm_reward=False)
    return eval_env


def evaluate_success(model: Any, eval_env: Any, n_episodes: int) -> tuple[list[float], float]:
    """Deterministic episode returns and the fraction of episodes whose final info has ``is_success``."""
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import sync_envs_normalization

    if model.get_vec_normalize_env() is not None:
        sync_envs_normalization(model.get_env(), eval_env)
    successes: list[float] = []

    def on_step(locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        if locals_["done"]:
            successes.append(float(locals_["info"].get("is_success", 0.0)))

    returns, _ = evaluate_policy(
        model, eval_env, n_eval_episodes=n_episodes, deterministic=True, return_episode_rewards=True, callback=on_step
    )
    assert isinstance(returns, list)
    return [float(r) for r in returns], float(np.mean(successes)) if successes else float("nan")


def _real_obs(env_id: str, n_envs: int) -> Any:
    from stable_baselines3.common.env_util import make_vec_env

    env = make_vec_env(env_id, n_envs=n_envs, seed=12345)
    obs = env.reset()
    env.close()
    return obs


def action_latency_ms(model: Any, env_id: str, n_envs: int, n_calls: int = 50) -> float:
    """Mean milliseconds per ``predict(deterministic=True)`` call on a batch of ``n_envs`` real observations."""
    obs = _real_obs(env_id, n_envs)
    model.predict(obs, deterministic=True)
    start = time.perf_counter()
    for _ in range(n_calls):
        model.predict(obs, deterministic=True)
    return 1000.0 * (time.perf_counter() - start) / n_calls


def matmul_fraction(model: Any, env_id: str, n_envs: int) -> float:
    """
    Time of the matrix products of one ``predict`` call (replayed alone) over the time of the call,
    for ``n_envs`` real observations (see :func:`sb3_dvpmc.common.profiling.planning_throughput`).
    """
    from sb3_dvpmc.common.profiling import planning_throughput

    obs = _real_obs(env_id, n_envs)
    return planning_throughput(lambda: model.predict(obs, deterministic=True))["matmul_fraction"]


def planned(algo: str) -> bool:
    """Whether the algorithm acts by planning through a model (the matmul fraction is reported for these)."""
    return base_algo(algo) in ("dvpmc", "mpcmfrl", "mpcmfrl_ppo")


def measure_latency(
    env_id: str, algos: Sequence[str], out_dir: str, warmup_steps: int = 1000, algo_kwargs: dict[str, Any] | None = None
) -> str:
    """
    Milliseconds per action of each algorithm at 1 and 8 envs, after ``warmup_steps`` of training
    (so DVPMC plans with fitted models), with one torch thread, and for the planners the fraction of
    the planning time that its matrix products alone take (the speed limit of the same shapes).
    Meant for an otherwise idle machine.
    """
    import torch as th

    th.set_num_threads(1)
    lines = [
        "| algo | ms per predict call, 1 env | ms per predict call, 8 envs | matmul time / planning time, 1 env "
        "| matmul time / planning time, 8 envs |",
        "|---|---|---|---|---|",
    ]
    for algo in algos:
        model = make_algo(algo, make_train_env(algo, env_id, 0), 0, (algo_kwargs or {}).get(algo, {}))
        model.learn(warmup_steps)
        fractions = [f"{matmul_fraction(model, env_id, n):.2f}" if planned(algo) else "-" for n in (1, 8)]
        lines.append(
            f"| {algo} | {action_latency_ms(model, env_id, 1):.2f} | {action_latency_ms(model, env_id, 8):.2f} "
            f"| {fractions[0]} | {fractions[1]} |"
        )
    table = "\n".join(lines)
    with open(os.path.join(out_dir, "latency.md"), "w") as f:
        f.write(table + "\n")
    return table


def run_one(cfg: RunConfig) -> str:
    """Train one (algo, seed), evaluating periodically; returns the path of its (first) run CSV."""
    import torch as th

    th.set_num_threads(1)
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import VecNormalize, sync_envs_normalization

    runs_dir = os.path.join(cfg.out_dir, "runs")
    os.makedirs(runs_dir, exist_ok=True)
    variants = VARIANTS.get(cfg.algo, [(cfg.algo, {}, True)])
    paths = {name: os.path.join(runs_dir, f"{name}_seed{cfg.seed}.csv") for name, _, _ in variants}
    path = paths[variants[0][0]]
    if os.path.exists(path) or not _claim(path + ".claim"):
        return path  # finished already, or being run by another benchmark process on the same folder
    model = make_algo(cfg.algo, make_train_env(cfg.algo, cfg.env_id, cfg.seed), cfg.seed, cfg.algo_kwargs)
    goal_env = is_goal_env(cfg.env_id)
    # Evaluated on true returns, with the training env's observation statistics where it has them.
    eval_env = make_eval_env(cfg.env_id, cfg.eval_episodes, 10_000 + cfg.seed, model)

    class PeriodicEval(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.next_eval = cfg.eval_freq
            self.eval_time = 0.0
            self.start = time.perf_counter()
            self.last_metric: dict[str, float] = {}

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next_eval:
                self.next_eval += cfg.eval_freq
                if isinstance(eval_env, VecNormalize):
                    sync_envs_normalization(self.training_env, eval_env)
                if cfg.save_models:
                    # Checkpoints let other acting settings be evaluated on the same agents later.
                    stem = os.path.join(runs_dir, f"{cfg.algo}_seed{cfg.seed}_{self.num_timesteps}")
                    self.model.save(stem + ".zip")
                    vec_normalize = self.model.get_vec_normalize_env()
                    if vec_normalize is not None:
                        vec_normalize.save(stem + "_vecnormalize.pkl")
                for name, settings, deterministic in variants:
                    saved = {key: getattr(self.model, key) for key in settings}
                    for key, value in settings.items():
                        setattr(self.model, key, value)
                    t0 = time.perf_counter()
                    returns: Any
                    if goal_env:
                        returns, success_rate = evaluate_success(self.model, eval_env, cfg.eval_episodes)
                    else:
                        returns, _ = evaluate_policy(
                            self.model,
                            eval_env,
                            n_eval_episodes=cfg.eval_episodes,
                            deterministic=deterministic,
                            return_episode_rewards=True,
                        )
                    eval_wall = time.perf_counter() - t0
                    for key, value in saved.items():
                        setattr(self.model, key, value)
                    self.eval_time += eval_wall
                    row = {
                        "algo": name,
                        "seed": cfg.seed,
                        "timesteps": self.num_timesteps,
                        "mean_return": float(np.mean(returns)),
                        "std_return": float(np.std(returns)),
                        "train_wall_s": time.perf_counter() - self.start - self.eval_time,
                        "eval_wall_s": eval_wall,
                    }
                    if goal_env:
                        row["success_rate"] = success_rate
                    self.last_metric[name] = success_rate if goal_env else float(np.mean(returns))
                    with open(paths[name] + ".partial", "a", newline="") as f:
                        writer = csv.DictWriter(f, fieldnames=GOAL_RUN_FIELDS if goal_env else RUN_FIELDS)
                        if f.tell() == 0:
                            writer.writeheader()
                        writer.writerow(row)
                # Steps to threshold are known once the first row reaches it; the rest would be spent on evaluations.
                first = variants[0][0]
                if cfg.stop_at is not None and self.last_metric.get(first, -np.inf) >= cfg.stop_at:
                    return False
            return True

    for name_path in paths.values():
        if os.path.exists(name_path + ".partial"):
            os.remove(name_path + ".partial")
    model.learn(cfg.budget, callback=PeriodicEval())
    timing = {f"act_ms_batch{n}": action_latency_ms(model, cfg.env_id, n) for n in (1, 8)}
    if planned(cfg.algo):
        timing["matmul_fraction_batch8"] = matmul_fraction(model, cfg.env_id, 8)
    with open(os.path.join(runs_dir, f"{variants[0][0]}_seed{cfg.seed}.json"), "w") as f:
        json.dump(timing, f)
    for name_path in paths.values():
        os.replace(name_path + ".partial", name_path)  # a run file exists only once the run is complete
    os.remove(path + ".claim")
    return path


def _claim(claim_path: str) -> bool:
    """Atomically claim a run, so several benchmark processes can share one output folder."""
    for _ in range(2):
        try:
            fd = os.open(claim_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            with open(claim_path) as f:
                owner = f.read().strip()
            try:
                os.kill(int(owner), 0)
                return False  # its owner is alive
            except (ValueError, ProcessLookupError):
                os.remove(claim_path)  # stale claim of a process that died: take the run over
                continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return True
    return False


def read_runs(out_dir: str, include_partial: bool = False) -> dict[tuple[str, int], list[dict[str, float]]]:
    """
    The evaluations of every run in ``out_dir``, keyed by (algo, seed).

    :param include_partial: Also read runs still in progress (``.csv.partial``), e.g. to report a
        benchmark that could not finish; a finished run is preferred over a partial one.
    """
    runs: dict[tuple[str, int], list[dict[str, float]]] = {}
    runs_dir = os.path.join(out_dir, "runs")
    if not os.path.isdir(runs_dir):
        return runs
    names = sorted(os.listdir(runs_dir))
    for name in names:
        partial = name.endswith(".csv.partial") and include_partial and name[: -len(".partial")] not in names
        if not (name.endswith(".csv") or partial):
            continue
        with open(os.path.join(runs_dir, name)) as f:
            rows = list(csv.DictReader(f))
        if rows:
            key = (rows[0]["algo"], int(rows[0]["seed"]))
            runs[key] = [{k: float(v) for k, v in row.items() if k != "algo"} for row in rows]
    return runs


def summarize_run(rows: list[dict[str, float]], threshold: float | None) -> dict[str, float]:
    """
    Steps and training wall-clock to the first evaluation at or above ``threshold`` (inf if never);
    the metric is the success rate for goal-based runs and the mean return otherwise.
    """
    metric = _metric(rows)
    steps, wall = float("inf"), float("inf")
    if threshold is not None:
        for row in rows:
            if row[metric] >= threshold:
                steps, wall = row["timesteps"], row["train_wall_s"]
                break
    summary = {
        "steps_to_threshold": steps,
        "train_wall_to_threshold_s": wall,
        "final_return": rows[-1]["mean_return"],
        "train_wall_s": rows[-1]["train_wall_s"],
    }
    if metric == "success_rate":
        summary["final_success_rate"] = rows[-1]["success_rate"]
    return summary


def _metric(rows: Sequence[dict[str, float]]) -> str:
    return "success_rate" if rows and "success_rate" in rows[0] else "mean_return"


def _median_range(values: Sequence[float], fmt: str = "{:.0f}") -> str:
    finite = [v for v in values if np.isfinite(v)]
    values = [v for v in values if not np.isnan(v)]  # NaN: not measured (e.g. latency of an ablation row)
    if not values:
        return "-"
    med = statistics.median(values)  # inf counts as 'not reached' and can be the median
    med_s = fmt.format(med) if np.isfinite(med) else "not reached"
    rng = f"{fmt.format(min(finite))}-{fmt.format(max(finite))}" if finite else "-"
    return f"{med_s} [{rng}]"


def return_at(rows: list[dict[str, float]], step: int, metric: str = "mean_return") -> float:
    """
    ``metric`` (the mean evaluation return by default) of the last evaluation at or before ``step``;
    NaN if there is none or the run has not got as far as ``step`` (a partial run does not count at
    later checkpoints).
    """
    if not rows or rows[-1]["timesteps"] < step:
        return float("nan")
    before = [row[metric] for row in rows if row["timesteps"] <= step]
    return before[-1] if before else float("nan")


def summarize(
    out_dir: str,
    threshold: float | None,
    algos: Sequence[str],
    checkpoints: Sequence[int] = (),
    include_partial: bool = False,
    ratio_to: str = "mf_d",
) -> str:
    """
    Write ``summary.csv`` and ``summary.md`` and return the markdown table.

    :param checkpoints: Env steps at which the table also reports the median return over seeds, the
        median success rate on goal-based envs (and its ratio to the median of the ``ratio_to`` row
        where present).
    :param ratio_to: Row the checkpoint returns are compared with (``mf_d``, the deterministic base
        policy of MPCMFRL, by default; ``sac`` for the DVPMC benchmarks).
    :param include_partial: Include runs still in progress (see :func:`read_runs`).
    """
    runs = read_runs(out_dir, include_partial)
    goal = any(_metric(run) == "success_rate" for run in runs.values())  # goal-based runs: success rates
    at, at_fmt = ("success_rate_at", "{:.2f}") if goal else ("return_at", "{:.1f}")
    rows = []
    for (algo, seed), run in sorted(runs.items()):
        summary: dict[str, Any] = {"algo": algo, "seed": seed, **summarize_run(run, threshold)}
        for step in checkpoints:
            summary[f"{at}_{step}"] = return_at(run, step, _metric(run))
        latency_path = os.path.join(out_dir, "runs", f"{algo}_seed{seed}.json")
        if os.path.exists(latency_path):
            with open(latency_path) as f:
                summary.update(json.load(f))
        rows.append(summary)
    with open(os.path.join(out_dir, "summary.csv"), "w", newline="") as f:
        fields = SUMMARY_FIELDS + [f"{at}_{step}" for step in checkpoints]
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)

    header = (
        "| algo | seeds | reached | steps to threshold, median [range] | train wall-clock to threshold (s) "
        + ("| final success rate, median [range] " if goal else "")
        + "| final return, median [range] | train wall-clock (s) | ms per predict call, 1 env | ms per predict call, 8 envs "
        "| matmul time / planning time, 8 envs |"
    )
    header += "".join(f" {at.replace('_', ' ')} {step:,}, median [range] (x {ratio_to}) |" for step in checkpoints)
    lines = [header, "|---" * (10 + int(goal) + len(checkpoints)) + "|"]
    rows_of = [name for algo in algos for name, _, _ in VARIANTS.get(algo, [(algo, {}, True)])]  # ablations after their run
    ordered = [a for a in rows_of if any(r["algo"] == a for r in rows)] + sorted({r["algo"] for r in rows} - set(rows_of))

    def median_at(algo: str, step: int) -> float:
        values = [r[f"{at}_{step}"] for r in rows if r["algo"] == algo and np.isfinite(r[f"{at}_{step}"])]
        return statistics.median(values) if values else float("nan")

    for algo in ordered:
        sub = [r for r in rows if r["algo"] == algo]
        reached = sum(np.isfinite(r["steps_to_threshold"]) for r in sub)
        line = (
            f"| {algo} | {len(sub)} | {reached}/{len(sub)} "
            f"| {_median_range([r['steps_to_threshold'] for r in sub])} "
            f"| {_median_range([r['train_wall_to_threshold_s'] for r in sub])} "
            + (f"| {_median_range([r.get('final_success_rate', float('nan')) for r in sub], '{:.2f}')} " if goal else "")
            + f"| {_median_range([r['final_return'] for r in sub], '{:.1f}')} "
            f"| {_median_range([r['train_wall_s'] for r in sub])} "
            f"| {_median_range([r.get('act_ms_batch1', float('nan')) for r in sub], '{:.2f}')} "
            f"| {_median_range([r.get('act_ms_batch8', float('nan')) for r in sub], '{:.2f}')} "
            f"| {_median_range([r.get('matmul_fraction_batch8', float('nan')) for r in sub], '{:.2f}')} |"
        )
        for step in checkpoints:
            ref = median_at(ratio_to, step)  # a ratio only to a positive reference (a success rate may be 0)
            ratio = median_at(algo, step) / ref if ref > 0 else float("nan")
            ratio_s = f" (x{ratio:.2f})" if np.isfinite(ratio) else ""
            line += f" {_median_range([r[f'{at}_{step}'] for r in sub], at_fmt)}{ratio_s} |"
        lines.append(line)
    table = "\n".join(lines)
    with open(os.path.join(out_dir, "summary.md"), "w") as f:
        f.write(table + "\n")
    return table


def plot(out_dir: str, env_id: str, threshold: float | None, algos: Sequence[str], include_partial: bool = False) -> str:
    """Learning curves: median over seeds with the min-max band, one line per algorithm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = read_runs(out_dir, include_partial)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    metric = _metric(next(iter(runs.values()), []))
    thin = False
    for algo in sorted({a for a, _ in runs}, key=lambda a: (a not in algos, a)):
        curves = [run for (a, _), run in runs.items() if a == algo]
        length = min(len(c) for c in curves)
        steps = np.array([row["timesteps"] for row in curves[0][:length]])
        values = np.array([[row[metric] for row in c[:length]] for c in curves])
        seeds = f"{len(curves)} seed" + ("s" if len(curves) != 1 else "")
        (line,) = ax.plot(steps, np.median(values, axis=0), label=f"{algo} (median of {seeds})")
        ax.fill_between(steps, values.min(axis=0), values.max(axis=0), alpha=0.2)
        for curve in curves:  # a seed that went further than the others (a partial run): its own thin line
            if len(curve) > length:
                further = curve[length - 1 :]
                ax.plot([r["timesteps"] for r in further], [r[metric] for r in further], color=line.get_color(), lw=0.8)
                thin = True
    if threshold is not None:
        ax.axhline(threshold, color="gray", linestyle="--", linewidth=1, label=f"threshold {threshold:g}")
    ax.set_xlabel("environment steps")
    success = metric == "success_rate"
    # Deterministic evaluations, except rows that sample the policy on purpose (MF(S)).
    ax.set_ylabel("success rate (deterministic evaluation)" if success else "mean evaluation return")
    title = f"{env_id}: median over seeds, band from min to max"
    ax.set_title(title + ("\n(thin lines: seeds that ran further than the others)" if thin else ""), fontsize=10)
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = os.path.join(out_dir, "learning_curve.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", required=True, help="Gymnasium env id, e.g. InvertedPendulum-v5")
    parser.add_argument("--algos", nargs="+", default=["dvpmc", "sac", "td3"], help=", ".join(ALGOS))
    parser.add_argument("--seeds", type=int, default=5, help="number of seeds, 0..n-1")
    parser.add_argument("--budget", type=int, default=10_000, help="env steps per run (same for all algos)")
    parser.add_argument("--eval-freq", type=int, default=500)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument(
        "--threshold", type=float, default=None, help="return that counts as solved (success rate on goal-based envs)"
    )
    parser.add_argument("--workers", type=int, default=2, help="parallel processes")
    parser.add_argument("--out", default=None, help="output folder (default benchmarks/<env>)")
    parser.add_argument(
        "--algo-kwargs", type=json.loads, default={}, help='JSON per algo, e.g. \'{"dvpmc": {"horizon": 15}}\''
    )
    parser.add_argument(
        "--checkpoints",
        type=int,
        nargs="*",
        default=[],
        help="env steps at which to report the median return (success rate on goal envs)",
    )
    parser.add_argument("--save-models", action="store_true", help="save the agent (and VecNormalize) at every evaluation")
    parser.add_argument(
        "--include-partial", action="store_true", help="also summarise runs still in progress (.csv.partial)"
    )
    parser.add_argument(
        "--stop-at-threshold",
        action="store_true",
        help="end each run at its first evaluation that reaches --threshold (saves the evaluations after it)",
    )
    parser.add_argument("--ratio-to", default="mf_d", help="row that checkpoint returns are compared with (e.g. sac)")
    parser.add_argument("--summarize-only", action="store_true", help="rebuild table and plot from existing runs")
    parser.add_argument("--latency-only", action="store_true", help="only time actions at 1 and 8 envs (idle machine)")
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.budget < 1 or args.eval_freq < 1 or args.eval_episodes < 1:
        parser.error("--seeds, --budget, --eval-freq and --eval-episodes must be >= 1")
    if args.stop_at_threshold and args.threshold is None:
        parser.error("--stop-at-threshold needs --threshold")
    unknown = {algo for algo in args.algos if algo.split("-", 1)[0] not in ALGOS}
    if unknown:
        parser.error(f"unknown algos {sorted(unknown)}; supported: {', '.join(ALGOS)}")

    out_dir = args.out or os.path.join("benchmarks", args.env)
    os.makedirs(out_dir, exist_ok=True)
    if args.latency_only:
        print(measure_latency(args.env, args.algos, out_dir, algo_kwargs=args.algo_kwargs))
        return
    if not args.summarize_only:
        done = read_runs(out_dir)
        configs = [
            RunConfig(
                algo,
                seed,
                args.env,
                args.budget,
                args.eval_freq,
                args.eval_episodes,
                out_dir,
                args.algo_kwargs.get(algo, {}),
                args.save_models,
                args.threshold if args.stop_at_threshold else None,
            )
            for seed in range(args.seeds)  # seed-major, so every algorithm has results early
            for algo in args.algos
            if (algo, seed) not in done
        ]
        with open(os.path.join(out_dir, "command.json"), "w") as f:
            json.dump(
                {
                    "argv": list(argv) if argv is not None else None,
                    "args": vars(args),
                    "machine": platform.platform(),
                    "processor": platform.processor(),
                    "cpu_count": os.cpu_count(),
                },
                f,
                indent=2,
            )
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            for path in pool.map(run_one, configs):
                print("finished", path, flush=True)
    print(summarize(out_dir, args.threshold, args.algos, args.checkpoints, args.include_partial, args.ratio_to))
    print("plot:", plot(out_dir, args.env, args.threshold, args.algos, args.include_partial))


if __name__ == "__main__":
    main()
