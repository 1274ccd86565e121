"""Headless rendering for the robot tests: MuJoCo picks its GL backend when first imported."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
