from sb3_dvpmc.mpcmfrl.mpcmfrl import MPCMFRL
from sb3_dvpmc.mpcmfrl.policies import MPCMFRLPolicy

__all__ = ["MPCMFRL", "MPCMFRLPolicy"]
