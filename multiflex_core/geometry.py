r"""Signed distances and closest points between swept-sphere primitives.

The robot links are capsules and the cell's static objects are swept-sphere
primitives (capsules, spheres) or boxes, as in the paper's local planner. This
module computes, for many pairs at once, the signed distance ``d`` and a
closest point pair ``(p_a, p_b)`` with a unit normal ``n`` -- the quantities
the collision constraint

.. math::

    \hat d^\top J(q)\,\dot q[k+1] \le \hat d^\top v_r
        - \alpha \log\frac{d_{react} - \|d\|}{d_{react} - d_{eq}}

needs. Two implementations are given: numpy functions vectorized over pairs
(:func:`capsule_capsule`, :func:`capsule_sphere`, :func:`capsule_box`), and
numba kernels for the real-time loop that evaluate all pairs into
preallocated outputs (:func:`all_pairs_capsule_capsule`,
:func:`all_pairs_capsule_static`). They implement the same algorithms and agree
to rounding.

Primitives
----------
* Capsule :math:`A = S_A \oplus \mathcal B(r_A)`, the set of points within
  :math:`r_A` of the core segment :math:`S_A = \{a_0 + s(a_1 - a_0),\ s\in[0,1]\}`.
  A sphere is a capsule with :math:`a_0 = a_1`.
* Box :math:`B = \{c + R\,x : |x_k| \le h_k\}`; the columns of ``R`` are the
  box axes in world (``R`` is ``box_in_world``'s rotation), ``h`` the half
  extents.

Conventions
-----------
* Signed distance ``d``: the distance between the sets when they are disjoint,
  minus the penetration depth (the length of the smallest translation that
  separates them) when they overlap. ``d < 0`` means penetration.
* ``p_a`` lies on the surface of A, ``p_b`` on the surface of B, and
  ``n`` is a unit vector pointing *from B to A* with

  .. math:: p_a - p_b = d\,n

  exactly (to rounding) in every case. Moving A by :math:`-d\,n` (or B by
  :math:`d\,n`) brings the shapes into contact. ``n`` is well defined when
  they touch or penetrate, where :math:`(p_a - p_b)/\|p_a - p_b\|` is not.
* For the collision constraint with A = the robot's capsule and B = the
  other object, the paper's :math:`\hat d` (from the robot's closest point
  towards the obstacle's, :math:`\hat d^\top J\dot q` = approach speed) is
  :math:`-n`, and the distance in the barrier term is ``d`` (negative under penetration).

Capsule--capsule
----------------
With :math:`(s^*, t^*)` minimising :math:`\|a(s) - b(t)\|` over
:math:`[0,1]^2` (core closest points :math:`x_a, x_b`),

.. math:: d = \|x_a - x_b\| - r_A - r_B,\quad n = \frac{x_a - x_b}{\|x_a - x_b\|},
          \quad p_a = x_a - r_A n,\quad p_b = x_b + r_B n .

This is the exact signed distance also under penetration: the Minkowski
difference of the cores is a parallelogram (flat), so when the cores intersect
the depth is :math:`r_A + r_B`. The minimum over the square is found among five
candidates (each endpoint projected onto the other segment, and the clamped
interior stationary point); each candidate is a valid pair of points, so
parallel and zero-length segments need no special case. When the cores touch
(:math:`\|x_a - x_b\| \le` ``EPS_CORE``) the normal is
:math:`u_A \times u_B` normalised, signed so that its largest component is
positive (deterministic; either side is a valid separation direction), or,
for parallel/zero-length cores, a unit vector perpendicular to the cores
(the direction between the midpoints if that is not along the cores).

Capsule--box
------------
In the box frame (:math:`x = R^\top(p - c)`) the squared distance from the
core point :math:`x(t) = x_0 + t u` to the box,
:math:`f(t) = \|x(t) - \mathrm{clamp}(x(t), -h, h)\|^2`, is convex, C¹ and
piecewise quadratic with breakpoints where a coordinate crosses
:math:`\pm h_k`. :math:`f'` is monotone and piecewise linear, so its root is
found exactly by bracketing it between breakpoints. If the core is outside the
box (distance :math:`\delta >` ``EPS_CORE``):
:math:`d = \delta - r`, :math:`n = (x - \mathrm{clamp}(x))/\delta`.

If the core segment intersects the box, the penetration depth of the segment
is computed by the separating axis theorem: the facets of the Minkowski
difference :math:`B \ominus S` have normals among the three box axes
:math:`e_k` and the three cross products :math:`e_k \times u`, so

.. math:: \text{depth} = \min_{m} \min(\,h_B(m) - \min_{S} m^\top x,\;
          \max_{S} m^\top x + h_B(-m)\,),\qquad d = -\text{depth} - r,

exact for the capsule (not an approximation). The witness on the segment is
its support point in :math:`-n` (the endpoint, or for a segment parallel to
the face the midpoint of the part inside the box; for an edge axis, the closest
point to that box edge), :math:`p_a = x_s - r n`, :math:`p_b = x_s + \text{depth}\,n`.

Numba kernels
-------------
``@numba.njit(cache=True, fastmath=False, error_model="numpy")``: compiled on
first call and cached on disk; call :func:`warmup` once at start-up (outside
the real-time loop) so that no compilation happens in it. The kernels do not
allocate.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from multiflex_core.errors import ConfigError

__all__ = [
    "EPS_CORE",
    "StaticObstacles",
    "all_pairs_capsule_capsule",
    "all_pairs_capsule_capsule_kernel",
    "all_pairs_capsule_static",
    "all_pairs_capsule_static_kernel",
    "capsule_box",
    "capsule_capsule",
    "capsule_sphere",
    "min_distance",
    "rpy_to_matrix",
    "segment_segment_closest",
    "warmup",
]

EPS_CORE: float = 1e-12
"""Core distance [m] below which two cores are treated as touching (normal by fallback)."""

_TIE = 1e-12  # [m] endpoints closer than this along an axis are a tie (segment parallel to a face)
_CROSS_MIN = 1e-9  # |e_k x u| / |u| below this: edge axis skipped (parallel to a box axis)
_FACE_PREF = 1e-12  # an edge axis must beat the best face axis by this [m] to be chosen

FloatArray = NDArray[np.float64]


# --------------------------------------------------------------------------------------
# Static obstacles
# --------------------------------------------------------------------------------------


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> FloatArray:
    """Rotation matrix from roll-pitch-yaw [rad]: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

    Same convention as ``pinocchio.rpy.rpyToMatrix`` (fixed axes X, Y, Z).

    Returns:
        (3, 3) rotation matrix.
    """
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _frozen(x: ArrayLike, shape: tuple[int, ...], what: str) -> FloatArray:
    arr = np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(shape))
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"StaticObstacles.{what}: non-finite values")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, slots=True)
class StaticObstacles:
    """The cell's static objects, batched for the distance kernels.

    Arrays are converted to read-only C-contiguous float64 on construction.

    Attributes:
        capsule_a: (ns, 3) first core endpoint [m] (spheres: the centre).
        capsule_b: (ns, 3) second core endpoint [m] (spheres: equal to ``capsule_a``).
        capsule_r: (ns,) radius [m].
        box_center: (nb, 3) box centre in world [m].
        box_rot: (nb, 3, 3) box axes in world (columns).
        box_half: (nb, 3) half extents [m].
        names: ns + nb names, capsules (and spheres) first, then boxes -- the
            column order of :func:`all_pairs_capsule_static`'s outputs.
    """

    capsule_a: FloatArray
    capsule_b: FloatArray
    capsule_r: FloatArray
    box_center: FloatArray
    box_rot: FloatArray
    box_half: FloatArray
    names: tuple[str, ...]

    def __post_init__(self) -> None:
        ns = int(np.asarray(self.capsule_r).size)
        nb = int(np.asarray(self.box_half).size) // 3
        object.__setattr__(self, "capsule_a", _frozen(self.capsule_a, (ns, 3), "capsule_a"))
        object.__setattr__(self, "capsule_b", _frozen(self.capsule_b, (ns, 3), "capsule_b"))
        object.__setattr__(self, "capsule_r", _frozen(self.capsule_r, (ns,), "capsule_r"))
        object.__setattr__(self, "box_center", _frozen(self.box_center, (nb, 3), "box_center"))
        object.__setattr__(self, "box_rot", _frozen(self.box_rot, (nb, 3, 3), "box_rot"))
        object.__setattr__(self, "box_half", _frozen(self.box_half, (nb, 3), "box_half"))
        object.__setattr__(self, "names", tuple(self.names))
        if len(self.names) != ns + nb:
            raise ValueError(
                f"StaticObstacles: {len(self.names)} names for {ns} capsules + {nb} boxes"
            )
        if np.any(self.capsule_r < 0.0) or np.any(self.box_half < 0.0):
            raise ValueError("StaticObstacles: negative radius or half extent")

    @property
    def n_capsules(self) -> int:
        """Number of capsules (spheres included)."""
        return int(self.capsule_r.shape[0])

    @property
    def n_boxes(self) -> int:
        """Number of boxes."""
        return int(self.box_half.shape[0])

    @property
    def n(self) -> int:
        """Total number of obstacles (columns of the static distance outputs)."""
        return self.n_capsules + self.n_boxes

    @staticmethod
    def empty() -> StaticObstacles:
        """No static obstacles."""
        return StaticObstacles(
            np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)),
            np.zeros((0, 3, 3)), np.zeros((0, 3)), (),
        )  # fmt: skip

    @staticmethod
    def from_specs(specs: Iterable[Mapping[str, Any]], where: str = "statics") -> StaticObstacles:
        """Build from a list of dict specs (e.g. the cell file's ``[[statics]]`` tables).

        Spec keys (lengths in metres, angles in degrees):

        * ``type = "sphere"``: ``center`` (or ``xyz``), ``radius``.
        * ``type = "capsule"``: ``p0``, ``p1``, ``radius``.
        * ``type = "box"``: ``center`` (or ``xyz``), ``size`` (full extents) or
          ``half_extents``, optional ``rpy_deg`` (see :func:`rpy_to_matrix`) or
          ``rotation`` (3x3, axes as columns).

        Every spec needs a ``name``. Capsules and spheres come first, in the
        given order, then boxes.

        Args:
            specs: the specs.
            where: prefix for error messages (file / section).

        Raises:
            ConfigError: unknown type, missing or malformed field.
        """
        cap_a: list[FloatArray] = []
        cap_b: list[FloatArray] = []
        cap_r: list[float] = []
        cap_names: list[str] = []
        box_c: list[FloatArray] = []
        box_R: list[FloatArray] = []
        box_h: list[FloatArray] = []
        box_names: list[str] = []

        for i, spec in enumerate(specs):
            name = str(spec.get("name", ""))
            loc = f"{where}[{i}]" + (f" ('{name}')" if name else "")
            if not name:
                raise ConfigError(loc, "missing 'name'")

            def vec(
                key: str, n: int = 3, *, _spec: Mapping[str, Any] = spec, _loc: str = loc
            ) -> FloatArray:
                alt = "xyz" if key == "center" else None
                if key not in _spec and alt is not None and alt in _spec:
                    key = alt
                if key not in _spec:
                    raise ConfigError(_loc, f"missing '{key}'")
                try:
                    v = np.asarray(_spec[key], dtype=np.float64)
                except (TypeError, ValueError) as exc:
                    raise ConfigError(_loc, f"'{key}' is not numeric: {_spec[key]!r}") from exc
                if v.size != n or not np.all(np.isfinite(v)):
                    raise ConfigError(
                        _loc, f"'{key}' must be {n} finite numbers, got {_spec[key]!r}"
                    )
                return v.reshape(-1) if n != 9 else v.reshape(3, 3)

            def positive(key: str, *, _spec: Mapping[str, Any] = spec, _loc: str = loc) -> float:
                if key not in _spec:
                    raise ConfigError(_loc, f"missing '{key}'")
                try:
                    v = float(_spec[key])
                except (TypeError, ValueError) as exc:
                    raise ConfigError(_loc, f"'{key}' is not a number: {_spec[key]!r}") from exc
                if not np.isfinite(v) or v < 0.0:
                    raise ConfigError(_loc, f"'{key}' must be >= 0, got {v}")
                return v

            kind = spec.get("type")
            if kind == "sphere":
                c = vec("center")
                cap_a.append(c)
                cap_b.append(c.copy())
                cap_r.append(positive("radius"))
                cap_names.append(name)
            elif kind == "capsule":
                cap_a.append(vec("p0"))
                cap_b.append(vec("p1"))
                cap_r.append(positive("radius"))
                cap_names.append(name)
            elif kind == "box":
                c = vec("center")
                if "half_extents" in spec:
                    h = vec("half_extents")
                elif "size" in spec:
                    h = 0.5 * vec("size")
                else:
                    raise ConfigError(loc, "box needs 'size' (full extents) or 'half_extents'")
                if np.any(h < 0.0):
                    raise ConfigError(loc, f"box extents must be >= 0, got {h.tolist()}")
                if "rotation" in spec:
                    R = vec("rotation", 9)
                    if not np.allclose(R.T @ R, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
                        raise ConfigError(loc, "'rotation' is not a rotation matrix")
                elif "rpy_deg" in spec:
                    R = rpy_to_matrix(*np.deg2rad(vec("rpy_deg")))
                else:
                    R = np.eye(3)
                box_c.append(c)
                box_R.append(R)
                box_h.append(h)
                box_names.append(name)
            else:
                raise ConfigError(
                    loc, f"unknown type {kind!r} (expected 'box', 'sphere' or 'capsule')"
                )

        return StaticObstacles(
            capsule_a=np.array(cap_a).reshape(-1, 3),
            capsule_b=np.array(cap_b).reshape(-1, 3),
            capsule_r=np.array(cap_r, dtype=np.float64),
            box_center=np.array(box_c).reshape(-1, 3),
            box_rot=np.array(box_R).reshape(-1, 3, 3),
            box_half=np.array(box_h).reshape(-1, 3),
            names=tuple(cap_names + box_names),
        )


# --------------------------------------------------------------------------------------
# numpy, vectorized over pairs
# --------------------------------------------------------------------------------------


def _dot(x: FloatArray, y: FloatArray) -> FloatArray:
    out: FloatArray = np.einsum("...i,...i->...", x, y)
    return out


def _clip01(x: FloatArray) -> FloatArray:
    return np.minimum(np.maximum(x, 0.0), 1.0)


def _segseg_np(
    p0: FloatArray, p1: FloatArray, q0: FloatArray, q1: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Flat (n, 3) inputs -> parameters s, t (n,) and squared distance (n,)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return _segseg_np_impl(p0, p1, q0, q1)


def _segseg_np_impl(
    p0: FloatArray, p1: FloatArray, q0: FloatArray, q1: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = _dot(d1, d1)
    e = _dot(d2, d2)
    b = _dot(d1, d2)
    c = _dot(d1, r)
    f = _dot(d2, r)
    apos = a > 0.0
    epos = e > 0.0
    sa = np.where(apos, a, 1.0)
    se = np.where(epos, e, 1.0)
    zero = np.zeros_like(a)
    one = np.ones_like(a)
    # candidates, in the same order as the numba kernel (ties resolve alike)
    s_c = [
        zero,
        one,
        np.where(apos, _clip01(-c / sa), 0.0),
        np.where(apos, _clip01((b - c) / sa), 0.0),
    ]
    t_c = [
        np.where(epos, _clip01(f / se), 0.0),
        np.where(epos, _clip01((b + f) / se), 0.0),
        zero,
        one,
    ]
    denom = a * e - b * b
    inner = apos & epos & (denom > 0.0)
    s5 = _clip01(np.where(inner, (b * f - c * e) / np.where(inner, denom, 1.0), 0.0))
    t5 = np.where(epos, _clip01((b * s5 + f) / se), 0.0)
    s5 = np.where(apos, _clip01((b * t5 - c) / sa), 0.0)
    s_c.append(np.where(inner, s5, 0.0))
    t_c.append(np.where(inner, t5, t_c[0]))
    S = np.stack(s_c, axis=1)
    T = np.stack(t_c, axis=1)
    gap = r[:, None, :] + S[..., None] * d1[:, None, :] - T[..., None] * d2[:, None, :]
    D2 = _dot(gap, gap)
    k = np.argmin(D2, axis=1)
    idx = np.arange(a.shape[0])
    return S[idx, k], T[idx, k], D2[idx, k]


def segment_segment_closest(
    p0: ArrayLike, p1: ArrayLike, q0: ArrayLike, q1: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Closest points between segments ``[p0, p1]`` and ``[q0, q1]``, vectorized.

    Robust for parallel, overlapping and zero-length segments (any minimising
    pair is returned).

    Args:
        p0, p1, q0, q1: (..., 3) endpoints, broadcast against each other.

    Returns:
        ``(s, t, cp, cq, dist)``: parameters (...,) in [0, 1], closest points
        ``cp = p0 + s (p1 - p0)``, ``cq = q0 + t (q1 - q0)`` (..., 3) and the
        distance (...,).
    """
    arrs = [np.asarray(x, dtype=np.float64) for x in (p0, p1, q0, q1)]
    shape = np.broadcast_shapes(*(x.shape for x in arrs))
    P0, P1, Q0, Q1 = (np.broadcast_to(x, shape).reshape(-1, 3) for x in arrs)
    s, t, d2 = _segseg_np(P0, P1, Q0, Q1)
    cp = P0 + s[:, None] * (P1 - P0)
    cq = Q0 + t[:, None] * (Q1 - Q0)
    b = shape[:-1]
    return s.reshape(b), t.reshape(b), cp.reshape(shape), cq.reshape(shape), np.sqrt(d2).reshape(b)


def _unit(v: FloatArray) -> tuple[FloatArray, FloatArray]:
    nrm = np.sqrt(_dot(v, v))
    return v / np.where(nrm > 0.0, nrm, 1.0)[:, None], nrm


def _fallback_normal_np(u1: FloatArray, u2: FloatArray, m: FloatArray) -> FloatArray:
    """Unit normal for touching cores: u1 x u2, else perpendicular to the cores.

    ``m`` is the vector from B's core midpoint to A's (direction for parallel/zero-length cores).
    """
    n = np.zeros_like(u1)
    n[:, 2] = 1.0
    l1 = _dot(u1, u1)
    l2 = _dot(u2, u2)
    cr, crn = _unit(np.cross(u1, u2))
    use_cr = crn * crn > 1e-24 * l1 * l2
    use_cr &= crn > 0.0
    # deterministic sign: largest component positive (m lies in the cores' plane, no help here)
    big = cr[np.arange(cr.shape[0]), np.argmax(np.abs(cr), axis=1)]
    flip = big < 0.0
    cr = np.where(flip[:, None], -cr, cr)
    # parallel or zero-length: perpendicular to the longer core, towards A if possible
    u = np.where((l1 >= l2)[:, None], u1, u2)
    lu = np.maximum(l1, l2)
    has_u = lu > 0.0
    slu = np.where(has_u, lu, 1.0)
    mp = m - (_dot(m, u) / slu)[:, None] * u
    mpu, mpn = _unit(mp)
    k = np.argmin(np.abs(u), axis=1)
    ek = np.zeros_like(u)
    ek[np.arange(u.shape[0]), k] = 1.0
    perp, _ = _unit(np.cross(u, ek))
    perp = np.where((mpn > EPS_CORE)[:, None], mpu, perp)
    mu, mn = _unit(m)
    pts = np.where((mn > EPS_CORE)[:, None], mu, n)
    n = np.where(has_u[:, None], perp, pts)
    return np.where(use_cr[:, None], cr, n)


def _broadcast(
    vecs: tuple[ArrayLike, ...], scalars: tuple[ArrayLike, ...], mats: tuple[ArrayLike, ...] = ()
) -> tuple[tuple[int, ...], list[FloatArray], list[FloatArray], list[FloatArray]]:
    v = [np.asarray(x, dtype=np.float64) for x in vecs]
    s = [np.asarray(x, dtype=np.float64) for x in scalars]
    m = [np.asarray(x, dtype=np.float64) for x in mats]
    for x in v:
        if x.ndim < 1 or x.shape[-1] != 3:
            raise ValueError(f"expected (..., 3) points, got shape {x.shape}")
    for x in m:
        if x.ndim < 2 or x.shape[-2:] != (3, 3):
            raise ValueError(f"expected (..., 3, 3) rotations, got shape {x.shape}")
    batch = np.broadcast_shapes(
        *(x.shape[:-1] for x in v), *(x.shape for x in s), *(x.shape[:-2] for x in m)
    )
    n = int(np.prod(batch, dtype=np.int64))
    v = [np.broadcast_to(x, batch + (3,)).reshape(n, 3) for x in v]
    s = [np.broadcast_to(x, batch).reshape(n) for x in s]
    m = [np.broadcast_to(x, batch + (3, 3)).reshape(n, 3, 3) for x in m]
    return batch, v, s, m


def _finish(
    batch: tuple[int, ...],
    d: FloatArray,
    pa: FloatArray,
    pb: FloatArray,
    n: FloatArray,
    return_normal: bool,
) -> tuple[FloatArray, ...]:
    out = (d.reshape(batch), pa.reshape(batch + (3,)), pb.reshape(batch + (3,)))
    if return_normal:
        return out + (n.reshape(batch + (3,)),)
    return out


def capsule_capsule(
    a0: ArrayLike,
    a1: ArrayLike,
    ra: ArrayLike,
    b0: ArrayLike,
    b1: ArrayLike,
    rb: ArrayLike,
    *,
    return_normal: bool = False,
) -> tuple[FloatArray, ...]:
    """Signed distance and closest points between capsules A and B, vectorized.

    Args:
        a0, a1: (..., 3) core endpoints of A [m].
        ra: (...,) radius of A [m].
        b0, b1: (..., 3) core endpoints of B [m].
        rb: (...,) radius of B [m].
        return_normal: also return the unit normal ``n`` (B -> A).

    All inputs broadcast against each other (e.g. ``A[:, None]`` against
    ``B[None, :]`` for all pairs).

    Returns:
        ``(d, pa, pb)`` or ``(d, pa, pb, n)``: signed distance (...,) [m]
        (negative = penetration depth), ``pa`` on A's surface, ``pb`` on B's,
        ``n`` (..., 3) with ``pa - pb = d * n``.
    """
    batch, (A0, A1, B0, B1), (RA, RB), _ = _broadcast((a0, a1, b0, b1), (ra, rb))
    s, t, d2 = _segseg_np(A0, A1, B0, B1)
    u1 = A1 - A0
    u2 = B1 - B0
    xa = A0 + s[:, None] * u1
    xb = B0 + t[:, None] * u2
    w = xa - xb
    dc = np.sqrt(d2)
    ok = dc > EPS_CORE
    n = w / np.where(ok, dc, 1.0)[:, None]
    if not np.all(ok):
        bad = ~ok
        n[bad] = _fallback_normal_np(
            u1[bad], u2[bad], 0.5 * (A0[bad] + A1[bad] - B0[bad] - B1[bad])
        )
    pa = xa - RA[:, None] * n
    pb = xb + RB[:, None] * n
    return _finish(batch, dc - RA - RB, pa, pb, n, return_normal)


def capsule_sphere(
    a0: ArrayLike,
    a1: ArrayLike,
    ra: ArrayLike,
    center: ArrayLike,
    radius: ArrayLike,
    *,
    return_normal: bool = False,
) -> tuple[FloatArray, ...]:
    """Capsule A against sphere B: :func:`capsule_capsule` with ``b0 == b1 == center``."""
    return capsule_capsule(a0, a1, ra, center, center, radius, return_normal=return_normal)


def capsule_box(
    a0: ArrayLike,
    a1: ArrayLike,
    ra: ArrayLike,
    c: ArrayLike,
    R: ArrayLike,
    h: ArrayLike,
    *,
    return_normal: bool = False,
) -> tuple[FloatArray, ...]:
    """Signed distance and closest points between capsule A and box B, vectorized.

    Exact also when the capsule's core penetrates the box (separating-axis
    penetration depth, see the module docstring).

    Args:
        a0, a1: (..., 3) core endpoints of A [m].
        ra: (...,) radius of A [m].
        c: (..., 3) box centre [m].
        R: (..., 3, 3) box axes in world (columns).
        h: (..., 3) half extents [m].
        return_normal: also return the unit normal ``n`` (box -> capsule).

    Returns:
        ``(d, pa, pb)`` or ``(d, pa, pb, n)``, as :func:`capsule_capsule`.
    """
    batch, (A0, A1, C, H), (RA,), (RR,) = _broadcast((a0, a1, c, h), (ra,), (R,))
    nrow = RA.shape[0]
    P0 = np.einsum("nji,nj->ni", RR, A0 - C)  # box frame
    P1 = np.einsum("nji,nj->ni", RR, A1 - C)
    U = P1 - P0

    def fprime(t: FloatArray) -> FloatArray:  # t (n, m) -> f'(t)/2 (n, m)
        X = P0[:, None, :] + t[..., None] * U[:, None, :]
        return _dot(U[:, None, :], X - np.clip(X, -H[:, None, :], H[:, None, :]))

    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        Tb = np.concatenate([(-H - P0) / U, (H - P0) / U], axis=1)
    Tb = np.where((Tb > 0.0) & (Tb < 1.0), Tb, 0.0)  # invalid breakpoints -> t = 0 (harmless)
    Tall = np.concatenate([np.zeros((nrow, 1)), Tb, np.ones((nrow, 1))], axis=1)
    F = fprime(Tall)
    tl = np.max(np.where(F <= 0.0, Tall, -1.0), axis=1)
    tr = np.min(np.where(F > 0.0, Tall, 2.0), axis=1)
    f0 = F[:, 0]
    f1 = F[:, -1]
    tl = np.clip(tl, 0.0, 1.0)
    tr = np.clip(tr, 0.0, 1.0)
    fl = fprime(tl[:, None])[:, 0]
    fr = fprime(tr[:, None])[:, 0]
    den = fr - fl
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        troot = tl + (tr - tl) * (-fl) / np.where(den > 0.0, den, 1.0)
    troot = np.where(den > 0.0, np.clip(troot, tl, tr), tl)
    t = np.where(f0 > 0.0, 0.0, np.where(f1 <= 0.0, 1.0, troot))

    X = P0 + t[:, None] * U
    Q = np.clip(X, -H, H)
    w = X - Q
    dc = np.sqrt(_dot(w, w))
    sep = dc > EPS_CORE
    n_loc = w / np.where(sep, dc, 1.0)[:, None]
    xs = X.copy()  # core witness
    xb = Q.copy()  # box witness
    d = dc - RA

    pen = ~sep
    if np.any(pen):
        ip = np.nonzero(pen)[0]
        dp, xsp, xbp, np_ = _segment_box_penetration_np(P0[ip], P1[ip], H[ip], t[ip])
        d[ip] = -dp - RA[ip]
        xs[ip] = xsp
        xb[ip] = xbp
        n_loc[ip] = np_

    pa_loc = xs - RA[:, None] * n_loc
    pa = C + np.einsum("nij,nj->ni", RR, pa_loc)
    pb = C + np.einsum("nij,nj->ni", RR, xb)
    n = np.einsum("nij,nj->ni", RR, n_loc)
    return _finish(batch, d, pa, pb, n, return_normal)


def _segment_box_penetration_np(
    P0: FloatArray, P1: FloatArray, H: FloatArray, tstar: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """SAT depth of segments intersecting axis-aligned boxes (box frame).

    Returns depth (m,), core witness (m, 3), box witness (m, 3), normal (m, 3).
    """
    m = P0.shape[0]
    rows = np.arange(m)
    U = P1 - P0
    # face axes
    lo = np.minimum(P0, P1)
    hi = np.maximum(P0, P1)
    plus = H - lo
    minus = hi + H
    fdep = np.minimum(plus, minus)
    fsgn = np.where(plus <= minus, 1.0, -1.0)
    kf = np.argmin(fdep, axis=1)
    face_depth = fdep[rows, kf]
    # edge axes e_k x u
    E = np.eye(3)
    Cx = np.cross(E[None, :, :], U[:, None, :])  # (m, 3, 3), row k = e_k x u
    cn = np.sqrt(_dot(Cx, Cx))
    un = np.sqrt(_dot(U, U))
    valid = (un[:, None] > 0.0) & (cn > _CROSS_MIN * un[:, None])
    N = Cx / np.where(valid, cn, 1.0)[..., None]
    ext = np.einsum("mkj,mj->mk", np.abs(N), H)
    sp = np.einsum("mkj,mj->mk", N, P0)
    eplus = ext - sp
    eminus = sp + ext
    edep = np.where(valid, np.minimum(eplus, eminus), np.inf)
    esgn = np.where(eplus <= eminus, 1.0, -1.0)
    ke = np.argmin(edep, axis=1)
    edge_depth = edep[rows, ke]
    use_edge = edge_depth < face_depth - _FACE_PREF

    depth = np.where(use_edge, edge_depth, face_depth)
    n_face = np.zeros((m, 3))
    n_face[rows, kf] = fsgn[rows, kf]
    n_edge = esgn[rows, ke][:, None] * N[rows, ke]
    n = np.where(use_edge[:, None], n_edge, n_face)

    # face witness: support point of the segment in -n
    proj0 = _dot(P0, n_face)
    proj1 = _dot(P1, n_face)
    tmid = _clip_mid_np(P0, U, H, tstar)
    tw = np.where(proj0 < proj1 - _TIE, 0.0, np.where(proj1 < proj0 - _TIE, 1.0, tmid))
    xs_face = P0 + tw[:, None] * U
    # edge witness: closest point to the box edge parallel to e_ke on the support side
    if np.any(use_edge):
        sg = np.where(n_edge >= 0.0, 1.0, -1.0) * H
        E0 = sg.copy()
        E1 = sg.copy()
        E0[rows, ke] = -H[rows, ke]
        E1[rows, ke] = H[rows, ke]
        se, _, _ = _segseg_np(P0, P1, E0, E1)
        xs_edge = P0 + se[:, None] * U
        xs = np.where(use_edge[:, None], xs_edge, xs_face)
    else:
        xs = xs_face
    xb = np.clip(xs + depth[:, None] * n, -H, H)
    return depth, xs, xb, n


def _clip_mid_np(P0: FloatArray, U: FloatArray, H: FloatArray, tstar: FloatArray) -> FloatArray:
    """Midpoint parameter of the part of the segment inside the box (``tstar`` if none)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ta = (-H - P0) / U
        tb = (H - P0) / U
    nz = U != 0.0
    inside = np.abs(P0) <= H
    lo = np.where(nz, np.minimum(ta, tb), np.where(inside, -np.inf, np.inf))
    hi = np.where(nz, np.maximum(ta, tb), np.where(inside, np.inf, -np.inf))
    tlo = np.maximum(np.max(lo, axis=1), 0.0)
    thi = np.minimum(np.min(hi, axis=1), 1.0)
    with np.errstate(invalid="ignore"):
        return np.where(tlo <= thi, 0.5 * (tlo + thi), tstar)


def min_distance(
    A: ArrayLike,
    ra: ArrayLike,
    B: ArrayLike | None = None,
    rb: ArrayLike | None = None,
    obstacles: StaticObstacles | None = None,
) -> float:
    """Smallest signed distance [m] of capsules A to capsules B and/or static obstacles.

    Not for the real-time loop (allocates); for monitors, checks and tests.

    Args:
        A: (na, 2, 3) capsule core endpoints; ra: (na,) radii.
        B: (nb, 2, 3) other capsules; rb: (nb,) radii (optional).
        obstacles: static obstacles (optional).

    Returns:
        The minimum over all pairs, ``inf`` if there are none.
    """
    Aa = np.asarray(A, dtype=np.float64).reshape(-1, 2, 3)
    rA = np.asarray(ra, dtype=np.float64).reshape(-1)
    best = np.inf
    if B is not None and rb is not None:
        Bb = np.asarray(B, dtype=np.float64).reshape(-1, 2, 3)
        rB = np.asarray(rb, dtype=np.float64).reshape(-1)
        if Aa.shape[0] and Bb.shape[0]:
            d = capsule_capsule(
                Aa[:, None, 0],
                Aa[:, None, 1],
                rA[:, None],
                Bb[None, :, 0],
                Bb[None, :, 1],
                rB[None, :],
            )[0]
            best = min(best, float(d.min()))
    if obstacles is not None and Aa.shape[0]:
        o = obstacles
        if o.n_capsules:
            d = capsule_capsule(
                Aa[:, None, 0], Aa[:, None, 1], rA[:, None],
                o.capsule_a[None], o.capsule_b[None], o.capsule_r[None],
            )[0]  # fmt: skip
            best = min(best, float(d.min()))
        if o.n_boxes:
            d = capsule_box(
                Aa[:, None, 0], Aa[:, None, 1], rA[:, None],
                o.box_center[None], o.box_rot[None], o.box_half[None],
            )[0]  # fmt: skip
            best = min(best, float(d.min()))
    return best


# --------------------------------------------------------------------------------------
# numba kernels (scalar arithmetic: no temporaries, no allocation)
# --------------------------------------------------------------------------------------


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def _c01(x: float) -> float:
    if x < 0.0:
        return 0.0
    if x > 1.0:
        return 1.0
    return x


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def _clampf(x: float, lo: float, hi: float) -> float:
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def _gap2(rx, ry, rz, d1x, d1y, d1z, d2x, d2y, d2z, s, t):  # type: ignore[no-untyped-def]
    gx = rx + s * d1x - t * d2x
    gy = ry + s * d1y - t * d2y
    gz = rz + s * d1z - t * d2z
    return gx * gx + gy * gy + gz * gz


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def _segseg_nb(p0x, p0y, p0z, p1x, p1y, p1z, q0x, q0y, q0z, q1x, q1y, q1z):  # type: ignore[no-untyped-def]
    """Closest parameters (s, t) and squared distance between two segments."""
    d1x = p1x - p0x
    d1y = p1y - p0y
    d1z = p1z - p0z
    d2x = q1x - q0x
    d2y = q1y - q0y
    d2z = q1z - q0z
    rx = p0x - q0x
    ry = p0y - q0y
    rz = p0z - q0z
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    b = d1x * d2x + d1y * d2y + d1z * d2z
    c = d1x * rx + d1y * ry + d1z * rz
    f = d2x * rx + d2y * ry + d2z * rz
    # candidate 1: s = 0
    t1 = _c01(f / e) if e > 0.0 else 0.0
    bs = 0.0
    bt = t1
    best = _gap2(rx, ry, rz, d1x, d1y, d1z, d2x, d2y, d2z, 0.0, t1)
    # candidate 2: s = 1
    t = _c01((b + f) / e) if e > 0.0 else 0.0
    g = _gap2(rx, ry, rz, d1x, d1y, d1z, d2x, d2y, d2z, 1.0, t)
    if g < best:
        best = g
        bs = 1.0
        bt = t
    # candidate 3: t = 0
    s = _c01(-c / a) if a > 0.0 else 0.0
    g = _gap2(rx, ry, rz, d1x, d1y, d1z, d2x, d2y, d2z, s, 0.0)
    if g < best:
        best = g
        bs = s
        bt = 0.0
    # candidate 4: t = 1
    s = _c01((b - c) / a) if a > 0.0 else 0.0
    g = _gap2(rx, ry, rz, d1x, d1y, d1z, d2x, d2y, d2z, s, 1.0)
    if g < best:
        best = g
        bs = s
        bt = 1.0
    # candidate 5: interior stationary point, clamped, refined by one alternation
    denom = a * e - b * b
    if a > 0.0 and e > 0.0 and denom > 0.0:
        s = _c01((b * f - c * e) / denom)
        t = _c01((b * s + f) / e)
        s = _c01((b * t - c) / a)
        g = _gap2(rx, ry, rz, d1x, d1y, d1z, d2x, d2y, d2z, s, t)
        if g < best:
            best = g
            bs = s
            bt = t
    return bs, bt, best


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def _fallback_normal_nb(u1x, u1y, u1z, u2x, u2y, u2z, mx, my, mz):  # type: ignore[no-untyped-def]
    """Unit normal for touching cores; mirrors :func:`_fallback_normal_np`."""
    l1 = u1x * u1x + u1y * u1y + u1z * u1z
    l2 = u2x * u2x + u2y * u2y + u2z * u2z
    cx = u1y * u2z - u1z * u2y
    cy = u1z * u2x - u1x * u2z
    cz = u1x * u2y - u1y * u2x
    cn2 = cx * cx + cy * cy + cz * cz
    if cn2 > 1e-24 * l1 * l2 and cn2 > 0.0:
        cn = np.sqrt(cn2)
        cx /= cn
        cy /= cn
        cz /= cn
        # deterministic sign: largest component positive (as the numpy version)
        ax, ay, az = abs(cx), abs(cy), abs(cz)
        if ax >= ay and ax >= az:
            big = cx
        elif ay >= az:
            big = cy
        else:
            big = cz
        if big < 0.0:
            return -cx, -cy, -cz
        return cx, cy, cz
    if l1 >= l2:
        ux, uy, uz, lu = u1x, u1y, u1z, l1
    else:
        ux, uy, uz, lu = u2x, u2y, u2z, l2
    if lu > 0.0:
        k = (mx * ux + my * uy + mz * uz) / lu
        px = mx - k * ux
        py = my - k * uy
        pz = mz - k * uz
        pn = np.sqrt(px * px + py * py + pz * pz)
        if pn > EPS_CORE:
            return px / pn, py / pn, pz / pn
        ax, ay, az = abs(ux), abs(uy), abs(uz)
        # u x e_k with k = argmin |u_k| (first minimum, as np.argmin)
        if ax <= ay and ax <= az:
            px, py, pz = 0.0, uz, -uy
        elif ay <= az:
            px, py, pz = -uz, 0.0, ux
        else:
            px, py, pz = uy, -ux, 0.0
        pn = np.sqrt(px * px + py * py + pz * pz)
        return px / pn, py / pn, pz / pn
    mn = np.sqrt(mx * mx + my * my + mz * mz)
    if mn > EPS_CORE:
        return mx / mn, my / mn, mz / mn
    return 0.0, 0.0, 1.0


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _cc_pair(A, i, ra, B, j, rb):  # type: ignore[no-untyped-def]
    """Capsule A[i] vs capsule B[j] ((n, 2, 3) arrays) -> (d, pa xyz, pb xyz, n xyz)."""
    return _cc_scalar(
        A[i, 0, 0], A[i, 0, 1], A[i, 0, 2], A[i, 1, 0], A[i, 1, 1], A[i, 1, 2], ra,
        B[j, 0, 0], B[j, 0, 1], B[j, 0, 2], B[j, 1, 0], B[j, 1, 1], B[j, 1, 2], rb,
    )  # fmt: skip


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _cs_pair(A, i, ra, Ca, Cb, j, rb):  # type: ignore[no-untyped-def]
    """Capsule A[i] vs static capsule j (endpoints Ca[j], Cb[j]) -> (d, pa, pb, n) scalars."""
    return _cc_scalar(
        A[i, 0, 0], A[i, 0, 1], A[i, 0, 2], A[i, 1, 0], A[i, 1, 1], A[i, 1, 2], ra,
        Ca[j, 0], Ca[j, 1], Ca[j, 2], Cb[j, 0], Cb[j, 1], Cb[j, 2], rb,
    )  # fmt: skip


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _cc_scalar(  # type: ignore[no-untyped-def]
    a0x, a0y, a0z, a1x, a1y, a1z, ra, b0x, b0y, b0z, b1x, b1y, b1z, rb
):
    """Capsule-capsule on scalar endpoints -> (d, pa xyz, pb xyz, n xyz)."""
    s, t, g2 = _segseg_nb(a0x, a0y, a0z, a1x, a1y, a1z, b0x, b0y, b0z, b1x, b1y, b1z)
    u1x = a1x - a0x
    u1y = a1y - a0y
    u1z = a1z - a0z
    u2x = b1x - b0x
    u2y = b1y - b0y
    u2z = b1z - b0z
    xax = a0x + s * u1x
    xay = a0y + s * u1y
    xaz = a0z + s * u1z
    xbx = b0x + t * u2x
    xby = b0y + t * u2y
    xbz = b0z + t * u2z
    dc = np.sqrt(g2)
    if dc > EPS_CORE:
        nx = (xax - xbx) / dc
        ny = (xay - xby) / dc
        nz = (xaz - xbz) / dc
    else:
        nx, ny, nz = _fallback_normal_nb(
            u1x, u1y, u1z, u2x, u2y, u2z,
            0.5 * (a0x + a1x - b0x - b1x), 0.5 * (a0y + a1y - b0y - b1y),
            0.5 * (a0z + a1z - b0z - b1z),
        )  # fmt: skip
    return (
        dc - ra - rb,
        xax - ra * nx, xay - ra * ny, xaz - ra * nz,
        xbx + rb * nx, xby + rb * ny, xbz + rb * nz,
        nx, ny, nz,
    )  # fmt: skip


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def _fprime(p0x, p0y, p0z, ux, uy, uz, hx, hy, hz, t):  # type: ignore[no-untyped-def]
    x = p0x + t * ux
    y = p0y + t * uy
    z = p0z + t * uz
    return (
        ux * (x - _clampf(x, -hx, hx))
        + uy * (y - _clampf(y, -hy, hy))
        + uz * (z - _clampf(z, -hz, hz))
    )


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def _cb_pair(A, i, ra, bc, bR, bh, j):  # type: ignore[no-untyped-def]
    """Capsule A[i] vs box j -> (d, pa xyz, pb xyz, n xyz)."""
    cx = bc[j, 0]
    cy = bc[j, 1]
    cz = bc[j, 2]
    r00 = bR[j, 0, 0]
    r01 = bR[j, 0, 1]
    r02 = bR[j, 0, 2]
    r10 = bR[j, 1, 0]
    r11 = bR[j, 1, 1]
    r12 = bR[j, 1, 2]
    r20 = bR[j, 2, 0]
    r21 = bR[j, 2, 1]
    r22 = bR[j, 2, 2]
    hx = bh[j, 0]
    hy = bh[j, 1]
    hz = bh[j, 2]
    # endpoints in the box frame: R^T (p - c)
    dx = A[i, 0, 0] - cx
    dy = A[i, 0, 1] - cy
    dz = A[i, 0, 2] - cz
    p0x = r00 * dx + r10 * dy + r20 * dz
    p0y = r01 * dx + r11 * dy + r21 * dz
    p0z = r02 * dx + r12 * dy + r22 * dz
    dx = A[i, 1, 0] - cx
    dy = A[i, 1, 1] - cy
    dz = A[i, 1, 2] - cz
    p1x = r00 * dx + r10 * dy + r20 * dz
    p1y = r01 * dx + r11 * dy + r21 * dz
    p1z = r02 * dx + r12 * dy + r22 * dz
    ux = p1x - p0x
    uy = p1y - p0y
    uz = p1z - p0z

    # root of f'(t) on [0, 1] by bracketing between breakpoints
    f0 = _fprime(p0x, p0y, p0z, ux, uy, uz, hx, hy, hz, 0.0)
    f1 = _fprime(p0x, p0y, p0z, ux, uy, uz, hx, hy, hz, 1.0)
    if f0 > 0.0:
        t = 0.0
    elif f1 <= 0.0:
        t = 1.0
    else:
        tl = 0.0
        tr = 1.0
        for k in range(3):
            if k == 0:
                pk, uk, hk = p0x, ux, hx
            elif k == 1:
                pk, uk, hk = p0y, uy, hy
            else:
                pk, uk, hk = p0z, uz, hz
            if uk != 0.0:
                for side in range(2):
                    tb = ((-hk if side == 0 else hk) - pk) / uk
                    if tb > 0.0 and tb < 1.0:
                        fb = _fprime(p0x, p0y, p0z, ux, uy, uz, hx, hy, hz, tb)
                        if fb <= 0.0:
                            if tb > tl:
                                tl = tb
                        elif tb < tr:
                            tr = tb
        fl = _fprime(p0x, p0y, p0z, ux, uy, uz, hx, hy, hz, tl)
        fr = _fprime(p0x, p0y, p0z, ux, uy, uz, hx, hy, hz, tr)
        den = fr - fl
        if den > 0.0:
            t = _clampf(tl + (tr - tl) * (-fl) / den, tl, tr)
        else:
            t = tl
    xx = p0x + t * ux
    xy = p0y + t * uy
    xz = p0z + t * uz
    qx = _clampf(xx, -hx, hx)
    qy = _clampf(xy, -hy, hy)
    qz = _clampf(xz, -hz, hz)
    wx = xx - qx
    wy = xy - qy
    wz = xz - qz
    dc = np.sqrt(wx * wx + wy * wy + wz * wz)
    if dc > EPS_CORE:
        nx = wx / dc
        ny = wy / dc
        nz = wz / dc
        d = dc - ra
    else:
        # core segment intersects the box: separating-axis penetration depth
        depth = np.inf
        nx = 0.0
        ny = 0.0
        nz = 1.0
        fk = 0
        for k in range(3):
            if k == 0:
                a0k, a1k, hk = p0x, p1x, hx
            elif k == 1:
                a0k, a1k, hk = p0y, p1y, hy
            else:
                a0k, a1k, hk = p0z, p1z, hz
            lo = min(a0k, a1k)
            hi = max(a0k, a1k)
            plus = hk - lo
            minus = hi + hk
            if plus <= minus:
                dk = plus
                sg = 1.0
            else:
                dk = minus
                sg = -1.0
            if dk < depth:
                depth = dk
                fk = k
                nx = sg if k == 0 else 0.0
                ny = sg if k == 1 else 0.0
                nz = sg if k == 2 else 0.0
        # face witness: support point of the segment in -n
        if fk == 0:
            pr0, pr1 = nx * p0x, nx * p1x
        elif fk == 1:
            pr0, pr1 = ny * p0y, ny * p1y
        else:
            pr0, pr1 = nz * p0z, nz * p1z
        if pr0 < pr1 - _TIE:
            tw = 0.0
        elif pr1 < pr0 - _TIE:
            tw = 1.0
        else:
            tlo = 0.0
            thi = 1.0
            for k in range(3):
                if k == 0:
                    pk, uk, hk = p0x, ux, hx
                elif k == 1:
                    pk, uk, hk = p0y, uy, hy
                else:
                    pk, uk, hk = p0z, uz, hz
                if uk != 0.0:
                    ta = (-hk - pk) / uk
                    tb = (hk - pk) / uk
                    if ta > tb:
                        ta, tb = tb, ta
                    tlo = max(tlo, ta)
                    thi = min(thi, tb)
                elif abs(pk) > hk:
                    tlo = np.inf
            tw = 0.5 * (tlo + thi) if tlo <= thi else t
        xsx = p0x + tw * ux
        xsy = p0y + tw * uy
        xsz = p0z + tw * uz
        # edge axes e_k x u
        un = np.sqrt(ux * ux + uy * uy + uz * uz)
        if un > 0.0:
            edepth = np.inf
            ke = -1
            enx = 0.0
            eny = 0.0
            enz = 0.0
            for k in range(3):
                if k == 0:
                    mx, my, mz = 0.0, -uz, uy
                elif k == 1:
                    mx, my, mz = uz, 0.0, -ux
                else:
                    mx, my, mz = -uy, ux, 0.0
                mn = np.sqrt(mx * mx + my * my + mz * mz)
                if mn > _CROSS_MIN * un:
                    mx /= mn
                    my /= mn
                    mz /= mn
                    ext = hx * abs(mx) + hy * abs(my) + hz * abs(mz)
                    sp = mx * p0x + my * p0y + mz * p0z
                    plus = ext - sp
                    minus = sp + ext
                    if plus <= minus:
                        dk = plus
                        sg = 1.0
                    else:
                        dk = minus
                        sg = -1.0
                    if dk < edepth:
                        edepth = dk
                        ke = k
                        enx = sg * mx
                        eny = sg * my
                        enz = sg * mz
            if ke >= 0 and edepth < depth - _FACE_PREF:
                depth = edepth
                nx = enx
                ny = eny
                nz = enz
                # box edge parallel to e_ke on the support side of n
                ex = hx if nx >= 0.0 else -hx
                ey = hy if ny >= 0.0 else -hy
                ez = hz if nz >= 0.0 else -hz
                e0x, e0y, e0z, e1x, e1y, e1z = ex, ey, ez, ex, ey, ez
                if ke == 0:
                    e0x, e1x = -hx, hx
                elif ke == 1:
                    e0y, e1y = -hy, hy
                else:
                    e0z, e1z = -hz, hz
                se, _te, _g = _segseg_nb(p0x, p0y, p0z, p1x, p1y, p1z, e0x, e0y, e0z, e1x, e1y, e1z)
                xsx = p0x + se * ux
                xsy = p0y + se * uy
                xsz = p0z + se * uz
        xx = xsx
        xy = xsy
        xz = xsz
        qx = _clampf(xsx + depth * nx, -hx, hx)
        qy = _clampf(xsy + depth * ny, -hy, hy)
        qz = _clampf(xsz + depth * nz, -hz, hz)
        d = -depth - ra
    # back to world
    pax = xx - ra * nx
    pay = xy - ra * ny
    paz = xz - ra * nz
    return (
        d,
        cx + r00 * pax + r01 * pay + r02 * paz,
        cy + r10 * pax + r11 * pay + r12 * paz,
        cz + r20 * pax + r21 * pay + r22 * paz,
        cx + r00 * qx + r01 * qy + r02 * qz,
        cy + r10 * qx + r11 * qy + r12 * qz,
        cz + r20 * qx + r21 * qy + r22 * qz,
        r00 * nx + r01 * ny + r02 * nz,
        r10 * nx + r11 * ny + r12 * nz,
        r20 * nx + r21 * ny + r22 * nz,
    )


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _store(res, i, j, out_d, out_pa, out_pb, out_n, wn):  # type: ignore[no-untyped-def]
    out_d[i, j] = res[0]
    out_pa[i, j, 0] = res[1]
    out_pa[i, j, 1] = res[2]
    out_pa[i, j, 2] = res[3]
    out_pb[i, j, 0] = res[4]
    out_pb[i, j, 1] = res[5]
    out_pb[i, j, 2] = res[6]
    if wn:
        out_n[i, j, 0] = res[7]
        out_n[i, j, 1] = res[8]
        out_n[i, j, 2] = res[9]


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def all_pairs_capsule_capsule_kernel(A, ra, B, rb, out_d, out_pa, out_pb, out_n):  # type: ignore[no-untyped-def]
    """Numba kernel of :func:`all_pairs_capsule_capsule` (callable from other njit code).

    ``out_n`` is (na, nb, 3), or an empty (0, 0, 3) array to skip the normals.
    """
    na = A.shape[0]
    nb = B.shape[0]
    if (
        A.shape[1] != 2 or A.shape[2] != 3 or B.shape[1] != 2 or B.shape[2] != 3
        or ra.shape[0] != na or rb.shape[0] != nb
        or out_d.shape[0] != na or out_d.shape[1] != nb
        or out_pa.shape[0] != na or out_pa.shape[1] != nb or out_pa.shape[2] != 3
        or out_pb.shape[0] != na or out_pb.shape[1] != nb or out_pb.shape[2] != 3
    ):  # fmt: skip
        raise ValueError("all_pairs_capsule_capsule: inconsistent shapes")
    wn = out_n.shape[0] != 0
    if wn and (out_n.shape[0] != na or out_n.shape[1] != nb or out_n.shape[2] != 3):
        raise ValueError("all_pairs_capsule_capsule: out_n must be (na, nb, 3) or empty")
    for i in range(na):
        for j in range(nb):
            res = _cc_pair(A, i, ra[i], B, j, rb[j])
            _store(res, i, j, out_d, out_pa, out_pb, out_n, wn)


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def all_pairs_capsule_static_kernel(  # type: ignore[no-untyped-def]
    A, ra, cap_a, cap_b, cap_r, box_c, box_R, box_h, out_d, out_pa, out_pb, out_n
):
    """Numba kernel of :func:`all_pairs_capsule_static` on the obstacle arrays.

    Columns ``0..ns-1`` are the capsules, ``ns..ns+nb-1`` the boxes. ``out_n``
    is (na, ns + nb, 3), or an empty (0, 0, 3) array to skip the normals.
    """
    na = A.shape[0]
    ns = cap_r.shape[0]
    nb = box_h.shape[0]
    m = ns + nb
    if (
        A.shape[1] != 2 or A.shape[2] != 3 or ra.shape[0] != na
        or cap_a.shape[0] != ns or cap_b.shape[0] != ns
        or box_c.shape[0] != nb or box_R.shape[0] != nb
        or out_d.shape[0] != na or out_d.shape[1] != m
        or out_pa.shape[0] != na or out_pa.shape[1] != m or out_pa.shape[2] != 3
        or out_pb.shape[0] != na or out_pb.shape[1] != m or out_pb.shape[2] != 3
    ):  # fmt: skip
        raise ValueError("all_pairs_capsule_static: inconsistent shapes")
    wn = out_n.shape[0] != 0
    if wn and (out_n.shape[0] != na or out_n.shape[1] != m or out_n.shape[2] != 3):
        raise ValueError("all_pairs_capsule_static: out_n must be (na, ns + nb, 3) or empty")
    for i in range(na):
        r = ra[i]
        for j in range(ns):
            res = _cs_pair(A, i, r, cap_a, cap_b, j, cap_r[j])
            _store(res, i, j, out_d, out_pa, out_pb, out_n, wn)
        for j in range(nb):
            res = _cb_pair(A, i, r, box_c, box_R, box_h, j)
            _store(res, i, ns + j, out_d, out_pa, out_pb, out_n, wn)


_NO_NORMALS = np.empty((0, 0, 3))  # "no normals wanted" (writable: the kernels are typed for it)


def all_pairs_capsule_capsule(
    A: FloatArray,
    ra: FloatArray,
    B: FloatArray,
    rb: FloatArray,
    out_d: FloatArray,
    out_pa: FloatArray,
    out_pb: FloatArray,
    out_n: FloatArray | None = None,
) -> None:
    """All pairs capsule A[i] -- capsule B[j] into preallocated outputs (numba, hot path).

    Args:
        A: (na, 2, 3) core endpoints [m]; ra: (na,) radii [m].
        B: (nb, 2, 3) core endpoints [m]; rb: (nb,) radii [m].
        out_d: (na, nb) signed distance [m], written.
        out_pa: (na, nb, 3) closest point on A[i]'s surface, written.
        out_pb: (na, nb, 3) closest point on B[j]'s surface, written.
        out_n: optional (na, nb, 3) unit normal from B[j] to A[i], written
            (``out_pa - out_pb == out_d[..., None] * out_n``).

    Raises:
        ValueError: inconsistent shapes.
    """
    all_pairs_capsule_capsule_kernel(
        A, ra, B, rb, out_d, out_pa, out_pb, _NO_NORMALS if out_n is None else out_n
    )


def all_pairs_capsule_static(
    A: FloatArray,
    ra: FloatArray,
    obstacles: StaticObstacles,
    out_d: FloatArray,
    out_pa: FloatArray,
    out_pb: FloatArray,
    out_n: FloatArray | None = None,
) -> None:
    """All pairs capsule A[i] -- static obstacle j into preallocated outputs (numba, hot path).

    Column ``j`` follows ``obstacles.names`` (capsules and spheres first, then boxes).

    Args:
        A: (na, 2, 3) core endpoints [m]; ra: (na,) radii [m].
        obstacles: the static obstacles (ns capsules, nb boxes).
        out_d: (na, ns + nb) signed distance [m], written.
        out_pa: (na, ns + nb, 3) closest point on A[i]'s surface, written.
        out_pb: (na, ns + nb, 3) closest point on the obstacle's surface, written.
        out_n: optional (na, ns + nb, 3) unit normal from the obstacle to A[i].

    Raises:
        ValueError: inconsistent shapes.
    """
    o = obstacles
    all_pairs_capsule_static_kernel(
        A, ra, o.capsule_a, o.capsule_b, o.capsule_r, o.box_center, o.box_rot, o.box_half,
        out_d, out_pa, out_pb, _NO_NORMALS if out_n is None else out_n,
    )  # fmt: skip


def warmup() -> None:
    """Compile (or load from the on-disk cache) every kernel for the usual argument types.

    Call once at start-up, before the real-time loop: float64 C-contiguous
    writable robot arrays, read-only obstacle arrays, with and without normals.
    """
    A = np.zeros((1, 2, 3))
    A[0, 1, 2] = 0.1
    ra = np.full(1, 0.05)
    d = np.empty((1, 1))
    pa = np.empty((1, 1, 3))
    pb = np.empty((1, 1, 3))
    nn = np.empty((1, 1, 3))
    all_pairs_capsule_capsule(A, ra, A, ra, d, pa, pb)
    all_pairs_capsule_capsule(A, ra, A, ra, d, pa, pb, nn)
    obs = StaticObstacles.from_specs(
        [
            {"name": "s", "type": "sphere", "center": [0.0, 0.0, 1.0], "radius": 0.1},
            {"name": "b", "type": "box", "center": [1.0, 0.0, 0.0], "size": [0.1, 0.1, 0.1]},
        ]
    )
    d2 = np.empty((1, 2))
    pa2 = np.empty((1, 2, 3))
    pb2 = np.empty((1, 2, 3))
    nn2 = np.empty((1, 2, 3))
    all_pairs_capsule_static(A, ra, obs, d2, pa2, pb2)
    all_pairs_capsule_static(A, ra, obs, d2, pa2, pb2, nn2)
