"""The planning-throughput measurement: it must see every matrix product a planning call performs."""

import pytest
import torch as th
from torch import nn

from sb3_dvpmc.common.profiling import planning_throughput


def test_every_matrix_product_is_recorded_and_replayed():
    net = nn.Sequential(nn.Linear(5, 16), nn.ReLU(), nn.Linear(16, 3))
    weights = th.randn(4, 7, 2)
    x, y = th.randn(64, 5), th.randn(4, 10, 7)

    def plan() -> None:
        for _ in range(3):
            net(x)  # two addmm per call
        th.bmm(y, weights)  # one bmm
        x.sum()  # not a matrix product

    stats = planning_throughput(plan, repeats=3)
    assert stats["n_matmuls"] == 7
    assert stats["plan_ms"] > 0 and stats["matmul_ms"] > 0
    assert stats["matmul_fraction"] == pytest.approx(stats["matmul_ms"] / stats["plan_ms"])
    flops = 3 * 2 * 64 * (5 * 16 + 16 * 3) + 2 * 4 * 10 * 7 * 2
    assert stats["gflops_planning"] == pytest.approx(flops / (stats["plan_ms"] / 1000) / 1e9)


def test_products_are_recorded_in_inference_mode():
    # predict plans in inference mode, where linear and matmul reach the recorder undecomposed.
    net = nn.Sequential(nn.Linear(5, 16), nn.ReLU(), nn.Linear(16, 3))
    x, y, z = th.randn(2, 32, 5), th.randn(4, 10, 7), th.randn(7, 6)

    def plan() -> None:
        with th.inference_mode():
            net(x)  # two linear
            y @ z  # one matmul, the (7, 6) operand broadcast over the batch of 4

    stats = planning_throughput(plan, repeats=3)
    assert stats["n_matmuls"] == 3
    flops = 2 * 64 * (5 * 16 + 16 * 3) + 2 * 4 * 10 * 7 * 6
    assert stats["gflops_planning"] == pytest.approx(flops / (stats["plan_ms"] / 1000) / 1e9)


def test_a_call_without_matrix_products_is_refused():
    with pytest.raises(ValueError, match="no matrix multiplication"):
        planning_throughput(lambda: th.ones(3).sum())
