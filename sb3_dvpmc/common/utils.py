"""Small helpers shared by the algorithms."""

import torch as th
from torch import nn


def check_finite_weights(module: nn.Module) -> None:
    """
    Raise a ``ValueError`` naming the first tensor of ``module.state_dict()`` that holds NaN or inf,
    so that ``save()`` never writes (or overwrites a good file with) a corrupted model.

    :param module: The policy (or any module) about to be saved.
    """
    for name, tensor in module.state_dict().items():
        if isinstance(tensor, th.Tensor) and tensor.is_floating_point() and not th.isfinite(tensor).all():
            raise ValueError(f"Refusing to save: the policy tensor {name!r} contains NaN or inf values.")
