"""Small helpers shared by the algorithms."""

import math
from collections.abc import Iterator
from contextlib import contextmanager
from numbers import Real
from typing import Any

import torch as th
from torch import nn


def is_finite_number(value: Any) -> bool:
    """A finite real number (Python or NumPy), not a bool: the check of every numeric setting."""
    return isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)


def check_finite_weights(module: nn.Module) -> None:
    """
    Raise a ``ValueError`` naming the first tensor of ``module.state_dict()`` that holds NaN or inf,
    so that ``save()`` never writes (or overwrites a good file with) a corrupted model.

    :param module: The policy (or any module) about to be saved.
    """
    for name, tensor in module.state_dict().items():
        if isinstance(tensor, th.Tensor) and tensor.is_floating_point() and not th.isfinite(tensor).all():
            raise ValueError(f"Refusing to save: the policy tensor {name!r} contains NaN or inf values.")


class ActingSetting:
    """
    An acting setting of a trained algorithm (its planner's horizon, MPCMFRL's lookahead, ...), read
    as an attribute. It changes through ``model.set_acting(...)`` only, which validates the new value
    and applies it to the policy; plain assignment raises an ``AttributeError`` that says so.
    """

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, objtype: type | None = None) -> Any:
        if obj is None:
            return self
        return obj.acting_settings()[self.name]

    def __set__(self, obj: Any, value: Any) -> None:
        raise AttributeError(
            f"{self.name!r} is an acting setting of {type(obj).__name__}: change it with "
            f"model.set_acting({self.name}={value!r}), which validates it and applies it to the policy."
        )


def check_not_in_policy_kwargs(algo: str, own: dict[str, Any], policy_kwargs: dict[str, Any] | None) -> None:
    """
    Raise a ``ValueError`` naming both places when a setting the algorithm owns is also in ``policy_kwargs``.

    :param algo: Name of the algorithm, for the message.
    :param own: The algorithm's own settings ``{name: value}``.
    :param policy_kwargs: The user's ``policy_kwargs``.
    """
    twice = sorted(set(own) & set(policy_kwargs or {}))
    if twice:
        assert policy_kwargs is not None
        given = ", ".join(f"{algo}({n}={own[n]!r}) and policy_kwargs[{n!r}]={policy_kwargs[n]!r}" for n in twice)
        raise ValueError(
            f"Setting given twice: {given}. {twice} are {algo} settings: pass them to {algo}(...) only; "
            "policy_kwargs take the network settings."
        )


class ActingMixin:
    """
    ``set_acting(**settings)``: the one way to change how a trained algorithm acts (its planner, the
    horizon, the number of samples, MPCMFRL's lookahead on or off). The settings are stored in
    ``_acting`` (saved with the model), read through :class:`ActingSetting` attributes, validated by
    ``_apply_acting`` before anything changes, and applied to the policy at once.
    """

    _acting: dict[str, Any]

    def acting_settings(self) -> dict[str, Any]:
        """The current acting settings, ``{name: value}``."""
        return dict(self._acting)

    def _apply_acting(self, acting: dict[str, Any]) -> None:
        """Validate ``acting`` (raise a ``ValueError`` naming the bad setting) and apply it to the policy."""
        raise NotImplementedError

    def set_acting(self, **settings: Any) -> None:
        """
        Change acting settings of the model; the others keep their values. They are validated
        first (a ``ValueError`` names the bad one and changes nothing), apply to every later
        ``predict()`` and are saved with the model.

        :param settings: New values of some of :meth:`acting_settings`.
        """
        unknown = sorted(set(settings) - set(self._acting))
        if unknown:
            raise ValueError(
                f"Unknown acting settings {unknown} for {type(self).__name__}.set_acting(); "
                f"supported: {sorted(self._acting)}"
            )
        acting = {**self._acting, **settings}
        self._apply_acting(acting)
        self._acting = acting


def check_num_threads(algo: str, num_threads: Any) -> None:
    """Raise a ``ValueError`` unless ``num_threads`` is ``None`` or an integer >= 1."""
    if num_threads is not None and (not isinstance(num_threads, int) or isinstance(num_threads, bool) or num_threads < 1):
        raise ValueError(
            f"Invalid {algo} parameter num_threads={num_threads!r}: it must be an integer >= 1 or None (torch's own setting)"
        )


@contextmanager
def torch_threads(num_threads: int | None) -> Iterator[None]:
    """
    Run the block with ``num_threads`` torch threads and restore the previous count after it.
    Planning runs many small matrix products, which lose to thread contention as soon as another
    process shares the cores (see the README); ``None`` leaves torch's setting alone.

    :param num_threads: Threads inside the block, or ``None``.
    """
    previous = th.get_num_threads()
    if num_threads is None or num_threads == previous:
        yield
        return
    th.set_num_threads(num_threads)
    try:
        yield
    finally:
        th.set_num_threads(previous)
