"""The report of a benchmark folder: per-seed ``summary.csv``, the ``summary.md`` table and ``learning_curve.png``."""

import csv
import json
import os
import statistics
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from sb3_dvpmc.benchmark import runs as storage
from sb3_dvpmc.benchmark.protocol import variants
from sb3_dvpmc.benchmark.stats import iqm_ci, median_range, metric, summarize_run, value_at

SUMMARY_FIELDS = ["algo", "seed", "steps_to_threshold", "train_wall_to_threshold_s", "final_return", "train_wall_s"]
SUMMARY_FIELDS += ["act_ms_batch1", "act_ms_batch8", "matmul_fraction_batch8", "final_success_rate"]
NAN = float("nan")


def summarize(
    out_dir: str,
    threshold: float | None,
    algos: Sequence[str],
    checkpoints: Sequence[int] = (),
    include_partial: bool = False,
    ratio_to: str = "mf_d",
) -> str:
    """Write ``summary.csv`` (one line per run) and ``summary.md`` (one line per row: median [range] over
    seeds, and for the final and checkpoint scores also the IQM with its 95% bootstrap interval).

    :param out_dir: The benchmark folder.
    :param threshold: The level that counts as solved (a success rate on goal-based envs); ``None``: none.
    :param algos: The rows to list first, in this order (each followed by its ablation rows); rows of
        the folder that are not named follow in alphabetical order.
    :param checkpoints: Env steps at which the table also reports the return (the success rate on
        goal-based envs), with the ratio of its median to the median of the ``ratio_to`` row.
    :param include_partial: Include runs still in progress (see :func:`~sb3_dvpmc.benchmark.runs.read_runs`).
    :param ratio_to: The row the checkpoint medians are compared with (``mf_d``, MPCMFRL's plain
        deterministic policy, by default; ``sac`` for the DVPMC benchmarks).
    :return: The markdown table.
    """
    runs = storage.read_runs(out_dir, include_partial)
    goal = any(metric(run) == "success_rate" for run in runs.values())
    at, at_fmt = ("success_rate_at", "{:.2f}") if goal else ("return_at", "{:.1f}")
    rows: list[dict[str, Any]] = []
    for (algo, seed), run in sorted(runs.items()):
        summary = {"algo": algo, "seed": seed, **summarize_run(run, threshold)}
        timing = storage.run_path(out_dir, algo, seed, ".json")  # written when a run finishes (not for ablation rows)
        if os.path.exists(timing):
            with open(timing) as f:
                summary.update(json.load(f))
        rows.append({**summary, **{f"{at}_{step}": value_at(run, step, metric(run)) for step in checkpoints}})
    with open(os.path.join(out_dir, "summary.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=SUMMARY_FIELDS + [f"{at}_{step}" for step in checkpoints], extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)

    Cell = Callable[[list[dict[str, Any]]], str]

    def values(sub: list[dict[str, Any]], key: str) -> list[float]:
        return [r.get(key, NAN) for r in sub]

    def stat(key: str, fmt: str = "{:.0f}", over_seeds: Callable[[list[float], str], str] = median_range) -> Cell:
        return lambda sub: over_seeds(values(sub, key), fmt)

    def median_of(algo: str, key: str) -> float:
        finite = [v for v in values([r for r in rows if r["algo"] == algo], key) if np.isfinite(v)]
        return statistics.median(finite) if finite else NAN

    def with_ratio(key: str) -> Cell:
        def cell(sub: list[dict[str, Any]]) -> str:
            ref = median_of(ratio_to, key)  # a ratio only to a positive reference (a success rate may be 0)
            ratio = median_of(sub[0]["algo"], key) / ref if ref > 0 else NAN
            return median_range(values(sub, key), at_fmt) + (f" (x{ratio:.2f})" if np.isfinite(ratio) else "")

        return cell

    # (header, cell of one row's seeds): every column is defined once, here.
    columns: list[tuple[str, Cell]] = [
        ("seeds", lambda sub: str(len(sub))),
        ("reached", lambda sub: f"{sum(np.isfinite(r['steps_to_threshold']) for r in sub)}/{len(sub)}"),
        ("steps to threshold, median [range]", stat("steps_to_threshold")),
        ("train wall-clock to threshold (s)", stat("train_wall_to_threshold_s")),
    ]
    scores = [("final_success_rate", "final success rate", "{:.2f}")] if goal else []
    for key, name, fmt in [*scores, ("final_return", "final return", "{:.1f}")]:
        columns += [(f"{name}, median [range]", stat(key, fmt)), (f"{name}, IQM [95% CI]", stat(key, fmt, iqm_ci))]
    columns += [
        ("train wall-clock (s)", stat("train_wall_s")),
        ("ms per predict call, 1 env", stat("act_ms_batch1", "{:.2f}")),
        ("ms per predict call, 8 envs", stat("act_ms_batch8", "{:.2f}")),
        ("matmul time / planning time, 8 envs", stat("matmul_fraction_batch8", "{:.2f}")),
    ]
    # The header names the reference row only where the folder has one (e.g. no "x mf_d" for DVPMC ablations).
    ratio_note = f" (x {ratio_to})" if any(r["algo"] == ratio_to for r in rows) else ""
    for step in checkpoints:
        name = f"{at.replace('_', ' ')} {step:,}"
        columns.append((f"{name}, median [range]{ratio_note}", with_ratio(f"{at}_{step}")))
        columns.append((f"{name}, IQM [95% CI]", stat(f"{at}_{step}", at_fmt, iqm_ci)))

    listed = [name for algo in algos for name, _, _ in variants(algo)]  # ablation rows after their run
    present = {r["algo"] for r in rows}
    lines = ["| algo | " + " | ".join(header for header, _ in columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for algo in [a for a in listed if a in present] + sorted(present - set(listed)):
        sub = [r for r in rows if r["algo"] == algo]
        lines.append(f"| {algo} | " + " | ".join(cell(sub) for _, cell in columns) + " |")
    table = "\n".join(lines)
    with open(os.path.join(out_dir, "summary.md"), "w") as f:
        f.write(table + "\n")
    return table


def plot(out_dir: str, env_id: str, threshold: float | None, algos: Sequence[str], include_partial: bool = False) -> str:
    """Learning curves: the median over seeds with the min-max band, one line per row; a seed that ran
    further than the others (a partial run) gets its own thin line.

    :param out_dir: The benchmark folder.
    :param env_id: Gymnasium id (for the title).
    :param threshold: Drawn as a dashed line where given.
    :param algos: Rows listed first in the legend.
    :param include_partial: Include runs still in progress.
    :return: The path of ``learning_curve.png``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = storage.read_runs(out_dir, include_partial)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    key = metric(next(iter(runs.values()), []))
    thin = False
    for algo in sorted({a for a, _ in runs}, key=lambda a: (a not in algos, a)):
        curves = [run for (a, _), run in runs.items() if a == algo]
        length = min(len(c) for c in curves)
        steps = np.array([row["timesteps"] for row in curves[0][:length]])
        curve_values = np.array([[row[key] for row in c[:length]] for c in curves])
        seeds = f"{len(curves)} seed" + ("s" if len(curves) != 1 else "")
        # Markers keep a row with a single evaluation visible: a one-point line draws nothing.
        median_curve = np.median(curve_values, axis=0)
        (line,) = ax.plot(steps, median_curve, marker="o", markersize=3, label=f"{algo} (median of {seeds})")
        ax.fill_between(steps, curve_values.min(axis=0), curve_values.max(axis=0), alpha=0.2)
        for curve in curves:
            if len(curve) > length:
                further = curve[length - 1 :]
                ax.plot([r["timesteps"] for r in further], [r[key] for r in further], color=line.get_color(), lw=0.8)
                thin = True
    if threshold is not None:
        ax.axhline(threshold, color="gray", linestyle="--", linewidth=1, label=f"threshold {threshold:g}")
    ax.set_xlabel("environment steps")
    # Deterministic evaluations, except rows that sample the policy on purpose (MF(S)).
    ax.set_ylabel("success rate (deterministic evaluation)" if key == "success_rate" else "mean evaluation return")
    title = f"{env_id}: median over seeds, band from min to max"
    ax.set_title(title + ("\n(thin lines: seeds that ran further than the others)" if thin else ""), fontsize=10)
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = os.path.join(out_dir, "learning_curve.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
