"""
Run storage: one CSV per (row, seed) in ``<out>/runs/``, appended to ``<row>_seed<k>.csv.partial`` at
every evaluation and renamed to ``.csv`` when the run is complete, with the run's timing and command in ``.json``;
a ``.claim`` file names the process running it, so several benchmark commands can share one folder.
"""

import contextlib
import csv
import json
import os
from typing import Any

RUN_FIELDS = ["algo", "seed", "timesteps", "mean_return", "std_return", "train_wall_s", "eval_wall_s"]
GOAL_RUN_FIELDS = [*RUN_FIELDS, "success_rate"]
#: The evaluations of every run, keyed by (row name, seed).
Runs = dict[tuple[str, int], list[dict[str, float]]]


def run_path(out_dir: str, name: str, seed: int, suffix: str = ".csv") -> str:
    """The file of one run.

    :param out_dir: The benchmark folder.
    :param name: Row name (an algorithm, a labelled setting or an ablation row).
    :param seed: The run's seed.
    :param suffix: ``.csv`` (evaluations), ``.json`` (timing and command) or ``.claim``.
    """
    return os.path.join(out_dir, "runs", f"{name}_seed{seed}{suffix}")


def _claim_owner(path: str) -> str | None:
    """The process id written in a claim file, or ``None`` if the file is gone."""
    try:
        with open(path) as f:
            return f.read().strip()
    except FileNotFoundError:
        return None


def _is_alive(owner: str) -> bool:
    """Whether the process of a claim's owner id still runs (an unreadable id counts as dead)."""
    try:
        os.kill(int(owner), 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:
        pass  # it runs, under another user
    return True


def claim(path: str) -> bool:
    """Atomically claim a run for this process, taking over the claim of a process that died.

    The claim file is written under a name of this process first and then hard-linked into place,
    so it never exists without its owner's id: two processes starting at the same moment cannot
    both read an empty claim, take it for a dead one's and run the same seed into one run file.

    :param path: The claim file.
    :return: Whether this process now owns the run.
    """
    os.makedirs(os.path.dirname(path), exist_ok=True)
    pid = str(os.getpid())
    own = f"{path}.{pid}.claim"
    with open(own, "w") as f:
        f.write(pid)
    try:
        for _ in range(3):
            try:
                os.link(own, path)
                return True
            except FileExistsError:
                pass
            owner = _claim_owner(path)
            if owner is None:
                continue  # released meanwhile
            if _is_alive(owner):
                return False
            # Its owner died: move the stale claim aside (only one process can) and claim afresh.
            stale = f"{path}.{pid}.stale.claim"
            try:
                os.replace(path, stale)
            except FileNotFoundError:
                continue
            if _claim_owner(stale) != owner:
                # Another process took the run over in between: give its claim back.
                with contextlib.suppress(FileExistsError):
                    os.link(stale, path)
                os.remove(stale)
                return False
            os.remove(stale)
        return False
    finally:
        os.remove(own)


def append_row(path: str, row: dict[str, Any]) -> None:
    """Append one evaluation to ``path + ".partial"``, with a header if the file is new.

    :param path: The run file.
    :param row: The evaluation: the keys of :data:`RUN_FIELDS`, and ``success_rate`` on goal-based envs.
    """
    with open(path + ".partial", "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=GOAL_RUN_FIELDS if "success_rate" in row else RUN_FIELDS)
        if f.tell() == 0:
            writer.writeheader()
        writer.writerow(row)


def truncate_partial(path: str, timesteps: int) -> None:
    """Keep only the evaluations of ``path + ".partial"`` up to ``timesteps`` (those of a resume checkpoint).

    :param path: The run file.
    :param timesteps: The checkpoint's env steps.
    :raises ValueError: If the file does not reach ``timesteps``: the checkpoint would go on without its evaluations.
    """
    partial = path + ".partial"
    rows: list[dict[str, str]] = []
    fields: list[str] = RUN_FIELDS
    if os.path.exists(partial):
        with open(partial, newline="") as f:
            reader = csv.DictReader(f)
            fields, rows = list(reader.fieldnames or RUN_FIELDS), list(reader)
    kept = [row for row in rows if float(row["timesteps"]) <= timesteps]
    if not kept or float(kept[-1]["timesteps"]) != timesteps:
        raise ValueError(
            f"{partial} has no evaluation at {timesteps} env steps, where the run's resume checkpoint is: "
            "delete its runs/*_resume* files to start the run afresh."
        )
    with open(partial + ".tmp", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(kept)
    os.replace(partial + ".tmp", partial)


def save_agent(model: Any, stem: str) -> bool:
    """Save an agent as ``stem + ".zip"`` and, where it trains on one, its ``VecNormalize`` statistics as
    ``stem + "_vecnormalize.pkl"``.

    :param model: The agent.
    :param stem: The path without suffix.
    :return: Whether it has ``VecNormalize`` statistics (saved).
    """
    model.save(stem + ".zip")
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None:
        vec_normalize.save(stem + "_vecnormalize.pkl")
    return vec_normalize is not None


def finish(paths: list[str], claim_path: str, info: dict[str, Any]) -> None:
    """Complete one training run: write its information next to its first file, drop ``.partial`` and release the claim.

    :param paths: The run files of one training run (one per evaluated row, its own first).
    :param claim_path: Its claim file.
    :param info: ms per action and matmul share, the command that ran it and the settings it was built with.
    """
    with open(paths[0][: -len(".csv")] + ".json", "w") as f:
        json.dump(info, f)
    for path in paths:
        os.replace(path + ".partial", path)
    os.remove(claim_path)


def read_runs(out_dir: str, include_partial: bool = False) -> Runs:
    """The evaluations of every run in ``out_dir``, keyed by (row name, seed).

    :param out_dir: The benchmark folder.
    :param include_partial: Also read runs still in progress (``.csv.partial``), e.g. to report a
        benchmark that could not finish; a finished run is preferred over a partial one.
    """
    runs: Runs = {}
    runs_dir = os.path.join(out_dir, "runs")
    names = sorted(os.listdir(runs_dir)) if os.path.isdir(runs_dir) else []
    for name in names:
        partial = include_partial and name.endswith(".csv.partial") and name[: -len(".partial")] not in names
        if not (name.endswith(".csv") or partial):
            continue
        with open(os.path.join(runs_dir, name)) as f:
            rows = list(csv.DictReader(f))
        if rows:
            runs[(rows[0]["algo"], int(rows[0]["seed"]))] = [{k: float(v) for k, v in r.items() if k != "algo"} for r in rows]
    return runs

