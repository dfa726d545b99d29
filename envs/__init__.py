"""ltbench's MuJoCo tasks and the framework they share.

This package never imports torch. Importing it is cheap: the simulator code
loads only when a task is built (``ltbench.envs.specs`` holds the registry entries).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
