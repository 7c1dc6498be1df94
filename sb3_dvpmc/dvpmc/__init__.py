from sb3_dvpmc.dvpmc.dvpmc import DVPMC
from sb3_dvpmc.dvpmc.policies import DVPMCPolicy, MlpPolicy

__all__ = ["DVPMC", "DVPMCPolicy", "MlpPolicy"]
