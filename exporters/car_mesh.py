"""A car-shaped triangle mesh for the MuJoCo and USD exporters.

The mesh is a sedan side profile extruded across the car's width, built with
trimesh.  It fills the unit box exactly: x (forward) in [-0.5, 0.5], y (left)
in [-0.5, 0.5], z (up) in [0, 1], so the origin is the bottom centre of the
box, as in Popup's world-frame actor pose, and scaling by (length, width,
height) [m] gives a car whose axis-aligned bounds are the actor's box.
"""

from __future__ import annotations

import numpy as np

# Side profile (x forward, z up) of a unit sedan: front bumper at +0.5, roof at 1.
_PROFILE = np.array(
    [
        [-0.50, 0.00], [0.50, 0.00], [0.50, 0.42], [0.44, 0.52], [0.20, 0.60],
        [0.06, 1.00], [-0.26, 1.00], [-0.42, 0.64], [-0.50, 0.58],
    ]
)


def unit_car():
    """The unit car as a watertight ``trimesh.Trimesh`` (outward normals, positive volume)."""
    import shapely.geometry
    import trimesh

    mesh = trimesh.creation.extrude_polygon(shapely.geometry.Polygon(_PROFILE), height=1.0)
    # Extruded along +z with the profile in xy: turn the profile's y into z (rotation, so the winding stays).
    rotate = trimesh.transformations.rotation_matrix(np.pi / 2, [1.0, 0.0, 0.0])
    mesh.apply_transform(rotate)
    mesh.apply_translation([0.0, 0.5, 0.0])
    return mesh


ACTOR_COLOURS = ((0.85, 0.15, 0.1), (0.1, 0.35, 0.85), (0.95, 0.7, 0.1), (0.2, 0.7, 0.3), (0.6, 0.2, 0.7),
                 (0.1, 0.7, 0.75))
"""Display colours of the reconstructed actors, in scene order (RGB, 0-1)."""
EGO_COLOUR = (0.9, 0.9, 0.9)


def actor_colour(kind: str, i: int) -> tuple[float, float, float]:
    """The display colour of the ``i``-th actor of the scene, shared by the MuJoCo and USD exports."""
    return EGO_COLOUR if kind == "ego" else ACTOR_COLOURS[i % len(ACTOR_COLOURS)]
