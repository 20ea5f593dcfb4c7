"""Terrains: the ground-height query against MuJoCo's own ray casts, and the layout of tiles and spawns."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lapp_backends.mujoco import MujocoBackend
from lapp_backends.terrain import PLATFORM, build_terrain

from lapp_cli.spec.models import SimSpec, TerrainSpec

torch.set_num_threads(1)


KINDS = ["plane", "stairs", "obstacles", "slope", "wave"]


def _terrain(kind: str) -> TerrainSpec:
    return TerrainSpec(type=kind, rows=2, cols=3, tile_size=6.0, difficulty=1.0, num_obstacles=15)


def _away_from_box_edges(terrain, x: np.ndarray, y: np.ndarray, margin: float) -> np.ndarray:
    keep = np.ones(x.shape, dtype=bool)
    for cx, cy, _, hx, hy, _ in terrain.boxes:
        for edge, coord in ((cx - hx, x), (cx + hx, x), (cy - hy, y), (cy + hy, y)):
            keep &= np.abs(coord - edge) > margin
    return keep


@pytest.mark.integration
@pytest.mark.parametrize("kind", KINDS)
def test_height_query_matches_mujoco_ray_casts(kind: str) -> None:
    backend = MujocoBackend(SimSpec(num_envs=1, terrain=_terrain(kind)))
    terrain = backend.terrain
    rng = np.random.default_rng(1)
    hx, hy = terrain.half_extent
    x = rng.uniform(-hx - 1.0, hx + 1.0, 4000)  # the whole grid and some border
    y = rng.uniform(-hy - 1.0, hy + 1.0, 4000)
    keep = _away_from_box_edges(terrain, x, y, 1e-3)
    x, y = x[keep], y[keep]
    top = 5.0
    points = np.stack([x, y, np.full_like(x, top)], axis=1)
    down = np.array([0.0, 0.0, -1.0])
    terrain_only = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)  # geom group 0: the robot is group 1
    dist, geom = backend.batch.ray(points, down, geomgroup=terrain_only, ids=[0])
    assert (geom[0] >= 0).all()
    hit = top - dist[0]
    query = terrain.height(x, y)
    assert np.abs(hit - query).max() < 1e-6
    if kind != "plane":
        assert np.ptp(query) > 0.05  # the terrain is really there
    got = backend.ground_height(torch.from_numpy(x), torch.from_numpy(y))
    assert torch.allclose(got.double(), torch.from_numpy(query), atol=1e-6)


@pytest.mark.unit
def test_shapes_follow_the_spec() -> None:
    spec = _terrain("stairs")
    stairs = build_terrain(spec)
    centre = stairs.origins[0]
    steps = int((0.5 * spec.tile_size - 0.5 * PLATFORM) // spec.step_width)
    assert stairs.height(centre[0], centre[1]) == pytest.approx(steps * spec.step_height)
    edge = centre + np.array([0.5 * spec.tile_size - 0.5 * spec.step_width, 0.0])
    assert stairs.height(edge[0], edge[1]) == 0.0  # the outermost tread is the ground
    assert stairs.height(edge[0] - spec.step_width, edge[1]) == pytest.approx(spec.step_height)

    slope = build_terrain(_terrain("slope"))
    top = slope.height(*slope.origins[0])
    assert top == pytest.approx(spec.slope * 0.5 * (spec.tile_size - PLATFORM), rel=1e-6)

    wave = build_terrain(_terrain("wave"))
    x, y = np.meshgrid(np.linspace(-6, 6, 200), np.linspace(-9, 9, 200))
    h = wave.height(x, y)
    assert h.min() >= -1e-9 and h.max() <= 2 * spec.amplitude + 1e-6

    easy = build_terrain(TerrainSpec(type="stairs", difficulty=0.0))
    assert len(easy.boxes) == 0  # difficulty 0 is flat

    obstacles = build_terrain(_terrain("obstacles"), seed=4)
    assert len(obstacles.boxes) == 6 * 15
    near = obstacles.origins[:, None, :] + np.linspace(-0.4 * PLATFORM, 0.4 * PLATFORM, 9)[:, None]
    assert (obstacles.height(near[..., 0], near[..., 1]) == 0).all()  # spawn platforms stay clear
    assert not np.array_equal(obstacles.boxes, build_terrain(_terrain("obstacles"), seed=5).boxes)


@pytest.mark.integration
@pytest.mark.parametrize("kind", ["stairs", "slope", "wave"])
def test_envs_spread_over_tiles_and_spawn_above_the_ground(kind: str) -> None:
    backend = MujocoBackend(SimSpec(num_envs=12, terrain=_terrain(kind), init={"base_vel": 0.0}))
    tiles = backend.terrain.tile_of(backend.state["base_pos"][:, 0].double().numpy(),
                                    backend.state["base_pos"][:, 1].double().numpy())
    assert sorted(set(tiles.tolist())) == list(range(6))
    assert torch.allclose(backend.state["base_height"][:, 0], torch.full((12,), 0.42), atol=1e-5)
    for _ in range(25):  # half a second of standing still on the spawn point
        result = backend.step(torch.zeros(12, 12))
        assert not result.dones.any()
    assert (backend.state["base_height"][:, 0] > 0.2).all()
