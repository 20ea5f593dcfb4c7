"""Backend-neutral terrains: geometry from a ``TerrainSpec`` and an exact ground-height query.

The world is a grid of ``rows x cols`` square tiles centred on the origin (rows along x, cols along y), on an
infinite plane at z = 0 that also serves as the border.  Envs are spread over the tiles and spawn at a
tile centre, on a flat platform (``PLATFORM`` m square) where the terrain has one.

Geometry, chosen so that ``height(x, y)`` is exactly what a simulator sees:

* plane — the plane alone.
* stairs (pyramid, rising towards the tile centre) and obstacles (raised blocks) — axis-aligned boxes
  standing on the plane, so treads are flat and risers vertical.  The query is the highest box top
  containing the point; it is exact everywhere except exactly on a box edge.
* slope (pyramid, rising towards the centre) and wave — a height field sampled every ``HFIELD_RESOLUTION``
  m, stored as MuJoCo stores it (float32 values in [0, 1] times a z range).  The query interpolates the
  samples on the same triangles MuJoCo uses (each cell split along its (r, c)-(r+1, c+1) diagonal), so it
  is exact everywhere on the field.

Difficulty scales every height parameter linearly (0 = flat, 1 = the spec's full value), the same on all
tiles; obstacle placement is random per tile (seeded).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from lapp_backends.rotations import namespace

if TYPE_CHECKING:
    from lapp_cli.spec.models import TerrainSpec

HFIELD_RESOLUTION = 0.1  # m between height-field samples
PLATFORM = 2.0  # side of the flat spawn square at each tile centre, m
MIN_BOX_HEIGHT = 1e-3  # boxes lower than this are left out (difficulty 0 -> a plain plane)


@dataclass(frozen=True)
class HeightField:
    """Samples on a regular grid; ``data[r, c]`` lies at x = x0 + c * dx, y = y0 + r * dy."""

    x0: float
    y0: float
    dx: float
    dy: float
    z0: float  # height of data value 0
    z_range: float  # height of data value 1 minus z0
    data: np.ndarray  # float32 (nrow, ncol) in [0, 1], as MuJoCo stores hfield_data

    @property
    def nrow(self) -> int:
        return int(self.data.shape[0])

    @property
    def ncol(self) -> int:
        return int(self.data.shape[1])

    @property
    def half_x(self) -> float:
        return 0.5 * self.dx * (self.ncol - 1)

    @property
    def half_y(self) -> float:
        return 0.5 * self.dy * (self.nrow - 1)

    @property
    def center(self) -> tuple[float, float]:
        return self.x0 + self.half_x, self.y0 + self.half_y

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return ((x >= self.x0) & (x <= self.x0 + 2 * self.half_x)
                & (y >= self.y0) & (y <= self.y0 + 2 * self.half_y))

    def height(self, x: Any, y: Any, z: Any) -> Any:
        """Interpolated height at points inside the field (callers mask the rest); ``z`` is ``heights()`` in
        the kind of ``x`` (numpy, or torch on its device)."""
        xp = namespace(x)
        u = xp.clip((x - self.x0) / self.dx, 0.0, self.ncol - 1.0)
        v = xp.clip((y - self.y0) / self.dy, 0.0, self.nrow - 1.0)
        c = xp.clip(xp.astype(u, xp.int64), None, self.ncol - 2)
        r = xp.clip(xp.astype(v, xp.int64), None, self.nrow - 2)
        fx, fy = u - c, v - r
        h00, h11 = z[r, c], z[r + 1, c + 1]
        h10, h01 = z[r, c + 1], z[r + 1, c]  # (row r, col c+1) and (row r+1, col c)
        lower = fx >= fy  # the triangle below the diagonal
        return xp.where(lower, (1 - fx) * h00 + (fx - fy) * h10 + fy * h11,
                        (1 - fy) * h00 + (fy - fx) * h01 + fx * h11)

    def heights(self) -> np.ndarray:
        """The samples in metres (float64)."""
        return self.data.astype(np.float64) * self.z_range + self.z0


@dataclass(frozen=True)
class Terrain:
    kind: str
    tile_size: float
    rows: int
    cols: int
    origins: np.ndarray  # (rows * cols, 2) tile centres x, y; tile k = row * cols + col
    boxes: np.ndarray  # (nbox, 6) centre x y z, half-extents x y z; axis-aligned, standing on z = 0
    hfield: HeightField | None
    has_platform: bool  # a flat PLATFORM square at each tile centre
    tile_boxes: np.ndarray = field(init=False, repr=False)  # (tiles, k, 5) x0 x1 y0 y1 top, for the query
    # the query's tables as torch tensors, per (device, dtype): a device-filled backend's query stays there
    _tensors: dict[Any, tuple[Any, Any]] = field(init=False, repr=False, compare=False, default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tile_boxes", self._group_boxes())

    def _tables(self, like: Any) -> tuple[Any, Any]:
        """``tile_boxes`` and the height-field samples in the kind of ``like`` (numpy float64, or torch)."""
        z = self.hfield.heights() if self.hfield is not None else None
        if isinstance(like, np.ndarray):
            return self.tile_boxes, z
        key = (like.device, like.dtype)
        if key not in self._tensors:
            import torch

            self._tensors[key] = tuple(None if t is None else torch.as_tensor(t, dtype=like.dtype, device=like.device)
                                       for t in (self.tile_boxes, z))
        return self._tensors[key]

    @property
    def num_tiles(self) -> int:
        return self.rows * self.cols

    @property
    def half_extent(self) -> tuple[float, float]:
        return 0.5 * self.rows * self.tile_size, 0.5 * self.cols * self.tile_size

    def tile_of(self, x: Any, y: Any) -> Any:
        """Index of the tile under each point, -1 outside the grid (numpy or torch)."""
        xp = namespace(x)
        hx, hy = self.half_extent
        r = xp.astype(xp.floor((x + hx) / self.tile_size), xp.int64)
        c = xp.astype(xp.floor((y + hy) / self.tile_size), xp.int64)
        inside = (r >= 0) & (r < self.rows) & (c >= 0) & (c < self.cols)
        return xp.where(inside, r * self.cols + c, -1)

    def height(self, x: Any, y: Any) -> Any:
        """Exact ground height under world points (x, y), any matching shapes: float64 numpy for numbers and
        numpy arrays; for torch tensors a tensor of their dtype on their device (no host copy)."""
        if not hasattr(x, "detach"):  # anything but a torch tensor: float64 numpy, as it always was
            x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        xp = namespace(x)
        boxes, z = self._tables(x)
        h = xp.zeros_like(x)
        if len(self.boxes):
            h = xp.maximum(h, self._box_height(x, y, boxes))
        if self.hfield is not None:
            inside = self.hfield.contains(x, y)
            h = xp.where(inside, xp.maximum(h, self.hfield.height(x, y, z)), h)
        return h

    def _box_height(self, x: Any, y: Any, tile_boxes: Any) -> Any:
        xp = namespace(x)
        tile = self.tile_of(x, y)
        b = tile_boxes[xp.clip(tile, 0, None)]  # (..., k, 5): x0 x1 y0 y1 top
        xe, ye = x[..., None], y[..., None]
        inside = (xe > b[..., 0]) & (xe < b[..., 1]) & (ye > b[..., 2]) & (ye < b[..., 3])
        top = xp.max(xp.where(inside, b[..., 4], 0.0), axis=-1)  # every tile has k >= 1 (padded) boxes
        return xp.where(tile >= 0, top, 0.0)

    def _group_boxes(self) -> np.ndarray:
        # each box lies inside one tile: group them per tile, padded with boxes that contain nothing
        cx, cy, cz, hx, hy, hz = self.boxes.T
        tile = self.tile_of(cx, cy)
        k = max(1, int(np.bincount(tile, minlength=self.num_tiles).max())) if len(tile) else 1
        out = np.zeros((self.num_tiles, k, 5))
        out[..., 0] = out[..., 1] = np.inf
        fill = np.zeros(self.num_tiles, dtype=np.int64)
        for i, t in enumerate(tile):
            out[t, fill[t]] = (cx[i] - hx[i], cx[i] + hx[i], cy[i] - hy[i], cy[i] + hy[i], cz[i] + hz[i])
            fill[t] += 1
        return out


def build_terrain(spec: TerrainSpec, seed: int = 0) -> Terrain:
    """The terrain a spec describes; obstacle placement is drawn from ``seed``."""
    rows, cols, size = spec.rows, spec.cols, spec.tile_size
    hx, hy = 0.5 * rows * size, 0.5 * cols * size
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    origins = np.stack([(r.ravel() + 0.5) * size - hx, (c.ravel() + 0.5) * size - hy], axis=1)
    boxes = np.zeros((0, 6))
    hfield = None
    d = spec.difficulty
    if spec.type == "stairs":
        step = d * spec.step_height
        boxes = np.concatenate([_stair_boxes(o, size, spec.step_width, step) for o in origins])
    elif spec.type == "obstacles":
        rng = np.random.default_rng(seed)
        boxes = np.concatenate([_obstacle_boxes(o, size, spec, rng) for o in origins])
    elif spec.type in ("slope", "wave"):
        nx = round(rows * size / HFIELD_RESOLUTION) + 1
        ny = round(cols * size / HFIELD_RESOLUTION) + 1
        xs = np.linspace(-hx, hx, nx)
        ys = np.linspace(-hy, hy, ny)
        gx, gy = np.meshgrid(xs, ys)  # (ny, nx): rows along y, as the field stores them
        if spec.type == "slope":
            z = _slope_heights(gx, gy, size, hx, hy, d * spec.slope)
        else:
            z = _wave_heights(gx, gy, hx, hy, d * spec.amplitude, spec.wavelength)
        if z.max() >= MIN_BOX_HEIGHT:  # else the plane alone
            hfield = _to_field(z, -hx, -hy, xs[1] - xs[0], ys[1] - ys[0])
    boxes = boxes[boxes[:, 5] * 2 >= MIN_BOX_HEIGHT] if len(boxes) else boxes
    return Terrain(kind=spec.type, tile_size=size, rows=rows, cols=cols, origins=origins, boxes=boxes,
                   hfield=hfield, has_platform=spec.type in ("stairs", "obstacles", "slope"))


def _stair_boxes(origin: np.ndarray, size: float, width: float, step: float) -> np.ndarray:
    """Nested squares, each one step higher, up to the central platform."""
    n = int((0.5 * size - 0.5 * PLATFORM) // width)
    out = []
    for k in range(1, n + 1):
        half = 0.5 * size - k * width
        top = k * step
        out.append((origin[0], origin[1], 0.5 * top, half, half, 0.5 * top))
    return np.array(out).reshape(-1, 6)


def _obstacle_boxes(origin: np.ndarray, size: float, spec: TerrainSpec, rng: np.random.Generator
                    ) -> np.ndarray:
    """Random raised blocks inside the tile, keeping the spawn platform clear."""
    top_max = spec.difficulty * spec.obstacle_height
    out: list[tuple[float, ...]] = []
    tries = 0
    while len(out) < spec.num_obstacles and tries < 50 * max(1, spec.num_obstacles):
        tries += 1
        sx, sy = rng.uniform(*spec.obstacle_size, size=2)
        cx = rng.uniform(-0.5 * size + 0.5 * sx, 0.5 * size - 0.5 * sx)
        cy = rng.uniform(-0.5 * size + 0.5 * sy, 0.5 * size - 0.5 * sy)
        clear = 0.5 * PLATFORM
        if abs(cx) < clear + 0.5 * sx and abs(cy) < clear + 0.5 * sy:
            continue
        top = top_max * rng.uniform(0.5, 1.0)
        out.append((origin[0] + cx, origin[1] + cy, 0.5 * top, 0.5 * sx, 0.5 * sy, 0.5 * top))
    return np.array(out).reshape(-1, 6)


def _slope_heights(gx: np.ndarray, gy: np.ndarray, size: float, hx: float, hy: float, slope: float
                   ) -> np.ndarray:
    """Per tile, rising at ``slope`` from the tile edge up to the central platform."""
    lx = np.mod(gx + hx, size) - 0.5 * size
    ly = np.mod(gy + hy, size) - 0.5 * size
    # the last sample sits on the far edge, where mod wraps to the tile start: both are height 0
    dist_to_edge = 0.5 * size - np.maximum(np.abs(lx), np.abs(ly))
    return slope * np.clip(dist_to_edge, 0.0, 0.5 * (size - PLATFORM))


def _wave_heights(gx: np.ndarray, gy: np.ndarray, hx: float, hy: float, amplitude: float,
                  wavelength: float) -> np.ndarray:
    """Crossed sine waves in [0, 2 * amplitude], faded out over one wavelength at the grid border."""
    k = 2 * np.pi / wavelength
    z = amplitude * (1.0 + 0.5 * (np.sin(k * (gx + hx)) + np.sin(k * (gy + hy))))
    edge = np.minimum(np.minimum(gx + hx, hx - gx), np.minimum(gy + hy, hy - gy))
    return z * np.clip(edge / wavelength, 0.0, 1.0)


def _to_field(z: np.ndarray, x0: float, y0: float, dx: float, dy: float) -> HeightField:
    lo, hi = float(z.min()), float(z.max())
    span = max(hi - lo, 1e-6)
    data = ((z - lo) / span).astype(np.float32)
    return HeightField(x0=x0, y0=y0, dx=dx, dy=dy, z0=lo, z_range=span, data=data)


__all__ = ["HFIELD_RESOLUTION", "PLATFORM", "HeightField", "Terrain", "build_terrain"]
