"""3-D terrain of a world: the height grid of ``[world.terrain]``, its exact height function and
its watertight mesh, cached on disk (numpy + trimesh, no pybullet).

**The grid.** A terrain is a regular grid of nodes ``(xs[ix], ys[iy])`` with heights
``heights[iy, ix]`` (m): the heightmap file's grid, or, for generators only, a grid covering
exactly the world bounds (spacing the largest <= ``resolution_m`` dividing each extent). The
generators' closed forms (:class:`~testbed.world.schema.TerrainLayer`) are evaluated at the nodes
and summed with the heightmap.

**The surface.** Each grid cell is two triangles split along the diagonal from node
``(ix, iy)`` to ``(ix + 1, iy + 1)``. :meth:`Terrain.height_m` is the piecewise-linear
interpolation on exactly these triangles (not a bilinear patch, which is not planar and would
differ from the mesh by up to a quarter of the cell's twist), so the mesh and the function agree
to rounding.

**The mesh.** The heightfield surface, four vertical side walls down to
``min(heights) - ground_thickness_m`` and a bottom (a fan around its centre): watertight, outward
normals, ``2 * (nx - 1) * (ny - 1)`` surface triangles plus ``6 * (nx + ny - 2)`` for walls and
bottom.

**Features.** Potholes, rocks and curb steps are *features*, each a
:class:`TerrainFeature` with a name (``pothole_3``); the heightmap and the other generators make
the *base* surface, the local ground that a feature's height is measured from (a wheel meeting a
pothole's far rim meets a step of its depth above the hole's floor). :class:`Terrain` keeps the
base heights, a label per node (the feature setting its height) and :meth:`Terrain.feature_at`.

**The cache.** :func:`build_terrain` keys a terrain by a SHA-256 of a format version, the
terrain config, the grid's extent and the heightmap file's bytes, and keeps heights, vertices and
faces in ``<cache>/terrain/<key>.npz`` (``$TESTBED_CACHE_DIR``, else ``$XDG_CACHE_HOME/testbed``
or ``~/.cache/testbed``); a second build loads that file. :data:`CACHE_STATS` counts both.

**Objects on terrain** stand on the plane of the terrain under them
(:mod:`testbed.world.placement`).
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import trimesh

from testbed.errors import ConfigError
from testbed.world.schema import TerrainConfig, TerrainLayer, WorldConfig

#: Bump when what goes into a cached terrain changes.
_FORMAT = "2"

#: How many terrains :func:`build_terrain` built from scratch and loaded from the disk cache.
CACHE_STATS: dict[str, int] = {"built": 0, "loaded": 0}


def cache_dir() -> Path:
    """The terrain cache: ``$TESTBED_CACHE_DIR/terrain``, else the XDG cache's ``testbed``."""
    env = os.environ.get("TESTBED_CACHE_DIR")
    if env:
        return Path(env) / "terrain"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "testbed" / "terrain"


# ---------------------------------------------------------------------------- heightmap files


@functools.lru_cache(maxsize=8)
def _read_heightmap(path: str, suffix: str, lo_hi: tuple[float, float] | None,
                    _stamp: tuple[int, int]) -> np.ndarray:
    p = Path(path)
    if suffix == "npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except Exception as exc:  # numpy raises several types for bad files
            raise ConfigError("", "heightmap", f"cannot read .npy: {exc}", path) from None
        if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
            raise ConfigError("", "heightmap", f"must hold real numbers, not {arr.dtype}", path)
        arr = arr.astype(float)
    else:
        from PIL import Image

        try:
            with Image.open(p) as img:
                mode = img.mode
                raw = np.asarray(img)
        except Exception as exc:
            raise ConfigError("", "heightmap", f"cannot read PNG: {exc}", path) from None
        if mode not in ("I;16", "I;16B", "I;16L", "I") or raw.ndim != 2:
            raise ConfigError("", "heightmap", f"must be a 16-bit greyscale PNG (got mode {mode})",
                              path)
        assert lo_hi is not None
        lo, hi = lo_hi
        arr = lo + raw.astype(float)[::-1] / 65535.0 * (hi - lo)  # top image row = largest y
    if arr.ndim != 2 or min(arr.shape) < 2:
        raise ConfigError("", "heightmap", f"must be a 2-D grid of at least 2 x 2 nodes "
                          f"(shape {arr.shape})", path)
    if not np.isfinite(arr).all():
        raise ConfigError("", "heightmap", "holds NaN or infinite heights", path)
    arr.setflags(write=False)
    return arr


def load_heightmap(cfg: TerrainConfig) -> np.ndarray:
    """The heightmap of ``cfg`` as heights ``h[iy, ix]`` (m), read-only.

    Raises:
        ConfigError: (field ``heightmap``) missing, unreadable, not 2-D, not finite, or a PNG that
            is not 16-bit greyscale.
    """
    p = Path(cfg.heightmap)
    if not p.is_file():
        raise ConfigError("", "heightmap", "heightmap file not found", cfg.heightmap)
    st = p.stat()
    suffix = p.suffix.lower().lstrip(".")
    return _read_heightmap(str(p.resolve()), suffix, cfg.height_range_m,
                           (st.st_mtime_ns, st.st_size))


# ---------------------------------------------------------------------------- the grid


def grid_axes(world: WorldConfig) -> tuple[np.ndarray, np.ndarray]:
    """Node coordinates (xs, ys) of the terrain grid of ``world`` (which must have terrain)."""
    cfg = world.terrain
    assert cfg is not None
    if cfg.heightmap:
        ny, nx = load_heightmap(cfg).shape
        ox, oy = cfg.origin_xy_m or (world.x_min_m, world.y_min_m)
        r = cfg.resolution_m
        return ox + r * np.arange(nx), oy + r * np.arange(ny)
    axes = []
    for lo, hi in ((world.x_min_m, world.x_max_m), (world.y_min_m, world.y_max_m)):
        n = max(2, math.ceil((hi - lo) / cfg.resolution_m - 1e-9) + 1)
        axes.append(np.linspace(lo, hi, n))
    return axes[0], axes[1]


def _area(layer: TerrainLayer, xs: np.ndarray, ys: np.ndarray) -> tuple[float, float, float, float]:
    if layer.area_xy_m is not None:
        return layer.area_xy_m
    return (float(xs[0]), float(ys[0]), float(xs[-1]), float(ys[-1]))


def _value_noise(rng: np.random.Generator, x: np.ndarray, y: np.ndarray, spacing: float,
                 area: tuple[float, float, float, float]) -> np.ndarray:
    """Smooth random lattice noise in [-1, 1]: uniform values on a lattice of ``spacing``,
    interpolated with the smoothstep weights 3 s^2 - 2 s^3."""
    x0, y0, x1, y1 = area
    nx = math.ceil((x1 - x0) / spacing) + 2
    ny = math.ceil((y1 - y0) / spacing) + 2
    vals = rng.uniform(-1.0, 1.0, (ny, nx))
    fx = np.clip((x - x0) / spacing, 0.0, nx - 1 - 1e-9)
    fy = np.clip((y - y0) / spacing, 0.0, ny - 1 - 1e-9)
    ix, iy = np.floor(fx).astype(int), np.floor(fy).astype(int)
    sx, sy = fx - ix, fy - iy
    sx, sy = sx * sx * (3 - 2 * sx), sy * sy * (3 - 2 * sy)
    v00, v10 = vals[iy, ix], vals[iy, ix + 1]
    v01, v11 = vals[iy + 1, ix], vals[iy + 1, ix + 1]
    return (v00 * (1 - sx) + v10 * sx) * (1 - sy) + (v01 * (1 - sx) + v11 * sx) * sy


def pothole_centres(layer: TerrainLayer, area: tuple[float, float, float, float],
                    resolution_m: float, rng: np.random.Generator) -> np.ndarray:
    """Centres (count, 2) of non-overlapping potholes wholly inside ``area`` (seeded).

    Raises:
        ConfigError: (field ``count``) they do not fit.
    """
    r = layer.diameter_m / 2  # type: ignore[operator]
    x0, y0, x1, y1 = area
    gap = layer.diameter_m + 2 * resolution_m  # type: ignore[operator]
    out: list[tuple[float, float]] = []
    tries = 0
    while len(out) < layer.count:  # type: ignore[operator]
        if tries > 2000 * (layer.count + 1) or x1 - x0 <= 2 * r or y1 - y0 <= 2 * r:  # type: ignore[operator]
            raise ConfigError("", "count", f"{layer.count} potholes of diameter "
                              f"{layer.diameter_m:g} m do not fit in the area without overlapping",
                              layer.count)
        tries += 1
        c = (float(rng.uniform(x0 + r, x1 - r)), float(rng.uniform(y0 + r, y1 - r)))
        if all(math.dist(c, o) >= gap for o in out):
            out.append(c)
    return np.asarray(out, dtype=float).reshape(-1, 2)


@dataclass(frozen=True)
class TerrainFeature:
    """One discrete feature of a terrain: a pothole, a rock or a curb step.

    Attributes:
        name: ``pothole_K``, ``rock_K`` or ``step_K`` (K counts that kind over all layers, in
            layer order).
        kind: ``pothole``, ``rock`` or ``step``.
        x_m, y_m: its centre (m).
        size_m: the pothole's diameter, the rock's base diameter, the step's length (m).
        height_m: its height above the base surface (m): > 0 for rocks and steps, minus the depth
            for potholes.
    """

    name: str
    kind: Literal["pothole", "rock", "step"]
    x_m: float
    y_m: float
    size_m: float
    height_m: float


_FEATURE_KINDS: tuple[Literal["pothole", "rock", "step"], ...] = ("pothole", "rock", "step")


@dataclass
class _Features:
    """Features of a grid as they are generated: the list, and per node the index of the feature
    that sets its height (-1: the base surface)."""

    labels: np.ndarray
    found: list[TerrainFeature]

    def add(self, kind: Literal["pothole", "rock", "step"], x: float, y: float, size: float,
            height: float) -> int:
        k = sum(f.kind == kind for f in self.found)
        self.found.append(TerrainFeature(f"{kind}_{k}", kind, float(x), float(y), float(size),
                                         float(height)))
        return len(self.found) - 1


def layer_heights(layer: TerrainLayer, xs: np.ndarray, ys: np.ndarray, resolution_m: float,
                  rng: np.random.Generator, features: _Features | None = None) -> np.ndarray:
    """Heights (ny, nx) of one generator at the grid nodes, 0 outside its area. A feature
    generator (potholes, rocks, curb_steps) also records its features and labels their nodes in
    ``features`` when given (a node keeps the label of the feature that sets its height)."""
    area = _area(layer, xs, ys)
    x, y = np.meshgrid(xs, ys)
    x0, y0, x1, y1 = area
    inside = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    g = layer.generator
    h = np.zeros(x.shape)
    label = np.full(x.shape, -1, dtype=np.int32)
    found = features if features is not None else _Features(label, [])
    if g == "rough":
        weights = 0.5 ** np.arange(layer.octaves)  # type: ignore[arg-type]
        for k, wgt in enumerate(weights):
            h += wgt * _value_noise(rng, x, y, layer.wavelength_m / 2**k, area)  # type: ignore[operator]
        h *= layer.amplitude_m / weights.sum()  # type: ignore[operator]
    elif g == "slope":
        px, py = layer.pivot_xy_m  # type: ignore[misc]
        d = layer.direction_rad
        s = (x - px) * math.cos(d) + (y - py) * math.sin(d)  # type: ignore[arg-type]
        h = math.tan(math.radians(layer.grade_deg)) * s  # type: ignore[arg-type]
    elif g == "ramp":
        a, b = layer.ramp_start_x_m, layer.ramp_end_x_m
        h = layer.rise_m * np.clip((x - a) / (b - a), 0.0, 1.0)  # type: ignore[operator]
    elif g == "potholes":
        r = layer.diameter_m / 2  # type: ignore[operator]
        for cx, cy in pothole_centres(layer, area, resolution_m, rng):
            hole = (x - cx) ** 2 + (y - cy) ** 2 <= r * r
            h[hole] = -layer.depth_m  # type: ignore[operator]
            label[hole] = found.add("pothole", cx, cy, 2 * r, -layer.depth_m)  # type: ignore[operator]
    elif g == "rocks":
        n = round(layer.density_per_m2 * (x1 - x0) * (y1 - y0))  # type: ignore[operator]
        cx = rng.uniform(x0, x1, n)
        cy = rng.uniform(y0, y1, n)
        heights = np.minimum(rng.exponential(layer.rock_height_mean_m, n),  # type: ignore[arg-type]
                             layer.rock_height_max_m)
        dx, dy = xs[1] - xs[0], ys[1] - ys[0]
        for rx, ry, rh in zip(cx, cy, heights, strict=True):
            i0, i1 = np.searchsorted(xs, [rx - rh - dx, rx + rh + dx])
            j0, j1 = np.searchsorted(ys, [ry - rh - dy, ry + rh + dy])
            sub_x, sub_y = x[j0:j1, i0:i1], y[j0:j1, i0:i1]
            dome = np.sqrt(np.maximum(rh * rh - (sub_x - rx) ** 2 - (sub_y - ry) ** 2, 0.0))
            sub_h, sub_label = h[j0:j1, i0:i1], label[j0:j1, i0:i1]
            wins = dome > sub_h
            if wins.any():  # a rock wholly between nodes is not on the grid
                sub_label[wins] = found.add("rock", rx, ry, 2 * rh, rh)
                sub_h[wins] = dome[wins]
    elif g == "washboard":
        d = layer.direction_rad
        s = x * math.cos(d) + y * math.sin(d)  # type: ignore[arg-type]
        h = layer.height_m * 0.5 * (1.0 - np.cos(2 * math.pi * s / layer.period_m))  # type: ignore[operator]
    elif g == "curb_steps":
        half_l, half_w = layer.step_length_m / 2, layer.step_width_m / 2  # type: ignore[operator]
        for _ in range(layer.count):  # type: ignore[arg-type]
            cx, cy = float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1))
            heading = float(rng.uniform(0.0, math.pi))
            rise = float(rng.uniform(layer.step_height_min_m, layer.step_height_max_m))  # type: ignore[arg-type]
            c, s_ = math.cos(heading), math.sin(heading)
            u = (x - cx) * c + (y - cy) * s_
            w = -(x - cx) * s_ + (y - cy) * c
            wins = (np.abs(u) <= half_l) & (np.abs(w) <= half_w) & (rise > h)
            if wins.any():
                label[wins] = found.add("step", cx, cy, 2 * half_l, rise)
                h[wins] = rise
    else:  # pragma: no cover - the schema checks the name
        raise ConfigError("", "generator", "unknown generator", g)
    if features is not None:
        # the feature's label only where its height is not masked off by the area
        features.labels[(label >= 0) & inside] = label[(label >= 0) & inside]
    return np.where(inside, h, 0.0)


def is_feature_generator(layer: TerrainLayer) -> bool:
    """True for the generators whose heights are features (potholes, rocks, curb steps)."""
    return layer.generator in ("potholes", "rocks", "curb_steps")


@dataclass(frozen=True)
class GridHeights:
    """The terrain of a world on its grid, computed: total and base heights (ny, nx, m), the
    feature label of each node (-1: none) and the features."""

    xs: np.ndarray
    ys: np.ndarray
    heights: np.ndarray
    base: np.ndarray
    labels: np.ndarray
    features: tuple[TerrainFeature, ...]


def grid_heights(world: WorldConfig) -> GridHeights:
    """The terrain of ``world`` on its grid, computed (no cache). Heights add up over the
    heightmap and the layers; a node's label is that of the last feature layer giving it a
    non-zero height."""
    cfg = world.terrain
    assert cfg is not None
    xs, ys = grid_axes(world)
    base = np.zeros((len(ys), len(xs)))
    if cfg.heightmap:
        base += load_heightmap(cfg)
        if cfg.area_xy_m is not None:
            x, y = np.meshgrid(xs, ys)
            x0, y0, x1, y1 = cfg.area_xy_m
            base[~((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1))] = 0.0
    features = _Features(np.full(base.shape, -1, dtype=np.int32), [])
    relief = np.zeros(base.shape)
    for i, (_, layer) in enumerate(cfg.parts()):
        rng = np.random.default_rng([cfg.seed, i])
        if is_feature_generator(layer):
            relief += layer_heights(layer, xs, ys, cfg.resolution_m, rng, features)
        else:
            base += layer_heights(layer, xs, ys, cfg.resolution_m, rng)
    return GridHeights(xs, ys, base + relief, base, features.labels, tuple(features.found))


# ---------------------------------------------------------------------------- the terrain


def heightfield_mesh(xs: np.ndarray, ys: np.ndarray, h: np.ndarray,
                     z_bottom: float) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, faces (F, 3) int32) of the closed heightfield solid."""
    ny, nx = h.shape
    gx, gy = np.meshgrid(xs, ys)
    top = np.column_stack([gx.ravel(), gy.ravel(), h.ravel()])
    idx = np.arange(nx * ny, dtype=np.int64).reshape(ny, nx)
    v00, v10 = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    v01, v11 = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    surface = np.concatenate([np.column_stack([v00, v10, v11]), np.column_stack([v00, v11, v01])])
    # boundary ring, counter-clockwise seen from above
    ring = np.concatenate([idx[0, :], idx[1:, -1], idx[-1, -2::-1], idx[-2:0:-1, 0]])
    nb, nv = len(ring), nx * ny
    bottom = top[ring].copy()
    bottom[:, 2] = z_bottom
    centre = np.array([[(xs[0] + xs[-1]) / 2, (ys[0] + ys[-1]) / 2, z_bottom]])
    k = np.arange(nb)
    a, b = ring, ring[(k + 1) % nb]
    a2, b2 = nv + k, nv + (k + 1) % nb
    c = np.full(nb, nv + nb)
    walls = np.concatenate([np.column_stack([a, a2, b2]), np.column_stack([a, b2, b])])
    floor = np.column_stack([c, b2, a2])
    vertices = np.vstack([top, bottom, centre])
    faces = np.concatenate([surface, walls, floor]).astype(np.int32)
    return vertices, faces


def _on_triangles(xs: np.ndarray, ys: np.ndarray, h: np.ndarray, x: np.ndarray, y: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(z, dz/dx, dz/dy, inside) of the grid surface ``h`` at (x, y), linear on the mesh's
    triangles (see the module docstring)."""
    x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
    dx, dy = float(xs[1] - xs[0]), float(ys[1] - ys[0])
    fx = (x - xs[0]) / dx
    fy = (y - ys[0]) / dy
    ix = np.clip(np.floor(fx).astype(np.int64), 0, len(xs) - 2)
    iy = np.clip(np.floor(fy).astype(np.int64), 0, len(ys) - 2)
    s, t = fx - ix, fy - iy
    h00, h10 = h[iy, ix], h[iy, ix + 1]
    h01, h11 = h[iy + 1, ix], h[iy + 1, ix + 1]
    lower = s >= t  # triangle v00, v10, v11; else v00, v11, v01
    z = np.where(lower, h00 + s * (h10 - h00) + t * (h11 - h10),
                 h00 + t * (h01 - h00) + s * (h11 - h01))
    dz_ds = np.where(lower, h10 - h00, h11 - h01)
    dz_dt = np.where(lower, h11 - h10, h01 - h00)
    tol = 1e-9
    inside = ((x >= xs[0] - tol) & (x <= xs[-1] + tol) & (y >= ys[0] - tol)
              & (y <= ys[-1] + tol))
    return z, dz_ds / dx, dz_dt / dy, inside


@dataclass(frozen=True, eq=False)
class Terrain:
    """The terrain grid of a world with its exact height function and mesh (read-only arrays).

    Attributes:
        xs, ys: node coordinates (m), increasing, evenly spaced.
        heights: ``heights[iy, ix]`` at node ``(xs[ix], ys[iy])`` (m).
        mesh: the watertight mesh (see the module docstring), world frame.
        key: the cache key (SHA-256 hex) of this terrain.
        base: the base surface at the nodes (m): the heights without the features.
        labels: per node, the index in ``features`` of the feature setting its height, or -1.
        features: the potholes, rocks and curb steps (see :class:`TerrainFeature`).
    """

    xs: np.ndarray
    ys: np.ndarray
    heights: np.ndarray
    mesh: trimesh.Trimesh
    key: str
    base: np.ndarray
    labels: np.ndarray
    features: tuple[TerrainFeature, ...] = ()

    @property
    def resolution_xy_m(self) -> tuple[float, float]:
        return (float(self.xs[1] - self.xs[0]), float(self.ys[1] - self.ys[0]))

    def height_m(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Surface height (m) at world (x, y), vectorised: linear on the mesh's triangles (see
        the module docstring); NaN outside the grid."""
        z, _, _, inside = _on_triangles(self.xs, self.ys, self.heights, x, y)
        return np.where(inside, z, np.nan)

    def base_height_m(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height (m) of the base surface (the terrain without its features) at world (x, y),
        vectorised, on the same triangles; NaN outside the grid."""
        z, _, _, inside = _on_triangles(self.xs, self.ys, self.base, x, y)
        return np.where(inside, z, np.nan)

    def base_normal(self, x: float, y: float) -> tuple[float, float, float]:
        """Unit upward normal of the base surface's triangle at world (x, y) (clamped to the
        grid's edge cells outside it). Scalar Python: the impact detector asks it at every
        physics step (~1 us; numpy's array machinery costs ~25 us a call)."""
        dx, dy = self.resolution_xy_m
        fx = (x - float(self.xs[0])) / dx
        fy = (y - float(self.ys[0])) / dy
        ix = min(max(math.floor(fx), 0), len(self.xs) - 2)
        iy = min(max(math.floor(fy), 0), len(self.ys) - 2)
        h = self.base
        if fx - ix >= fy - iy:  # triangle v00, v10, v11 (see _on_triangles)
            h10, h11 = float(h[iy, ix + 1]), float(h[iy + 1, ix + 1])
            gx, gy = (h10 - float(h[iy, ix])) / dx, (h11 - h10) / dy
        else:  # triangle v00, v11, v01
            h01 = float(h[iy + 1, ix])
            gx, gy = (float(h[iy + 1, ix + 1]) - h01) / dx, (h01 - float(h[iy, ix])) / dy
        norm = math.sqrt(gx * gx + gy * gy + 1.0)
        return (-gx / norm, -gy / norm, 1.0 / norm)

    def feature_at(self, x: float, y: float) -> TerrainFeature | None:
        """The feature at world (x, y): that of the nearest labelled node among the 4 x 4 nodes
        around the point's cell (a feature's cells dilated by one cell), or None."""
        if not self.features:
            return None
        dx, dy = self.resolution_xy_m
        ix = math.floor((x - self.xs[0]) / dx)
        iy = math.floor((y - self.ys[0]) / dy)
        i0, i1 = max(ix - 1, 0), min(ix + 3, len(self.xs))
        j0, j1 = max(iy - 1, 0), min(iy + 3, len(self.ys))
        if i0 >= i1 or j0 >= j1:
            return None
        block = self.labels[j0:j1, i0:i1]
        jj, ii = np.nonzero(block >= 0)
        if len(ii) == 0:
            return None
        d2 = (self.xs[i0 + ii] - x) ** 2 + (self.ys[j0 + jj] - y) ** 2
        k = int(np.argmin(d2))
        return self.features[int(block[jj[k], ii[k]])]


_KIND_CODE = {kind: i for i, kind in enumerate(_FEATURE_KINDS)}


def _features_array(features: tuple[TerrainFeature, ...]) -> np.ndarray:
    return np.array([[_KIND_CODE[f.kind], f.x_m, f.y_m, f.size_m, f.height_m] for f in features],
                    dtype=float).reshape(-1, 5)


def _features_of(rows: np.ndarray) -> tuple[TerrainFeature, ...]:
    out: list[TerrainFeature] = []
    counts = dict.fromkeys(_FEATURE_KINDS, 0)
    for code, x, y, size, height in rows:
        kind = _FEATURE_KINDS[int(code)]
        out.append(TerrainFeature(f"{kind}_{counts[kind]}", kind, float(x), float(y),
                                  float(size), float(height)))
        counts[kind] += 1
    return tuple(out)


def cache_key(world: WorldConfig) -> str:
    """SHA-256 hex of everything a terrain depends on (config, grid extent, heightmap bytes)."""
    cfg = world.terrain
    assert cfg is not None
    digest = hashlib.sha256()
    bounds = (world.x_min_m, world.x_max_m, world.y_min_m, world.y_max_m, world.ground_thickness_m)
    digest.update(f"{_FORMAT}|{cfg!r}|{bounds!r}".encode())
    if cfg.heightmap:
        digest.update(Path(cfg.heightmap).read_bytes())
    return digest.hexdigest()


def _freeze(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.setflags(write=False)


def build_terrain(world: WorldConfig, *, use_cache: bool = True) -> Terrain:
    """The terrain of ``world`` (which must have ``terrain``): loaded from the disk cache when
    there, else computed and stored (atomically). See the module docstring."""
    key = cache_key(world)
    path = cache_dir() / f"{key}.npz"
    if use_cache and path.is_file():
        try:
            with np.load(path, allow_pickle=False) as data:
                xs, ys, h = data["xs"], data["ys"], data["heights"]
                vertices, faces = data["vertices"], data["faces"]
                base, labels = data["base"], data["labels"]
                features = _features_of(data["features"])
            mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
            _freeze(xs, ys, h, base, labels)
            CACHE_STATS["loaded"] += 1
            return Terrain(xs, ys, h, mesh, key, base, labels, features)
        except (OSError, ValueError, KeyError):
            pass  # a damaged cache file is rebuilt
    grid = grid_heights(world)
    xs, ys, h = grid.xs, grid.ys, grid.heights
    z_bottom = float(h.min()) - world.ground_thickness_m
    vertices, faces = heightfield_mesh(xs, ys, h, z_bottom)
    CACHE_STATS["built"] += 1
    if use_cache:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(suffix=".npz.tmp", dir=path.parent)
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, xs=xs, ys=ys, heights=h, vertices=vertices, faces=faces,
                         base=grid.base, labels=grid.labels,
                         features=_features_array(grid.features))
            os.replace(tmp, path)
        except OSError:
            pass  # a read-only cache only costs the rebuild next time
    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    _freeze(xs, ys, h, grid.base, grid.labels)
    return Terrain(xs, ys, h, mesh, key, grid.base, grid.labels, grid.features)


@functools.lru_cache(maxsize=8)
def terrain_of(world: WorldConfig) -> Terrain | None:
    """:func:`build_terrain` of ``world``, cached per world in memory; None without terrain."""
    if world.terrain is None:
        return None
    return build_terrain(world)


# ---------------------------------------------------------------------------- validation


def active_areas(world: WorldConfig, xs: np.ndarray, ys: np.ndarray
                  ) -> list[tuple[str, tuple[float, float, float, float]]]:
    """(field, x_min, y_min, x_max, y_max) of every part of the terrain that may be non-zero
    (the heightmap's area, each generator's area)."""
    cfg = world.terrain
    assert cfg is not None
    out = []
    if cfg.heightmap:
        out.append(("terrain.heightmap" if cfg.area_xy_m is None else "terrain.area_xy_m",
                    cfg.area_xy_m or (float(xs[0]), float(ys[0]), float(xs[-1]), float(ys[-1]))))
    for prefix, layer in cfg.parts():
        field = f"terrain.{prefix}" + ("area_xy_m" if layer.area_xy_m else "generator")
        out.append((field, _area(layer, xs, ys)))
    return out


def check_terrain(world: WorldConfig) -> None:
    """Cross-checks of a world's terrain (called by :class:`WorldConfig`):

    - a heightmap covers the world bounds;
    - potholes fit in their area (their placement is seeded, so it is checked here);
    - every object stands on planar terrain (:func:`testbed.world.placement.check_placement`).

    Raises:
        ConfigError: naming the field (``terrain....``).
    """
    cfg = world.terrain
    assert cfg is not None
    xs, ys = grid_axes(world)
    if cfg.heightmap:
        tol = 1e-9
        if (xs[0] > world.x_min_m + tol or xs[-1] < world.x_max_m - tol
                or ys[0] > world.y_min_m + tol or ys[-1] < world.y_max_m - tol):
            raise ConfigError("", "terrain.heightmap", "the heightmap grid "
                              f"x [{xs[0]:g}, {xs[-1]:g}], y [{ys[0]:g}, {ys[-1]:g}] does not "
                              "cover the world bounds", cfg.heightmap)
    for i, (prefix, layer) in enumerate(cfg.parts()):
        if layer.generator == "potholes":
            try:
                pothole_centres(layer, _area(layer, xs, ys), cfg.resolution_m,
                                np.random.default_rng([cfg.seed, i]))
            except ConfigError as exc:
                raise ConfigError("", f"terrain.{prefix}{exc.field}", exc.reason,
                                  exc.value) from None
    from testbed.world.placement import check_placement

    check_placement(world)
