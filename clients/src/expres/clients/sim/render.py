"""Offscreen rendering with quality presets.

On a CPU-only machine (Mesa through EGL) the cost of a frame is dominated by shadows, multisampling and
the 134k-triangle visual meshes of the arm, not by resolution. The fast preset therefore draws the arm's
collision meshes, with shadows, skybox and multisampling off: a 224x224 frame costs a few milliseconds
instead of about a hundred. Reflections stay on when the domain has a reflective surface, because there
they are the point of the domain. The full preset is for videos and figures.
"""

from __future__ import annotations

from typing import Literal

import mujoco
import numpy as np

from expres.clients.sim import robot

RenderQuality = Literal["fast", "full"]
RENDER_QUALITIES: tuple[RenderQuality, ...] = ("fast", "full")


class CameraRenderer:
    """Renders named cameras of one model at one resolution and quality."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int, quality: RenderQuality) -> None:
        if quality not in RENDER_QUALITIES:
            raise ValueError(f"render_quality must be one of {list(RENDER_QUALITIES)}, got {quality!r}")
        self.quality = quality
        model.vis.quality.offsamples = 0 if quality == "fast" else 4
        self._renderer = mujoco.Renderer(model, height=height, width=width)
        self._option = mujoco.MjvOption()
        groups = self._option.geomgroup
        groups[:] = 0
        groups[robot.GROUP_SCENE] = 1
        groups[robot.GROUP_ARM_COLLISION if quality == "fast" else robot.GROUP_ARM_VISUAL] = 1
        self._model = model
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = quality == "full"
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
        flags[mujoco.mjtRndFlag.mjRND_HAZE] = False

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        # Checked per frame: a domain switched at reset may have made a surface reflective.
        reflective = self.quality == "full" or bool(np.any(self._model.mat_reflectance > 0.0))
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = reflective
        self._renderer.update_scene(data, camera=camera, scene_option=self._option)
        return self._renderer.render()

    def close(self) -> None:
        self._renderer.close()
