"""
Replay a trained agent with the RL Zoo: ``python -m sb3_dvpmc.enjoy --algo dvpmc --env InvertedPendulum-v5 -f logs/``.

rl_zoo3's own ``enjoy`` (same flags: ``--exp-id``, ``--load-best``, ``-n``, ``--no-render``, ...)
with our algorithms registered (see :mod:`sb3_dvpmc.zoo`).
"""

import rl_zoo3.enjoy

from sb3_dvpmc.zoo import register


def main() -> None:
    """Run rl_zoo3's ``enjoy`` on the command line of this process, with our algorithms registered."""
    register()
    rl_zoo3.enjoy.enjoy()


if __name__ == "__main__":
    main()
