"""Stage 3: camera-frame tracks to a world-frame scene (:func:`build_scene`).

``placement`` (where the camera is), ``actors`` (tracks to world-frame
actors), ``roads`` (the road under them), ``collisions`` (the scene's own
contact analysis), ``builder`` (the steps in order).
"""

from .builder import build_scene, build_scene_cli

__all__ = ["build_scene", "build_scene_cli"]
