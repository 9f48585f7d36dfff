r"""The Global Planner: one per robot, a dynamic roadmap queried under the current occupancy.

In the Multi-FLEX architecture every robot has its own Global Planner. Each planning cycle
the Motion Coordinator registers the other robots' bodies and reservations as occupied
voxels; the Global Planner invalidates its roadmap against them
(:meth:`~multiflex_core.roadmap.Roadmap.invalidate`) and searches a geometric path
(:meth:`~multiflex_core.roadmap.Roadmap.plan`, A* plus lazily checked start / goal
connections and shortcutting). The result is a :class:`~multiflex_core.roadmap.PlanResult`;
no path is a status.

The planner also gives the coordinator the volumes it compares and reserves, rasterized the
same conservative way (:mod:`multiflex_core.voxels`):

* :meth:`GlobalPlanner.occupancy` — the robot's body at a configuration;
* :meth:`GlobalPlanner.goal_occupancy` — the RM goal-pose reservation;
* :meth:`GlobalPlanner.swept` — the NRM reservation (swept volume of a joint path).

By default these leave out the robot's fixed capsules (its base): those are static obstacles
in every other robot's roadmap already, and registering their voxels would needlessly block
the other roadmaps' vertices that pass near them.

Nothing here reads a clock: it is time-free and deterministic for given inputs.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import MultiflexError
from .geometry import StaticObstacles
from .roadmap import (
    PlanResult,
    PlanStatus,
    ProgressFn,
    Roadmap,
    RoadmapConfig,
    fixed_capsules_of,
    merge_obstacles,
)
from .voxels import Sweeper, VoxelGrid

if TYPE_CHECKING:  # pragma: no cover
    from .cell import CellConfig
    from .robot import RobotModel

__all__ = [
    "GlobalPlanner",
    "GlobalPlannerConfig",
    "GlobalPlannerStats",
    "PlanResult",
    "PlanStatus",
    "cache_file_name",
    "planners_for_cell",
    "swept_fn",
]


@dataclass(frozen=True, slots=True)
class GlobalPlannerConfig:
    """Global Planner settings.

    Attributes:
        roadmap: roadmap build and query parameters.
        clear_start_overlap: drop the occupied voxels that overlap the start pose's own
            voxels before planning (a robot may always back out of where it is). Off by
            default: the Motion Coordinator already subtracts the robot's body.
        volume_inflate_m: extra radius of the volumes :meth:`GlobalPlanner.occupancy`,
            :meth:`~GlobalPlanner.goal_occupancy` and :meth:`~GlobalPlanner.swept` return
            by default [m].
        moving_only: leave the fixed (base) capsules out of those volumes.
    """

    roadmap: RoadmapConfig = field(default_factory=RoadmapConfig)
    clear_start_overlap: bool = False
    volume_inflate_m: float = 0.0
    moving_only: bool = True


@dataclass(slots=True)
class GlobalPlannerStats:
    """Counters over the planner's life (time-free)."""

    plans: int = 0
    by_status: dict[str, int] = field(default_factory=dict)
    expanded: int = 0
    local_checks: int = 0
    fk_evals: int = 0


class GlobalPlanner:
    """One robot's Global Planner: roadmap + robot model + static obstacles.

    Args:
        robot: the robot model (its holding state is read at every query).
        roadmap: the robot's roadmap (bound to the same robot, grid and obstacles).
        config: settings.
    """

    def __init__(
        self, robot: RobotModel, roadmap: Roadmap, config: GlobalPlannerConfig | None = None
    ) -> None:
        if roadmap.robot is not robot:
            raise MultiflexError(
                f"GlobalPlanner '{robot.name}': the roadmap was built for another robot model object"
            )
        self.robot = robot
        self.roadmap = roadmap
        self.config = config or GlobalPlannerConfig(roadmap=roadmap.config)
        self.grid: VoxelGrid = roadmap.grid
        self.obstacles: StaticObstacles = roadmap.obstacles
        self.stats = GlobalPlannerStats()
        self._sweeper = Sweeper(self.grid, robot, roadmap.step)
        self._mask = np.zeros(self.grid.n_voxels, dtype=np.bool_)

    @property
    def name(self) -> str:
        return str(self.robot.name)

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(
        cls,
        robot: RobotModel,
        grid: VoxelGrid,
        statics: StaticObstacles,
        others: Sequence[RobotModel] = (),
        config: GlobalPlannerConfig | None = None,
        *,
        cache_path: str | Path | None = None,
        extra_configs: ArrayLike | None = None,
        progress: ProgressFn | None = None,
        description_sha256: str = "",
        force: bool = False,
    ) -> GlobalPlanner:
        """Build (or load from ``cache_path``) the robot's roadmap and wrap it.

        Args:
            robot: the robot.
            grid: the cell's voxel grid.
            statics: the cell's static obstacles.
            others: the other robots of the cell (their fixed capsules become obstacles).
            config: settings (``config.roadmap`` drives the build).
            cache_path: ``.npz`` cache file (None: build in memory, no file).
            extra_configs: (m, nq) extra roadmap vertices (home, station goals).
            progress: build progress callback ``progress(done, total)``.
            description_sha256: robot description hash (part of the cache key).
            force: rebuild even if the cache file matches.
        """
        cfg = config or GlobalPlannerConfig()
        caps, radii, names = fixed_capsules_of([o for o in others if o is not robot])
        obstacles = merge_obstacles(statics, caps, radii, names)
        if cache_path is None:
            rm = Roadmap.build(
                robot, grid, obstacles, cfg.roadmap,
                extra_configs=extra_configs, progress=progress, description_sha256=description_sha256,
            )  # fmt: skip
        else:
            rm = Roadmap.load_or_build(
                cache_path, robot, grid, obstacles, cfg.roadmap,
                extra_configs=extra_configs, progress=progress,
                description_sha256=description_sha256, force=force,
            )  # fmt: skip
        return cls(robot, rm, cfg)

    # ------------------------------------------------------------------ planning
    def plan(
        self, q_start: ArrayLike, q_goal: ArrayLike, occupied_mask: ArrayLike | None = None
    ) -> PlanResult:
        """Invalidate against the occupancy, then plan on the roadmap.

        Args:
            q_start: (nq,) start [rad] (the measured configuration).
            q_goal: (nq,) goal [rad].
            occupied_mask: (n_voxels,) bool or flat voxel ids occupied by others (None: free).

        Returns:
            the :class:`~multiflex_core.roadmap.PlanResult`.
        """
        occ: ArrayLike
        if occupied_mask is None:
            occ = np.zeros(0, dtype=np.int64)
        else:
            occ = occupied_mask
        if self.config.clear_start_overlap:
            m = self._as_mask(occ)
            qs = np.asarray(q_start, dtype=np.float64)
            if qs.shape == (int(self.robot.nq),) and np.all(np.isfinite(qs)):
                own = self._sweeper.swept(
                    np.clip(qs, self.robot.q_min, self.robot.q_max)[None], moving_only=True
                )
                m[own] = False
            occ = m
        res = self.roadmap.plan(q_start, q_goal, occ)
        st = self.stats
        st.plans += 1
        st.by_status[res.status.name] = st.by_status.get(res.status.name, 0) + 1
        st.expanded += res.stats.expanded
        st.local_checks += res.stats.local_checks
        st.fk_evals += res.stats.fk_evals
        return res

    def _as_mask(self, occ: ArrayLike) -> NDArray[np.bool_]:
        a = np.asarray(occ)
        if a.dtype == np.bool_:
            if a.shape != (self.grid.n_voxels,):
                raise MultiflexError(
                    f"occupancy mask must have shape ({self.grid.n_voxels},), got {a.shape}"
                )
            np.copyto(self._mask, a)
        else:
            self._mask[:] = False
            idx = a.astype(np.int64).reshape(-1)
            self._mask[idx[(idx >= 0) & (idx < self.grid.n_voxels)]] = True
        return self._mask

    # ------------------------------------------------------------------ volumes for the coordinator
    def occupancy(self, q: ArrayLike, inflate_m: float | None = None) -> NDArray[np.int64]:
        """Sorted voxel ids of the robot's body at ``q`` (active capsules, current holding state)."""
        infl = self.config.volume_inflate_m if inflate_m is None else float(inflate_m)
        return self._sweeper.swept(
            np.asarray(q, dtype=np.float64)[None], moving_only=self.config.moving_only, inflate=infl
        )

    def goal_occupancy(
        self, q_goal: ArrayLike, inflate_m: float | None = None
    ) -> NDArray[np.int64]:
        """The RM goal reservation: the body's voxels at the goal configuration."""
        return self.occupancy(q_goal, inflate_m)

    def swept(self, path: ArrayLike, inflate_m: float | None = None) -> NDArray[np.int64]:
        """Sorted voxel ids swept by the body along a joint path (m, nq) (hole-free, conservative)."""
        infl = self.config.volume_inflate_m if inflate_m is None else float(inflate_m)
        return self._sweeper.swept(path, moving_only=self.config.moving_only, inflate=infl)

    def mask(self, voxels: ArrayLike) -> NDArray[np.bool_]:
        """A new (n_voxels,) bool mask from voxel ids."""
        return self.grid.mask(voxels)

    def path_is_free(self, path: ArrayLike, occupied_mask: ArrayLike | None = None) -> bool:
        """Whether every segment of ``path`` is free of statics and of the occupancy (checked
        like the planner's local edges, with the query's endpoint margin)."""
        P = np.asarray(path, dtype=np.float64)
        if occupied_mask is not None:
            self.roadmap.invalidate(occupied_mask)
        m = self.roadmap.config.endpoint_margin_m
        return all(self.roadmap.segment_free(P[i], P[i + 1], m) for i in range(P.shape[0] - 1))


# --------------------------------------------------------------------------- cell helpers


def cache_file_name(cell_name: str, robot_name: str, key: str) -> str:
    """Cache file name of a robot's roadmap: ``<cell>-<robot>-<key[:16]>.npz``."""
    return f"{cell_name}-{robot_name}-{key[:16]}.npz"


def roadmap_config_for(
    cell: CellConfig, overrides: Mapping[str, Any] | None = None
) -> RoadmapConfig:
    """The cell's ``[roadmap]`` table (plus ``overrides``) as a :class:`RoadmapConfig`.

    Unless the cell sets ``margin_m``, roadmap vertices and edges keep ``d_eq + μ`` of the
    cell's ``[local_planner]`` from the statics: a reactive path then keeps the clearance
    the local planner and the monitor enforce, and the collision rows guard against
    deviations from it, not the path itself. With the old 0.01 m a roadmap path could run
    inside d_eq of a fixture (the CI soak's r2 finger over the wheel at 0.031 m, in three
    runs of four).
    """
    table = dict(cell.roadmap)
    if "margin_m" not in table:
        lp = cell.local_planner
        table["margin_m"] = float(lp.get("d_eq", 0.04)) + float(lp.get("mu", 0.005))
    table.update(overrides or {})
    return RoadmapConfig.from_mapping(table, where=f"{cell.name}: [roadmap]")


def planners_for_cell(
    cell: CellConfig,
    robots: Sequence[RobotModel] | None = None,
    *,
    cache_dir: str | Path | None = None,
    only: Sequence[str] | None = None,
    config: GlobalPlannerConfig | None = None,
    roadmap_overrides: Mapping[str, Any] | None = None,
    extra_configs: Mapping[str, ArrayLike] | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    force: bool = False,
) -> dict[str, GlobalPlanner]:
    """One Global Planner per robot of a cell, roadmaps cached in ``cache_dir``.

    The one place that turns a cell into planners, so the CLI (``multiflex roadmap build``),
    the simulation and the planner service agree on cache keys.

    Args:
        cell: the loaded cell.
        robots: the cell's robot models (default ``cell.build_robots()``), in cell order.
        cache_dir: directory of the cache files (None: no cache).
        only: robot names to build (default all).
        config: settings; ``config.roadmap`` is replaced by the cell's ``[roadmap]`` table
            (plus ``roadmap_overrides``) unless ``config`` is given explicitly.
        roadmap_overrides: fields to override in the cell's roadmap table (e.g. n_vertices).
        extra_configs: robot name -> (m, nq) extra vertices; the robot's home is always added.
        progress: ``progress(robot_name, done, total)``.
        force: rebuild even when the cache matches.
    """
    models = list(robots) if robots is not None else cell.build_robots()
    statics = cell.build_statics()
    grid = cell.grid()
    if config is None:
        config = GlobalPlannerConfig(roadmap=roadmap_config_for(cell, roadmap_overrides))
    out: dict[str, GlobalPlanner] = {}
    for model in models:
        name = str(model.name)
        if only is not None and name not in only:
            continue
        spec = cell.robot(name)
        extras = [spec.home_q()[None]]
        if extra_configs is not None and name in extra_configs:
            extras.append(
                np.asarray(extra_configs[name], dtype=np.float64).reshape(-1, int(model.nq))
            )
        extra = np.concatenate(extras, axis=0)
        desc = cell.robot_description_sha256(name)
        cache_path = None
        if cache_dir is not None:
            caps, radii, names = fixed_capsules_of([o for o in models if o is not model])
            obstacles = merge_obstacles(statics, caps, radii, names)
            key = Roadmap.cache_key(model, grid, obstacles, config.roadmap, extra, desc)
            cache_path = Path(cache_dir) / cache_file_name(cell.name, name, key)

        def prog(done: int, total: int, _n: str = name) -> None:
            if progress is not None:
                progress(_n, done, total)

        out[name] = GlobalPlanner.create(
            model, grid, statics, models, config,
            cache_path=cache_path, extra_configs=extra, progress=prog, description_sha256=desc, force=force,
        )  # fmt: skip
    return out


def swept_fn(
    grid: VoxelGrid, step: float | None = None
) -> Callable[[RobotModel, NDArray[np.float64], float], NDArray[np.int64]]:
    """A ``(robot, path (m, nq), extra_radius) -> voxel ids`` rasterizer for the Motion Coordinator.

    Uses one :class:`~multiflex_core.voxels.Sweeper` per robot (kept in the closure) and
    leaves out the fixed (base) capsules. A one-row path gives the pose occupancy.
    """
    sweepers: dict[int, tuple[RobotModel, Sweeper]] = {}

    def fn(robot: RobotModel, path: NDArray[np.float64], extra_radius: float) -> NDArray[np.int64]:
        entry = sweepers.get(id(robot))
        if entry is None or entry[0] is not robot:
            entry = (robot, Sweeper(grid, robot, step))
            sweepers[id(robot)] = entry
        return entry[1].swept(np.atleast_2d(path), moving_only=True, inflate=float(extra_radius))

    return fn
