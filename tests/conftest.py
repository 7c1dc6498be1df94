"""Test configuration of the sb3_dvpmc suite."""

import torch as th

# The suite runs beside other jobs on few cores: one thread keeps torch from oversubscribing them.
th.set_num_threads(1)
