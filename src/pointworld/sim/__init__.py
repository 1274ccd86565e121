"""pointworld.sim: MuJoCo scenes, scripted interactions, rendering, exact ground-truth flows, clip filter, generator.

MuJoCo chooses its OpenGL backend when it is first imported; headless EGL is the default here unless
MUJOCO_GL is already set (e.g. to osmesa).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
