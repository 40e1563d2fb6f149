"""Heightfield terrains (HIMLoco's mix) generated in NumPy from a seed, and height look-ups in JAX.

The map is a grid of ``num_rows`` difficulty levels (along x, difficulty d = row / num_rows) by
``num_cols`` terrain-type columns (along y), each tile ``tile_size`` metres square with a flat
platform at its centre where robots spawn, surrounded by a flat border. Heights are sampled on a
regular grid with spacing ``horizontal_scale``; ``heights[iy, ix]`` is the height at
``(ix * hs, iy * hs)``, which is exactly MuJoCo's heightfield layout for a geom whose corner sits at
the world origin (see `piploco.go1.model.go1_model`).

Look-ups use bilinear interpolation on that grid, the same surface MuJoCo's prisms describe along
the grid lines, so base height and the 187-point height scan need no ray casts; or, for the scan and
the base height as HIMLoco reads them, the lowest of three neighbouring samples
(``TerrainConfig.height_sampling``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

TERRAIN_TYPES = ("smooth_slope", "rough_slope", "stairs_up", "stairs_down", "discrete")
# HIMLoco's mix (its legged_gym terrain config, terrain_proportions), in TERRAIN_TYPES order.
HIMLOCO_PROPORTIONS = (0.1, 0.2, 0.3, 0.3, 0.1)
PLATFORM_SIZE = 3.0
STAIR_WIDTH = 0.30

# 17 x 11 scan grid in the base's yaw frame: x in -0.8..0.8, y in -0.5..0.5, step 0.1 (187 points).
_SCAN_X = np.linspace(-0.8, 0.8, 17)
_SCAN_Y = np.linspace(-0.5, 0.5, 11)
SCAN_POINTS = np.stack(np.meshgrid(_SCAN_X, _SCAN_Y, indexing="ij"), -1).reshape(-1, 2).astype(np.float32)
# HIMLoco's base-height region (_init_base_height_points): 7 x 9 points, x in -0.15..0.15, y in -0.2..0.2.
BASE_HEIGHT_POINTS = (
    np.stack(np.meshgrid(np.linspace(-0.15, 0.15, 7), np.linspace(-0.2, 0.2, 9), indexing="ij"), -1)
    .reshape(-1, 2)
    .astype(np.float32)
)


@struct.dataclass
class Terrain:
    """What jitted code needs of the terrain. ``heights`` is ``None``-like (1x1 zeros) for flat ground."""

    heights: jax.Array  # [ny, nx] metres
    origins: jax.Array  # [num_rows, num_cols, 3] spawn point of each tile (centre, on the platform)
    col_types: jax.Array  # [num_cols] int index into TERRAIN_TYPES (-1 for flat)
    horizontal_scale: float = struct.field(pytree_node=False, default=0.1)
    flat: bool = struct.field(pytree_node=False, default=True)

    @property
    def num_rows(self) -> int:
        return self.origins.shape[0]

    @property
    def num_cols(self) -> int:
        return self.origins.shape[1]


def column_types(num_cols: int, proportions: tuple[float, ...]) -> np.ndarray:
    """Terrain type of each column: the cumulative proportions split [0, 1) over the columns."""
    edges = np.cumsum(proportions) / np.sum(proportions)
    centres = (np.arange(num_cols) + 0.5) / num_cols
    return np.searchsorted(edges, centres, side="right").clip(0, len(proportions) - 1)


def _pyramid_slope(n: int, hs: float, slope: float) -> np.ndarray:
    """Heights rising linearly (``slope`` m/m) from the tile edge to a flat central platform."""
    c = (n - 1) / 2
    idx = np.arange(n)
    dist_to_edge = np.minimum(idx, n - 1 - idx) * hs
    d = np.minimum(dist_to_edge[:, None], dist_to_edge[None, :])
    top = c * hs - PLATFORM_SIZE / 2
    return slope * np.minimum(d, top)


def _pyramid_stairs(n: int, hs: float, step: float) -> np.ndarray:
    """Concentric square steps of ``STAIR_WIDTH``; ``step`` > 0 rises towards the centre."""
    idx = np.arange(n)
    dist_to_edge = np.minimum(idx, n - 1 - idx) * hs
    d = np.minimum(dist_to_edge[:, None], dist_to_edge[None, :])
    top = n * hs / 2 - PLATFORM_SIZE / 2
    rings = np.floor(np.minimum(d, top) / STAIR_WIDTH)
    return step * rings


def _discrete(n: int, hs: float, height: float, rng: np.random.Generator) -> np.ndarray:
    """Random rectangles 1-2 m wide with heights in {-h, -h/2, h/2, h}; flat central platform."""
    h = np.zeros((n, n))
    for _ in range(20):
        w, l = rng.integers(int(1.0 / hs), int(2.0 / hs) + 1, size=2)
        i, j = rng.integers(0, n - 1, size=2)
        h[i : i + w, j : j + l] = rng.choice([-height, -height / 2, height / 2, height])
    c, p = n // 2, int(PLATFORM_SIZE / hs / 2)
    h[c - p : c + p + 1, c - p : c + p + 1] = 0.0
    return h


def tile_heights(kind: str, difficulty: float, n: int, hs: float, rng: np.random.Generator) -> np.ndarray:
    """Heights [n, n] of one tile of a terrain type at difficulty in [0, 1]."""
    if kind == "smooth_slope":
        return _pyramid_slope(n, hs, 0.4 * difficulty)
    if kind == "rough_slope":
        amp = 0.01 + 0.07 * difficulty
        return _pyramid_slope(n, hs, 0.4 * difficulty) + rng.uniform(-amp, amp, (n, n))
    if kind == "stairs_up":  # a pit: walking out of the platform climbs up
        return -_pyramid_stairs(n, hs, 0.05 + 0.18 * difficulty)
    if kind == "stairs_down":  # a pyramid: walking out of the platform steps down
        return _pyramid_stairs(n, hs, 0.05 + 0.18 * difficulty)
    if kind == "discrete":
        return _discrete(n, hs, 0.05 + 0.1 * difficulty, rng)
    raise ValueError(f"unknown terrain type {kind!r}; expected one of {TERRAIN_TYPES}")


def generate(
    num_rows: int,
    num_cols: int,
    tile_size: float,
    horizontal_scale: float,
    border: float,
    proportions: tuple[float, ...],
    seed: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(heights [ny, nx], origins [rows, cols, 3], column types [cols]) of a curriculum map."""
    rng = np.random.default_rng(seed)
    n = int(round(tile_size / horizontal_scale))
    b = int(round(border / horizontal_scale))
    heights = np.zeros((num_cols * n + 2 * b + 1, num_rows * n + 2 * b + 1), np.float32)
    types = column_types(num_cols, proportions)
    origins = np.zeros((num_rows, num_cols, 3), np.float32)
    for row in range(num_rows):
        for col in range(num_cols):
            tile = tile_heights(TERRAIN_TYPES[types[col]], row / num_rows, n, horizontal_scale, rng)
            y0, x0 = b + col * n, b + row * n
            heights[y0 : y0 + n, x0 : x0 + n] = tile.T  # tile is [x, y]; the map is [y, x]
            cx, cy = (x0 + n / 2) * horizontal_scale, (y0 + n / 2) * horizontal_scale
            origins[row, col] = (cx, cy, tile[n // 2, n // 2])
    return heights, origins, types


def step_down(height: float, distance: float, horizontal_scale: float, length: float = 14.0, width: float = 6.0):
    """(heights [ny, nx], origins [1, 1, 3], column types [1]) of a platform ``height`` m high that
    ends ``distance`` m ahead (+x) of the spawn point, with flat ground ``length`` m long below it."""
    hs = horizontal_scale
    nx, ny = int(round(length / hs)) + 1, int(round(width / hs)) + 1
    spawn = np.array([2.0, width / 2, height], np.float32)
    heights = np.zeros((ny, nx), np.float32)
    heights[:, np.arange(nx) * hs < spawn[0] + distance] = height
    return heights, spawn.reshape(1, 1, 3), np.full(1, -1)


def flat_terrain() -> Terrain:
    return Terrain(
        heights=jnp.zeros((2, 2)),
        origins=jnp.zeros((1, 1, 3)),
        col_types=jnp.full((1,), -1, jnp.int32),
        flat=True,
    )


def height_at(terrain: Terrain, xy: jax.Array, sampling: str = "bilinear") -> jax.Array:
    """Terrain height at world points ``xy`` [..., 2]; 0 off the map or when flat. ``sampling``
    'bilinear' interpolates the grid; 'himloco' takes the lowest of the sample at the point's cell corner
    (floor index) and its +x and +y neighbours, as HIMLoco's ``_get_heights``."""
    if sampling not in ("bilinear", "himloco"):
        raise ValueError(f"height sampling must be 'bilinear' or 'himloco', got {sampling!r}")
    if terrain.flat:
        return jnp.zeros(xy.shape[:-1])
    ny, nx = terrain.heights.shape
    g = xy / terrain.horizontal_scale
    gx = jnp.clip(g[..., 0], 0.0, nx - 1.001)
    gy = jnp.clip(g[..., 1], 0.0, ny - 1.001)
    ix, iy = jnp.floor(gx).astype(jnp.int32), jnp.floor(gy).astype(jnp.int32)
    fx, fy = gx - ix, gy - iy
    h = terrain.heights
    h00, h01 = h[iy, ix], h[iy, ix + 1]
    h10, h11 = h[iy + 1, ix], h[iy + 1, ix + 1]
    if sampling == "himloco":
        return jnp.minimum(jnp.minimum(h00, h01), h10)
    return (1 - fy) * ((1 - fx) * h00 + fx * h01) + fy * ((1 - fx) * h10 + fx * h11)


def height_scan(
    terrain: Terrain,
    base_pos: jax.Array,
    yaw: jax.Array,
    points: np.ndarray = SCAN_POINTS,
    sampling: str = "bilinear",
) -> jax.Array:
    """Heights [P] under ``points`` [P, 2] (base yaw frame; default the 187-point scan) around the base,
    read as `height_at` ``sampling`` says."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    pts = jnp.asarray(points)
    world = base_pos[:2] + jnp.stack([c * pts[:, 0] - s * pts[:, 1], s * pts[:, 0] + c * pts[:, 1]], -1)
    return height_at(terrain, world, sampling)
