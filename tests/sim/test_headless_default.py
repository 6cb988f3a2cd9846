"""Rendering works with no MUJOCO_GL and no display configured: the package picks EGL before MuJoCo loads."""

from __future__ import annotations

import os
import subprocess
import sys


def test_rendering_without_mujoco_gl_or_display():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    code = (
        "import expres.clients.sim.env\n"  # the package import must come before MuJoCo's
        "from expres.clients.sim import make_env\n"
        "env = make_env('knock_over_can', 'source', image_size=32, seed=0)\n"
        "observation, _ = env.reset(seed=0)\n"
        "print(observation['image'].shape)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "(32, 32, 3)" in result.stdout
