"""Dynamic roadmap: offline build, voxel-graph map, invalidation, A* queries, cache."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from multiflex_core.errors import ConfigError
from multiflex_core.geometry import all_pairs_capsule_static, min_distance
from multiflex_core.roadmap import (
    PlanStatus,
    Roadmap,
    RoadmapCacheError,
    RoadmapConfig,
    fixed_capsules_of,
    merge_obstacles,
)
from multiflex_core.voxels import (
    BatchFK,
    Rasterizer,
    Sweeper,
    VoxelGrid,
    capsule_levers,
    path_samples,
)

REPO = Path(__file__).resolve().parents[2]
CELL = REPO / "deploy" / "cells" / "deburr.toml"
N_MAIN = 500


@pytest.fixture(scope="module")
def cell():
    from multiflex_core.cell import load_cell

    return load_cell(CELL)


@pytest.fixture(scope="module")
def robots(cell):
    return cell.build_robots()


@pytest.fixture(scope="module")
def grid(cell):
    return cell.grid()


@pytest.fixture(scope="module")
def obstacles(cell, robots):
    caps, radii, names = fixed_capsules_of([robots[1]])
    return merge_obstacles(cell.build_statics(), caps, radii, names)


@pytest.fixture(scope="module")
def home(cell):
    return cell.robot("r1").home_q()


@pytest.fixture(scope="module")
def rm(robots, grid, obstacles, home, tmp_path_factory):
    calls: list[tuple[int, int]] = []
    cfg = RoadmapConfig(n_vertices=N_MAIN, k=10, seed=7)
    r = Roadmap.build(
        robots[0],
        grid,
        obstacles,
        cfg,
        extra_configs=home[None],
        progress=lambda d, t: calls.append((d, t)),
    )
    r.test_progress = calls  # type: ignore[attr-defined]
    return r


def _other_body(cell, robots, grid, q2):
    return Sweeper(grid, robots[1]).swept(q2[None], moving_only=True, inflate=0.03)


def _r2_pose_in_middle(cell):
    """r2 reaching towards the shared middle of the cell (J2 forward, elbow up)."""
    return np.radians([0.0, -35.0, 150.0, 0.0, 60.0, 0.0])


def _min_static(robot, obstacles, Q) -> NDArray[np.float64]:
    """(S,) exact minimum signed distance of the moving active capsules to the obstacles."""
    sel = robot.capsule_active & ~robot.fixed_capsules
    caps = np.stack([robot.capsules(q) for q in Q])[:, sel]
    A = np.ascontiguousarray(caps.reshape(-1, 2, 3))
    ra = np.ascontiguousarray(np.tile(robot.capsule_radius[sel], len(Q)))
    d = np.empty((A.shape[0], obstacles.n))
    all_pairs_capsule_static(
        A, ra, obstacles, d, np.empty(d.shape + (3,)), np.empty(d.shape + (3,))
    )
    return d.reshape(len(Q), -1).min(axis=1)


def _dense_free(robot, grid, obstacles, path, mask, step=0.008) -> tuple[bool, float]:
    """Dense check of a path: exact capsules (no inflation) against the mask, exact statics."""
    Q = path_samples(path, capsule_levers(robot), step)
    caps = BatchFK(robot)(Q)
    sel = robot.capsule_active & ~robot.fixed_capsules
    ras = Rasterizer(grid)
    r = robot.capsule_radius[sel]
    for c in caps:
        if ras.hits(c[sel], r, mask):
            return False, 0.0
    dmin = float(_min_static(robot, obstacles, Q).min())
    return dmin > 0.0, dmin


# --------------------------------------------------------------------------- build


def test_build_stats_and_progress(rm, home):
    s = rm.build_stats
    assert rm.n_vertices == N_MAIN + 1 and s["extra_vertices"] == 1
    assert np.allclose(rm.q[0], home)
    assert rm.n_edges > 3 * N_MAIN
    assert s["largest_component"] > 0.9 * rm.n_vertices
    calls = rm.test_progress
    assert calls and calls[-1][0] == calls[-1][1]
    done = [d for d, _ in calls]
    assert done == sorted(done)
    print(f"\nN={rm.n_vertices} E={rm.n_edges} stats={s}")


def test_vertices_and_edges_clear_the_statics(rm, robots, obstacles):
    robot = robots[0]
    assert np.all(_min_static(robot, obstacles, rm.q) > rm.config.margin_m)
    assert np.all((rm.q >= robot.q_min) & (rm.q <= robot.q_max))
    rng = np.random.default_rng(0)
    for e in rng.choice(rm.n_edges, 60, replace=False):
        a, b = rm.edges[e]
        Q = rm.q[a] + np.linspace(0, 1, 200)[:, None] * (rm.q[b] - rm.q[a])
        assert _min_static(robot, obstacles, Q).min() > rm.config.margin_m - 1e-9


def test_vertex_voxels_are_the_vertex_occupancy(rm, robots, grid):
    robot = robots[0]
    sel = ~robot.fixed_capsules
    radii = robot.capsule_radius.copy()
    radii[robot.held_capsule_index] = robot.held_radius_max  # held part at its largest
    ras = Rasterizer(grid)
    for i in (0, 5, 17, 200):
        ref = ras.capsules(robot.capsules(rm.q[i])[sel], radii[sel])
        assert np.array_equal(rm.vertex_voxels(i), ref)


def test_build_is_deterministic(robots, grid, obstacles):
    cfg = RoadmapConfig(n_vertices=60, k=5, seed=3)
    a = Roadmap.build(robots[0], grid, obstacles, cfg)
    b = Roadmap.build(robots[0], grid, obstacles, cfg)
    assert np.array_equal(a.q, b.q) and np.array_equal(a.edges, b.edges)
    assert np.array_equal(a.edge_vox, b.edge_vox) and a.key == b.key
    c = Roadmap.build(robots[0], grid, obstacles, cfg.replace(seed=4))
    assert not np.array_equal(a.q, c.q) and a.key != c.key


# --------------------------------------------------------------------------- invalidation


def test_invalidate_matches_brute_force(rm, grid):
    rng = np.random.default_rng(1)
    vsets = [set(rm.vertex_voxels(i).tolist()) for i in range(rm.n_vertices)]
    for trial in range(4):
        # a blob of occupied voxels around a random point plus random scattered ones
        c = grid.centers(rng.integers(grid.n_voxels, size=1))[0]
        all_c = grid.centers(np.arange(grid.n_voxels))
        blob = np.flatnonzero(np.linalg.norm(all_c - c, axis=1) < 0.15)
        occ = np.unique(np.concatenate([blob, rng.integers(grid.n_voxels, size=100)]))
        occ_set = set(occ.tolist())
        st = rm.invalidate(occ)
        v_ref = np.array([not (s & occ_set) for s in vsets])
        assert np.array_equal(rm.vertex_valid, v_ref)
        for e in rng.choice(rm.n_edges, 300, replace=False):
            a, b = rm.edges[e]
            ok = v_ref[a] and v_ref[b] and not (set(rm.edge_swept_voxels(e).tolist()) & occ_set)
            assert rm.edge_valid[e] == ok
        assert st.vertices_valid == int(v_ref.sum()) and st.occupied_voxels == occ.size
        # the same occupancy as a boolean mask gives the same result
        vv, ev = rm.vertex_valid.copy(), rm.edge_valid.copy()
        rm.invalidate(grid.mask(occ))
        assert np.array_equal(vv, rm.vertex_valid) and np.array_equal(ev, rm.edge_valid)
        if trial == 0:
            # unsorted, duplicated and out-of-range ids are tolerated
            rm.invalidate(np.concatenate([occ[::-1], occ[:5], [-3, grid.n_voxels + 7]]))
            assert np.array_equal(vv, rm.vertex_valid)
    rm.invalidate(np.zeros(0, dtype=np.int64))
    assert rm.vertex_valid.all() and rm.edge_valid.all()


def test_invalidate_timing(rm, cell, robots, grid):
    import time

    occ = _other_body(cell, robots, grid, _r2_pose_in_middle(cell))
    mask = grid.mask(occ)
    rm.invalidate(occ)
    ts = []
    for _ in range(200):
        t0 = time.perf_counter()
        rm.invalidate(occ)
        ts.append(time.perf_counter() - t0)
    tm = []
    for _ in range(200):
        t0 = time.perf_counter()
        rm.invalidate(mask)
        tm.append(time.perf_counter() - t0)
    st = rm.last_invalidation
    print(
        f"\ninvalidate N={rm.n_vertices} E={rm.n_edges}, {occ.size} occupied voxels: "
        f"ids {np.median(ts) * 1e6:.0f} us, mask {np.median(tm) * 1e6:.0f} us (median); {st}"
    )
    rm.invalidate(np.zeros(0, dtype=np.int64))


def test_holding_uses_the_part_clearance(rm, robots, grid, obstacles, tmp_path):
    robot = robots[0]
    assert not rm.vertex_ok_holding.all()  # some vertices only clear the statics without a part
    small = Roadmap.build(robot, grid, obstacles, RoadmapConfig(n_vertices=40, k=5, seed=1))
    small.save(tmp_path / "s.npz")
    try:
        robot.set_holding(True)
        rm.invalidate(np.zeros(0, dtype=np.int64))
        assert np.array_equal(rm.vertex_valid, rm.vertex_ok_holding)
        assert not np.any(rm.edge_valid & ~rm.edge_ok_holding)
        # the holding state does not change the cache key, and a roadmap loaded or built
        # while holding is the same roadmap
        cfg = small.config
        assert Roadmap.cache_key(robot, grid, obstacles, cfg) == small.key
        loaded = Roadmap.load(tmp_path / "s.npz", robot, grid, obstacles, cfg)
        loaded.invalidate(np.zeros(0, dtype=np.int64))
        assert np.array_equal(loaded.vertex_valid, small.vertex_ok_holding)
        again = Roadmap.build(robot, grid, obstacles, cfg)
        assert np.array_equal(again.q, small.q) and np.array_equal(again.edge_vox, small.edge_vox)
    finally:
        robot.set_holding(False)
    rm.invalidate(np.zeros(0, dtype=np.int64))
    assert rm.vertex_valid.all()


# --------------------------------------------------------------------------- queries


def test_paths_are_collision_free_against_the_occupancy(rm, cell, robots, grid, obstacles):
    import time

    robot = robots[0]
    rng = np.random.default_rng(2)
    poses = [_r2_pose_in_middle(cell), np.radians([30.0, -60.0, 170.0, 0.0, 40.0, 0.0])]
    statuses: dict[str, int] = {}
    times = []
    n_graph = 0
    for q2 in poses:
        occ = _other_body(cell, robots, grid, q2)
        mask = grid.mask(occ)
        rm.invalidate(occ)
        valid = np.flatnonzero(rm.vertex_valid)
        for _ in range(12):
            qs = rm.q[rng.choice(valid)]
            qg = np.clip(
                rm.q[rng.choice(valid)] + rng.normal(size=6) * 0.03, robot.q_min, robot.q_max
            )
            t0 = time.perf_counter()
            res = rm.plan(qs, qg, occ)
            times.append(time.perf_counter() - t0)
            statuses[res.status.name] = statuses.get(res.status.name, 0) + 1
            if res.status != PlanStatus.OK:
                assert res.path.shape == (0, 6) and res.message
                continue
            assert np.allclose(res.path[0], qs) and np.allclose(res.path[-1], qg)
            assert res.stats.path_length > 0.0
            n_graph += not res.stats.direct
            ok, dmin = _dense_free(robot, grid, obstacles, res.path, mask)
            assert ok, f"path collides (static clearance {dmin:.4f} m) {res.stats}"
    assert statuses.get("OK", 0) >= 12
    assert n_graph >= 3  # some queries needed the graph, not just the direct segment
    print(
        f"\nplan {statuses}: p50 {np.percentile(times, 50) * 1e3:.1f} ms, "
        f"p95 {np.percentile(times, 95) * 1e3:.1f} ms (N={rm.n_vertices})"
    )


def _wall_occupancy(grid, lo, hi):
    c = grid.centers(np.arange(grid.n_voxels))
    return np.flatnonzero(np.all((c >= lo) & (c <= hi), axis=1))


def test_blocked_corridor_gives_detour_or_no_path(rm, robots, grid, obstacles):
    robot = robots[0]
    # arm stretched out at mid height, to the left and to the right of r1 (base at x = -0.41)
    qs = np.radians([-80.0, -20.0, 100.0, 0.0, 0.0, 0.0])
    qg = np.radians([80.0, -20.0, 100.0, 0.0, 0.0, 0.0])
    free = rm.plan(qs, qg, np.zeros(0, dtype=np.int64))
    assert free.status == PlanStatus.OK
    # a wall in front of the robot, across the direct swing
    wall = _wall_occupancy(grid, np.array([-0.15, -0.35, 0.0]), np.array([-0.05, 0.35, 0.9]))
    mask = grid.mask(wall)
    assert np.any(
        mask[Sweeper(grid, robot).swept(np.stack([qs, qg]), moving_only=True)]
    )  # blocks it
    res = rm.plan(qs, qg, wall)
    assert res.status in (PlanStatus.OK, PlanStatus.NO_PATH)
    assert not res.stats.direct
    if res.status == PlanStatus.OK:
        ok, _ = _dense_free(robot, grid, obstacles, res.path, mask)
        assert ok
        assert res.path.shape[0] >= 3  # a detour, not the straight swing


def test_enclosed_goal_gives_no_path(rm, robots, grid):
    robot = robots[0]
    qs = np.radians([-80.0, -20.0, 100.0, 0.0, 0.0, 0.0])
    qg = np.radians([80.0, -20.0, 100.0, 0.0, 0.0, 0.0])
    sw = Sweeper(grid, robot)
    keep = np.union1d(sw.swept(qs[None], moving_only=True), sw.swept(qg[None], moving_only=True))
    occ = np.setdiff1d(np.arange(grid.n_voxels), keep)
    res = rm.plan(qs, qg, occ)
    assert res.status == PlanStatus.NO_PATH and res.path.shape == (0, 6)
    assert res.stats.vertices_valid < rm.n_vertices


def _in_static_collision(robot, obstacles, rng):
    sel = robot.capsule_active & ~robot.fixed_capsules
    while True:
        q = robot.q_min + rng.random(6) * (robot.q_max - robot.q_min)
        if (
            min_distance(robot.capsules(q)[sel], robot.capsule_radius[sel], obstacles=obstacles)
            < -0.01
        ):
            return q


def test_start_or_goal_in_collision_and_bad_input(rm, robots, grid, obstacles, home):
    robot = robots[0]
    rng = np.random.default_rng(3)
    bad = _in_static_collision(robot, obstacles, rng)
    q_ok = rm.q[3]
    empty = np.zeros(0, dtype=np.int64)
    r = rm.plan(bad, q_ok, empty)
    assert r.status == PlanStatus.START_IN_COLLISION and "static" in r.message
    r = rm.plan(q_ok, bad, empty)
    assert r.status == PlanStatus.GOAL_IN_COLLISION
    sw = Sweeper(grid, robot)
    r = rm.plan(q_ok, home, sw.swept(q_ok[None], moving_only=True))
    assert r.status == PlanStatus.START_IN_COLLISION and "occupied" in r.message
    goal_only = np.setdiff1d(
        sw.swept(home[None], moving_only=True), sw.swept(q_ok[None], moving_only=True)
    )
    r = rm.plan(q_ok, home, goal_only)
    assert r.status == PlanStatus.GOAL_IN_COLLISION and "occupied" in r.message
    for q in (np.full(6, np.nan), np.zeros(5), robot.q_max + 0.1, "nope"):
        r = rm.plan(q, home, empty)
        assert r.status == PlanStatus.INVALID_INPUT and r.message
        r = rm.plan(home, q, empty)
        assert r.status == PlanStatus.INVALID_INPUT


def test_direct_connection_and_goal_on_a_vertex(rm, home):
    empty = np.zeros(0, dtype=np.int64)
    r = rm.plan(home, home + np.radians([5.0, 0, 0, 0, 0, 0]), empty)
    assert r.status == PlanStatus.OK and r.stats.direct and r.path.shape == (2, 6)
    r = rm.plan(rm.q[10], home, empty)  # home is vertex 0
    assert r.status == PlanStatus.OK and np.array_equal(r.path[-1], home)


# --------------------------------------------------------------------------- cache


def test_cache_round_trip_and_keys(robots, grid, obstacles, cell, tmp_path):
    robot = robots[0]
    cfg = RoadmapConfig(n_vertices=50, k=5, seed=1)
    a = Roadmap.build(robot, grid, obstacles, cfg)
    p = tmp_path / "r1.npz"
    a.save(p)
    assert [f.name for f in tmp_path.iterdir()] == ["r1.npz"]  # no temp file left behind
    b = Roadmap.load(p, robot, grid, obstacles, cfg)
    assert b.from_cache and b.key == a.key
    for name in (
        "q",
        "edges",
        "edge_length",
        "vert_vox",
        "edge_vox",
        "vox2vert",
        "vox2edge_indptr",
    ):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert b.build_stats["edges"] == a.n_edges
    # a query-only parameter does not change the key; build parameters, grid, statics, robot do
    assert Roadmap.cache_key(robot, grid, obstacles, cfg.replace(n_connect=3)) == a.key
    keys = {
        Roadmap.cache_key(robot, grid, obstacles, cfg.replace(n_vertices=51)),
        Roadmap.cache_key(robot, grid, obstacles, cfg.replace(seed=2)),
        Roadmap.cache_key(robot, grid, obstacles, cfg.replace(margin_m=0.02)),
        Roadmap.cache_key(robot, VoxelGrid(grid.origin, grid.shape, 0.05), obstacles, cfg),
        Roadmap.cache_key(robot, grid, cell.build_statics(), cfg),
        Roadmap.cache_key(robots[1], grid, obstacles, cfg),
        Roadmap.cache_key(robot, grid, obstacles, cfg, extra_configs=np.zeros((1, 6))),
        Roadmap.cache_key(robot, grid, obstacles, cfg, description_sha256="abc"),
    }
    assert len(keys) == 8 and a.key not in keys
    with pytest.raises(RoadmapCacheError, match="key mismatch"):
        Roadmap.load(p, robot, grid, obstacles, cfg.replace(seed=2))
    with pytest.raises(RoadmapCacheError, match="no such file"):
        Roadmap.load(tmp_path / "missing.npz", robot, grid, obstacles, cfg)


def test_corrupt_cache_is_rebuilt(robots, grid, obstacles, tmp_path):
    robot = robots[0]
    cfg = RoadmapConfig(n_vertices=40, k=5, seed=1)
    p = tmp_path / "cache" / "r1.npz"
    first = Roadmap.load_or_build(p, robot, grid, obstacles, cfg)
    assert not first.from_cache and p.is_file()
    again = Roadmap.load_or_build(p, robot, grid, obstacles, cfg)
    assert again.from_cache
    good = p.read_bytes()
    for damaged in (good[: len(good) // 2], b"garbage" * 10, b""):
        p.write_bytes(damaged)
        with pytest.raises(RoadmapCacheError):
            Roadmap.load(p, robot, grid, obstacles, cfg)
        r = Roadmap.load_or_build(p, robot, grid, obstacles, cfg)
        assert not r.from_cache and r.build_stats["cache_problem"]
        assert np.array_equal(r.q, first.q)
        assert Roadmap.load(p, robot, grid, obstacles, cfg).from_cache
    forced = Roadmap.load_or_build(p, robot, grid, obstacles, cfg, force=True)
    assert not forced.from_cache
    assert sorted(os.listdir(p.parent)) == ["r1.npz"]


def test_config_from_mapping():
    c = RoadmapConfig.from_mapping({"n_vertices": 3000, "k": 10, "seed": 1, "margin_m": 0.02})
    assert c.n_vertices == 3000 and c.margin_m == 0.02
    with pytest.raises(ConfigError, match="unknown roadmap parameter"):
        RoadmapConfig.from_mapping({"n_vertex": 3})
    with pytest.raises(ConfigError):
        RoadmapConfig.from_mapping({"k": "ten"})
    with pytest.raises(ConfigError):
        RoadmapConfig(n_vertices=1)


def test_unwrap_takes_a_section_a_turn_away_back_by_the_shorter_way(rm, home):
    """A* may route through vertices a whole wrist turn away (the metric weights the wrist
    lightly): the section is moved back by 2π as one, only when its segments are free."""
    from multiflex_core.roadmap import PlanStats

    r = rm.robot
    j = 5
    assert r.q_max[j] - r.q_min[j] > 2.0 * np.pi  # the wrist samples both twins
    qs = np.clip(np.asarray(home, dtype=float), r.q_min, r.q_max)
    qs[j] = 0.5 * (r.q_min[j] + r.q_max[j]) - 0.5
    qg = qs.copy()
    qg[j] -= 1.0
    mid = np.linspace(qs, qg, 5)[1:-1].copy()
    mid[:, j] += 2.0 * np.pi  # the same poses, a turn away
    path = np.vstack([qs, mid, qg])
    travel = lambda p: float(np.abs(np.diff(p[:, j])).sum())  # noqa: E731
    checked = []

    def free(a, b, margin):
        checked.append((a.copy(), b.copy()))
        return True

    st = PlanStats()
    out = rm._unwrap(path, 0.01, free, st)
    np.testing.assert_allclose(out[1:-1, j], mid[:, j] - 2.0 * np.pi)
    np.testing.assert_array_equal(out[:, :j], path[:, :j])
    np.testing.assert_array_equal(out[[0, -1]], path[[0, -1]])
    assert travel(out) < 1.0 + 1e-9 < travel(path)
    assert st.unwrapped == 3 and len(checked) == 4  # every changed segment was checked
    # a changed segment that is not free: the A* path stands
    out2 = rm._unwrap(path, 0.01, lambda a, b, m: False, PlanStats())
    np.testing.assert_array_equal(out2, path)
    # nothing to unwrap: the same array back, no check spent
    checked.clear()
    straight = np.linspace(qs, qg, 5)
    assert rm._unwrap(straight, 0.01, free, PlanStats()) is straight and not checked
