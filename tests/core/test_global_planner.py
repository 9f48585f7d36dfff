"""Global Planner: per-robot roadmap + occupancy helpers for the Motion Coordinator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from multiflex_core.errors import MultiflexError
from multiflex_core.global_planner import (
    GlobalPlanner,
    GlobalPlannerConfig,
    cache_file_name,
    planners_for_cell,
    swept_fn,
)
from multiflex_core.roadmap import PlanStatus, Roadmap, RoadmapConfig
from multiflex_core.voxels import Rasterizer, capsule_levers, occupancy, path_samples

REPO = Path(__file__).resolve().parents[2]
CELL = REPO / "deploy" / "cells" / "deburr.toml"
# a deliberately small roadmap for fast tests; its static margin pinned to the value these
# tests were written for (the cell default is now d_eq + mu, tested on its own below, and
# leaves a 300-vertex roadmap too sparse for the random replanning queries here)
SMALL = {"n_vertices": 300, "k": 8, "seed": 2, "margin_m": 0.01}


@pytest.fixture(scope="module")
def cell():
    from multiflex_core.cell import load_cell

    return load_cell(CELL)


@pytest.fixture(scope="module")
def planners(cell, tmp_path_factory):
    cache = tmp_path_factory.mktemp("roadmaps")
    robots = cell.build_robots()
    seen: dict[str, list[tuple[int, int]]] = {}
    out = planners_for_cell(
        cell, robots, cache_dir=cache, roadmap_overrides=SMALL,
        progress=lambda name, d, t: seen.setdefault(name, []).append((d, t)),
    )  # fmt: skip
    return out, robots, cache, seen


def test_planners_for_cell_builds_then_loads(cell, planners):
    out, robots, cache, seen = planners
    assert set(out) == {"r1", "r2"} and set(seen) == {"r1", "r2"}
    for name, gp in out.items():
        assert gp.name == name and not gp.roadmap.from_cache
        assert np.allclose(gp.roadmap.q[0], cell.robot(name).home_q())  # home is a vertex
        # the other robot's fixed base is an obstacle of this roadmap
        other = "r2" if name == "r1" else "r1"
        assert f"{other}.base" in gp.obstacles.names
        p = cache / cache_file_name(cell.name, name, gp.roadmap.key)
        assert p.is_file()
    files = sorted(f.name for f in cache.iterdir())
    assert len(files) == 2
    again = planners_for_cell(cell, cell.build_robots(), cache_dir=cache, roadmap_overrides=SMALL)
    assert all(gp.roadmap.from_cache for gp in again.values())
    assert sorted(f.name for f in cache.iterdir()) == files
    only = planners_for_cell(
        cell, cell.build_robots(), cache_dir=cache, roadmap_overrides=SMALL, only=["r2"]
    )
    assert set(only) == {"r2"}


def _dense_ok(gp: GlobalPlanner, path, mask) -> bool:
    robot = gp.robot
    Q = path_samples(path, capsule_levers(robot), 0.01)
    sel = robot.capsule_active & ~robot.fixed_capsules
    ras = Rasterizer(gp.grid)
    return not any(ras.hits(robot.capsules(q)[sel], robot.capsule_radius[sel], mask) for q in Q)


def test_plan_around_the_other_robot(cell, planners):
    out, _, _, _ = planners
    g1, g2 = out["r1"], out["r2"]
    q2 = np.radians([0.0, -35.0, 150.0, 0.0, 60.0, 0.0])  # r2 reaching into the middle
    body2 = g2.occupancy(q2, inflate_m=0.02)
    mask = g1.mask(body2)
    rng = np.random.default_rng(0)
    rm = g1.roadmap
    rm.invalidate(mask)
    valid = np.flatnonzero(rm.vertex_valid)
    n_ok = 0
    for _ in range(10):
        qs, qg = rm.q[rng.choice(valid)], rm.q[rng.choice(valid)]
        res = g1.plan(qs, qg, mask)
        if res.status == PlanStatus.OK:
            n_ok += 1
            assert _dense_ok(g1, res.path, mask)
            assert g1.path_is_free(res.path, mask)
        else:
            assert res.status == PlanStatus.NO_PATH
    assert n_ok >= 5
    assert g1.stats.plans >= 10 and sum(g1.stats.by_status.values()) == g1.stats.plans


def test_volume_helpers(cell, planners):
    out, _, _, _ = planners
    g1 = out["r1"]
    robot = g1.robot
    q = cell.robot("r1").home_q()
    body = g1.occupancy(q)
    assert np.array_equal(body, occupancy(g1.grid, robot, q, moving_only=True))
    assert np.array_equal(g1.goal_occupancy(q), body)
    path = np.stack([q, q + np.radians([60.0, 20.0, -30.0, 0.0, 0.0, 90.0])])
    sw = g1.swept(path)
    assert np.all(np.isin(body, sw)) and np.all(np.isin(g1.occupancy(path[1]), sw))
    assert np.all(np.isin(sw, g1.swept(path, inflate_m=0.03)))
    # the coordinator's rasterizer gives the same volumes
    fn = swept_fn(g1.grid)
    assert np.array_equal(fn(robot, q[None], 0.0), body)
    assert np.array_equal(fn(robot, path, 0.0), sw)
    # fixed capsules only with moving_only=False
    full = GlobalPlanner(
        robot, g1.roadmap, GlobalPlannerConfig(roadmap=g1.roadmap.config, moving_only=False)
    )
    assert np.all(np.isin(body, full.occupancy(q))) and full.occupancy(q).size > body.size


def test_clear_start_overlap(cell, planners):
    out, _, _, _ = planners
    g1 = out["r1"]
    q_start = cell.robot("r1").home_q()
    q_goal = q_start + np.radians([40.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    occ = g1.occupancy(q_start)  # something sits where the robot is
    assert g1.plan(q_start, q_goal, occ).status == PlanStatus.START_IN_COLLISION
    lenient = GlobalPlanner(
        g1.robot,
        g1.roadmap,
        GlobalPlannerConfig(roadmap=g1.roadmap.config, clear_start_overlap=True),
    )
    res = lenient.plan(q_start, q_goal, g1.mask(occ))
    assert res.status == PlanStatus.OK


def test_statuses_pass_through_and_no_exceptions(cell, planners):
    out, _, _, _ = planners
    g1 = out["r1"]
    home = cell.robot("r1").home_q()
    assert g1.plan(np.full(6, np.nan), home).status == PlanStatus.INVALID_INPUT
    assert g1.plan(home, home).status == PlanStatus.OK
    with pytest.raises(MultiflexError):
        g1.plan(home, home, np.zeros(7, dtype=bool))  # a malformed mask is a programming error


def test_roadmap_must_belong_to_the_robot(cell, planners):
    out, robots, _, _ = planners
    with pytest.raises(MultiflexError):
        GlobalPlanner(cell.build_robot("r1"), out["r1"].roadmap)


def test_create_without_cache(cell):
    robots = cell.build_robots()
    gp = GlobalPlanner.create(
        robots[0], cell.grid(), cell.build_statics(), robots,
        GlobalPlannerConfig(roadmap=RoadmapConfig(n_vertices=40, k=5, seed=1)),
    )  # fmt: skip
    assert isinstance(gp.roadmap, Roadmap) and gp.roadmap.n_vertices == 40
    assert "r2.base" in gp.obstacles.names and "r1.base" not in gp.obstacles.names


def test_cli_build_and_info(tmp_path, capsys):
    import argparse

    from services.cli import roadmap as cli

    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    cache = tmp_path / "rm"
    args = parser.parse_args(
        ["build", str(CELL), "--cache-dir", str(cache), "--vertices", "40", "--robot", "r1"]
    )
    assert cli.run(args) == 0
    out = capsys.readouterr()
    assert "r1:" in out.out and "cache" in out.out and "r2:" not in out.out
    assert len(list(cache.glob("deburr-r1-*.npz"))) == 1
    info = parser.parse_args(["info", str(CELL), "--cache-dir", str(cache), "--vertices", "40"])
    assert cli.run(info) == 1  # r2 was not built
    out = capsys.readouterr().out
    assert "r1:" in out and "(from cache)" in out and "r2: not built" in out
    bad = parser.parse_args(["build", str(CELL), "--cache-dir", str(cache), "--robot", "r9"])
    assert cli.run(bad) == 1


def test_roadmap_margin_defaults_to_the_clearance_the_local_planner_enforces() -> None:
    """Reactive paths from the roadmap keep d_eq + μ from the statics unless the cell says
    otherwise (a path within d_eq of a fixture leaves the barrier no slack)."""
    from pathlib import Path

    from multiflex_core.cell import load_cell
    from multiflex_core.global_planner import roadmap_config_for

    cell = load_cell(Path(__file__).resolve().parents[2] / "deploy" / "cells" / "deburr.toml")
    lp = cell.local_planner
    assert roadmap_config_for(cell).margin_m == pytest.approx(lp["d_eq"] + lp["mu"])
    assert roadmap_config_for(cell, {"margin_m": 0.02}).margin_m == pytest.approx(0.02)
