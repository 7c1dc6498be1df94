"""
Train with the RL Zoo: ``python -m sb3_dvpmc.train --algo dvpmc --env InvertedPendulum-v5``.

rl_zoo3's own ``train`` (every flag of ``python -m rl_zoo3.train``: ``-n``, ``--seed``, ``-f``,
``-tb``, ``--eval-freq``, ``-params``, ``-conf``, ``-optimize``, ``--storage``, ...) with our
algorithms registered next to the Zoo's and our hyperparameter files as defaults
(see :mod:`sb3_dvpmc.zoo`). Runs land in the Zoo's layout, ``<log-folder>/<algo>/<env>_<id>/``.
"""

import rl_zoo3.train

from sb3_dvpmc.zoo import ExperimentManager, register


def main() -> None:
    """Run rl_zoo3's ``train`` on the command line of this process, with our algorithms registered."""
    register()
    # rl_zoo3.train builds its ExperimentManager by this module-level name.
    rl_zoo3.train.ExperimentManager = ExperimentManager  # type: ignore[misc]
    rl_zoo3.train.train()


if __name__ == "__main__":
    main()
