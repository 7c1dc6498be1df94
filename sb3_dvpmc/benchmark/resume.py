"""
Resume checkpoints of benchmark runs (``--resumable``): an off-policy run that is stopped part-way
continues from its last evaluation instead of starting again.

After every evaluation but the last, a resumable run saves its agent (SB3's ``save``: the networks,
the optimisers and the algorithm's counters), its replay buffer (SB3's ``save_replay_buffer``) and,
where it trains on one, its ``VecNormalize`` statistics, as ``runs/<row>_seed<k>_resume_<step>*``.
``runs/<row>_seed<k>_resume.json`` names the files of the last complete checkpoint and is replaced
last, so an interruption while a checkpoint is written leaves the previous one intact. The files are
large (the buffer is saved at its full capacity) and are not kept in git; they are deleted when the
run is complete.

A resumed run is a valid run of the same seed, but not the run an uninterrupted process would have
made: the training env starts a new episode at the checkpoint (the transition of the checkpoint's
own step is not kept: SB3 stores it after the evaluation callback), the random generators are
seeded anew (``seed + step``), and the evaluation env starts from its seed again.
"""

import json
import os
from dataclasses import dataclass, field
from typing import Any

from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecNormalize

from sb3_dvpmc.benchmark import runs

#: The settings a checkpoint must share with the command that resumes it.
SAME_SETTINGS = ("env_id", "budget", "eval_freq", "eval_episodes", "algo_kwargs", "stop_at")


@dataclass
class ResumePoint:
    """
    The last complete checkpoint of a run.

    :param timesteps: Env steps trained when it was saved (an evaluation step).
    :param train_wall_s: Training wall-clock up to then (evaluations and checkpoints excluded).
    :param settings: The run's :data:`SAME_SETTINGS` when it started.
    :param command: The command that started the run.
    :param resumes: The earlier resumes, ``{"timesteps": ..., "command": ...}`` each.
    :param files: The checkpoint's ``agent``, ``buffer`` and ``vecnormalize`` files (names in ``runs/``;
        ``vecnormalize`` is ``None`` without ``VecNormalize``).
    :param hyperparams: The row's settings (Zoo format) the run was built with when it started; the
        agent resumes with them whatever its ``hyperparams/`` entry says later. ``None`` in checkpoints
        that do not record them.
    """

    timesteps: int
    train_wall_s: float
    settings: dict[str, Any]
    command: dict[str, Any]
    resumes: list[dict[str, Any]] = field(default_factory=list)
    files: dict[str, str | None] = field(default_factory=dict)
    hyperparams: dict[str, Any] | None = None


def pointer_path(out_dir: str, row: str, seed: int) -> str:
    """The file that names a run's last complete checkpoint, ``runs/<row>_seed<k>_resume.json``."""
    return runs.run_path(out_dir, row, seed, "_resume.json")


def read_point(out_dir: str, row: str, seed: int) -> ResumePoint | None:
    """The run's last complete checkpoint, or ``None`` if it has none."""
    path = pointer_path(out_dir, row, seed)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return ResumePoint(**json.load(f))


def check_settings(point: ResumePoint, settings: dict[str, Any], path: str) -> None:
    """
    Refuse to resume a checkpoint under other settings than those it was made with.

    :param point: The checkpoint.
    :param settings: The resuming command's :data:`SAME_SETTINGS`.
    :param path: Its pointer file, named in the error.
    :raises ValueError: Naming each setting that differs.
    """
    differ = [f"{key}: {point.settings.get(key)!r} there, {settings[key]!r} here" for key in SAME_SETTINGS
              if point.settings.get(key) != settings[key]]  # fmt: skip
    if differ:
        raise ValueError(
            f"The resume checkpoint {path} was made with other settings ({'; '.join(differ)}). "
            "Resume it with the settings it was made with, or delete its runs/*_resume* files to start the run afresh."
        )


def save_point(model: OffPolicyAlgorithm, out_dir: str, row: str, seed: int, point: ResumePoint) -> None:
    """
    Save the agent, its replay buffer and its ``VecNormalize`` statistics at ``point.timesteps``, then
    make them the run's checkpoint and delete the previous one.

    :param model: The agent.
    :param out_dir: The benchmark folder.
    :param row: The run's row.
    :param seed: Its seed.
    :param point: What the checkpoint records (its ``files`` are filled in here).
    """
    previous = read_point(out_dir, row, seed)
    stem = runs.run_path(out_dir, row, seed, f"_resume_{point.timesteps}")
    normalized = runs.save_agent(model, stem)
    model.save_replay_buffer(stem + "_buffer.pkl")
    point.files = {
        "agent": os.path.basename(stem + ".zip"),
        "buffer": os.path.basename(stem + "_buffer.pkl"),
        "vecnormalize": os.path.basename(stem + "_vecnormalize.pkl") if normalized else None,
    }
    path = pointer_path(out_dir, row, seed)
    with open(path + ".tmp", "w") as f:
        json.dump(point.__dict__, f)
    os.replace(path + ".tmp", path)  # the new checkpoint is complete: only now does it replace the old one
    if previous is not None and previous.timesteps != point.timesteps:
        _remove_files(out_dir, previous)


def load_point(fresh: OffPolicyAlgorithm, point: ResumePoint, out_dir: str, seed: int) -> OffPolicyAlgorithm:
    """
    The agent of a checkpoint on the training envs of ``fresh`` (the run's agent as the benchmark
    builds it), with its replay buffer and ``VecNormalize`` statistics, seeded with ``seed + timesteps``.

    :param fresh: The newly built agent whose envs the resumed one trains on.
    :param point: The checkpoint.
    :param out_dir: The benchmark folder.
    :param seed: The run's seed.
    """
    folder = os.path.join(out_dir, "runs")
    files = point.files
    assert files["agent"] is not None and files["buffer"] is not None
    env = fresh.get_env()
    vec_normalize = fresh.get_vec_normalize_env()
    if files["vecnormalize"] is not None and vec_normalize is not None:
        saved = VecNormalize.load(os.path.join(folder, files["vecnormalize"]), vec_normalize.venv)
        vec_normalize.obs_rms, vec_normalize.ret_rms = saved.obs_rms, saved.ret_rms
    # SB3's load with an env resets it (force_reset): training goes on from a new episode.
    model = type(fresh).load(os.path.join(folder, files["agent"]), env=env, device=fresh.device)
    model.load_replay_buffer(os.path.join(folder, files["buffer"]))
    model.set_random_seed(seed + point.timesteps)
    return model


def remove_point(out_dir: str, row: str, seed: int) -> None:
    """Delete a run's checkpoint (when the run is complete)."""
    point = read_point(out_dir, row, seed)
    if point is not None:
        _remove_files(out_dir, point)
        os.remove(pointer_path(out_dir, row, seed))


def _remove_files(out_dir: str, point: ResumePoint) -> None:
    for name in point.files.values():
        if name is not None and os.path.exists(os.path.join(out_dir, "runs", name)):
            os.remove(os.path.join(out_dir, "runs", name))
