"""sb3-dvpmc: model-based RL with model predictive control for Stable-Baselines3."""

import os

from sb3_dvpmc.dvpmc import DVPMC
from sb3_dvpmc.mpcmfrl import MPCMFRL

with open(os.path.join(os.path.dirname(__file__), "version.txt")) as file_handler:
    __version__ = file_handler.read().strip()

__all__ = ["DVPMC", "MPCMFRL", "__version__"]
