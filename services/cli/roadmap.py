"""``multiflex roadmap build|info CELL.toml`` — build, cache and inspect the per-robot roadmaps.

``build`` builds (or finds in the cache) every robot's dynamic roadmap with a progress line on
stderr; ``info`` prints vertices, edges, voxel-map sizes and the cache file of each robot.
The roadmaps are keyed exactly as ``multiflex simulate`` and the planner service key them
(:func:`multiflex_core.global_planner.planners_for_cell`, with the station configurations of
:func:`multiflex_core.sim.station_configs` as extra vertices), so a ``build`` here pre-fills
the cache they use. ``--vertices`` overrides the cell's ``[roadmap] n_vertices`` (a separate
cache entry, which the other commands only use with the same override).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("multiflex.roadmap")


def default_cache_dir() -> Path:
    """``<repo>/.cache/roadmaps``."""
    return Path(__file__).resolve().parents[2] / ".cache" / "roadmaps"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="roadmap_command", metavar="SUBCOMMAND")
    b = sub.add_parser(
        "build",
        help="build and cache each robot's roadmap",
        description="build and cache each robot's roadmap",
    )
    i = sub.add_parser(
        "info",
        help="print each robot's roadmap figures and cache file",
        description="print roadmap figures",
    )
    for q in (b, i):
        q.add_argument("cell", type=Path, help="cell file (deploy/cells/*.toml)")
        q.add_argument(
            "--robot",
            action="append",
            default=None,
            help="only this robot (repeatable; default all)",
        )
        q.add_argument(
            "--cache-dir",
            type=Path,
            default=None,
            help="cache directory (default <repo>/.cache/roadmaps)",
        )
        q.add_argument("--vertices", type=int, default=None, help="override [roadmap] n_vertices")
    b.add_argument("--force", action="store_true", help="rebuild even if the cache matches")
    b.add_argument(
        "--jobs", type=int, default=1, help="build robots in parallel processes (default 1)"
    )


class _Progress:
    """A throttled progress line on stderr (one line per robot when several run at once)."""

    def __init__(self, one_line: bool) -> None:
        self.one_line = one_line
        self.last: dict[str, float] = {}
        self.t0: dict[str, float] = {}

    def __call__(self, robot: str, done: int, total: int) -> None:
        if total <= 0:
            return
        now = time.perf_counter()
        self.t0.setdefault(robot, now)
        frac = done / total
        finished = done >= total
        step = 0.002 if self.one_line else 0.1
        if not finished and frac - self.last.get(robot, -1.0) < step:
            return
        self.last[robot] = frac
        el = now - self.t0[robot]
        msg = f"roadmap {robot}: {done}/{total} ({100.0 * frac:5.1f} %) {el:6.1f} s"
        if self.one_line:
            sys.stderr.write(msg + ("\n" if finished else "\r"))
        else:
            sys.stderr.write(msg + "\n")
        sys.stderr.flush()


def _extra_configs(cell: Any, models: list[Any]) -> dict[str, Any] | None:
    """The station configurations ``multiflex simulate`` adds (same cache key), if available."""
    try:
        from multiflex_core.sim import station_configs
    except ImportError:  # pragma: no cover - sim not present
        return None
    return station_configs(cell, {str(m.name): m for m in models})


def _planners(
    args: argparse.Namespace, only: list[str] | None, progress: Any, force: bool
) -> dict[str, Any]:
    from multiflex_core.cell import load_cell
    from multiflex_core.global_planner import planners_for_cell

    cell = load_cell(args.cell)
    models = cell.build_robots()
    overrides = {"n_vertices": int(args.vertices)} if args.vertices is not None else None
    return planners_for_cell(
        cell, models,
        cache_dir=args.cache_dir or default_cache_dir(), only=only,
        roadmap_overrides=overrides, extra_configs=_extra_configs(cell, models),
        progress=progress, force=force,
    )  # fmt: skip


def _build_child(argv: tuple[str, str | None, int | None, bool, str]) -> tuple[str, float, str]:
    """Process-pool worker: build one robot's roadmap into the cache."""
    cell_path, cache_dir, vertices, force, robot = argv
    ns = argparse.Namespace(
        cell=Path(cell_path), cache_dir=Path(cache_dir) if cache_dir else None, vertices=vertices
    )
    t0 = time.perf_counter()
    try:
        _planners(ns, [robot], _Progress(one_line=False), force)
    except Exception as exc:  # reported by the parent
        return robot, time.perf_counter() - t0, f"{type(exc).__name__}: {exc}"
    return robot, time.perf_counter() - t0, ""


def _describe(name: str, gp: Any) -> str:
    rm = gp.roadmap
    s = rm.build_stats
    nbytes = sum(
        getattr(rm, a).nbytes
        for a in ("q", "edges", "vert_vox", "edge_vox", "vox2vert", "vox2edge")
    )
    lines = [
        f"{name}: {rm.n_vertices} vertices, {rm.n_edges} edges, "
        f"{s.get('components', '?')} component(s) (largest {s.get('largest_component', '?')})",
        f"  voxels: grid {rm.grid.n_voxels} ({rm.grid.resolution:.3f} m), "
        f"{rm.vert_vox.size} vertex entries ({rm.vert_vox.size / max(rm.n_vertices, 1):.0f}/vertex), "
        f"{rm.edge_vox.size} edge entries ({rm.edge_vox.size / max(rm.n_edges, 1):.0f}/edge), "
        f"{nbytes / 2**20:.1f} MiB in memory",
        f"  build: {s.get('draws', '?')} draws, {s.get('fk_evals', '?')} FK evaluations, "
        f"extra vertices {s.get('extra_vertices', 0)} (rejected {len(s.get('extra_rejected', []))})",
        f"  key {rm.key[:16]}  {'(from cache)' if rm.from_cache else '(built now)'}",
    ]
    return "\n".join(lines)


def _cache_path(cell_name: str, name: str, gp: Any, cache_dir: Path) -> Path:
    from multiflex_core.global_planner import cache_file_name

    return cache_dir / cache_file_name(cell_name, name, gp.roadmap.key)


def run(args: argparse.Namespace) -> int:
    from multiflex_core.errors import MultiflexError

    cmd = getattr(args, "roadmap_command", None)
    if cmd not in ("build", "info"):
        print("usage: multiflex roadmap {build,info} CELL.toml [options]", file=sys.stderr)
        return 2
    cache_dir = args.cache_dir or default_cache_dir()
    try:
        from multiflex_core.cell import load_cell

        cell = load_cell(args.cell)
        names = list(args.robot) if args.robot else list(cell.robot_names)
        for n in names:
            cell.robot(n)
        if cmd == "build":
            jobs = max(1, int(getattr(args, "jobs", 1) or 1))
            t0 = time.perf_counter()
            if jobs > 1 and len(names) > 1:
                import multiprocessing as mp
                from concurrent.futures import ProcessPoolExecutor

                ctx = mp.get_context("spawn")
                work = [
                    (str(args.cell), str(cache_dir), args.vertices, bool(args.force), n)
                    for n in names
                ]
                with ProcessPoolExecutor(max_workers=min(jobs, len(names)), mp_context=ctx) as ex:
                    for robot, dt, err in ex.map(_build_child, work):
                        if err:
                            print(f"error: roadmap {robot}: {err}", file=sys.stderr)
                            return 1
                        print(f"roadmap {robot}: ready in {dt:.1f} s", file=sys.stderr)
                planners = _planners(args, names, None, False)  # load what the children cached
            else:
                planners = _planners(
                    args, names, _Progress(one_line=sys.stderr.isatty()), bool(args.force)
                )
            total = time.perf_counter() - t0
            for n, gp in planners.items():
                print(_describe(n, gp))
                print(f"  cache {_cache_path(cell.name, n, gp, cache_dir)}")
            print(f"done in {total:.1f} s")
            return 0
        # info: load only (build nothing): a missing cache is reported, not built
        from multiflex_core.global_planner import (
            GlobalPlannerConfig,
            cache_file_name,
            roadmap_config_for,
        )
        from multiflex_core.roadmap import (
            Roadmap,
            RoadmapCacheError,
            fixed_capsules_of,
            merge_obstacles,
        )

        models = cell.build_robots()
        extras = _extra_configs(cell, models) or {}
        over = {} if args.vertices is None else {"n_vertices": int(args.vertices)}
        cfg = GlobalPlannerConfig(roadmap=roadmap_config_for(cell, over))
        statics = cell.build_statics()
        grid = cell.grid()
        rc = 0
        import numpy as np

        for m in models:
            n = str(m.name)
            if n not in names:
                continue
            caps, radii, cnames = fixed_capsules_of([o for o in models if o is not m])
            obstacles = merge_obstacles(statics, caps, radii, cnames)
            extra = [cell.robot(n).home_q()[None]]
            if n in extras:
                extra.append(np.asarray(extras[n], dtype=float).reshape(-1, int(m.nq)))
            extra_a = np.concatenate(extra)
            desc = cell.robot_description_sha256(n)
            key = Roadmap.cache_key(m, grid, obstacles, cfg.roadmap, extra_a, desc)
            path = cache_dir / cache_file_name(cell.name, n, key)
            try:
                rm = Roadmap.load(
                    path,
                    m,
                    grid,
                    obstacles,
                    cfg.roadmap,
                    extra_configs=extra_a,
                    description_sha256=desc,
                )
            except RoadmapCacheError as exc:
                print(f"{n}: not built ({exc.problem}); run `multiflex roadmap build {args.cell}`")
                print(f"  cache {path}")
                rc = 1
                continue

            class _GP:  # the description helper only needs .roadmap
                roadmap = rm

            print(_describe(n, _GP()))
            print(f"  cache {path} ({path.stat().st_size / 2**20:.1f} MiB)")
        return rc
    except MultiflexError as exc:
        log.error("%s", exc)
        print(f"error: {exc}", file=sys.stderr)
        return 1
