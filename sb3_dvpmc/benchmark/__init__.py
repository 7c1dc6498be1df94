"""
The benchmark, ``python -m sb3_dvpmc.benchmark`` (the command is documented in its ``__main__``):
:mod:`~sb3_dvpmc.benchmark.protocol` builds and runs the algorithms, :mod:`~sb3_dvpmc.benchmark.runs`
stores the runs, :mod:`~sb3_dvpmc.benchmark.stats` computes the statistics over seeds and
:mod:`~sb3_dvpmc.benchmark.report` writes the tables and the plot.
"""

from sb3_dvpmc.benchmark.protocol import make_algo, measure_latency, run_one

__all__ = ["make_algo", "measure_latency", "run_one"]
