"""One push_box ArmEnv shared by the 9B plan tests (compiling a scene with the arm takes about a second)."""

from __future__ import annotations

import os
from functools import cache

os.environ.setdefault("MUJOCO_GL", "egl")


@cache
def push_box_env():
    """The push_box env of (seed 0, index 0) at its start state, plus that state (tests restore it)."""
    from pointworld.plan.families import make_env

    env = make_env("push_box", 0, 0)
    return env, env.save_state()


def fresh(env_and_state):
    """Restore the shared env to its start state and re-capture, so tests do not see each other's motion."""
    env, state = env_and_state
    env.restore_state(state)
    env.capture()
    return env
