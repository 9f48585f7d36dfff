r"""Voxel grid over the cell, conservative capsule rasterization, occupancy and swept volume.

The Motion Coordinator and the Global Planner talk about space in voxels: a robot's
*occupancy* at a configuration, the *swept volume* of a joint path, the voxels a roadmap
vertex or edge needs. Everything here is conservative: a voxel that touches a capsule is
occupied (false positives near the surface are allowed, false negatives are not).

Grid
    An axis-aligned grid with corner ``origin`` (3,) [m], ``shape = (nx, ny, nz)`` and cubic
    voxels of edge ``h = resolution`` [m]. Voxel ``(i, j, k)`` is the cube
    ``origin + h·[i, i+1] × h·[j, j+1] × h·[k, k+1]``; its flat index (C order) is
    ``f = (i·ny + j)·nz + k``. Space outside the grid is not represented: the parts of a
    capsule outside the grid are ignored (clipped), and :meth:`VoxelGrid.index` returns -1
    for points outside.

Conservative rasterization (column scan)
    A capsule is a segment :math:`s(t) = a + t(b-a),\ t\in[0,1]` and a radius :math:`r`.
    For every voxel column (fixed :math:`i, j`) with centre line
    :math:`\ell(z) = (x_c, y_c, z)`, every point of the column lies within
    :math:`h/\sqrt2` of the line (horizontally). Hence if the capsule meets a voxel of the
    column at height :math:`z`, then :math:`\operatorname{dist}(\ell(z), s) \le r + h/\sqrt2`.
    The set :math:`\{z : \operatorname{dist}(\ell(z), s) \le R\}`, :math:`R = r + h/\sqrt2`,
    is an interval (the capsule is convex); it is computed in closed form as the union of the
    line's intersections with the two end spheres and with the finite cylinder
    (:math:`|w|^2 - (w\cdot d)^2/|d|^2 \le R^2,\ 0 \le w\cdot d/|d|^2 \le 1`, quadratic in
    :math:`z`). Every voxel of the column whose z-range meets that interval is marked.
    This is strictly conservative (a superset of the voxels the capsule touches), inflates
    only horizontally and costs O(columns + marked voxels) per capsule — a numba kernel.

Swept volume of a joint path
    Along a straight joint segment the core points of capsule :math:`c` move by at most
    :math:`d_c = \sum_j L_{cj} |\Delta q_j|` (per-capsule lever arms :math:`L_{cj}` from the
    kinematic chain, :func:`capsule_levers`, capped by the robot's global bound
    :meth:`~multiflex_core.robot.RobotModel.max_point_speed_bound`). A segment is sampled at
    :math:`n = \lceil \max_c d_c / \delta \rceil` equal steps (``δ`` = ``step``, default
    the voxel size); capsule :math:`c` is rasterized at every :math:`m_c`-th sample with
    :math:`m_c = \lfloor n\delta / d_c \rfloor`, its radius inflated by half its own sample
    spacing :math:`d_c m_c / 2n \le \delta/2`. Every intermediate pose of the capsule lies
    within that inflation of a rasterized sample (same material points), so the union covers
    the true swept volume: no gap can open between samples (a hole-free superset by
    construction, not by sampling luck). Capsules near the base, which move slowly, are
    rasterized less often (:class:`Sweeper`).

Speed
    Consecutive sweep samples overlap almost entirely: the kernel remembers, per column, the
    z-run it already marked in the current call and only visits what is new. Hit tests
    against a fixed occupancy (:meth:`Rasterizer.hits` with an :class:`OccupancyIndex`)
    use per-column prefix counts (O(1) per column) and skip capsules whose footprint covers
    no occupied column at all. Capsule end points for many configurations come from one
    numba forward-kinematics kernel (:class:`BatchFK`), validated against
    :meth:`~multiflex_core.robot.RobotModel.capsules` at construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import MultiflexError
from .kinematics import SerialChain, batch_capsules_kernel

if TYPE_CHECKING:  # pragma: no cover
    from .robot import RobotModel

__all__ = [
    "BatchFK",
    "OccupancyIndex",
    "Rasterizer",
    "Sweeper",
    "capsule_levers",
    "VoxelGrid",
    "capsule_selection",
    "occupancy",
    "path_samples",
    "rasterize_capsules",
    "segment_sample_count",
    "swept_volume",
]

_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_EPS = 1e-9


# --------------------------------------------------------------------------- grid


@dataclass(frozen=True, slots=True, eq=False)
class VoxelGrid:
    """An axis-aligned voxel grid over the cell.

    Attributes:
        origin: world position of the grid's minimum corner, (3,) [m].
        shape: number of voxels along x, y, z, (3,) int64.
        resolution: voxel edge length ``h`` [m].
    """

    origin: NDArray[np.float64]
    shape: NDArray[np.int64]
    resolution: float

    def __post_init__(self) -> None:
        origin = np.array(self.origin, dtype=np.float64).reshape(-1)
        shape = np.array(self.shape).reshape(-1)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise MultiflexError(f"VoxelGrid: origin must be 3 finite numbers, got {self.origin!r}")
        if shape.shape != (3,) or np.any(shape < 1) or np.any(shape != np.round(shape)):
            raise MultiflexError(
                f"VoxelGrid: shape must be 3 positive integers, got {self.shape!r}"
            )
        res = float(self.resolution)
        if not (math.isfinite(res) and res > 0.0):
            raise MultiflexError(f"VoxelGrid: resolution must be > 0, got {self.resolution!r}")
        origin.setflags(write=False)
        shape = shape.astype(np.int64)
        shape.setflags(write=False)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "resolution", res)

    # ---- identity
    def key(self) -> tuple[float, float, float, int, int, int, float]:
        """A hashable identity (origin, shape, resolution)."""
        o, s = self.origin, self.shape
        return (
            float(o[0]),
            float(o[1]),
            float(o[2]),
            int(s[0]),
            int(s[1]),
            int(s[2]),
            self.resolution,
        )

    def __eq__(self, other: object) -> bool:
        return isinstance(other, VoxelGrid) and self.key() == other.key()

    def __hash__(self) -> int:
        return hash(self.key())

    def __repr__(self) -> str:
        o, s = self.origin, self.shape
        return (
            f"VoxelGrid(origin=({o[0]:.3f}, {o[1]:.3f}, {o[2]:.3f}), "
            f"shape=({s[0]}, {s[1]}, {s[2]}), resolution={self.resolution:.4f})"
        )

    # ---- geometry
    @property
    def n_voxels(self) -> int:
        """Total number of voxels ``nx·ny·nz``."""
        return int(self.shape[0] * self.shape[1] * self.shape[2])

    @property
    def upper(self) -> NDArray[np.float64]:
        """World position of the grid's maximum corner, (3,) [m]."""
        return self.origin + self.resolution * self.shape

    def ijk(self, points: ArrayLike) -> NDArray[np.int64]:
        """Integer voxel coordinates of points (not clipped; may lie outside the grid).

        Args:
            points: (m, 3) or (3,) world points [m].

        Returns:
            (m, 3) int64.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.floor((p - self.origin) / self.resolution).astype(np.int64)

    def index(self, points: ArrayLike) -> NDArray[np.int64]:
        """Flat voxel index of each point; -1 for points outside the grid (or not finite).

        Args:
            points: (m, 3) or (3,) world points [m].

        Returns:
            (m,) int64 flat indices.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        with np.errstate(invalid="ignore"):
            g = np.floor((p - self.origin) / self.resolution)
            inside = np.all(np.isfinite(g), axis=1) & np.all((g >= 0) & (g < self.shape), axis=1)
        g = np.where(inside[:, None], g, 0).astype(np.int64)
        flat = (g[:, 0] * self.shape[1] + g[:, 1]) * self.shape[2] + g[:, 2]
        return np.where(inside, flat, -1)

    def unravel(self, flat: ArrayLike) -> NDArray[np.int64]:
        """(m, 3) voxel coordinates of flat indices."""
        f = np.asarray(flat, dtype=np.int64).reshape(-1)
        ny, nz = int(self.shape[1]), int(self.shape[2])
        return np.stack([f // (ny * nz), (f // nz) % ny, f % nz], axis=1)

    def centers(self, flat: ArrayLike) -> NDArray[np.float64]:
        """World centres of voxels, (m, 3) [m]."""
        return self.origin + (self.unravel(flat) + 0.5) * self.resolution

    def mask(self, flat: ArrayLike, out: NDArray[np.bool_] | None = None) -> NDArray[np.bool_]:
        """Boolean occupancy mask (n_voxels,) from flat indices (``out`` is cleared and reused)."""
        if out is None:
            out = np.zeros(self.n_voxels, dtype=np.bool_)
        else:
            out[:] = False
        f = np.asarray(flat, dtype=np.int64).reshape(-1)
        out[f] = True
        return out


# --------------------------------------------------------------------------- kernels


@numba.njit(cache=True)
def _column_interval(
    xc: float, yc: float, ax: float, ay: float, az: float, bx: float, by: float, bz: float, R: float
) -> tuple[bool, float, float]:
    """z-interval where the vertical line (xc, yc, z) is within R of segment a-b."""
    R2 = R * R
    ok = False
    lo = np.inf
    hi = -np.inf
    # end spheres
    rho2 = (xc - ax) ** 2 + (yc - ay) ** 2
    if rho2 <= R2:
        s = math.sqrt(R2 - rho2)
        ok = True
        lo = min(lo, az - s)
        hi = max(hi, az + s)
    rho2 = (xc - bx) ** 2 + (yc - by) ** 2
    if rho2 <= R2:
        s = math.sqrt(R2 - rho2)
        ok = True
        lo = min(lo, bz - s)
        hi = max(hi, bz + s)
    # finite cylinder
    dx = bx - ax
    dy = by - ay
    dz = bz - az
    dd = dx * dx + dy * dy + dz * dz
    if dd > 1e-18:
        w0x = xc - ax
        w0y = yc - ay
        w0z = -az
        wd = w0x * dx + w0y * dy + w0z * dz
        A = 1.0 - dz * dz / dd
        B = 2.0 * (w0z - wd * dz / dd)
        C = w0x * w0x + w0y * w0y + w0z * w0z - wd * wd / dd - R2
        if A < 1e-9:
            # (near-)vertical segment: perpendicular distance independent of z.
            if C <= 1e-12:
                ok = True
                lo = min(lo, min(az, bz))
                hi = max(hi, max(az, bz))
        else:
            disc = B * B - 4.0 * A * C
            if disc >= 0.0:
                sq = math.sqrt(disc)
                z1 = (-B - sq) / (2.0 * A)
                z2 = (-B + sq) / (2.0 * A)
                if abs(dz) > 1e-12:
                    zt0 = -wd / dz
                    zt1 = (dd - wd) / dz
                    s_lo = max(z1, min(zt0, zt1))
                    s_hi = min(z2, max(zt0, zt1))
                    if s_lo <= s_hi:
                        ok = True
                        lo = min(lo, s_lo)
                        hi = max(hi, s_hi)
                else:
                    t = wd / dd
                    if 0.0 <= t <= 1.0:
                        ok = True
                        lo = min(lo, z1)
                        hi = max(hi, z2)
    return ok, lo, hi


@numba.njit(cache=True)
def _stadium_slice(
    xc: float, ax: float, ay: float, bx: float, by: float, R: float
) -> tuple[bool, float, float]:
    """y-interval of the line x = xc inside the 2-D stadium (segment a-b in xy, radius R)."""
    R2 = R * R
    ok = False
    lo = np.inf
    hi = -np.inf
    u = xc - ax
    if u * u <= R2:
        s = math.sqrt(R2 - u * u)
        ok = True
        lo = min(lo, ay - s)
        hi = max(hi, ay + s)
    u2 = xc - bx
    if u2 * u2 <= R2:
        s = math.sqrt(R2 - u2 * u2)
        ok = True
        lo = min(lo, by - s)
        hi = max(hi, by + s)
    ex = bx - ax
    ey = by - ay
    ee = ex * ex + ey * ey
    if ee > 1e-18:
        ne = math.sqrt(ee)
        # band |ex (y - ay) - ey u| <= R |e|  and slab 0 <= (u ex + (y - ay) ey) / ee <= 1
        if abs(ex) > 1e-12 * ne:
            b0 = (ey * u - R * ne) / ex
            b1 = (ey * u + R * ne) / ex
            blo = min(b0, b1)
            bhi = max(b0, b1)
        elif abs(ey * u) <= R * ne:
            blo = -np.inf
            bhi = np.inf
        else:
            return ok, lo, hi
        if abs(ey) > 1e-12 * ne:
            s0 = (-u * ex) / ey
            s1 = (ee - u * ex) / ey
            slo = min(s0, s1)
            shi = max(s0, s1)
        else:
            t = u * ex / ee
            if 0.0 <= t <= 1.0:
                slo = -np.inf
                shi = np.inf
            else:
                return ok, lo, hi
        plo = max(blo, slo)
        phi = min(bhi, shi)
        if plo <= phi:
            ok = True
            lo = min(lo, ay + plo)
            hi = max(hi, ay + phi)
    return ok, lo, hi


@numba.njit(cache=True)
def _raster_kernel(
    origin: NDArray[np.float64],
    shape: NDArray[np.int64],
    h: float,
    caps: NDArray[np.float64],
    radii: NDArray[np.float64],
    inflate: float,
    stamp: NDArray[np.int32],
    stamp_id: int,
    out: NDArray[np.int64],
    mask: NDArray[np.bool_],
    stop_on_hit: bool,
    col_id: NDArray[np.int32],
    col_lo: NDArray[np.int32],
    col_hi: NDArray[np.int32],
) -> int:
    """Mark the voxels of capsules; dedupe with ``stamp``.

    Writes up to ``out.size`` indices (unsorted) and returns the total count (which may exceed
    ``out.size``: the caller then grows ``out`` and repeats with a fresh ``stamp_id``). With
    ``stop_on_hit`` it returns -1 as soon as a marked voxel is set in ``mask``.
    """
    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    nx = shape[0]
    ny = shape[1]
    nz = shape[2]
    inv_h = 1.0 / h
    cap_out = out.size
    count = 0
    for c in range(caps.shape[0]):
        r = radii[c] + inflate
        R = r + h * 0.7071067811865476 + 1e-9
        ax = caps[c, 0, 0]
        ay = caps[c, 0, 1]
        az = caps[c, 0, 2]
        bx = caps[c, 1, 0]
        by = caps[c, 1, 1]
        bz = caps[c, 1, 2]
        ix0 = max(0, math.floor((min(ax, bx) - r - ox) * inv_h))
        ix1 = min(nx - 1, math.floor((max(ax, bx) + r - ox) * inv_h))
        iyb0 = max(0, math.floor((min(ay, by) - r - oy) * inv_h))
        iyb1 = min(ny - 1, math.floor((max(ay, by) + r - oy) * inv_h))
        if ix0 > ix1 or iyb0 > iyb1:
            continue
        for ix in range(ix0, ix1 + 1):
            xc = ox + (ix + 0.5) * h
            # columns whose centre line can come within R: the xy-stadium sliced at x = xc
            ok2, ylo, yhi = _stadium_slice(xc, ax, ay, bx, by, R)
            if not ok2:
                continue
            iy0 = max(iyb0, math.ceil((ylo - oy) * inv_h - 0.5))
            iy1 = min(iyb1, math.floor((yhi - oy) * inv_h - 0.5))
            for iy in range(iy0, iy1 + 1):
                yc = oy + (iy + 0.5) * h
                ok, zlo, zhi = _column_interval(xc, yc, ax, ay, az, bx, by, bz, R)
                if not ok:
                    continue
                iz0 = max(0, math.floor((zlo - oz) * inv_h))
                iz1 = min(nz - 1, math.floor((zhi - oz) * inv_h))
                base = (ix * ny + iy) * nz
                if stop_on_hit:
                    for iz in range(iz0, iz1 + 1):
                        if mask[base + iz]:
                            return -1
                    continue
                if iz0 > iz1:
                    continue
                # skip the z-run this call already marked in this column (consecutive sweep
                # samples overlap almost entirely); the stamp still dedupes everything else
                col = ix * ny + iy
                a0 = iz0
                a1 = iz1
                b0 = 1
                b1 = 0
                if col_id[col] == stamp_id:
                    lo = col_lo[col]
                    hi = col_hi[col]
                    if iz0 >= lo and iz1 <= hi:
                        continue
                    if iz1 >= lo and iz0 <= hi:  # overlap: visit the parts outside [lo, hi]
                        a1 = lo - 1
                        b0 = hi + 1
                        b1 = iz1
                    if iz0 <= hi + 1 and iz1 >= lo - 1:
                        col_lo[col] = min(lo, iz0)
                        col_hi[col] = max(hi, iz1)
                    elif iz1 - iz0 > hi - lo:
                        col_lo[col] = iz0
                        col_hi[col] = iz1
                else:
                    col_id[col] = stamp_id
                    col_lo[col] = iz0
                    col_hi[col] = iz1
                for iz in range(a0, a1 + 1):
                    v = base + iz
                    if stamp[v] != stamp_id:
                        stamp[v] = stamp_id
                        if count < cap_out:
                            out[count] = v
                        count += 1
                for iz in range(b0, b1 + 1):
                    v = base + iz
                    if stamp[v] != stamp_id:
                        stamp[v] = stamp_id
                        if count < cap_out:
                            out[count] = v
                        count += 1
    return count


# --------------------------------------------------------------------------- rasterizer


def _as_caps(caps: ArrayLike, radius: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    c = np.ascontiguousarray(caps, dtype=np.float64)
    if not c.flags.writeable:  # one kernel specialization (numba types read-only arrays apart)
        c = c.copy()
    if c.ndim == 2 and c.shape == (2, 3):
        c = c[None]
    if c.ndim != 3 or c.shape[1:] != (2, 3):
        raise MultiflexError(f"capsules must have shape (n, 2, 3), got {c.shape}")
    r = np.array(np.broadcast_to(np.asarray(radius, dtype=np.float64), (c.shape[0],)))  # a copy
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(r))):
        raise MultiflexError("capsules and radii must be finite")
    if np.any(r < 0.0):
        raise MultiflexError("capsule radii must be >= 0")
    return c, r


@numba.njit(cache=True)
def _occ_index_kernel(
    mask: NDArray[np.bool_], nx: int, ny: int, nz: int, P: NDArray[np.int32], S2: NDArray[np.int32]
) -> None:
    """Column prefix counts ``P[i, j, k] = #occupied in column (i, j) below k`` and the 2-D
    summed-area table ``S2`` of the per-column totals."""
    for i in range(nx):
        for j in range(ny):
            base = (i * ny + j) * nz
            acc = 0
            P[i, j, 0] = 0
            for k in range(nz):
                if mask[base + k]:
                    acc += 1
                P[i, j, k + 1] = acc
    for i in range(nx + 1):
        S2[i, 0] = 0
    for j in range(ny + 1):
        S2[0, j] = 0
    for i in range(nx):
        for j in range(ny):
            S2[i + 1, j + 1] = P[i, j, nz] + S2[i, j + 1] + S2[i + 1, j] - S2[i, j]


@numba.njit(cache=True)
def _hits_index_kernel(
    origin: NDArray[np.float64],
    shape: NDArray[np.int64],
    h: float,
    caps: NDArray[np.float64],
    radii: NDArray[np.float64],
    P: NDArray[np.int32],
    S2: NDArray[np.int32],
) -> bool:
    """Whether any voxel the capsules mark (same rule as :func:`_raster_kernel`) is occupied,
    using the occupancy index: O(1) per column, capsules over empty columns skipped."""
    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    nx = shape[0]
    ny = shape[1]
    nz = shape[2]
    inv_h = 1.0 / h
    if S2[nx, ny] == 0:
        return False
    for c in range(caps.shape[0]):
        r = radii[c]
        R = r + h * 0.7071067811865476 + 1e-9
        ax = caps[c, 0, 0]
        ay = caps[c, 0, 1]
        az = caps[c, 0, 2]
        bx = caps[c, 1, 0]
        by = caps[c, 1, 1]
        bz = caps[c, 1, 2]
        ix0 = max(0, math.floor((min(ax, bx) - r - ox) * inv_h))
        ix1 = min(nx - 1, math.floor((max(ax, bx) + r - ox) * inv_h))
        iyb0 = max(0, math.floor((min(ay, by) - r - oy) * inv_h))
        iyb1 = min(ny - 1, math.floor((max(ay, by) + r - oy) * inv_h))
        if ix0 > ix1 or iyb0 > iyb1:
            continue
        if S2[ix1 + 1, iyb1 + 1] - S2[ix0, iyb1 + 1] - S2[ix1 + 1, iyb0] + S2[ix0, iyb0] == 0:
            continue  # no occupied voxel under the capsule's footprint
        for ix in range(ix0, ix1 + 1):
            xc = ox + (ix + 0.5) * h
            ok2, ylo, yhi = _stadium_slice(xc, ax, ay, bx, by, R)
            if not ok2:
                continue
            iy0 = max(iyb0, math.ceil((ylo - oy) * inv_h - 0.5))
            iy1 = min(iyb1, math.floor((yhi - oy) * inv_h - 0.5))
            for iy in range(iy0, iy1 + 1):
                if P[ix, iy, nz] == 0:
                    continue
                yc = oy + (iy + 0.5) * h
                ok, zlo, zhi = _column_interval(xc, yc, ax, ay, az, bx, by, bz, R)
                if not ok:
                    continue
                iz0 = max(0, math.floor((zlo - oz) * inv_h))
                iz1 = min(nz - 1, math.floor((zhi - oz) * inv_h))
                if iz0 <= iz1 and P[ix, iy, iz1 + 1] - P[ix, iy, iz0] > 0:
                    return True
    return False


class OccupancyIndex:
    """Prefix counts of an occupancy mask for fast capsule hit tests (:meth:`Rasterizer.hits`).

    Args:
        grid: the voxel grid.
        mask: (n_voxels,) bool occupancy.
    """

    __slots__ = ("grid", "P", "S2", "n_occupied")

    def __init__(self, grid: VoxelGrid, mask: NDArray[np.bool_]) -> None:
        if mask.shape != (grid.n_voxels,) or mask.dtype != np.bool_:
            raise MultiflexError(
                f"mask must be bool ({grid.n_voxels},), got {mask.dtype} {mask.shape}"
            )
        nx, ny, nz = (int(v) for v in grid.shape)
        self.grid = grid
        self.P = np.empty((nx, ny, nz + 1), dtype=np.int32)
        self.S2 = np.empty((nx + 1, ny + 1), dtype=np.int32)
        _occ_index_kernel(np.ascontiguousarray(mask), nx, ny, nz, self.P, self.S2)
        self.n_occupied = int(self.S2[nx, ny])


class Rasterizer:
    """Reusable conservative rasterizer for one grid (keeps its scratch buffers).

    Use one per thread; the module-level :func:`rasterize_capsules` allocates a fresh one.

    Args:
        grid: the voxel grid.
        initial_capacity: starting size of the output buffer (grows on demand).
    """

    __slots__ = (
        "grid", "_origin", "_shape", "_stamp", "_stamp_id", "_out", "_dummy_mask",
        "_col_id", "_col_lo", "_col_hi",
    )  # fmt: skip

    def __init__(self, grid: VoxelGrid, initial_capacity: int = 4096) -> None:
        self.grid = grid
        self._origin = np.ascontiguousarray(grid.origin, dtype=np.float64)
        self._shape = np.ascontiguousarray(grid.shape, dtype=np.int64)
        self._stamp = np.zeros(grid.n_voxels, dtype=np.int32)
        self._stamp_id = 0
        self._out = np.empty(max(16, int(initial_capacity)), dtype=np.int64)
        self._dummy_mask = np.zeros(1, dtype=np.bool_)
        ncol = int(grid.shape[0] * grid.shape[1])
        self._col_id = np.zeros(ncol, dtype=np.int32)
        self._col_lo = np.zeros(ncol, dtype=np.int32)
        self._col_hi = np.zeros(ncol, dtype=np.int32)

    def _next_id(self) -> int:
        self._stamp_id += 1
        if self._stamp_id >= 2**31 - 2:
            self._stamp[:] = 0
            self._col_id[:] = 0
            self._stamp_id = 1
        return self._stamp_id

    def capsules(
        self,
        caps: ArrayLike,
        radius: ArrayLike,
        inflate: float = 0.0,
        *,
        sort: bool = True,
        exclude: NDArray[np.integer] | None = None,
        check: bool = True,
    ) -> NDArray[np.int64]:
        """Voxels touched by capsules (conservative).

        Args:
            caps: (n, 2, 3) segment end points [m], world frame.
            radius: (n,) radii [m] (or a scalar).
            inflate: extra radius added to every capsule [m].
            sort: sort the result (unique either way).
            exclude: voxel ids to leave out of the result (valid ids only).
            check: validate shapes and values (internal callers with trusted arrays skip it).

        Returns:
            unique flat int64 indices (sorted unless ``sort=False``); parts outside the grid
            are ignored.
        """
        if check:
            c, r = _as_caps(caps, radius)
        else:
            c = caps  # type: ignore[assignment]
            r = radius  # type: ignore[assignment]
        while True:
            sid = self._next_id()
            if exclude is not None and len(exclude):
                self._stamp[exclude] = sid
            n = _raster_kernel(
                self._origin, self._shape, self.grid.resolution, c, r, float(inflate),
                self._stamp, sid, self._out, self._dummy_mask, False,
                self._col_id, self._col_lo, self._col_hi,
            )  # fmt: skip
            if n <= self._out.size:
                break
            self._out = np.empty(max(2 * self._out.size, n + 1024), dtype=np.int64)
        res = self._out[:n].copy()
        if sort:
            res.sort()
        return res

    def hits(
        self,
        caps: ArrayLike,
        radius: ArrayLike,
        mask: NDArray[np.bool_] | OccupancyIndex,
        inflate: float = 0.0,
    ) -> bool:
        """True if any voxel touched by the capsules is occupied (early exit).

        Args:
            caps: (n, 2, 3) segment end points [m].
            radius: (n,) radii [m].
            mask: (n_voxels,) boolean occupancy, or its :class:`OccupancyIndex` (faster when
                many tests run against the same occupancy).
            inflate: extra radius [m].
        """
        c, r = _as_caps(caps, radius)
        if inflate:
            r = r + float(inflate)
        if isinstance(mask, OccupancyIndex):
            if mask.grid != self.grid:
                raise MultiflexError("OccupancyIndex was built for another grid")
            return bool(
                _hits_index_kernel(
                    self._origin, self._shape, self.grid.resolution, c, r, mask.P, mask.S2
                )
            )
        if mask.shape != (self.grid.n_voxels,) or mask.dtype != np.bool_:
            raise MultiflexError(
                f"mask must be bool ({self.grid.n_voxels},), got {mask.dtype} {mask.shape}"
            )
        n = _raster_kernel(
            self._origin, self._shape, self.grid.resolution, c, r, 0.0,
            self._stamp, 0, self._out, mask, True, self._col_id, self._col_lo, self._col_hi,
        )  # fmt: skip
        return n < 0


def rasterize_capsules(
    grid: VoxelGrid, caps: ArrayLike, radius: ArrayLike, inflate: float = 0.0
) -> NDArray[np.int64]:
    """Sorted unique flat indices of every voxel that touches one of the capsules.

    Conservative: each voxel the capsule touches is included (plus some voxels within
    ``h/√2`` horizontally of its surface, see the module docstring). Capsule parts outside the
    grid are ignored.

    Args:
        grid: the voxel grid.
        caps: (n, 2, 3) segment end points [m], world frame.
        radius: (n,) radii [m] (or a scalar).
        inflate: extra radius added to every capsule [m].

    Returns:
        (m,) int64 sorted unique flat indices.
    """
    return Rasterizer(grid).capsules(caps, radius, inflate)


# --------------------------------------------------------------------------- robots & paths


def capsule_selection(robot: RobotModel, moving_only: bool = False) -> NDArray[np.bool_]:
    """Which capsules count for occupancy: the active ones (optionally minus the fixed base).

    Args:
        robot: the robot model.
        moving_only: drop the capsules that never move (``robot.fixed_capsules``); other
            robots' roadmaps treat those as static obstacles already.

    Returns:
        (n_capsules,) bool.
    """
    sel = np.asarray(robot.capsule_active, dtype=np.bool_).copy()
    if moving_only:
        sel &= ~np.asarray(robot.fixed_capsules, dtype=np.bool_)
    return sel


def occupancy(
    grid: VoxelGrid,
    robot: RobotModel,
    q: ArrayLike,
    *,
    moving_only: bool = False,
    inflate: float = 0.0,
) -> NDArray[np.int64]:
    """Voxels occupied by the robot's active capsules at configuration ``q``.

    Args:
        grid: the voxel grid.
        robot: the robot model.
        q: (nq,) joint configuration [rad].
        moving_only: leave out the fixed (base) capsules.
        inflate: extra radius [m].

    Returns:
        sorted unique flat int64 indices.
    """
    sel = capsule_selection(robot, moving_only)
    caps = robot.capsules(np.asarray(q, dtype=np.float64))
    return rasterize_capsules(grid, caps[sel], np.asarray(robot.capsule_radius)[sel], inflate)


def capsule_levers(robot: RobotModel) -> NDArray[np.float64]:
    r"""Per-capsule lever arms (n_capsules, nq) [m/rad]: capsule ``c``'s core points move by at
    most :math:`\sum_j L_{cj} |\Delta q_j|` along a straight joint segment.

    For joint :math:`j` up to the capsule's joint :math:`j_c` (zero beyond),
    :math:`L_{cj} = \operatorname{dist}(o_{j+1}, \text{axis}_j) + \sum_{i=j+2}^{j_c} |t_i| +
    \max_k |p_k|` (joint origins :math:`o`, joint offsets :math:`t_i`, core end points
    :math:`p_k` in the frame of joint :math:`j_c`); for :math:`j = j_c` the exact
    :math:`\max_k \operatorname{dist}(p_k, \text{axis}_{j_c})`. The result is capped by the
    robot's global bound :meth:`~multiflex_core.robot.RobotModel.max_point_speed_bound`.
    Without a Pinocchio model the global bound is used for every capsule.
    """
    glob = np.asarray(robot.max_point_speed_bound(), dtype=np.float64)
    n = int(robot.n_capsules)
    out = np.tile(glob, (n, 1))
    model = getattr(robot, "pin_model", None)
    specs = getattr(robot, "capsule_specs", None)
    if model is None or specs is None:
        return out
    try:
        import pinocchio as pin

        nq = int(robot.nq)
        data = model.createData()
        q0 = np.zeros(model.nq)
        pin.forwardKinematics(model, data, q0)
        axes = np.zeros((model.njoints, 3))
        for j in range(1, model.njoints):
            J = pin.computeJointJacobian(model, data, q0, j)  # local frame of joint j
            w = J[3:, model.joints[j].idx_v]
            axes[j] = w / max(np.linalg.norm(w), 1e-12)
        t = [np.asarray(model.jointPlacements[i].translation) for i in range(model.njoints)]
        for c, spec in enumerate(specs):
            fid = model.getFrameId(spec.link)
            fr = model.frames[fid]
            jc = int(fr.parentJoint)
            R = np.asarray(fr.placement.rotation)
            tf = np.asarray(fr.placement.translation)
            pts = [
                R @ np.asarray(spec.p0, dtype=float) + tf,
                R @ np.asarray(spec.p1, dtype=float) + tf,
            ]
            reach = max(float(np.linalg.norm(p)) for p in pts)
            for j in range(1, min(jc, nq) + 1):
                if j == jc:
                    a = axes[j]
                    lev = max(float(np.linalg.norm(p - np.dot(p, a) * a)) for p in pts)
                else:
                    a = axes[j]
                    tn = t[j + 1]
                    lev = float(np.linalg.norm(tn - np.dot(tn, a) * a))
                    lev += sum(float(np.linalg.norm(t[i])) for i in range(j + 2, jc + 1)) + reach
                out[c, j - 1] = min(out[c, j - 1], lev)
            out[c, min(jc, nq) :] = 0.0
    except Exception:  # pragma: no cover - an unusual model layout: fall back to the global bound
        return np.tile(glob, (n, 1))
    return out


def segment_sample_count(
    q_a: NDArray[np.float64], q_b: NDArray[np.float64], lever: NDArray[np.float64], step: float
) -> int:
    """Number of equal steps ``n ≥ 1`` so that no capsule point moves more than ``step`` per step.

    Args:
        q_a, q_b: (nq,) segment end configurations [rad].
        lever: (nq,) per-joint lever arms [m/rad] (``robot.max_point_speed_bound()``), or
            (n_capsules, nq) per-capsule lever arms (:func:`capsule_levers`).
        step: maximum point displacement per step [m].
    """
    disp = float(np.max(np.asarray(lever) @ np.abs(np.asarray(q_b) - np.asarray(q_a))))
    return max(1, int(math.ceil(disp / step - 1e-12)))


def path_samples(path: ArrayLike, lever: NDArray[np.float64], step: float) -> NDArray[np.float64]:
    """Dense samples of a piecewise-linear joint path (every waypoint included, no duplicates).

    Each segment is split into :func:`segment_sample_count` equal steps, so consecutive
    samples are at most ``step`` [m] of point displacement apart.

    Args:
        path: (m, nq) waypoints [rad].
        lever: (nq,) or (n_capsules, nq) lever arms [m/rad].
        step: maximum point displacement between samples [m].

    Returns:
        (k, nq) samples, first = path[0], last = path[-1].
    """
    P = np.asarray(path, dtype=np.float64)
    if P.ndim != 2 or P.shape[0] < 1:
        raise MultiflexError(f"path must have shape (m, nq), m >= 1, got {P.shape}")
    chunks = [P[:1]]
    for i in range(P.shape[0] - 1):
        n = segment_sample_count(P[i], P[i + 1], lever, step)
        t = (np.arange(1, n + 1, dtype=np.float64) / n)[:, None]
        chunks.append(P[i] + t * (P[i + 1] - P[i]))
    return np.concatenate(chunks, axis=0)


class BatchFK:
    """Capsule end points for many configurations at once (a numba kernel).

    Built from the robot's Pinocchio model (revolute serial chain) and capsule specs, and
    validated against :meth:`RobotModel.capsules` at construction; when that is not possible
    (another model type, a mismatch) it falls back to calling ``robot.capsules`` per row.

    Args:
        robot: the robot model.
    """

    def __init__(self, robot: RobotModel) -> None:
        self.robot = robot
        self.n_caps = int(robot.n_capsules)
        self.fast = False
        try:
            self._setup()
            rng = np.random.default_rng(12345)
            lo = np.asarray(robot.q_min, dtype=np.float64)
            hi = np.asarray(robot.q_max, dtype=np.float64)
            Q = lo + rng.random((8, int(robot.nq))) * (hi - lo)
            mine = self._kernel(Q)
            ref = np.stack([np.asarray(robot.capsules(q)) for q in Q])
            self.fast = bool(np.max(np.abs(mine - ref)) < 1e-9)
        except Exception:  # any unusual layout: use the robot's own FK
            self.fast = False

    def _setup(self) -> None:
        robot = self.robot
        model = robot.pin_model
        specs = robot.capsule_specs
        nq = int(robot.nq)
        if model.njoints != nq + 1 or model.nq != nq:
            raise ValueError("not a plain serial chain")
        chain = SerialChain.from_pinocchio(model, strict=True)
        self._X_R = chain.X_R
        self._X_t = chain.X_t
        self._axes = chain.axes
        cj = np.zeros(len(specs), dtype=np.int64)
        cl = np.zeros((len(specs), 2, 3))
        for c, spec in enumerate(specs):
            fr = model.frames[model.getFrameId(spec.link)]
            cj[c] = int(fr.parentJoint)
            R = np.asarray(fr.placement.rotation)
            tf = np.asarray(fr.placement.translation)
            cl[c, 0] = R @ np.asarray(spec.p0, dtype=float) + tf
            cl[c, 1] = R @ np.asarray(spec.p1, dtype=float) + tf
        self._cap_joint = cj
        self._cap_local = cl

    def _kernel(self, Q: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.empty((Q.shape[0], self.n_caps, 2, 3))
        batch_capsules_kernel(
            np.ascontiguousarray(Q, dtype=np.float64), self._X_R, self._X_t, self._axes,
            self._cap_joint, self._cap_local, out,
        )  # fmt: skip
        return out

    def __call__(self, Q: ArrayLike) -> NDArray[np.float64]:
        """(S, n_capsules, 2, 3) world capsule end points for configurations Q (S, nq)."""
        Qa = np.asarray(Q, dtype=np.float64)
        if Qa.ndim == 1:
            Qa = Qa[None]
        if self.fast:
            return self._kernel(Qa)
        out = np.empty((Qa.shape[0], self.n_caps, 2, 3))
        for s in range(Qa.shape[0]):
            self.robot.capsules(Qa[s], out[s])
        return out


@numba.njit(cache=True)
def _segment_capsules_kernel(
    caps: NDArray[np.float64],
    d: NDArray[np.float64],
    sel_idx: NDArray[np.int64],
    radii: NDArray[np.float64],
    step: float,
    first: bool,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    n = caps.shape[0] - 1
    ms = np.empty(sel_idx.size, dtype=np.int64)
    total = 0
    for k in range(sel_idx.size):
        dc = d[sel_idx[k]]
        if n == 0 or dc <= 0.0:
            m = max(n, 1)
        else:
            m = max(1, min(n, int(math.floor(n * step / dc + 1e-12))))
        ms[k] = m
        cnt = 0
        i = 0 if first else m
        last = -1
        while i <= n:
            cnt += 1
            last = i
            i += m
        if last != n and (first or n > 0):
            cnt += 1
        total += cnt
    out_c = np.empty((total, 2, 3))
    out_r = np.empty(total)
    p = 0
    for k in range(sel_idx.size):
        c = sel_idx[k]
        m = ms[k]
        infl = radii[c] + 0.5 * d[c] * m / max(n, 1)
        i = 0 if first else m
        last = -1
        while i <= n:
            for e in range(2):
                for a in range(3):
                    out_c[p, e, a] = caps[i, c, e, a]
            out_r[p] = infl
            p += 1
            last = i
            i += m
        if last != n and (first or n > 0):
            for e in range(2):
                for a in range(3):
                    out_c[p, e, a] = caps[n, c, e, a]
            out_r[p] = infl
            p += 1
    return out_c[:p], out_r[:p]


class Sweeper:
    """Swept volumes of one robot's joint paths on one grid (keeps levers and buffers).

    Each straight segment is sampled at ``n = ceil(max_c d_c / step)`` equal steps, ``d_c``
    the displacement bound of capsule ``c`` (:func:`capsule_levers`). Capsule ``c`` is
    rasterized at every ``m_c``-th sample only, ``m_c = max(1, floor(n·step / d_c))`` (plus
    the last), with its radius inflated by half its own sample spacing ``d_c·m_c / (2n)``:
    slow capsules near the base are rasterized less often, and the union still covers the
    true swept volume (module docstring).

    Args:
        grid: the voxel grid.
        robot: the robot model.
        step: max point displacement between samples [m]; default the voxel size.
    """

    def __init__(self, grid: VoxelGrid, robot: RobotModel, step: float | None = None) -> None:
        self.grid = grid
        self.robot = robot
        self.step = float(grid.resolution if step is None else step)
        if not self.step > 0.0:
            raise MultiflexError(f"Sweeper: step must be > 0, got {step}")
        self.levers = capsule_levers(robot)
        self.ras = Rasterizer(grid)
        self.batch_fk = BatchFK(robot)

    def segment_count(
        self, q_a: NDArray[np.float64], q_b: NDArray[np.float64], sel: NDArray[np.bool_]
    ) -> tuple[int, NDArray[np.float64]]:
        """(n, d) — number of steps and per-capsule displacement bounds (n_capsules,) [m]."""
        d = self.levers @ np.abs(
            np.asarray(q_b, dtype=np.float64) - np.asarray(q_a, dtype=np.float64)
        )
        dmax = float(d[sel].max()) if sel.any() else 0.0
        return max(1, int(math.ceil(dmax / self.step - 1e-12))), d

    def segment_capsules(
        self,
        caps: NDArray[np.float64],
        d: NDArray[np.float64],
        sel: NDArray[np.bool_],
        radii: NDArray[np.float64],
        first: bool = True,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The capsules to rasterize for one segment's samples.

        Args:
            caps: (n+1, n_capsules, 2, 3) capsules at ``t = k/n``.
            d: (n_capsules,) displacement bounds of the segment [m].
            sel: (n_capsules,) capsules that count.
            radii: (n_capsules,) radii to use [m].
            first: include the first sample (False when it was covered by the previous segment).

        Returns:
            ((M, 2, 3) capsules, (M,) inflated radii).
        """
        sel_idx = np.flatnonzero(sel).astype(np.int64)
        return _segment_capsules_kernel(
            np.ascontiguousarray(caps), np.ascontiguousarray(d, dtype=np.float64), sel_idx,
            np.ascontiguousarray(radii, dtype=np.float64), self.step, bool(first),
        )  # fmt: skip

    def fk(self, Q: NDArray[np.float64]) -> NDArray[np.float64]:
        """(S, n_capsules, 2, 3) capsules at configurations (S, nq)."""
        return self.batch_fk(Q)

    def swept(
        self, path: ArrayLike, *, moving_only: bool = False, inflate: float = 0.0
    ) -> NDArray[np.int64]:
        """Sorted voxel ids swept by the active capsules along a piecewise-linear joint path.

        Args:
            path: (m, nq) waypoints [rad]; one row gives the occupancy at that pose.
            moving_only: leave out the fixed (base) capsules.
            inflate: extra radius on every capsule [m] (clearance built into the volume).
        """
        P = np.asarray(path, dtype=np.float64)
        if P.ndim == 1:
            P = P[None]
        nq = int(self.robot.nq)
        if P.ndim != 2 or P.shape[0] < 1 or P.shape[1] != nq or not np.all(np.isfinite(P)):
            raise MultiflexError(f"path must be finite with shape (m, {nq}), got {P.shape}")
        sel = capsule_selection(self.robot, moving_only)
        radii = np.asarray(self.robot.capsule_radius, dtype=np.float64) + float(inflate)
        if P.shape[0] == 1:
            caps = self.robot.capsules(P[0])
            return self.ras.capsules(caps[sel], radii[sel])
        all_c = []
        all_r = []
        for i in range(P.shape[0] - 1):
            n, d = self.segment_count(P[i], P[i + 1], sel)
            t = np.arange(n + 1, dtype=np.float64) / n
            caps = self.fk(P[i] + t[:, None] * (P[i + 1] - P[i]))
            c, r = self.segment_capsules(caps, d, sel, radii, first=True)
            all_c.append(c)
            all_r.append(r)
        return self.ras.capsules(np.concatenate(all_c), np.concatenate(all_r))


def swept_volume(
    grid: VoxelGrid,
    robot: RobotModel,
    path: ArrayLike,
    *,
    step: float | None = None,
    moving_only: bool = False,
    inflate: float = 0.0,
) -> NDArray[np.int64]:
    """Voxels swept by the robot's active capsules along a piecewise-linear joint path.

    Hole-free by construction: samples are at most ``step`` of point displacement apart and
    each is rasterized with the radius inflated by half the spacing (module docstring and
    :class:`Sweeper`). A single-row path gives the occupancy at that pose (no sweep inflation).
    For repeated calls keep a :class:`Sweeper`.

    Args:
        grid: the voxel grid.
        robot: the robot model.
        path: (m, nq) waypoints [rad].
        step: sample spacing in point displacement [m]; default ``grid.resolution``.
        moving_only: leave out the fixed (base) capsules.
        inflate: extra radius on every capsule [m].

    Returns:
        sorted unique flat int64 indices.
    """
    return Sweeper(grid, robot, step).swept(path, moving_only=moving_only, inflate=inflate)
