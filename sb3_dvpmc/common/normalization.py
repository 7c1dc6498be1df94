"""Normalisation layers whose statistics come from SB3's ``RunningMeanStd``."""

from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.running_mean_std import RunningMeanStd
from torch import nn


class Normalizer(nn.Module):
    """
    Standardises tensors with a mean and variance held as module buffers.

    The statistics are computed with SB3's :class:`RunningMeanStd` on numpy data and copied into
    buffers, so they travel with ``state_dict()`` (and hence with ``save()``/``load()``) and live
    on the model's device.

    :param shape: Shape of one sample.
    :param epsilon: Added to the variance before taking the square root.
    """

    mean: th.Tensor
    var: th.Tensor
    std: th.Tensor

    def __init__(self, shape: tuple[int, ...], epsilon: float = 1e-8) -> None:
        super().__init__()
        self.shape = shape
        self.epsilon = epsilon
        self.register_buffer("mean", th.zeros(shape))
        self.register_buffer("var", th.ones(shape))
        # Derived from var once per change instead of at every call (planners normalise at every
        # imagined step); not saved, so saved agents keep their two buffers and load as before.
        self.register_buffer("std", th.ones(shape), persistent=False)
        self._update_std()

    def _load_from_state_dict(self, *args: Any, **kwargs: Any) -> None:
        super()._load_from_state_dict(*args, **kwargs)
        self._update_std()  # load_state_dict replaced mean and var

    def _update_std(self) -> None:
        with th.no_grad():
            self.std.copy_(th.sqrt(self.var + self.epsilon))

    def set_from_data(self, data: np.ndarray) -> None:
        """
        Replace the statistics by those of ``data`` (first axis is the batch axis).

        :param data: Samples of shape ``(n, *shape)``; non-finite data raise a ``ValueError``.
        """
        if data.shape[0] == 0:
            return
        if not np.all(np.isfinite(data)):
            raise ValueError("Cannot compute normalisation statistics: the data contain NaN or inf values.")
        rms = RunningMeanStd(shape=self.shape)
        rms.update(data.reshape(-1, *self.shape))
        self.set_statistics(th.as_tensor(rms.mean, dtype=th.float32), th.as_tensor(rms.var, dtype=th.float32))

    def set_statistics(self, mean: th.Tensor | float, var: th.Tensor | float) -> None:
        """
        Replace the statistics (the only way to change them besides :meth:`set_from_data` and
        ``load_state_dict``, which keep the standard deviation in step).

        :param mean: The mean, broadcast to ``shape``.
        :param var: The variance, broadcast to ``shape``.
        """
        with th.no_grad():
            self.mean.copy_(th.as_tensor(mean, dtype=th.float32).expand(self.shape))
            self.var.copy_(th.as_tensor(var, dtype=th.float32).expand(self.shape))
        self._update_std()

    def normalize(self, x: th.Tensor) -> th.Tensor:
        return (x - self.mean) / self.std

    def unnormalize(self, x: th.Tensor) -> th.Tensor:
        return x * self.std + self.mean
