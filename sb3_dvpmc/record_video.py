"""
Record a video of a trained agent with the RL Zoo, offscreen:
``python -m sb3_dvpmc.record_video --algo dvpmc --env InvertedPendulum-v5 -f logs/``.

rl_zoo3's own ``record_video`` (same flags: ``-o``, ``-n``, ``--exp-id``, ``--load-best``, ...)
with our algorithms registered (see :mod:`sb3_dvpmc.zoo`). The video is an mp4 in
``<log-folder>/<algo>/<env>_<id>/videos/`` unless ``-o`` says otherwise.

MuJoCo renders offscreen through ``MUJOCO_GL``: this command sets ``MUJOCO_GL=osmesa`` (software
rendering, Debian package ``libosmesa6``) unless it is set already, e.g. to ``egl`` on a GPU machine.
"""

import os
import runpy


def main() -> None:
    """Run rl_zoo3's ``record_video`` on the command line of this process, with our algorithms registered."""
    # MuJoCo picks its GL backend when it is first imported, so this must precede the imports below.
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    from sb3_dvpmc.zoo import register

    register()
    # rl_zoo3's record_video is a script (its code sits under ``if __name__ == "__main__"``).
    runpy.run_module("rl_zoo3.record_video", run_name="__main__")


if __name__ == "__main__":
    main()
