"""The backend-neutral terrain (backends/terrain.py) built in a PyBullet client, so that PyBullet's ground is
exactly what ``Terrain.height`` answers.

* The infinite z = 0 plane is a ``GEOM_PLANE``; stair and obstacle boxes are static box bodies on it.
* Slope and wave are a ``GEOM_HEIGHTFIELD``.  PyBullet centres a height field on its height range (so the
  body is raised by (max + min) / 2 to make the heights absolute) and splits each cell along the other
  diagonal from MuJoCo's; the field is therefore handed over turned by 90 degrees about z (a quarter turn
  maps one diagonal family of the square grid onto the other), which makes every triangle the one that
  ``HeightField.height`` interpolates.
* The terrain has its own collision group: robots collide with it and never with each other, and ray
  casts with ``TERRAIN_GROUP`` as mask see the ground alone.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import pybullet as p

if TYPE_CHECKING:
    from lapp_backends.terrain import HeightField, Terrain

ROBOT_GROUP = 1
TERRAIN_GROUP = 2
_QUARTER_TURN = (0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4))  # x y z w, +90 deg about z


def heightfield_samples(field: HeightField) -> tuple[np.ndarray, float]:
    """(samples in PyBullet's order, centre height): the field turned a quarter turn about z.

    The turned field's local x runs along world y and its local y along world -x, so its sample
    (row j, column i) is the world sample (row i, column ncol - 1 - j).
    """
    heights = field.data.astype(np.float64) * field.z_range + field.z0  # as HeightField.height computes them
    turned = heights[:, ::-1].T
    return turned, 0.5 * (float(heights.max()) + float(heights.min()))


def add_terrain(client: int, terrain: Terrain) -> list[int]:
    """Create the ground in ``client``; returns its body ids.  Friction and restitution are 1 on the
    ground so that a contact's (product-combined) coefficients are the robot link's own."""
    bodies = [p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client),
                                physicsClientId=client)]
    for cx, cy, cz, hx, hy, hz in terrain.boxes:
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[hx, hy, hz], physicsClientId=client)
        bodies.append(p.createMultiBody(0, shape, basePosition=[cx, cy, cz], physicsClientId=client))
    field = terrain.hfield
    if field is not None:
        samples, middle = heightfield_samples(field)
        shape = p.createCollisionShape(
            p.GEOM_HEIGHTFIELD, meshScale=[field.dy, field.dx, 1.0],
            heightfieldData=samples.ravel().tolist(), numHeightfieldRows=samples.shape[1],
            numHeightfieldColumns=samples.shape[0], physicsClientId=client)
        cx, cy = field.center
        bodies.append(p.createMultiBody(0, shape, basePosition=[cx, cy, middle],
                                        baseOrientation=_QUARTER_TURN, physicsClientId=client))
    for body in bodies:
        p.setCollisionFilterGroupMask(body, -1, TERRAIN_GROUP, ROBOT_GROUP, physicsClientId=client)
        p.changeDynamics(body, -1, lateralFriction=1.0, restitution=1.0, physicsClientId=client)
    return bodies


__all__ = ["ROBOT_GROUP", "TERRAIN_GROUP", "add_terrain", "heightfield_samples"]
