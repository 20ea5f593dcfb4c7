"""PyBullet's terrains: the ground it collides with is the height query's, and feet stand on it."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
import torch
from lapp_backends.pybullet import PybulletBackend
from lapp_backends.pybullet.terrain import TERRAIN_GROUP

from lapp_cli.spec.models import SimSpec

torch.set_num_threads(1)

pytestmark = pytest.mark.integration


STILL_START = {"joint_pos_scale": (1.0, 1.0), "base_vel": 0.0}  # exactly the default pose, at rest


# ---------------------------------------------------------------- terrains
@pytest.mark.parametrize("kind", ["stairs", "obstacles", "slope", "wave"])
def test_pybullet_ground_is_the_height_query(kind: str) -> None:
    """Rays that see the terrain alone (its collision group) hit it at ``ground_height``, robots present."""
    backend = PybulletBackend(SimSpec(num_envs=2, terrain={"type": kind, "rows": 2, "cols": 2, "difficulty": 0.9}))
    rng = np.random.default_rng(1)
    hx, hy = backend.terrain.half_extent
    x, y = rng.uniform(-hx - 1, hx + 1, 3000), rng.uniform(-hy - 1, hy + 1, 3000)
    x[:2], y[:2] = backend.state["base_pos"][:, 0].numpy(), backend.state["base_pos"][:, 1].numpy()  # under robots
    cid = backend.clients[0]
    hits = p.rayTestBatch(np.column_stack([x, y, np.full_like(x, 5.0)]).tolist(),
                          np.column_stack([x, y, np.full_like(x, -1.0)]).tolist(),
                          collisionFilterMask=TERRAIN_GROUP, physicsClientId=cid)
    z = np.array([h[3][2] for h in hits])
    expected = backend.ground_height(torch.from_numpy(x), torch.from_numpy(y)).numpy()
    assert np.abs(z - expected).max() < 1e-4  # exact up to ray precision and points on box edges
    assert np.ptp(expected) > 0.05  # the terrain is not flat
    backend.close()


@pytest.mark.parametrize("kind", ["stairs", "slope", "wave"])
def test_feet_stand_where_the_height_query_says_the_ground_is(kind: str) -> None:
    backend = PybulletBackend(SimSpec(num_envs=4, init=STILL_START, terrain={"type": kind, "difficulty": 0.5},
                                      termination={"base_contact": False}))
    # off the flat spawn platform, 1.6-2.2 m from the tile centres: on the treads / the slope
    rows = np.arange(4)
    xy = backend.terrain.origins[rows] + np.array([[1.6, 0.3], [-2.2, 0.0], [0.2, 1.9], [-0.4, -1.7]])
    z = backend.terrain.height(xy[:, 0], xy[:, 1]) + 0.42
    backend._place(rows, np.column_stack([xy, z]), np.tile([1.0, 0, 0, 0], (4, 1)),
                   np.tile(backend.default_joint_pos, (4, 1)), np.zeros((4, 3)), np.zeros((4, 3)))
    assert np.ptp(backend.terrain.height(xy[:, 0], xy[:, 1])) > 0.05 or kind == "wave"
    planted = []
    for _ in range(40):
        result = backend.step(torch.zeros(4, 12))
        assert not result.dones.any()
        down = backend.state["feet_contacts"] > 0
        planted.append(backend.state["feet_heights"][down])
    planted = torch.cat(planted[10:])
    assert len(planted) > 60
    # a foot in contact is on the ground the query reports (or against a riser, above the tread below it);
    # Bullet resolves a touch-down's penetration over a few steps, a few mm at most
    assert planted.min() > -0.005
    assert (planted.abs() < 0.003).float().mean() > 0.9
    backend.close()
