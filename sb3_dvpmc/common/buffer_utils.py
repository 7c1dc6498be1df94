"""Read the stored transitions of an SB3 replay buffer as one flat dataset."""

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize


def buffer_transitions(buffer: ReplayBuffer, vec_normalize_env: VecNormalize | None = None) -> dict[str, np.ndarray]:
    """
    All valid transitions of ``buffer``, flattened over time and envs.

    Observations are normalised with ``vec_normalize_env`` exactly as ``buffer.sample()`` does, so
    models fitted here see what the policy sees. ``terminated`` excludes time-limit truncations.

    :param buffer: An SB3 ``ReplayBuffer`` with Box observations.
    :param vec_normalize_env: The ``VecNormalize`` wrapper of the training env, if any.
    :return: ``obs``, ``actions`` (scaled to [-1, 1]), ``next_obs``, ``rewards`` and ``terminated``.
    """
    upper = buffer.buffer_size if buffer.full else buffer.pos
    obs = buffer.observations[:upper]
    if buffer.optimize_memory_usage:
        next_idx = (np.arange(upper) + 1) % buffer.buffer_size
        next_obs = buffer.observations[next_idx]
    else:
        next_obs = buffer.next_observations[:upper]
    dones = buffer.dones[:upper]
    timeouts = buffer.timeouts[:upper] if buffer.handle_timeout_termination else np.zeros_like(dones)
    n = upper * buffer.n_envs

    def flat(x: np.ndarray) -> np.ndarray:
        return x.reshape(n, *x.shape[2:]).astype(np.float32)

    obs_flat, next_flat = flat(obs), flat(next_obs)
    if vec_normalize_env is not None:
        obs_flat = vec_normalize_env.normalize_obs(obs_flat).astype(np.float32)
        next_flat = vec_normalize_env.normalize_obs(next_flat).astype(np.float32)
    return {
        "obs": obs_flat.reshape(n, -1),
        "actions": flat(buffer.actions[:upper]).reshape(n, -1),
        "next_obs": next_flat.reshape(n, -1),
        "rewards": flat(buffer.rewards[:upper]).reshape(n),
        "terminated": flat(dones * (1 - timeouts)).reshape(n),
    }
