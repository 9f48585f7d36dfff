"""Voxel grid, conservative capsule rasterization, occupancy and swept volumes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from multiflex_core.errors import MultiflexError
from multiflex_core.voxels import (
    BatchFK,
    OccupancyIndex,
    Rasterizer,
    Sweeper,
    VoxelGrid,
    capsule_levers,
    occupancy,
    path_samples,
    rasterize_capsules,
    segment_sample_count,
    swept_volume,
)

REPO = Path(__file__).resolve().parents[2]
CELL = REPO / "deploy" / "cells" / "deburr.toml"


def _grid() -> VoxelGrid:
    return VoxelGrid(
        origin=np.array([-1.0, -0.8, -0.05]), shape=np.array([50, 40, 30]), resolution=0.04
    )


def _points_in_capsule(rng: np.random.Generator, a, b, r, n):
    t = rng.random((n, 1))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rad = r * rng.random((n, 1)) ** (1.0 / 3.0)
    pts = a + t * (b - a) + d * rad
    # include surface points too
    pts[: n // 4] = (a + t * (b - a) + d * r)[: n // 4]
    return pts


def _seg_dist(p, a, b):
    ab = b - a
    L2 = float(ab @ ab)
    t = np.zeros(len(p)) if L2 == 0.0 else np.clip(((p - a) @ ab) / L2, 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


@pytest.fixture(scope="module")
def cell():
    from multiflex_core.cell import load_cell

    return load_cell(CELL)


@pytest.fixture(scope="module")
def robot(cell):
    return cell.build_robot("r1")


# --------------------------------------------------------------------------- grid


def test_grid_index_centers_round_trip():
    g = _grid()
    assert g.n_voxels == 50 * 40 * 30
    flat = np.array([0, 1, 29, 30, 1234, g.n_voxels - 1])
    c = g.centers(flat)
    assert np.array_equal(g.index(c), flat)
    assert np.array_equal(g.unravel(flat)[:, 2], flat % 30)
    # outside and non-finite points → -1
    out = g.index(np.array([[-5.0, 0, 0], [0.0, 0.0, 100.0], [np.nan, 0, 0], g.upper + 1e-6]))
    assert np.all(out == -1)
    m = g.mask([3, 5, 5])
    assert m.dtype == np.bool_ and m.sum() == 2


def test_grid_validation_and_equality():
    with pytest.raises(MultiflexError):
        VoxelGrid(origin=np.zeros(3), shape=np.array([0, 1, 1]), resolution=0.1)
    with pytest.raises(MultiflexError):
        VoxelGrid(origin=np.zeros(3), shape=np.array([2, 2, 2]), resolution=-1.0)
    a = _grid()
    b = VoxelGrid(origin=[-1.0, -0.8, -0.05], shape=(50, 40, 30), resolution=0.04)
    assert a == b and hash(a) == hash(b)
    assert a != VoxelGrid(origin=[-1.0, -0.8, -0.05], shape=(50, 40, 30), resolution=0.05)


def test_cell_grid_is_a_voxel_grid(cell):
    g = cell.grid()
    assert isinstance(g, VoxelGrid) and g.n_voxels > 0


# --------------------------------------------------------------------------- rasterization


def _check_capsule(g: VoxelGrid, a, b, r, rng) -> None:
    vox = rasterize_capsules(g, np.array([[a, b]]), np.array([r]))
    assert vox.dtype == np.int64
    assert np.all(np.diff(vox) > 0)  # sorted unique
    pts = _points_in_capsule(rng, a, b, r, 4000)
    idx = g.index(pts)
    idx = idx[idx >= 0]
    assert np.all(np.isin(idx, vox)), "a point inside the capsule fell in a free voxel"
    # not absurdly loose: every voxel centre within r + h (1/sqrt2 + 1/2) of the segment
    if vox.size:
        d = _seg_dist(g.centers(vox), a, b)
        assert np.all(d <= r + g.resolution * (2**-0.5 + 0.5) + 1e-9)


def test_points_inside_capsules_are_in_occupied_voxels():
    g = _grid()
    rng = np.random.default_rng(0)
    for trial in range(150):
        a = rng.uniform([-0.8, -0.6, 0.0], [0.8, 0.6, 1.0])
        kind = trial % 6
        if kind == 0:
            b = a.copy()  # sphere
        elif kind == 1:
            b = a + [0.0, 0.0, rng.uniform(0.05, 0.4)]  # vertical
        elif kind == 2:
            b = a + [rng.uniform(0.05, 0.4), 0.0, 0.0]  # along x
        elif kind == 3:
            b = a + [0.0, rng.uniform(0.05, 0.4), 0.0]  # along y
        else:
            b = a + rng.normal(size=3) * 0.2
        r = rng.uniform(0.0, 0.12)
        _check_capsule(g, a, b, r, rng)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-0.7, 0.7), min_size=6, max_size=6),
    st.floats(0.0, 0.1),
    st.integers(0, 2**31 - 1),
)
def test_rasterization_is_conservative_property(coords, r, seed):
    g = _grid()
    a = np.array(coords[:3]) + [0.0, 0.0, 0.5]
    b = np.array(coords[3:]) * 0.5 + a
    _check_capsule(g, a, b, r, np.random.default_rng(seed))


def test_capsules_outside_grid_are_clipped():
    g = _grid()
    far = np.array([[[10.0, 10.0, 10.0], [11.0, 10.0, 10.0]]])
    assert rasterize_capsules(g, far, [0.1]).size == 0
    # a capsule crossing the boundary: only in-grid voxels, all valid ids
    cross = np.array([[[-1.2, 0.0, 0.3], [-0.8, 0.0, 0.3]]])
    v = rasterize_capsules(g, cross, [0.05])
    assert v.size > 0 and v.min() >= 0 and v.max() < g.n_voxels
    assert np.all(g.centers(v)[:, 0] < -0.7)


def test_rasterizer_rejects_bad_input():
    g = _grid()
    with pytest.raises(MultiflexError):
        rasterize_capsules(g, np.zeros((3, 3)), [0.1])
    with pytest.raises(MultiflexError):
        rasterize_capsules(g, np.full((1, 2, 3), np.nan), [0.1])
    with pytest.raises(MultiflexError):
        rasterize_capsules(g, np.zeros((1, 2, 3)), [-0.1])


def test_hits_and_exclude_agree_with_sets():
    g = _grid()
    ras = Rasterizer(g, initial_capacity=16)  # forces the output buffer to grow
    rng = np.random.default_rng(3)
    for _ in range(40):
        caps = rng.uniform(-0.6, 0.6, (4, 2, 3)) + [0.0, 0.0, 0.6]
        radii = rng.uniform(0.01, 0.08, 4)
        vox = ras.capsules(caps, radii)
        occ = rng.choice(g.n_voxels, 300, replace=False)
        mask = g.mask(occ)
        assert ras.hits(caps, radii, mask) == bool(np.intersect1d(vox, occ).size)
        assert ras.hits(caps, radii, OccupancyIndex(g, mask)) == bool(np.intersect1d(vox, occ).size)
        # a single occupied voxel of the set is found, one just outside is not
        one = g.mask(vox[len(vox) // 2 : len(vox) // 2 + 1])
        assert ras.hits(caps, radii, one) and ras.hits(caps, radii, OccupancyIndex(g, one))
        free = np.setdiff1d(np.arange(g.n_voxels), vox)
        none = g.mask(free[:2000])
        assert not ras.hits(caps, radii, OccupancyIndex(g, none))
        assert not ras.hits(caps, radii, none)
        excl = vox[::3]
        assert np.array_equal(ras.capsules(caps, radii, exclude=excl), np.setdiff1d(vox, excl))
        assert np.array_equal(ras.capsules(caps, radii, inflate=0.0), vox)
    assert not ras.hits(caps, radii, np.zeros(g.n_voxels, dtype=bool))


# --------------------------------------------------------------------------- robot


def test_batch_fk_matches_robot(robot):
    fk = BatchFK(robot)
    assert fk.fast
    rng = np.random.default_rng(1)
    Q = robot.q_min + rng.random((50, 6)) * (robot.q_max - robot.q_min)
    ref = np.stack([robot.capsules(q) for q in Q])
    assert np.allclose(fk(Q), ref, atol=1e-12)


def test_capsule_levers_bound_the_motion(robot):
    L = capsule_levers(robot)
    glob = robot.max_point_speed_bound()
    assert L.shape == (robot.n_capsules, 6)
    assert np.all(L <= glob + 1e-12) and np.all(L >= 0.0)
    fk = BatchFK(robot)
    rng = np.random.default_rng(2)
    for _ in range(30):
        qa = robot.q_min + rng.random(6) * (robot.q_max - robot.q_min)
        qb = np.clip(qa + rng.normal(size=6) * 0.6, robot.q_min, robot.q_max)
        t = np.linspace(0.0, 1.0, 400)
        caps = fk(qa + t[:, None] * (qb - qa))  # (S, n, 2, 3)
        s = rng.random((caps.shape[1], 5))  # random core points of every capsule
        pts = caps[:, :, 0, None, :] + s[None, :, :, None] * (
            caps[:, :, 1, None, :] - caps[:, :, 0, None, :]
        )
        moved = np.linalg.norm(pts - pts[0], axis=-1).max(axis=(0, 2))  # (n,)
        bound = L @ np.abs(qb - qa)
        assert np.all(moved <= bound + 1e-9)


def test_occupancy_covers_active_capsules_only(robot):
    grid = VoxelGrid(origin=[-1.1, -0.95, -0.02], shape=(55, 48, 33), resolution=0.04)
    rng = np.random.default_rng(4)
    q = robot.q_min + rng.random(6) * (robot.q_max - robot.q_min)
    vox = occupancy(grid, robot, q)
    caps = robot.capsules(q)
    for c in np.flatnonzero(robot.capsule_active):
        pts = _points_in_capsule(rng, caps[c, 0], caps[c, 1], robot.capsule_radius[c], 500)
        idx = grid.index(pts)
        assert np.all(np.isin(idx[idx >= 0], vox))
    moving = occupancy(grid, robot, q, moving_only=True)
    assert np.all(np.isin(moving, vox)) and moving.size < vox.size
    # the held-part slot only counts while holding
    h = robot.held_capsule_index
    assert not robot.capsule_active[h]
    try:
        robot.set_holding(True, 0.05)
        held = occupancy(grid, robot, q)
        assert np.all(np.isin(vox, held))
        pts = _points_in_capsule(rng, caps[h, 0], caps[h, 1], 0.05, 300)
        idx = grid.index(pts)
        assert np.all(np.isin(idx[idx >= 0], held))
    finally:
        robot.set_holding(False)


def test_path_samples_spacing(robot):
    lever = robot.max_point_speed_bound()
    path = np.array([robot.q_min * 0.3, robot.q_max * 0.2, robot.q_min * 0.1])
    Q = path_samples(path, lever, 0.03)
    assert np.allclose(Q[0], path[0]) and np.allclose(Q[-1], path[-1])
    steps = np.abs(np.diff(Q, axis=0)) @ lever
    assert np.all(steps <= 0.03 + 1e-12)
    assert segment_sample_count(path[0], path[0], lever, 0.03) == 1


def test_swept_path_has_no_holes(robot):
    """Random points in the capsules at random intermediate configurations are all covered."""
    grid = VoxelGrid(origin=[-1.1, -0.95, -0.02], shape=(55, 48, 33), resolution=0.04)
    sw = Sweeper(grid, robot)
    rng = np.random.default_rng(5)
    sel = np.flatnonzero(robot.capsule_active)
    for _ in range(6):
        q0 = robot.q_min + rng.random(6) * (robot.q_max - robot.q_min)
        path = np.clip(
            q0 + np.cumsum(rng.normal(size=(3, 6)) * 0.5, axis=0), robot.q_min, robot.q_max
        )
        vox = sw.swept(path)
        assert np.array_equal(vox, swept_volume(grid, robot, path))
        # dense, continuous-parameter samples along every segment
        seg = rng.integers(0, path.shape[0] - 1, 300)
        t = rng.random(300)
        Q = path[seg] + t[:, None] * (path[seg + 1] - path[seg])
        caps = np.stack([robot.capsules(q) for q in Q])
        for c in sel:
            pts = np.concatenate(
                [
                    _points_in_capsule(
                        rng, caps[k, c, 0], caps[k, c, 1], robot.capsule_radius[c], 8
                    )
                    for k in range(0, 300, 3)
                ]
            )
            idx = grid.index(pts)
            assert np.all(np.isin(idx[idx >= 0], vox)), "hole in the swept volume"
        # every waypoint's occupancy is inside the swept volume
        for q in path:
            assert np.all(np.isin(occupancy(grid, robot, q), vox))


def test_swept_single_pose_equals_occupancy_and_inflate_grows(robot):
    grid = VoxelGrid(origin=[-1.1, -0.95, -0.02], shape=(55, 48, 33), resolution=0.04)
    q = 0.5 * (robot.q_min + robot.q_max)
    sw = Sweeper(grid, robot)
    assert np.array_equal(sw.swept(q[None]), occupancy(grid, robot, q))
    big = sw.swept(q[None], inflate=0.05)
    assert (
        np.all(np.isin(occupancy(grid, robot, q), big))
        and big.size > occupancy(grid, robot, q).size
    )
    with pytest.raises(MultiflexError):
        sw.swept(np.zeros((2, 5)))
