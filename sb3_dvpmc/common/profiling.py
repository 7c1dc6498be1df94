"""How close planning comes to the speed limit of its own matrix multiplications.

Planning is a chain of small network forwards (one per horizon step and iteration) with sampling,
normalisation and selection in between. Its speed limit on a given machine is the time of the
matrix multiplications alone. :func:`planning_throughput` records every matrix multiplication that
one planning call performs (at the ATen level, so any model layout is seen: ``nn.Linear``, batched
ensemble layers, ...), replays exactly those shapes as plain products on fresh contiguous tensors,
and reports the replay time as a fraction of the planning time: 1.0 means planning costs no more
than its matrix products, 0.5 means half of the time goes elsewhere.
"""

import math
import statistics
import time
from collections.abc import Callable
from typing import Any

import torch as th
from torch.utils._python_dispatch import TorchDispatchMode

_aten = th.ops.aten
# Under torch.inference_mode (how predict plans), linear and matmul reach the dispatcher whole
# instead of as their addmm/mm/bmm parts, so they are recorded as products of their own.
_MATMULS = {
    _aten.mm.default,
    _aten.addmm.default,
    _aten.bmm.default,
    _aten.baddbmm.default,
    _aten.linear.default,
    _aten.matmul.default,
}


class _MatmulRecorder(TorchDispatchMode):
    """Records ``(op, argument shapes, dtype, device)`` of every matrix product while active."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple[Any, list[tuple[int, ...]], th.dtype, th.device]] = []

    def __torch_dispatch__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        if func in _MATMULS:
            tensors = [arg for arg in args if isinstance(arg, th.Tensor)]
            self.calls.append((func, [tuple(t.shape) for t in tensors], tensors[0].dtype, tensors[0].device))
        return func(*args, **(kwargs or {}))


def _flops(func: Any, shapes: list[tuple[int, ...]]) -> float:
    if func == _aten.linear.default:  # input (..., k), weight (n, k), optional bias
        (*rows, k), (n, _) = shapes[0], shapes[1]
        return 2.0 * math.prod(rows) * k * n
    if func == _aten.matmul.default:  # (..., m, k) @ (..., k, n), batch dimensions broadcast
        left, right = shapes[0], shapes[1]
        m, k = (1, left[0]) if len(left) == 1 else left[-2:]
        n = 1 if len(right) == 1 else right[-1]
        batch = th.broadcast_shapes(tuple(left[:-2]), tuple(right[:-2]))
        return 2.0 * math.prod(batch) * m * k * n
    if func in (_aten.mm.default, _aten.addmm.default):
        (m, k), (_, n) = shapes[-2], shapes[-1]
        return 2.0 * m * k * n
    (b, m, k), (_, _, n) = shapes[-2], shapes[-1]
    return 2.0 * b * m * k * n


def _median_times(fns: list[Callable[[], Any]], repeats: int) -> list[float]:
    # The functions are timed in turn within every repetition, so that a change of load on a shared
    # machine affects all of them alike instead of biasing their ratio.
    for fn in fns:
        fn()  # warm-up (allocations, lazy initialisation)
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, fn_times in zip(fns, times, strict=True):
            start = time.perf_counter()
            fn()
            fn_times.append(time.perf_counter() - start)
    return [statistics.median(fn_times) for fn_times in times]


def planning_throughput(plan: Callable[[], Any], repeats: int = 20) -> dict[str, float]:
    """
    Time one planning call against a replay of its matrix products.

    :param plan: Performs one planning call (e.g. ``lambda: model.predict(obs, deterministic=True)``).
    :param repeats: Timed repetitions, planning and replay alternating; medians are reported.
    :return: ``plan_ms`` (median planning time), ``matmul_ms`` (median time of the replayed products),
        ``matmul_fraction`` (``matmul_ms / plan_ms``), ``n_matmuls`` per call, ``gflops_planning``
        (matrix-product GFLOP/s achieved inside planning) and ``gflops_matmul`` (of the replay).
    """
    with th.no_grad():
        recorder = _MatmulRecorder()
        with recorder:
            plan()
        calls = recorder.calls
        if not calls:
            raise ValueError("The planning call performed no matrix multiplication; nothing to compare with.")
        operands = [
            (func, [th.randn(shape, dtype=dtype, device=device) for shape in shapes]) for func, shapes, dtype, device in calls
        ]

        def replay() -> None:
            for func, tensors in operands:
                func(*tensors)

        plan_s, matmul_s = _median_times([plan, replay], repeats)
    flops = sum(_flops(func, shapes) for func, shapes, _, _ in calls)
    return {
        "plan_ms": 1000.0 * plan_s,
        "matmul_ms": 1000.0 * matmul_s,
        "matmul_fraction": matmul_s / plan_s,
        "n_matmuls": float(len(calls)),
        "gflops_planning": flops / plan_s / 1e9,
        "gflops_matmul": flops / matmul_s / 1e9,
    }
