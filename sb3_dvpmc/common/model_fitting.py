"""Fitting of a dynamics model and a reward model on a dataset of transitions."""

import numpy as np
import torch as th

from sb3_dvpmc.common.models import PredictiveModel, RewardModel


def fit_dynamics_and_reward(
    dynamics: PredictiveModel,
    reward_model: RewardModel | None,
    optimizer: th.optim.Optimizer,
    data: dict[str, np.ndarray],
    gradient_steps: int,
    batch_size: int,
    validation_fraction: float = 0.1,
    max_validation: int = 10_000,
) -> dict[str, float]:
    """
    Fit a dynamics model on state differences (seed 001, Eq. 1; seed 000, Algorithm 1 line 19) and
    optionally a reward model, with Adam minibatches drawn from ``data``.

    The normalisation statistics of both models are refreshed from the training part of the data
    first (SB3's ``RunningMeanStd`` through :class:`~sb3_dvpmc.common.normalization.Normalizer`).
    A fixed pseudo-random split holds ``validation_fraction`` of the transitions out, so the
    validation loss of successive fits is measured on the same transitions.

    :param dynamics: The dynamics model.
    :param reward_model: The reward model, or ``None``.
    :param optimizer: Optimiser over the parameters of both models.
    :param data: ``obs``, ``actions`` (scaled to [-1, 1]), ``next_obs`` and ``rewards`` as flat arrays.
    :param gradient_steps: Number of Adam steps.
    :param batch_size: Minibatch size.
    :param validation_fraction: Fraction of transitions held out, in [0, 1).
    :param max_validation: At most this many held-out transitions are scored.
    :return: Mean training losses and validation losses, keyed ``model/<name>_loss`` and ``model/<name>_val_loss``.
    """
    n_total = len(data["obs"])
    if n_total == 0:
        return {}
    for key in ("obs", "actions", "next_obs", "rewards"):
        if not np.all(np.isfinite(data[key])):
            raise ValueError(f"Cannot fit the models: the dataset's {key!r} contain NaN or inf values.")
    is_val = np.random.default_rng(12345).random(n_total) < validation_fraction
    if is_val.all():
        is_val[:] = False
    train_idx, val_idx = np.flatnonzero(~is_val), np.flatnonzero(is_val)[:max_validation]

    obs, actions, next_obs, rewards = data["obs"], data["actions"], data["next_obs"], data["rewards"]
    dynamics.obs_normalizer.set_from_data(obs[train_idx])
    dynamics.delta_normalizer.set_from_data(next_obs[train_idx] - obs[train_idx])
    if reward_model is not None:
        reward_model.obs_normalizer.set_from_data(obs[train_idx])
        reward_model.reward_normalizer.set_from_data(rewards[train_idx])

    device = dynamics.obs_normalizer.mean.device

    def tensor(x: np.ndarray) -> th.Tensor:
        return th.as_tensor(x, dtype=th.float32, device=device)

    t_obs, t_act, t_next, t_rew = map(tensor, (obs, actions, next_obs, rewards))

    def losses(idx: th.Tensor) -> dict[str, th.Tensor]:
        out = {"dynamics": dynamics.loss(t_obs[idx], t_act[idx], t_next[idx])}
        if reward_model is not None:
            out["reward"] = reward_model.loss(t_obs[idx], t_act[idx], t_next[idx], t_rew[idx])
        return out

    dynamics.train()
    if reward_model is not None:
        reward_model.train()
    train_idx_t = th.as_tensor(train_idx, device=device)
    batch = min(batch_size, len(train_idx))
    sums: dict[str, float] = {}
    n_steps = 0
    for _ in range(gradient_steps):
        idx = train_idx_t[th.randint(len(train_idx), (batch,), device=device)]
        parts = losses(idx)
        loss = sum(parts.values(), th.zeros((), device=device))
        if not th.isfinite(loss):
            continue  # a diverged step must not poison the weights; the caller sees fewer steps
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        n_steps += 1
        for key, part in parts.items():
            sums[key] = sums.get(key, 0.0) + part.item()
    dynamics.eval()
    if reward_model is not None:
        reward_model.eval()

    logs = {f"model/{key}_loss": total / max(n_steps, 1) for key, total in sums.items()}
    logs["model/n_skipped_steps"] = float(gradient_steps - n_steps)
    if len(val_idx) > 0:
        with th.no_grad():
            for key, val_loss in losses(th.as_tensor(val_idx, device=device)).items():
                logs[f"model/{key}_val_loss"] = val_loss.item()
    return logs
