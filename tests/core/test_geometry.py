"""Tests of multiflex_core.geometry against coal (Pinocchio's collision library) and analytic cases."""

from __future__ import annotations

import warnings

import coal
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from multiflex_core import geometry as g
from multiflex_core.errors import ConfigError

N_RANDOM = 1000
TOL_SEP = 1e-6  # separated distances vs coal
TOL_PEN = (
    1e-5  # penetration depth vs coal (EPA); ours is exact, coal's EPA converges to ~1e-12 here
)
TOL_GEOM = 1e-9  # internal consistency (our own identities)


# --------------------------------------------------------------------------------------
# coal reference
# --------------------------------------------------------------------------------------


def _frame_z(u: np.ndarray) -> tuple[np.ndarray, float]:
    """Rotation whose z axis is along u, and |u| (coal capsules lie along local z)."""
    L = float(np.linalg.norm(u))
    if L == 0.0:
        return np.eye(3), 0.0
    z = u / L
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z]), L


def _coal_capsule(
    a0: np.ndarray, a1: np.ndarray, r: float
) -> tuple[coal.Capsule, coal.Transform3s]:
    R, L = _frame_z(a1 - a0)
    return coal.Capsule(r, L), coal.Transform3s(R, 0.5 * (a0 + a1))


def _coal_distance(g1, T1, g2, T2) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    req = coal.DistanceRequest()
    req.enable_signed_distance = True
    req.gjk_tolerance = 1e-12
    req.epa_tolerance = 1e-12
    req.gjk_max_iterations = 1000
    req.epa_max_iterations = 1000
    res = coal.DistanceResult()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d = coal.distance(g1, T1, g2, T2, req, res)
    # coal: normal from o1 to o2 and p2 = p1 + d * normal; ours: n from B to A = -coal normal
    return (
        float(d),
        res.getNearestPoint1().copy(),
        res.getNearestPoint2().copy(),
        -res.normal.copy(),
    )


def coal_cc(a0, a1, ra, b0, b1, rb):  # type: ignore[no-untyped-def]
    return _coal_distance(*_coal_capsule(a0, a1, ra), *_coal_capsule(b0, b1, rb))


def coal_cs(a0, a1, ra, c, rs):  # type: ignore[no-untyped-def]
    return _coal_distance(
        *_coal_capsule(a0, a1, ra), coal.Sphere(rs), coal.Transform3s(np.eye(3), c)
    )


def coal_cb(a0, a1, ra, c, R, h):  # type: ignore[no-untyped-def]
    return _coal_distance(*_coal_capsule(a0, a1, ra), coal.Box(*(2.0 * h)), coal.Transform3s(R, c))


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module", autouse=True)
def _warm() -> None:
    g.warmup()


def point_to_segment(p: np.ndarray, a0: np.ndarray, a1: np.ndarray) -> np.ndarray:
    """Distance (n,) from points p (n, 3) to segments (n, 3)."""
    return g.segment_segment_closest(a0, a1, p, p)[4]


def box_surface_residual(p: np.ndarray, c: np.ndarray, R: np.ndarray, h: np.ndarray) -> np.ndarray:
    """max_k |x_k| - h_k in the box frame: 0 on the surface, < 0 inside, > 0 outside."""
    x = np.einsum("nji,nj->ni", R, p - c)
    return np.max(np.abs(x) - h, axis=1)


def check_consistent(d, pa, pb, n) -> None:  # type: ignore[no-untyped-def]
    """The conventions every result satisfies."""
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=TOL_GEOM)
    np.testing.assert_allclose(pa - pb, d[..., None] * n, atol=TOL_GEOM)
    np.testing.assert_allclose(np.linalg.norm(pa - pb, axis=-1), np.abs(d), atol=TOL_GEOM)


def random_capsules(rng: np.random.Generator, n: int, spread: float = 1.0):  # type: ignore[no-untyped-def]
    a0 = rng.uniform(-spread, spread, (n, 3))
    a1 = a0 + rng.normal(scale=0.5, size=(n, 3))
    r = rng.uniform(0.0, 0.3, n)
    return a0, a1, r


def random_boxes(rng: np.random.Generator, n: int):  # type: ignore[no-untyped-def]
    c = rng.uniform(-0.5, 0.5, (n, 3))
    R = Rotation.random(n, random_state=int(rng.integers(1 << 31))).as_matrix()
    h = rng.uniform(0.05, 0.6, (n, 3))
    return c, R, h


# --------------------------------------------------------------------------------------
# random pairs vs coal
# --------------------------------------------------------------------------------------


def test_capsule_capsule_random_vs_coal() -> None:
    rng = np.random.default_rng(1)
    a0, a1, ra = random_capsules(rng, N_RANDOM)
    b0, b1, rb = random_capsules(rng, N_RANDOM)
    d, pa, pb, n = g.capsule_capsule(a0, a1, ra, b0, b1, rb, return_normal=True)
    ref = [coal_cc(a0[i], a1[i], ra[i], b0[i], b1[i], rb[i]) for i in range(N_RANDOM)]
    dref = np.array([r[0] for r in ref])
    sep = d > 0.0
    assert 200 < sep.sum() < N_RANDOM - 50  # both regimes are exercised
    np.testing.assert_allclose(d[sep], dref[sep], atol=TOL_SEP)
    np.testing.assert_allclose(d[~sep], dref[~sep], atol=TOL_PEN)
    # closest points: unique for generic separated pairs -> coal's
    np.testing.assert_allclose(pa[sep], np.array([r[1] for r in ref])[sep], atol=1e-6)
    np.testing.assert_allclose(pb[sep], np.array([r[2] for r in ref])[sep], atol=1e-6)
    check_consistent(d, pa, pb, n)
    np.testing.assert_allclose(point_to_segment(pa, a0, a1), ra, atol=TOL_GEOM)  # on A's surface
    np.testing.assert_allclose(point_to_segment(pb, b0, b1), rb, atol=TOL_GEOM)  # on B's surface


def test_capsule_sphere_random_vs_coal() -> None:
    rng = np.random.default_rng(2)
    a0, a1, ra = random_capsules(rng, N_RANDOM)
    c = rng.uniform(-0.6, 0.6, (N_RANDOM, 3))
    rs = rng.uniform(0.0, 0.5, N_RANDOM)
    d, pa, pb, n = g.capsule_sphere(a0, a1, ra, c, rs, return_normal=True)
    ref = [coal_cs(a0[i], a1[i], ra[i], c[i], rs[i]) for i in range(N_RANDOM)]
    dref = np.array([r[0] for r in ref])
    sep = d > 0.0
    assert 200 < sep.sum() < N_RANDOM - 50
    np.testing.assert_allclose(d[sep], dref[sep], atol=TOL_SEP)
    np.testing.assert_allclose(d[~sep], dref[~sep], atol=TOL_PEN)
    np.testing.assert_allclose(pa[sep], np.array([r[1] for r in ref])[sep], atol=1e-6)
    np.testing.assert_allclose(pb[sep], np.array([r[2] for r in ref])[sep], atol=1e-6)
    check_consistent(d, pa, pb, n)
    np.testing.assert_allclose(point_to_segment(pa, a0, a1), ra, atol=TOL_GEOM)
    np.testing.assert_allclose(np.linalg.norm(pb - c, axis=1), rs, atol=TOL_GEOM)
    # the alias is capsule_capsule with a zero-length B
    d2 = g.capsule_capsule(a0, a1, ra, c, c, rs)[0]
    np.testing.assert_array_equal(d, d2)


@pytest.mark.parametrize("deep", [False, True], ids=["mixed", "core-in-box"])
def test_capsule_box_random_vs_coal(deep: bool) -> None:
    rng = np.random.default_rng(3 + deep)
    c, R, h = random_boxes(rng, N_RANDOM)
    if deep:  # core segments starting inside the box: mostly penetration of the core itself
        a0 = c + rng.uniform(-0.4, 0.4, (N_RANDOM, 3))
        a1 = a0 + rng.normal(scale=0.5, size=(N_RANDOM, 3))
        ra = rng.uniform(0.0, 0.3, N_RANDOM)
    else:
        a0, a1, ra = random_capsules(rng, N_RANDOM, spread=1.5)
    d, pa, pb, n = g.capsule_box(a0, a1, ra, c, R, h, return_normal=True)
    ref = [coal_cb(a0[i], a1[i], ra[i], c[i], R[i], h[i]) for i in range(N_RANDOM)]
    dref = np.array([r[0] for r in ref])
    sep = d > 0.0
    if deep:
        assert (d < -ra).sum() > 500  # the core penetrates: SAT branch
    else:
        assert 200 < sep.sum() < N_RANDOM - 50
    np.testing.assert_allclose(d[sep], dref[sep], atol=TOL_SEP)
    np.testing.assert_allclose(d[~sep], dref[~sep], atol=TOL_PEN)
    np.testing.assert_allclose(pa[sep], np.array([r[1] for r in ref])[sep], atol=1e-6)
    np.testing.assert_allclose(pb[sep], np.array([r[2] for r in ref])[sep], atol=1e-6)
    # penetration normal (the minimal separating direction) agrees with coal's where unique
    nref = np.array([r[3] for r in ref])
    agree = np.linalg.norm(n - nref, axis=1) < 1e-6
    assert agree[~sep].mean() > 0.97
    check_consistent(d, pa, pb, n)
    np.testing.assert_allclose(point_to_segment(pa, a0, a1), ra, atol=TOL_GEOM)
    np.testing.assert_allclose(box_surface_residual(pb, c, R, h), 0.0, atol=TOL_GEOM)


# --------------------------------------------------------------------------------------
# degenerate cases
# --------------------------------------------------------------------------------------

X = np.array([1.0, 0.0, 0.0])
Y = np.array([0.0, 1.0, 0.0])
Z = np.array([0.0, 0.0, 1.0])
O = np.zeros(3)


@pytest.mark.parametrize(
    ("offset", "direction_b", "expected"),
    [
        (0.3 * Y + 0.5 * X, X, 0.3 - 0.2),  # parallel, overlapping in x
        (0.3 * Y + 1.5 * X, -X, 0.3 - 0.2),  # anti-parallel, overlapping in x
        (1.5 * X, X, 0.5 - 0.2),  # collinear, separated
        (1.0 * X + 0.3 * Z, X, 0.3 - 0.2),  # parallel, touching ends in x
        (0.2 * X, X, -0.2),  # collinear, overlapping cores
        (0.05 * Y + 0.2 * X, X, 0.05 - 0.2),  # parallel, penetrating
        (0.3 * Y, X * (1.0 + 1e-9) + 1e-9 * Y, 0.3 - 0.2),  # nearly parallel
    ],
)
def test_parallel_segments(offset: np.ndarray, direction_b: np.ndarray, expected: float) -> None:
    a0, a1 = O, X
    b0, b1 = O + offset, offset + direction_b
    d, pa, pb, n = g.capsule_capsule(a0, a1, 0.1, b0, b1, 0.1, return_normal=True)
    assert d == pytest.approx(expected, abs=1e-9)
    assert d == pytest.approx(coal_cc(a0, a1, 0.1, b0, b1, 0.1)[0], abs=1e-6)
    check_consistent(d, pa, pb, n)
    assert point_to_segment(pa[None], a0[None], a1[None])[0] == pytest.approx(0.1, abs=1e-9)
    assert point_to_segment(pb[None], b0[None], b1[None])[0] == pytest.approx(0.1, abs=1e-9)


def test_zero_length_capsules() -> None:
    # sphere - sphere
    d, pa, pb, n = g.capsule_capsule(O, O, 0.1, Z, Z, 0.2, return_normal=True)
    assert d == pytest.approx(0.7)
    np.testing.assert_allclose(n, -Z)
    np.testing.assert_allclose(pa, -0.1 * -Z)
    np.testing.assert_allclose(pb, Z + 0.2 * -Z)
    # zero-length vs capsule, vs coal, both argument orders
    rng = np.random.default_rng(5)
    for _ in range(200):
        p = rng.uniform(-1, 1, 3)
        b0, b1 = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
        r1, r2 = rng.uniform(0, 0.4, 2)
        for args in ((p, p, r1, b0, b1, r2), (b0, b1, r2, p, p, r1)):
            d, pa, pb, n = g.capsule_capsule(*args, return_normal=True)
            assert d == pytest.approx(coal_cc(*args)[0], abs=1e-6)
            check_consistent(d, pa, pb, n)
    # coincident points: any unit normal, depth = ra + rb
    d, pa, pb, n = g.capsule_capsule(O, O, 0.1, O, O, 0.2, return_normal=True)
    assert d == pytest.approx(-0.3)
    check_consistent(d, pa, pb, n)
    # zero-radius, zero-length: point-point distance
    assert g.capsule_capsule(O, O, 0.0, X, X, 0.0)[0] == pytest.approx(1.0)


def test_intersecting_cores_normal_is_perpendicular() -> None:
    # crossing at the origin: depth ra + rb, normal along +-Z (perpendicular to both)
    d, pa, pb, n = g.capsule_capsule(-X, X, 0.1, -Y, Y, 0.05, return_normal=True)
    assert d == pytest.approx(-0.15)
    assert abs(n[2]) == pytest.approx(1.0)
    check_consistent(d, pa, pb, n)
    # skew crossing: n along u_A x u_B, deterministic sign (largest component positive)
    uA, uB = 2 * X - 0.4 * Z, 2 * Y + 2 * Z
    d, pa, pb, n = g.capsule_capsule(
        -X + 0.2 * Z, X - 0.2 * Z, 0.1, -Y - Z, Y + Z, 0.1, return_normal=True
    )
    assert d == pytest.approx(-0.2)
    cr = np.cross(uA, uB) / np.linalg.norm(np.cross(uA, uB))
    assert abs(np.dot(n, cr)) == pytest.approx(1.0)
    assert n[np.argmax(np.abs(n))] > 0.0
    check_consistent(d, pa, pb, n)
    # collinear overlapping cores: perpendicular to the common line
    d, pa, pb, n = g.capsule_capsule(O, X, 0.1, 0.5 * X, 2 * X, 0.1, return_normal=True)
    assert d == pytest.approx(-0.2)
    assert n[0] == pytest.approx(0.0, abs=1e-12)
    check_consistent(d, pa, pb, n)


def test_box_analytic_cases() -> None:
    c, R, h = O, np.eye(3), np.array([1.0, 1.0, 1.0])
    # segment completely inside: depth = smallest face distance + r
    d, pa, pb, n = g.capsule_box(
        np.array([0.5, 0.0, 0.0]), np.array([0.5, 0.2, 0.1]), 0.1, c, R, h, return_normal=True
    )
    assert d == pytest.approx(-(0.5 + 0.1))
    np.testing.assert_allclose(n, X)
    np.testing.assert_allclose(pb, [1.0, 0.1, 0.05])  # midpoint of the tie along the face
    check_consistent(d, pa, pb, n)
    # sphere centre inside a box
    d, pa, pb, n = g.capsule_box(
        np.array([0.0, 0.0, -0.7]), np.array([0.0, 0.0, -0.7]), 0.2, c, R, h, return_normal=True
    )
    assert d == pytest.approx(-0.5)
    np.testing.assert_allclose(n, -Z)
    # segment through the box along z: pushed sideways by 1 + r
    d, pa, pb, n = g.capsule_box(-3 * Z, 3 * Z, 0.1, c, R, h, return_normal=True)
    assert d == pytest.approx(-1.1)
    assert abs(n[2]) < 1e-12
    check_consistent(d, pa, pb, n)
    # chord cutting the (x=1, z=1) edge: the edge axis (1, 0, 1)/sqrt2 gives the depth
    a0, a1 = np.array([2.0, 0.0, -0.2]), np.array([-0.2, 0.0, 2.0])
    d, pa, pb, n = g.capsule_box(a0, a1, 0.05, c, R, h, return_normal=True)
    assert d == pytest.approx(-(0.2 / np.sqrt(2.0) + 0.05))
    np.testing.assert_allclose(n, np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0), atol=1e-12)
    np.testing.assert_allclose(pb, [1.0, 0.0, 1.0], atol=1e-12)
    assert d == pytest.approx(coal_cb(a0, a1, 0.05, c, R, h)[0], abs=TOL_PEN)
    check_consistent(d, pa, pb, n)
    # separated, closest to a face, an edge and a corner
    for p, dist in (
        (2.0 * X, 1.0),
        (2.0 * X + 2.0 * Y, np.sqrt(2.0)),
        (2.0 * (X + Y + Z), np.sqrt(3.0)),
    ):
        assert g.capsule_box(p, p + Z * 0.0, 0.25, c, R, h)[0] == pytest.approx(dist - 0.25)
    # core just touching a face: d = -r, normal = the face normal
    d, pa, pb, n = g.capsule_box(
        np.array([1.0, -0.5, 0.0]), np.array([1.0, 0.5, 0.0]), 0.1, c, R, h, return_normal=True
    )
    assert d == pytest.approx(-0.1)
    np.testing.assert_allclose(n, X, atol=1e-12)


def test_rotated_box_vs_coal_degenerate_segments() -> None:
    """Zero-length and axis-parallel segments in rotated boxes (ties in the SAT)."""
    rng = np.random.default_rng(6)
    c, R, h = random_boxes(rng, 300)
    a0 = c + rng.uniform(-0.5, 0.5, (300, 3))
    a1 = a0.copy()
    a1[100:200] += R[100:200, :, 0] * rng.uniform(-1.0, 1.0, (100, 1))  # parallel to a box axis
    a1[200:] += np.cross(R[200:, :, 0], R[200:, :, 1]) * 0.7  # parallel to a face (along axis 2)
    ra = rng.uniform(0.0, 0.2, 300)
    d, pa, pb, n = g.capsule_box(a0, a1, ra, c, R, h, return_normal=True)
    dref = np.array([coal_cb(a0[i], a1[i], ra[i], c[i], R[i], h[i])[0] for i in range(300)])
    np.testing.assert_allclose(d, dref, atol=TOL_PEN)
    check_consistent(d, pa, pb, n)
    np.testing.assert_allclose(box_surface_residual(pb, c, R, h), 0.0, atol=TOL_GEOM)
    np.testing.assert_allclose(point_to_segment(pa, a0, a1), ra, atol=TOL_GEOM)


def test_broadcasting_all_pairs_shapes() -> None:
    rng = np.random.default_rng(7)
    A = rng.uniform(-1, 1, (4, 2, 3))
    B = rng.uniform(-1, 1, (5, 2, 3))
    d, pa, pb = g.capsule_capsule(
        A[:, None, 0], A[:, None, 1], 0.1, B[None, :, 0], B[None, :, 1], 0.05
    )
    assert d.shape == (4, 5) and pa.shape == (4, 5, 3) and pb.shape == (4, 5, 3)
    assert d[2, 3] == pytest.approx(
        g.capsule_capsule(A[2, 0], A[2, 1], 0.1, B[3, 0], B[3, 1], 0.05)[0]
    )
    d = g.capsule_box(A[:, 0], A[:, 1], 0.1, O, np.eye(3), np.ones(3) * 0.2)[0]
    assert d.shape == (4,)
    with pytest.raises(ValueError):
        g.capsule_capsule(np.zeros((3, 2)), np.zeros((3, 2)), 0.1, O, O, 0.1)
    # no pairs at all
    z = np.zeros((0, 3))
    assert g.capsule_capsule(z, z, np.zeros(0), z, z, np.zeros(0))[0].shape == (0,)
    assert g.capsule_box(z, z, np.zeros(0), z, np.zeros((0, 3, 3)), z)[1].shape == (0, 3)


# --------------------------------------------------------------------------------------
# numba kernels == numpy
# --------------------------------------------------------------------------------------


def _scene(rng: np.random.Generator):  # type: ignore[no-untyped-def]
    A = rng.uniform(-0.6, 0.6, (12, 2, 3))
    A[0, 1] = A[0, 0]  # a zero-length capsule
    A[1, 1] = A[1, 0] + X * 0.3  # axis-parallel
    B = rng.uniform(-0.6, 0.6, (12, 2, 3))
    B[0] = A[1] + 0.1 * Y  # parallel to A[1]
    B[1] = A[1] + 0.1 * X  # collinear, overlapping
    ra = rng.uniform(0.02, 0.1, 12)
    rb = rng.uniform(0.02, 0.1, 12)
    specs = [
        {"name": "table", "type": "box", "center": [0, 0, -0.05], "size": [2, 2, 0.1]},
        {
            "name": "wheel",
            "type": "capsule",
            "p0": [0.3, 0, 0.2],
            "p1": [0.3, 0, 0.3],
            "radius": 0.1,
        },
        {
            "name": "feeder",
            "type": "box",
            "center": [0.4, 0.3, 0.2],
            "size": [0.2, 0.3, 0.4],
            "rpy_deg": [10, 20, 30],
        },
        {"name": "ball", "type": "sphere", "center": [-0.3, 0.2, 0.3], "radius": 0.05},
        {"name": "post", "type": "box", "xyz": [0.0, 0.0, 0.3], "half_extents": [0.3, 0.3, 0.3]},
    ]
    return A, ra, B, rb, g.StaticObstacles.from_specs(specs)


def test_numba_kernels_match_numpy() -> None:
    rng = np.random.default_rng(8)
    for _ in range(20):
        A, ra, B, rb, obs = _scene(rng)
        d = np.empty((12, 12))
        pa = np.empty((12, 12, 3))
        pb = np.empty((12, 12, 3))
        n = np.empty((12, 12, 3))
        g.all_pairs_capsule_capsule(A, ra, B, rb, d, pa, pb, n)
        dn, pan, pbn, nn = g.capsule_capsule(
            A[:, None, 0],
            A[:, None, 1],
            ra[:, None],
            B[None, :, 0],
            B[None, :, 1],
            rb[None, :],
            return_normal=True,
        )
        np.testing.assert_allclose(d, dn, atol=1e-12)
        np.testing.assert_allclose(pa, pan, atol=1e-12)
        np.testing.assert_allclose(pb, pbn, atol=1e-12)
        np.testing.assert_allclose(n, nn, atol=1e-12)
        d2 = np.empty((12, 12))
        g.all_pairs_capsule_capsule(A, ra, B, rb, d2, pa, pb)  # without normals
        np.testing.assert_array_equal(d2, d)

        m = obs.n
        ds = np.empty((12, m))
        pas = np.empty((12, m, 3))
        pbs = np.empty((12, m, 3))
        ns = np.empty((12, m, 3))
        g.all_pairs_capsule_static(A, ra, obs, ds, pas, pbs, ns)
        k = obs.n_capsules
        dc, pac, pbc, nc = g.capsule_capsule(
            A[:, None, 0], A[:, None, 1], ra[:, None],
            obs.capsule_a[None], obs.capsule_b[None], obs.capsule_r[None], return_normal=True,
        )  # fmt: skip
        db, pab, pbb, nb = g.capsule_box(
            A[:, None, 0], A[:, None, 1], ra[:, None],
            obs.box_center[None], obs.box_rot[None], obs.box_half[None], return_normal=True,
        )  # fmt: skip
        np.testing.assert_allclose(ds, np.concatenate([dc, db], axis=1), atol=1e-12)
        np.testing.assert_allclose(pas, np.concatenate([pac, pab], axis=1), atol=1e-12)
        np.testing.assert_allclose(pbs, np.concatenate([pbc, pbb], axis=1), atol=1e-12)
        np.testing.assert_allclose(ns, np.concatenate([nc, nb], axis=1), atol=1e-12)
        assert ds[:, k:].min() < 0.0  # the table and post are penetrated by some capsules
        check_consistent(ds, pas, pbs, ns)


def test_kernels_vs_coal_and_shape_errors() -> None:
    rng = np.random.default_rng(9)
    A, ra, B, rb, obs = _scene(rng)
    m = obs.n
    ds, pas, pbs = np.empty((12, m)), np.empty((12, m, 3)), np.empty((12, m, 3))
    g.all_pairs_capsule_static(A, ra, obs, ds, pas, pbs)
    for i in range(12):
        for j in range(obs.n_boxes):
            ref = coal_cb(
                A[i, 0], A[i, 1], ra[i], obs.box_center[j], obs.box_rot[j], obs.box_half[j]
            )[0]
            assert ds[i, obs.n_capsules + j] == pytest.approx(ref, abs=TOL_PEN)
    with pytest.raises(ValueError):
        g.all_pairs_capsule_static(A, ra, obs, np.empty((12, m + 1)), pas, pbs)
    with pytest.raises(ValueError):
        g.all_pairs_capsule_capsule(A, ra, B, rb, np.empty((12, 12)), pas, pbs)
    with pytest.raises(ValueError):
        d, p = np.empty((12, 12)), np.empty((12, 12, 3))
        g.all_pairs_capsule_capsule(A, ra, B, rb, d, p, p.copy(), np.empty((12, 11, 3)))
    # empty obstacles: nothing to do, no error
    g.all_pairs_capsule_static(
        A,
        ra,
        g.StaticObstacles.empty(),
        np.empty((12, 0)),
        np.empty((12, 0, 3)),
        np.empty((12, 0, 3)),
    )


def test_kernels_are_compiled_after_warmup() -> None:
    for k in (g.all_pairs_capsule_capsule_kernel, g.all_pairs_capsule_static_kernel):
        assert len(k.signatures) >= 1


# --------------------------------------------------------------------------------------
# StaticObstacles and min_distance
# --------------------------------------------------------------------------------------


def test_static_obstacles_from_specs_and_errors() -> None:
    obs = _scene(np.random.default_rng(0))[4]
    assert obs.names == ("wheel", "ball", "table", "feeder", "post")  # capsules first, then boxes
    assert obs.n_capsules == 2 and obs.n_boxes == 3 and obs.n == 5
    np.testing.assert_array_equal(obs.capsule_a[1], obs.capsule_b[1])  # sphere
    np.testing.assert_allclose(obs.box_half[0], [1.0, 1.0, 0.05])
    R = obs.box_rot[1]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(
        R, Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix(), atol=1e-12
    )
    assert not obs.box_center.flags.writeable
    empty = g.StaticObstacles.empty()
    assert empty.n == 0 and empty.names == ()
    bad = [
        [{"type": "box", "center": [0, 0, 0], "size": [1, 1, 1]}],  # no name
        [{"name": "x", "type": "cone"}],
        [{"name": "x", "type": "sphere", "center": [0, 0], "radius": 0.1}],
        [{"name": "x", "type": "sphere", "center": [0, 0, 0], "radius": -1}],
        [{"name": "x", "type": "box", "center": [0, 0, 0]}],
        [
            {
                "name": "x",
                "type": "box",
                "center": [0, 0, 0],
                "size": [1, 1, 1],
                "rotation": np.ones((3, 3)),
            }
        ],
        [{"name": "x", "type": "capsule", "p0": [0, 0, 0], "p1": ["a", 0, 0], "radius": 0.1}],
    ]
    for specs in bad:
        with pytest.raises(ConfigError):
            g.StaticObstacles.from_specs(specs, where="cell.toml: statics")
    with pytest.raises(ValueError):
        g.StaticObstacles(
            np.zeros((1, 3)),
            np.zeros((1, 3)),
            np.ones(1),
            np.zeros((0, 3)),
            np.zeros((0, 3, 3)),
            np.zeros((0, 3)),
            (),
        )


def test_min_distance() -> None:
    A, ra, B, rb, obs = _scene(np.random.default_rng(10))
    d = np.empty((12, 12))
    p = np.empty((12, 12, 3))
    g.all_pairs_capsule_capsule(A, ra, B, rb, d, p, p.copy())
    ds, ps = np.empty((12, obs.n)), np.empty((12, obs.n, 3))
    g.all_pairs_capsule_static(A, ra, obs, ds, ps, ps.copy())
    assert g.min_distance(A, ra, B, rb) == pytest.approx(d.min())
    assert g.min_distance(A, ra, obstacles=obs) == pytest.approx(ds.min())
    assert g.min_distance(A, ra, B, rb, obs) == pytest.approx(min(d.min(), ds.min()))
    assert g.min_distance(A, ra) == np.inf


# --------------------------------------------------------------------------------------
# properties
# --------------------------------------------------------------------------------------

coord = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)
point = st.tuples(coord, coord, coord).map(np.array)
radius = st.floats(0.0, 0.5)
half = st.floats(0.01, 1.0)
capsule = st.tuples(point, point, radius)
box = st.tuples(
    point,
    st.tuples(st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi)).map(
        lambda a: g.rpy_to_matrix(*a)
    ),
    st.tuples(half, half, half).map(np.array),
)
PROP = settings(max_examples=100, deadline=None, database=None, derandomize=True)


@PROP
@given(capsule, capsule)
def test_property_symmetry(A, B) -> None:  # type: ignore[no-untyped-def]
    d1, pa1, pb1, n1 = g.capsule_capsule(*A, *B, return_normal=True)
    d2, pa2, pb2, n2 = g.capsule_capsule(*B, *A, return_normal=True)
    assert d1 == pytest.approx(d2, abs=1e-12)
    if d1 - A[2] - B[2] > 1e-9 or d1 > 1e-9:  # separated cores: unique witness (up to ties)
        assert np.linalg.norm(pa1 - pb1) == pytest.approx(np.linalg.norm(pa2 - pb2), abs=1e-12)
    check_consistent(d1, pa1, pb1, n1)
    check_consistent(d2, pa2, pb2, n2)
    # reversing a segment's direction does not change the distance
    assert g.capsule_capsule(A[1], A[0], A[2], *B)[0] == pytest.approx(d1, abs=1e-12)


@PROP
@given(capsule, capsule, box, point)
def test_property_translation_invariance(A, B, Bx, t) -> None:  # type: ignore[no-untyped-def]
    d1, pa1, pb1 = g.capsule_capsule(*A, *B)
    d2, pa2, pb2 = g.capsule_capsule(A[0] + t, A[1] + t, A[2], B[0] + t, B[1] + t, B[2])
    assert d2 == pytest.approx(d1, abs=1e-9)
    np.testing.assert_allclose(np.linalg.norm(pa2 - pb2), np.linalg.norm(pa1 - pb1), atol=1e-9)
    c, R, h = Bx
    e1, qa1, qb1, m1 = g.capsule_box(*A, c, R, h, return_normal=True)
    e2, qa2, qb2, m2 = g.capsule_box(A[0] + t, A[1] + t, A[2], c + t, R, h, return_normal=True)
    assert e2 == pytest.approx(e1, abs=1e-9)
    check_consistent(e1, qa1, qb1, m1)
    assert box_surface_residual(qb1[None], c[None], R[None], h[None])[0] == pytest.approx(
        0.0, abs=1e-9
    )


@PROP
@given(capsule, capsule, st.floats(0.0, 1.0))
def test_property_separated_is_nonnegative(A, B, gap) -> None:  # type: ignore[no-untyped-def]
    # shift B so that its capsule lies in x >= max_x(A) + gap: separated by at least gap
    a0, a1, ra = A
    b0, b1, rb = B
    shift = (max(a0[0], a1[0]) + ra + gap) - (min(b0[0], b1[0]) - rb)
    b0 = b0 + shift * X
    b1 = b1 + shift * X
    d, pa, pb, n = g.capsule_capsule(a0, a1, ra, b0, b1, rb, return_normal=True)
    assert d >= gap - 1e-9
    if gap > 1e-9:
        assert n[0] <= 1e-9  # from B (on the right) to A
    # and a box placed beyond that plane
    c = np.array([max(a0[0], a1[0]) + ra + gap + 0.5, 0.0, 0.0])
    e = g.capsule_box(
        a0, a1, ra, c, g.rpy_to_matrix(0.3, 0.2, 0.1), np.full(3, 0.5) / np.sqrt(3.0)
    )[0]
    assert e >= gap - 1e-9


@PROP
@given(capsule, box)
def test_property_box_vs_point_sampling(A, Bx) -> None:  # type: ignore[no-untyped-def]
    """The separated distance is the minimum over the segment of the point-box distance."""
    c, R, h = Bx
    a0, a1, ra = A
    d = g.capsule_box(a0, a1, ra, c, R, h)[0]
    ts = np.linspace(0.0, 1.0, 201)
    pts = a0[None] + ts[:, None] * (a1 - a0)[None]
    x = (pts - c) @ R
    dist = np.linalg.norm(x - np.clip(x, -h, h), axis=1)
    step = (
        np.linalg.norm(a1 - a0) / 400.0
    )  # the point-box distance is 1-Lipschitz along the segment
    assert d + ra <= dist.min() + 1e-12
    if d + ra >= 0.0:
        assert d + ra >= dist.min() - step - 1e-12
    else:  # the core penetrates the box: some sample lies within one step of it
        assert dist.min() <= step + 1e-12
