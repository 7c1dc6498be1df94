r"""Benchmark DVPMC, MPCMFRL, SAC and TD3 on one env with the same seeds, budget and evaluation protocol.

Example::

    python -m sb3_dvpmc.benchmark --env InvertedPendulum-v5 --algos dvpmc sac td3 --seeds 5 \
        --budget 6000 --threshold 1000 --out benchmarks/InvertedPendulum-v5

Each algorithm is built as the RL Zoo builds it from its entry for the env in ``hyperparams/<algo>.yml``
(the files of ``python -m sb3_dvpmc.train``; ``mpcmfrl_ppo`` is MPCMFRL over PPO), else from the
file's ``default`` entry, else with the algorithm's defaults. ``--algo-kwargs`` overrides single keys
and ``--budget`` replaces ``n_timesteps``. A row ``<algo>-<label>`` is ``<algo>`` with the
``--algo-kwargs`` of that full name, so several settings of one algorithm can share a folder. On
goal-based envs (Dict observations with a ``desired_goal``, e.g. FetchReach-v4) the metric, and so
``--threshold``, is the success rate (``info["is_success"]`` at the end of each evaluation episode).

Every run (algo, seed) is a process with one torch thread; several commands may share one output
folder (each run is claimed by one process). Every ``--eval-freq`` env steps the agent is evaluated on
``--eval-episodes`` deterministic episodes side by side; each evaluation is appended to
``<out>/runs/<algo>_seed<k>.csv.partial``, which loses its ``.partial`` suffix when the run is
complete, so an interrupted benchmark resumes with the runs it has not finished; those start again
from step 0, unless ``--resumable`` kept a checkpoint of their agent and replay buffer at every
evaluation (DVPMC, SAC and TD3 rows; :mod:`sb3_dvpmc.benchmark.resume`), from which they go on. Training wall-clock
excludes evaluation time. Each finished run's ``<algo>_seed<k>.json`` holds its action latency and
the command that ran it; ``command.json`` keeps the first command run on the folder. ``--first-seed``
adds seeds to a folder from another number than 0 (``--seeds 2 --first-seed 2``: seeds 2 and 3). ``summary.csv``,
``summary.md`` (median [range] and IQM [95% bootstrap CI] over seeds) and ``learning_curve.png`` are
rebuilt from all run files. ``--save-models`` keeps the
agent of every evaluation and ``--save-datasets`` each run's transitions, for later studies
(:mod:`sb3_dvpmc.benchmark.data_source`).
"""

import argparse
import importlib.metadata
import json
import os
import platform
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from sb3_dvpmc.benchmark.protocol import ALGOS, RESUMABLE, RunConfig, base_algo, hyperparams, measure_latency, run_one
from sb3_dvpmc.benchmark.report import plot, summarize
from sb3_dvpmc.benchmark.resume import check_settings, pointer_path, read_point
from sb3_dvpmc.benchmark.runs import read_runs


def _algo_kwargs(text: str) -> dict[str, dict[str, Any]]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as error:
        raise argparse.ArgumentTypeError(f"not valid JSON ({error}): {text!r}") from None
    if not isinstance(value, dict) or not all(isinstance(kwargs, dict) for kwargs in value.values()):
        raise argparse.ArgumentTypeError(f'must be a JSON object of objects, {{"<algo>": {{"<key>": value}}}}: {text!r}')
    return value


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parse and check the command line; bad input exits with a message that names it, before any training.

    :param argv: The arguments (``None``: ``sys.argv``).
    """
    parser = argparse.ArgumentParser(
        "python -m sb3_dvpmc.benchmark", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", required=True, help="Gymnasium env id, e.g. InvertedPendulum-v5")
    parser.add_argument("--algos", nargs="+", default=["dvpmc", "sac", "td3"], help=", ".join(ALGOS))
    parser.add_argument("--seeds", type=int, default=5, help="number of seeds, from --first-seed on")
    parser.add_argument(
        "--first-seed",
        type=int,
        default=0,
        help="the first seed (default 0): --seeds n runs seeds first..first+n-1, e.g. to add seeds to a folder",
    )
    parser.add_argument("--budget", type=int, default=10_000, help="env steps per run (same for all algos)")
    parser.add_argument("--eval-freq", type=int, default=500)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument(
        "--threshold", type=float, default=None, help="return that counts as solved (success rate on goal-based envs)"
    )
    parser.add_argument("--workers", type=int, default=2, help="parallel processes")
    parser.add_argument("--out", default=None, help="output folder (default benchmarks/<env>)")
    parser.add_argument(
        "--algo-kwargs",
        type=_algo_kwargs,
        default={},
        help='JSON per algo, overriding its hyperparams/<algo>.yml entry, e.g. \'{"dvpmc": {"horizon": 15}}\'',
    )
    parser.add_argument(
        "--checkpoints", type=int, nargs="*", default=[], help="env steps at which to report the return (success rate)"
    )
    parser.add_argument("--save-models", action="store_true", help="save the agent (and VecNormalize) at every evaluation")
    parser.add_argument(
        "--save-datasets", action="store_true", help="save each run's transitions, runs/<algo>_seed<k>_dataset.npz"
    )
    parser.add_argument(
        "--resumable",
        action="store_true",
        help="keep a checkpoint (agent, replay buffer) at every evaluation, from which an interrupted run goes on",
    )
    parser.add_argument("--include-partial", action="store_true", help="also summarise runs still in progress (.csv.partial)")
    parser.add_argument(
        "--stop-at-threshold",
        action="store_true",
        help="end each run at its first evaluation that reaches --threshold (saves the evaluations after it)",
    )
    parser.add_argument("--ratio-to", default="mf_d", help="row that checkpoint returns are compared with (e.g. sac)")
    parser.add_argument("--summarize-only", action="store_true", help="rebuild table and plot from existing runs")
    parser.add_argument("--latency-only", action="store_true", help="only time actions at 1 and 8 envs (idle machine)")
    args = parser.parse_args(argv)
    if min(args.seeds, args.budget, args.eval_freq, args.eval_episodes) < 1:
        parser.error("--seeds, --budget, --eval-freq and --eval-episodes must be >= 1")
    if args.first_seed < 0:
        parser.error(f"--first-seed must be >= 0, not {args.first_seed}")
    if args.stop_at_threshold and args.threshold is None:
        parser.error("--stop-at-threshold needs --threshold")
    if args.resumable and not args.summarize_only:
        others = [row for row in args.algos if row.split("-", 1)[0] in ALGOS and base_algo(row) not in RESUMABLE]
        if others:
            parser.error(f"--resumable supports the rows of {list(RESUMABLE)} (with a replay buffer), not {others}")
    unknown = sorted(set(args.algo_kwargs) - set(args.algos))
    if unknown:
        parser.error(f"--algo-kwargs names {unknown}, which are not in --algos {args.algos}")
    try:
        for row in args.algos:
            base_algo(row)
            if not args.summarize_only:  # the settings of every run, checked before any of them trains
                hyperparams(row, args.env, args.algo_kwargs.get(row, {}))
    except ValueError as error:
        parser.error(str(error))
    return args


def _cpuinfo(path: str = "/proc/cpuinfo") -> dict[str, str]:
    """The first processor's fields of Linux's ``/proc/cpuinfo`` (empty where there is none)."""
    fields: dict[str, str] = {}
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                if not line.strip():
                    break  # the end of the first processor's block
                key, _, value = line.partition(":")
                fields.setdefault(key.strip(), value.strip())
    return fields


def machine_info() -> dict[str, Any]:
    """
    Where a run is made, kept in its ``.json``: the same code and seed can train another agent on
    another processor or with other package versions (other floating-point kernels), so runs made on
    different machines are not paired runs of one seed.

    :return: The platform, the processor's model name (``platform.processor()``, or ``/proc/cpuinfo``'s
        on Linux, where the former is empty; the architecture where neither names it), its family,
        model, stepping, clock and cache as ``/proc/cpuinfo`` gives them (a virtual machine's model
        name can be as short as "AMD EPYC" for processor generations of very different speed), the
        CPU count, and the versions of Python and of the packages a run's numbers depend on.
    """
    cpuinfo = _cpuinfo()
    processor = platform.processor() or cpuinfo.get("model name", "")
    processor = processor or platform.machine()  # e.g. ARM's cpuinfo has no model name: the architecture at least
    details = {key: cpuinfo[key] for key in ("cpu family", "model", "stepping", "cpu MHz", "cache size") if key in cpuinfo}
    versions: dict[str, str | None] = {"python": platform.python_version()}
    for package in ("sb3-dvpmc", "torch", "stable-baselines3", "sb3-contrib", "gymnasium", "mujoco", "numpy"):
        try:
            versions[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            versions[package] = None
    return {
        "machine": platform.platform(),
        "processor": processor,
        "processor_details": details,
        "cpu_count": os.cpu_count(),
        "versions": versions,
    }


def main(argv: Sequence[str] | None = None) -> None:
    """The benchmark command (see the module docstring).

    :param argv: The arguments (``None``: ``sys.argv``).
    """
    args = parse_args(argv)
    out_dir = args.out or os.path.join("benchmarks", args.env)
    os.makedirs(out_dir, exist_ok=True)
    if args.latency_only:
        print(measure_latency(args.env, args.algos, out_dir, args.algo_kwargs))
        return
    if not args.summarize_only:
        done = read_runs(out_dir)
        stop_at = args.threshold if args.stop_at_threshold else None
        machine = machine_info()
        command = {"argv": list(sys.argv[1:] if argv is None else argv), "args": vars(args), **machine}
        configs = [
            RunConfig(algo, seed, args.env, args.budget, args.eval_freq, args.eval_episodes, out_dir,
                      args.algo_kwargs.get(algo, {}), args.save_models, stop_at, args.save_datasets, command,
                      args.resumable)  # fmt: skip
            for seed in range(args.first_seed, args.first_seed + args.seeds)  # seed-major: every algorithm has results early
            for algo in args.algos
            if (algo, seed) not in done
        ]
        try:  # a checkpoint this command cannot resume stops it before any run trains
            for cfg in configs:
                point = read_point(out_dir, cfg.algo, cfg.seed)
                if point is not None:
                    check_settings(point, cfg.settings(), pointer_path(out_dir, cfg.algo, cfg.seed))
        except ValueError as error:
            sys.exit(f"python -m sb3_dvpmc.benchmark: error: {error}")
        folder_command = os.path.join(out_dir, "command.json")
        if not os.path.exists(folder_command):  # a later command adding runs keeps the folder's first one
            with open(folder_command, "w") as f:
                json.dump(command, f, indent=2)
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            for path, trained in pool.map(run_one, configs):
                print("finished" if trained else "skipped (finished, or run by another process):", path, flush=True)
    print(summarize(out_dir, args.threshold, args.algos, args.checkpoints, args.include_partial, args.ratio_to))
    print("plot:", plot(out_dir, args.env, args.threshold, args.algos, args.include_partial))


if __name__ == "__main__":
    main()
