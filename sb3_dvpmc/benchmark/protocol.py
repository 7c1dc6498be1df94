"""
The benchmark protocol: building each algorithm from its ``hyperparams/<algo>.yml`` entry, training
one (algorithm, seed) with periodic deterministic evaluations, and timing its actions.
"""

import dataclasses
import inspect
import os
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cache, partial
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_dvpmc import zoo
from sb3_dvpmc.benchmark import resume, runs

#: Benchmark algorithms and their Zoo algorithm; the settings of each are ``hyperparams/<name>.yml``.
ALGOS = {"dvpmc": "dvpmc", "sac": "sac", "td3": "td3", "mpcmfrl": "mpcmfrl", "mpcmfrl_ppo": "mpcmfrl"}
#: Rows evaluated on each run: (row name, acting settings for ``model.set_acting``, deterministic).
#: The MPCMFRL ablations only change how the trained agent acts (Hong, Pajarinen & Peters 2019, Sec. 4.5-4.7), so one
#: training run gives MPC-MFRL, MF(D), MF(S), Z = U and greedy selection side by side.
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
#: Algorithms that act by planning through a model (their matmul fraction is reported).
PLANNED = ("dvpmc", "mpcmfrl", "mpcmfrl_ppo")
#: Algorithms whose runs can keep a resume checkpoint (``--resumable``): SB3's off-policy
#: algorithms, whose replay buffer SB3 saves and loads (:mod:`sb3_dvpmc.benchmark.resume`).
RESUMABLE = ("dvpmc", "sac", "td3")


def base_algo(row: str) -> str:
    """The algorithm of a row name: ``"<algo>-<label>"`` (e.g. ``dvpmc-mppi-ensemble``) is ``<algo>``
    with the ``--algo-kwargs`` given for the full name, so several settings of one algorithm can run
    side by side in one benchmark folder.

    :param row: The row name.
    :raises ValueError: For an unknown algorithm.
    """
    name = row.split("-", 1)[0]
    if name not in ALGOS:
        raise ValueError(f"Unknown algo {row!r}; supported: {sorted(ALGOS)}, optionally followed by '-<label>'")
    return name


def variants(row: str) -> list[tuple[str, dict[str, Any], bool]]:
    """The rows one training run of ``row`` is evaluated as (see :data:`VARIANTS`); the first is ``row`` itself.

    :param row: The row name.
    """
    return VARIANTS.get(row, [(row, {}, True)])


@cache
def is_goal_env(env_id: str) -> bool:
    """Whether ``env_id`` is goal-based (Dict observations with a ``desired_goal``); judged by success rate.

    :param env_id: Gymnasium id (gymnasium-robotics' envs are registered first).
    """
    import gymnasium as gym

    zoo.register()
    env = gym.make(env_id)
    space = env.observation_space
    env.close()
    return isinstance(space, gym.spaces.Dict) and "desired_goal" in space.spaces


def hyperparams(row: str, env_id: str, overrides: dict[str, Any]) -> tuple[str, dict[str, Any], str]:
    """The settings of a row: its algorithm's ``hyperparams/<algo>.yml`` entry for ``env_id`` (or the
    file's ``default`` entry, as in the Zoo; without either, the algorithm's defaults), updated by
    ``overrides``, checked for keys the algorithm does not accept.

    :param row: The row name.
    :param env_id: Gymnasium id.
    :param overrides: The row's ``--algo-kwargs``.
    :return: The Zoo algorithm, the hyperparameters (Zoo format) and the file.
    :raises ValueError: Naming an unknown algorithm or key.
    """
    name = base_algo(row)
    config = str(zoo.HYPERPARAMS_DIR / f"{name}.yml")
    entry = zoo.find_entry(zoo.HYPERPARAMS_DIR / f"{name}.yml", env_id)
    if entry is None:
        entry = {"policy": "MultiInputPolicy" if is_goal_env(env_id) else "MlpPolicy"}
    settings = {**entry, **overrides}
    zoo.register()
    zoo.check_hyperparams_keys(ALGOS[name], env_id, settings, config, set(overrides), custom_flag="--algo-kwargs")
    if ALGOS[name] == "dvpmc":
        _check_dvpmc_settings(row, env_id, settings, config, overrides)
    return ALGOS[name], settings, config


def _check_dvpmc_settings(row: str, env_id: str, settings: dict[str, Any], config: str, overrides: dict[str, Any]) -> None:
    # An entry's settings may hold only with the rest of the entry: its planner_kwargs belong to its
    # planner (HalfCheetah-v5 sets the CEM's init_std, which MPPI does not have), and its
    # model_loss_steps > 1 to the deterministic model (HalfCheetah-v5, Walker2d-v5). A row that
    # switches the planner or the model must learn so before any run trains.
    from sb3_dvpmc.dvpmc.dvpmc import ACTING_KEYS, DVPMC, check_model_loss_settings, dvpmc_planner_settings

    defaults = inspect.signature(DVPMC).parameters
    value = {key: settings.get(key, param.default) for key, param in defaults.items()}

    def check(run: Callable[[], object], switched: str, follower: str, fix: str) -> None:
        try:
            run()
        except ValueError as error:
            hint = ""
            if switched in overrides and follower not in overrides:
                hint = f" (from the entry); a row that sets {switched!r} gives {fix} too"
            raise ValueError(f"{row!r} on {env_id}, settings of {config} with --algo-kwargs: {error}{hint}") from error

    acting = {key: value[key] for key in ACTING_KEYS}
    # A "dict(...)" string of planner_kwargs is evaluated when the Zoo builds the model, which checks it then.
    if acting["planner_kwargs"] is None or isinstance(acting["planner_kwargs"], dict):
        fix = f"the planner_kwargs of {acting['planner']!r}"
        check(lambda: dvpmc_planner_settings(acting), "planner", "planner_kwargs", fix)
    steps, decay, dynamics = value["model_loss_steps"], value["model_loss_decay"], value["dynamics_model"]
    fix = "model_loss_steps=1"
    check(lambda: check_model_loss_settings(steps, decay, dynamics), "dynamics_model", "model_loss_steps", fix)


def env_kwargs(row: str, env_id: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """The ``env_kwargs`` of a row's entry (as the Zoo reads them, e.g. Ant-v5's observation set),
    so that evaluation and timing envs are the env the row trains on.

    :param row: The row name.
    :param env_id: Gymnasium id.
    :param overrides: The row's ``--algo-kwargs``.
    """
    return dict(hyperparams(row, env_id, overrides)[1].get("env_kwargs") or {})


def make_algo(row: str, env_id: str, seed: int, overrides: dict[str, Any]) -> tuple[Any, list[BaseCallback]]:
    """Build a row's algorithm on its training envs from :func:`hyperparams`, as the Zoo builds it.

    :param row: The row name.
    :param env_id: Gymnasium id.
    :param seed: Seed of the algorithm and its envs.
    :param overrides: The row's ``--algo-kwargs``.
    :return: The model and the callbacks its entry asks for.
    """
    algo, settings, config = hyperparams(row, env_id, overrides)
    return zoo.build_model(algo, env_id, settings, seed, config, set(overrides))


def evaluate(model: Any, eval_env: Any, n_episodes: int, deterministic: bool = True) -> tuple[list[float], float]:
    """Episode returns, and the fraction of episodes whose final info has ``is_success`` (NaN if none reports it).

    :param model: The model to evaluate.
    :param eval_env: A VecEnv of ``n_episodes`` envs (a frozen ``VecNormalize`` where the model trains on one).
    :param n_episodes: Number of episodes.
    :param deterministic: Deterministic actions (``False`` only for rows that sample on purpose, MF(S)).
    """
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import sync_envs_normalization

    if model.get_vec_normalize_env() is not None:
        sync_envs_normalization(model.get_env(), eval_env)
    successes: list[float] = []

    def on_step(locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        if locals_["done"] and "is_success" in locals_["info"]:
            successes.append(float(locals_["info"]["is_success"]))

    returns, _ = evaluate_policy(
        model, eval_env, n_episodes, deterministic=deterministic, return_episode_rewards=True, callback=on_step
    )
    assert isinstance(returns, list)
    return [float(r) for r in returns], float(np.mean(successes)) if successes else float("nan")


@contextmanager
def acting(model: Any, settings: dict[str, Any]) -> Iterator[None]:
    """Act with ``settings`` (``model.set_acting``, the one way to change how a trained model acts)
    inside the block, and with the previous settings again after it.

    :param model: A trained model.
    :param settings: Acting settings; empty: no change.
    """
    if not settings:  # SAC and TD3 rows have no acting settings
        yield
        return
    current = model.acting_settings()
    previous = {key: current[key] for key in settings if key in current}  # set_acting names unknown ones
    model.set_acting(**settings)
    try:
        yield
    finally:
        model.set_acting(**previous)


def timing(
    model: Any,
    row: str,
    env_id: str,
    matmul_batches: Sequence[int] = (8,),
    n_calls: int = 50,
    make_kwargs: dict[str, Any] | None = None,
) -> dict[str, float]:
    """Mean ms per ``predict(deterministic=True)`` call on 1 and 8 real observations and, for planners,
    the share of one call that its matrix products alone take (:func:`~sb3_dvpmc.common.profiling.planning_throughput`).

    :param model: A trained model.
    :param row: The row name.
    :param env_id: Gymnasium id of the observations.
    :param matmul_batches: The batch sizes whose matmul share is measured.
    :param n_calls: Timed calls per batch size (after one untimed call).
    :param make_kwargs: The env's ``env_kwargs`` (:func:`env_kwargs`).
    :return: ``act_ms_batch<n>`` and, for planners, ``matmul_fraction_batch<n>``.
    """
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_dvpmc.common.profiling import planning_throughput

    result = {}
    for n in (1, 8):
        env = make_vec_env(env_id, n_envs=n, seed=12345, env_kwargs=make_kwargs)
        predict = partial(model.predict, env.reset(), deterministic=True)
        env.close()
        predict()
        start = time.perf_counter()
        for _ in range(n_calls):
            predict()
        result[f"act_ms_batch{n}"] = 1000.0 * (time.perf_counter() - start) / n_calls
        if n in matmul_batches and base_algo(row) in PLANNED:
            result[f"matmul_fraction_batch{n}"] = planning_throughput(predict)["matmul_fraction"]
    return result


def measure_latency(
    env_id: str, rows: Sequence[str], out_dir: str, algo_kwargs: dict[str, Any], warmup_steps: int = 1000
) -> str:
    """Time each row's actions at 1 and 8 envs after ``warmup_steps`` of training (so the models are
    fitted), with one torch thread; meant for an otherwise idle machine. Writes ``latency.md``.

    :param env_id: Gymnasium id.
    :param rows: Row names.
    :param out_dir: The benchmark folder.
    :param algo_kwargs: ``--algo-kwargs`` by row name.
    :param warmup_steps: Training steps before timing.
    :return: The markdown table.
    """
    import torch as th

    th.set_num_threads(1)
    lines = [
        "| algo | ms per predict call, 1 env | ms per predict call, 8 envs | matmul time / planning time, 1 env "
        "| matmul time / planning time, 8 envs |",
        "|---|---|---|---|---|",
    ]
    for row in rows:
        model, _ = make_algo(row, env_id, 0, algo_kwargs.get(row, {}))
        model.learn(warmup_steps)
        t = timing(model, row, env_id, matmul_batches=(1, 8), make_kwargs=env_kwargs(row, env_id, algo_kwargs.get(row, {})))
        keys = ("act_ms_batch1", "act_ms_batch8", "matmul_fraction_batch1", "matmul_fraction_batch8")
        cells = [f"{t[key]:.2f}" if key in t else "-" for key in keys]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    with open(os.path.join(out_dir, "latency.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    return "\n".join(lines)


@dataclass
class RunConfig:
    """One benchmark run and the shared protocol.

    :param algo: Row name.
    :param seed: Seed of the algorithm and its training envs (evaluation envs: ``10000 + seed``).
    :param env_id: Gymnasium id.
    :param budget: Env steps to train.
    :param eval_freq: Env steps between evaluations.
    :param eval_episodes: Deterministic episodes per evaluation, run side by side.
    :param out_dir: The benchmark folder.
    :param algo_kwargs: The row's ``--algo-kwargs``.
    :param save_models: Save the agent (and its ``VecNormalize``) at every evaluation.
    :param stop_at: End the run at the first evaluation whose metric reaches this (``None``: the budget).
    :param save_dataset: Save the agent's stored transitions at the end (:func:`save_dataset`).
    :param command: The benchmark command that started the run (its arguments and the machine),
        kept in the run's ``.json`` so every run says how it was made, whichever command ran the others.
    :param resumable: Keep a resume checkpoint after every evaluation (:mod:`sb3_dvpmc.benchmark.resume`);
        rows of :data:`RESUMABLE` only. A run with a checkpoint resumes from it whether or not this is set.
    """

    algo: str
    seed: int
    env_id: str
    budget: int
    eval_freq: int
    eval_episodes: int
    out_dir: str
    algo_kwargs: dict[str, Any] = field(default_factory=dict)
    save_models: bool = False
    stop_at: float | None = None
    save_dataset: bool = False
    command: dict[str, Any] = field(default_factory=dict)
    resumable: bool = False

    def settings(self) -> dict[str, Any]:
        """The settings a resume checkpoint must share with the command that resumes it."""
        return {key: getattr(self, key) for key in resume.SAME_SETTINGS}


class PeriodicEval(BaseCallback):
    """Evaluates every row of a run every ``cfg.eval_freq`` env steps and appends the results to the run
    files, then saves a resume checkpoint if the run keeps them; training wall-clock excludes both.

    :param cfg: The run.
    :param eval_env: The evaluation VecEnv, one env per episode.
    :param resumed: The checkpoint the run resumes from (``None``: it starts at step 0); its training
        wall-clock carries on from the checkpoint's.
    :param built_with: The row's settings (Zoo format) the agent was built with, kept in its checkpoints.
    """

    def __init__(
        self,
        cfg: RunConfig,
        eval_env: Any,
        resumed: resume.ResumePoint | None = None,
        built_with: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.cfg, self.eval_env, self.resumed, self.built_with = cfg, eval_env, resumed, built_with
        self.goal = is_goal_env(cfg.env_id)
        self.next_eval = cfg.eval_freq if resumed is None else resumed.timesteps + cfg.eval_freq
        # Time not spent training (evaluations, checkpoints), and the clock that started at step 0.
        self.eval_time = 0.0
        self.start = time.perf_counter() - (0.0 if resumed is None else resumed.train_wall_s)

    def _on_step(self) -> bool:
        cfg = self.cfg
        if self.num_timesteps < self.next_eval:
            return True
        self.next_eval += cfg.eval_freq
        if cfg.save_models:  # checkpoints let other acting settings be evaluated on the same agents later
            runs.save_agent(self.model, agent_stem(cfg.out_dir, cfg.algo, cfg.seed, self.num_timesteps))
        first_metric = -float("inf")
        for i, (name, settings, deterministic) in enumerate(variants(cfg.algo)):
            t0 = time.perf_counter()
            with acting(self.model, settings):
                returns, success_rate = evaluate(self.model, self.eval_env, cfg.eval_episodes, deterministic)
            eval_wall = time.perf_counter() - t0
            self.eval_time += eval_wall
            row: dict[str, Any] = {
                "algo": name,
                "seed": cfg.seed,
                "timesteps": self.num_timesteps,
                "mean_return": float(np.mean(returns)),
                "std_return": float(np.std(returns)),
                "train_wall_s": time.perf_counter() - self.start - self.eval_time,
                "eval_wall_s": eval_wall,
            }
            if self.goal:
                row["success_rate"] = success_rate
            runs.append_row(runs.run_path(cfg.out_dir, name, cfg.seed), row)
            if i == 0:
                first_metric = success_rate if self.goal else row["mean_return"]
        # Steps to threshold are known once the run's own row reaches it; the rest would be spent on evaluations.
        go_on = cfg.stop_at is None or first_metric < cfg.stop_at
        if go_on and self.num_timesteps < cfg.budget and (cfg.resumable or self.resumed is not None):
            self._save_checkpoint()
        return go_on

    def _save_checkpoint(self) -> None:
        cfg, t0 = self.cfg, time.perf_counter()
        if self.resumed is None:
            point = resume.ResumePoint(0, 0.0, cfg.settings(), cfg.command, hyperparams=self.built_with)
        else:  # the run's own history goes on
            point = dataclasses.replace(self.resumed, resumes=list(self.resumed.resumes))
        point.timesteps, point.train_wall_s = self.num_timesteps, t0 - self.start - self.eval_time
        assert isinstance(self.model, OffPolicyAlgorithm), "resume checkpoints need a replay buffer"
        resume.save_point(self.model, cfg.out_dir, cfg.algo, cfg.seed, point)
        self.eval_time += time.perf_counter() - t0


def run_one(cfg: RunConfig) -> tuple[str, bool]:
    """Train one (row, seed) with periodic evaluations, unless it is finished or claimed by another process.

    :param cfg: The run.
    :return: The path of its (first) run file, and whether this call trained it.
    """
    import torch as th

    th.set_num_threads(1)
    paths = [runs.run_path(cfg.out_dir, name, cfg.seed) for name, _, _ in variants(cfg.algo)]
    claim_path = runs.run_path(cfg.out_dir, cfg.algo, cfg.seed, ".claim")
    if os.path.exists(paths[0]) or not runs.claim(claim_path):
        return paths[0], False  # finished already, or being run by another benchmark process on the same folder
    if os.path.exists(paths[0]):  # it finished while this process was claiming it
        os.remove(claim_path)
        return paths[0], False
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    model, callbacks = make_algo(cfg.algo, cfg.env_id, cfg.seed, cfg.algo_kwargs)
    # Kept in the run's .json and checkpoints, so a run file says what it ran with after its entry changes.
    built_with = hyperparams(cfg.algo, cfg.env_id, cfg.algo_kwargs)[1]
    if cfg.save_dataset:
        check_dataset_fits(model, cfg.budget)
    make_kwargs = env_kwargs(cfg.algo, cfg.env_id, cfg.algo_kwargs)
    eval_env = make_vec_env(cfg.env_id, n_envs=cfg.eval_episodes, seed=10_000 + cfg.seed, env_kwargs=make_kwargs)
    if model.get_vec_normalize_env() is not None:  # true returns, with the training env's observation statistics
        eval_env = VecNormalize(eval_env, training=False, norm_reward=False)
    point = resume.read_point(cfg.out_dir, cfg.algo, cfg.seed)
    if point is None:
        for path in paths:  # an interrupted run without a checkpoint restarts from scratch
            if os.path.exists(path + ".partial"):
                os.remove(path + ".partial")
    else:  # it goes on from its last checkpoint, with the evaluations up to it
        resume.check_settings(point, cfg.settings(), resume.pointer_path(cfg.out_dir, cfg.algo, cfg.seed))
        for path in paths:
            runs.truncate_partial(path, point.timesteps)
        model = resume.load_point(model, point, cfg.out_dir, cfg.seed)
        point.resumes.append({"timesteps": point.timesteps, "command": cfg.command})
    done = 0 if point is None else point.timesteps
    callback = [*callbacks, PeriodicEval(cfg, eval_env, point, built_with)]
    model.learn(cfg.budget - done, callback=callback, reset_num_timesteps=point is None)
    if cfg.save_dataset:
        save_dataset(model, dataset_path(cfg.out_dir, cfg.algo, cfg.seed))
    info = {**timing(model, cfg.algo, cfg.env_id, make_kwargs=make_kwargs), "command": cfg.command, "hyperparams": built_with}
    if point is not None:  # the command and settings that started the run, and each command that resumed it
        info.update(command=point.command, resumed=point.resumes, hyperparams=point.hyperparams)
    runs.finish(paths, claim_path, info)
    resume.remove_point(cfg.out_dir, cfg.algo, cfg.seed)
    return paths[0], True


def agent_stem(out_dir: str, row: str, seed: int, step: int) -> str:
    """Where :class:`PeriodicEval` saves the agent of a run at ``step`` (``--save-models``), without
    ``.zip``; its ``VecNormalize`` statistics go to ``<stem>_vecnormalize.pkl``."""
    return runs.run_path(out_dir, row, seed, f"_{step}")


def check_saved_agent(out_dir: str, row: str, seed: int, step: int) -> str:
    """The :func:`agent_stem` of a saved agent.

    :raises ValueError: If it was not saved, naming the benchmark options that save it.
    """
    stem = agent_stem(out_dir, row, seed, step)
    if not os.path.exists(stem + ".zip"):
        raise ValueError(
            f"No saved agent {stem}.zip: run the benchmark for {row!r} with --save-models and an --eval-freq dividing {step}."
        )
    return stem


def load_saved_agent(out_dir: str, env_id: str, row: str, seed: int, step: int, episodes: int) -> tuple[Any, Any]:
    """The agent of ``row`` saved at ``step`` and the benchmark's evaluation env for it: ``episodes``
    envs seeded ``10000 + seed`` with the row's ``env_kwargs``, in the run's ``VecNormalize``
    statistics (frozen) where it trained on one.

    :param out_dir: The benchmark folder.
    :param env_id: Gymnasium id.
    :param row: The row that trained the agent (its algorithm loads it).
    :param seed: The run's seed.
    :param step: The env step it was saved at.
    :param episodes: Evaluation envs, one per episode.
    :raises ValueError: If the agent was not saved, or observes another space than the env.
    """
    import rl_zoo3.utils
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    stem = check_saved_agent(out_dir, row, seed, step)
    zoo.register()
    agent = rl_zoo3.utils.ALGOS[ALGOS[base_algo(row)]].load(stem + ".zip", device="cpu")
    eval_env: Any = make_vec_env(env_id, n_envs=episodes, seed=10_000 + seed, env_kwargs=env_kwargs(row, env_id, {}))
    if eval_env.observation_space != agent.observation_space:
        eval_env.close()
        raise ValueError(
            f"The agent {stem}.zip observes {agent.observation_space}, the evaluation env {eval_env.observation_space}: "
            f"give {env_id}'s env_kwargs in {row!r}'s hyperparams entry, where they are read from."
        )
    if os.path.exists(stem + "_vecnormalize.pkl"):
        eval_env = VecNormalize.load(stem + "_vecnormalize.pkl", eval_env)
        eval_env.training, eval_env.norm_reward = False, False  # true returns, the statistics frozen
    return agent, eval_env


def dataset_path(out_dir: str, row: str, seed: int) -> str:
    """Where :func:`run_one` saves a run's transitions (``runs/<row>_seed<k>_dataset.npz``, not in git)."""
    return runs.run_path(out_dir, row, seed, "_dataset.npz")


def check_dataset_fits(model: Any, budget: int) -> None:
    """
    Refuse, before training, a dataset that :func:`save_dataset` could not save in collection order.

    :param model: The model about to train.
    :param budget: Env steps it will train.
    :raises ValueError: For goal-based Dict buffers, and for buffers too small for ``budget`` (they wrap).
    """
    buffer = getattr(model, "replay_buffer", None)
    if buffer is None:
        raise ValueError(f"{type(model).__name__} stores no transitions (no replay_buffer) to save as a dataset.")
    if isinstance(buffer.observations, dict):
        raise ValueError("Saving a dataset supports Box observations only, not a goal-based Dict buffer.")
    capacity = buffer.buffer_size * buffer.n_envs
    if capacity < budget:
        raise ValueError(
            f"The replay buffer holds {capacity} transitions, fewer than the budget of {budget}: it would wrap and "
            "lose the first ones; raise buffer_size (dataset_size for MPCMFRL) to save the whole dataset."
        )


def save_dataset(model: Any, path: str) -> None:
    """
    Save the transitions in ``model.replay_buffer`` (DVPMC's and SAC's replay buffer, MPCMFRL's
    dataset D) in collection order, as raw env observations and rewards and actions scaled to
    [-1, 1] (:func:`~sb3_dvpmc.common.buffer_utils.buffer_transitions`, which also says the order):
    the first ``k`` rows are what the agent had collected after ``k`` env steps.

    :param model: A trained model with a ``replay_buffer``.
    :param path: The ``.npz`` file to write.
    """
    from sb3_dvpmc.common.buffer_utils import buffer_transitions

    data = buffer_transitions(model.replay_buffer)
    # Without the successor indices: they would not survive the subsets and mixtures the data-source study makes.
    np.savez_compressed(path, **{key: value for key, value in data.items() if key != "next_index"})  # type: ignore[arg-type]
