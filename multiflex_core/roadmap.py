r"""Dynamic roadmap: the Global Planner's graph (offline build, online invalidation + A*).

The collision checking it builds on lives in :mod:`multiflex_core.roadmap_collision` (obstacle
sets, self pairs, the clearance kernel, the certified-clearance context) and the A* kernel in
:mod:`multiflex_core.roadmap_search`; this module holds the graph: build, voxel map, cache,
invalidation and planning.

After Leven & Hutchinson's dynamic roadmaps, as used by the Multi-FLEX Global Planner.

Offline (:meth:`Roadmap.build`)
    1. Sample configurations uniformly in the joint limits with a seeded
       ``np.random.Generator``; keep those whose moving capsules clear every static obstacle
       (cell statics and the other robots' fixed parts) by more than ``margin_m``
       (exact signed capsule distances, :mod:`multiflex_core.geometry`). Extra given
       configurations (station goals, home) are added first when valid.
    2. Connect each vertex to its ``k`` nearest neighbours in the weighted joint metric
       :math:`\|q_a - q_b\|_W = \|W (q_a - q_b)\|_2`, :math:`W = \operatorname{diag}(w)`
       (default: the lever arms :math:`\lambda_j` of
       :meth:`~multiflex_core.robot.RobotModel.max_point_speed_bound`, floored at 10 % of
       the largest, so that the metric tracks Cartesian motion).
    3. Check each edge densely: sample it so no capsule point moves more than
       :math:`\delta` between samples (:func:`~multiflex_core.voxels.segment_sample_count`).
       The minimum static distance :math:`D(t)` is 1-Lipschitz in the point displacement, so
       between samples :math:`t_i, t_{i+1}` with displacement bound :math:`\delta_i`,
       :math:`D(t) \ge (D_i + D_{i+1} - \delta_i)/2`. An interval whose bound is not above the
       margin is bisected (up to ``max_refine`` levels): the edge is *certified* collision
       free, not merely sampled.
    4. Voxel-graph map: the voxels of every vertex (conservative rasterization of its moving
       capsules) and of every edge (its swept volume, :func:`~multiflex_core.voxels.swept_volume`
       rule: samples rasterized with the radius inflated by half the sample spacing), stored
       inverted as CSR: for voxel ``v``, ``vox2vert[vox2vert_indptr[v]:vox2vert_indptr[v+1]]``
       are the vertices that need it (same for edges). An edge stores only the voxels its end
       vertices do not already have (an edge is valid only with both ends valid, so this is
       equivalent and roughly halves the map). The held-part slot (inactive at build
       time) is included at its largest radius in the voxel maps, and its static clearance is
       stored separately (``vertex_ok_holding``, ``edge_ok_holding``), so a roadmap serves the
       robot both with and without a part.

Online
    :meth:`Roadmap.invalidate` takes the occupied voxels (other robots' bodies and
    reservations) and marks every vertex / edge listed under an occupied voxel as blocked —
    a gather over the CSR rows, numba, no allocation. :meth:`Roadmap.plan` then

    * validates the input (shape, finite, joint limits) → ``INVALID_INPUT``;
    * checks start and goal against the statics (``endpoint_margin_m``) and the occupancy →
      ``START_IN_COLLISION`` / ``GOAL_IN_COLLISION``;
    * returns the straight joint segment if it is free (direct connection);
    * otherwise runs A* (numba, weighted joint metric, admissible straight-line heuristic)
      over the valid graph with two virtual nodes: start and goal are connected to their
      ``n_connect`` nearest valid vertices by local edges that are collision-checked
      *lazily* — only the two on the best path found are checked (statics certified as in
      the build, swept voxels against the occupancy); a failing one is dropped and the
      search repeated;
    * shortcuts the path greedily (farthest reachable waypoint first, a bounded number of
      checks) against the same occupancy;
    * returns a :class:`PlanResult` (status, path incl. start and goal, stats). No path is a
      status (``NO_PATH``), never an exception.

Cache
    :meth:`Roadmap.save` writes an ``.npz`` to a temporary file and ``os.replace``-s it, so a
    crash never leaves a half file. :meth:`Roadmap.load` checks the key — a sha256 over the
    robot (limits, capsules, base pose, forward kinematics at fixed probe configurations,
    optionally the description file hash), the static obstacles, the grid, the build
    parameters and extra configurations — and raises :class:`RoadmapCacheError` on any
    mismatch or damage; :meth:`Roadmap.load_or_build` rebuilds then.
"""

from __future__ import annotations

import enum
import hashlib
import io
import json
import math
import os
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from .errors import ConfigError, MultiflexError
from .geometry import (
    StaticObstacles,
)
from .roadmap_collision import (
    _Collision,
    _held_part_radius,
    clearance_kernel,
    fixed_capsules_of,
    merge_obstacles,
    self_collision_pairs,
)
from .roadmap_search import _astar_kernel
from .voxels import OccupancyIndex, VoxelGrid

if TYPE_CHECKING:  # pragma: no cover
    from .robot import RobotModel

__all__ = [
    "FORMAT_VERSION",
    "InvalidationStats",
    "PlanResult",
    "PlanStats",
    "PlanStatus",
    "ProgressFn",
    "Roadmap",
    "RoadmapCacheError",
    "RoadmapConfig",
    "clearance_kernel",
    "fixed_capsules_of",
    "merge_obstacles",
    "self_collision_pairs",
]

FORMAT_VERSION = 1
"""Bumped whenever the cache layout or the build algorithm changes (part of the key)."""

ProgressFn = Callable[[int, int], None]
"""``progress(done, total)`` — build progress (``total`` may be revised once, upwards or down)."""

_LIMIT_TOL = 1e-6  # [rad] tolerance on joint limits for plan() input


class RoadmapCacheError(MultiflexError):
    """A roadmap cache file is missing, damaged, or was built for something else."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"roadmap cache {self.path}: {problem}")


class PlanStatus(enum.IntEnum):
    """Outcome of a roadmap query."""

    OK = 0
    NO_PATH = 1
    START_IN_COLLISION = 2
    GOAL_IN_COLLISION = 3
    INVALID_INPUT = 4


@dataclass(slots=True)
class PlanStats:
    """Counters of one query (time-free).

    Attributes:
        expanded: A* nodes closed.
        pushed: A* heap pushes.
        local_checks: local segment collision checks (start/goal connections, direct, shortcuts).
        local_checks_failed: of which found a collision.
        shortcut_checks: checks spent on shortcutting.
        shortcuts: waypoints removed by shortcutting.
        unwrapped: intermediate waypoints whose joints were taken by the shorter way round.
        raw_waypoints: waypoints of the A* path (incl. start and goal).
        fk_evals: forward-kinematics evaluations of the query.
        vertices_valid: roadmap vertices valid under the occupancy.
        edges_valid: roadmap edges valid under the occupancy.
        direct: the straight segment start → goal was free.
        path_length: weighted joint-space length of the returned path.
    """

    expanded: int = 0
    pushed: int = 0
    local_checks: int = 0
    local_checks_failed: int = 0
    shortcut_checks: int = 0
    shortcuts: int = 0
    unwrapped: int = 0
    raw_waypoints: int = 0
    fk_evals: int = 0
    vertices_valid: int = 0
    edges_valid: int = 0
    direct: bool = False
    path_length: float = 0.0


@dataclass(frozen=True, slots=True)
class PlanResult:
    """Result of :meth:`Roadmap.plan`.

    Attributes:
        status: outcome.
        path: (m, nq) joint waypoints [rad] including start and goal (m ≥ 2) when OK;
            (0, nq) otherwise.
        stats: counters.
        message: a human-readable reason for a non-OK status ('' when OK).
    """

    status: PlanStatus
    path: NDArray[np.float64]
    stats: PlanStats = field(default_factory=PlanStats)
    message: str = ""

    @property
    def ok(self) -> bool:
        return self.status == PlanStatus.OK


@dataclass(frozen=True, slots=True)
class InvalidationStats:
    """What the last :meth:`Roadmap.invalidate` did."""

    occupied_voxels: int
    vertices_blocked: int
    edges_blocked: int
    vertices_valid: int
    edges_valid: int


@dataclass(frozen=True, slots=True)
class RoadmapConfig:
    """Roadmap build and query parameters (the cell's ``[roadmap]`` table).

    Attributes:
        n_vertices: sampled vertices (besides the extra configurations).
        k: nearest neighbours per vertex for edges.
        seed: seed of the sampling generator.
        margin_m: static clearance required of roadmap vertices and edges [m].
        endpoint_margin_m: static clearance required of start, goal and their local edges,
            and of shortcuts touching them [m] (pick poses sit close to objects).
        sweep_step_m: max point displacement between edge samples [m]; None → voxel size.
        max_refine: bisection levels of the static certificate per failing interval.
        max_attempts_factor: give up sampling after ``factor · n_vertices`` draws.
        joint_weights: metric weights (nq,); None → lever arms floored at 10 % of the largest.
        sample_q_min: lower sampling bound (nq,) [rad]; None → the joint limits.
        sample_q_max: upper sampling bound (nq,) [rad]; None → the joint limits.
        max_edge_length: drop k-NN edges longer than this (weighted metric); None: keep all.
        n_connect: nearest valid vertices tried for the start and for the goal connection.
        shortcut_checks: segment checks the shortcutter may spend per query.
        self_collision_gap: check self-collision between moving capsules whose links are this
            many joints apart or more (0: off). Closer capsules overlap at the joints by design.
    """

    n_vertices: int = 3000
    k: int = 10
    seed: int = 1
    margin_m: float = 0.01
    endpoint_margin_m: float = 0.0
    sweep_step_m: float | None = None
    max_refine: int = 8
    max_attempts_factor: int = 50
    joint_weights: tuple[float, ...] | None = None
    sample_q_min: tuple[float, ...] | None = None
    sample_q_max: tuple[float, ...] | None = None
    max_edge_length: float | None = None
    n_connect: int = 8
    shortcut_checks: int = 24
    self_collision_gap: int = 3

    def __post_init__(self) -> None:
        w = "RoadmapConfig"
        if self.n_vertices < 2:
            raise ConfigError(f"{w}.n_vertices", f"must be >= 2, got {self.n_vertices}")
        if self.k < 1:
            raise ConfigError(f"{w}.k", f"must be >= 1, got {self.k}")
        if not self.margin_m >= 0.0 or not math.isfinite(self.margin_m):
            raise ConfigError(f"{w}.margin_m", f"must be >= 0, got {self.margin_m}")
        if not math.isfinite(self.endpoint_margin_m):
            raise ConfigError(
                f"{w}.endpoint_margin_m", f"must be finite, got {self.endpoint_margin_m}"
            )
        if self.sweep_step_m is not None and not self.sweep_step_m > 0.0:
            raise ConfigError(f"{w}.sweep_step_m", f"must be > 0, got {self.sweep_step_m}")
        if self.n_connect < 1:
            raise ConfigError(f"{w}.n_connect", f"must be >= 1, got {self.n_connect}")
        if self.shortcut_checks < 0 or self.max_refine < 0 or self.max_attempts_factor < 1:
            raise ConfigError(
                w, "shortcut_checks, max_refine must be >= 0 and max_attempts_factor >= 1"
            )
        for name in ("joint_weights", "sample_q_min", "sample_q_max"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, tuple(float(x) for x in v))

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str = "[roadmap]") -> RoadmapConfig:
        """Build from a TOML table; unknown keys and bad types are :class:`ConfigError`."""
        names = {f.name for f in fields(cls)}
        kw: dict[str, Any] = {}
        for key, value in data.items():
            if key not in names:
                raise ConfigError(
                    f"{where}.{key}",
                    f"unknown roadmap parameter (known: {', '.join(sorted(names))})",
                )
            kw[key] = value
        try:
            for key in (
                "n_vertices",
                "k",
                "seed",
                "max_refine",
                "max_attempts_factor",
                "n_connect",
                "shortcut_checks",
                "self_collision_gap",
            ):
                if key in kw:
                    if isinstance(kw[key], bool) or not isinstance(kw[key], int):
                        raise ConfigError(f"{where}.{key}", f"expected an integer, got {kw[key]!r}")
            for key in ("margin_m", "endpoint_margin_m", "sweep_step_m", "max_edge_length"):
                if key in kw and kw[key] is not None:
                    if isinstance(kw[key], bool) or not isinstance(kw[key], int | float):
                        raise ConfigError(f"{where}.{key}", f"expected a number, got {kw[key]!r}")
                    kw[key] = float(kw[key])
            for key in ("joint_weights", "sample_q_min", "sample_q_max"):
                if key in kw and kw[key] is not None:
                    v = kw[key]
                    if not isinstance(v, list | tuple) or not all(
                        isinstance(x, int | float) and not isinstance(x, bool) for x in v
                    ):
                        raise ConfigError(
                            f"{where}.{key}", f"expected a list of numbers, got {v!r}"
                        )
            return cls(**kw)
        except ConfigError:
            raise
        except (TypeError, ValueError) as exc:  # pragma: no cover - defensive
            raise ConfigError(where, str(exc)) from None

    def replace(self, **changes: Any) -> RoadmapConfig:
        """A copy with some fields changed."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d.update(changes)
        return RoadmapConfig(**d)

    def build_key_fields(self) -> dict[str, Any]:
        """The fields that change the built roadmap (query-only fields excluded)."""
        d = asdict(self)
        for k in ("endpoint_margin_m", "n_connect", "shortcut_checks"):
            d.pop(k)
        return d


# --------------------------------------------------------------------------- cache-key helpers


def _robot_fingerprint(robot: RobotModel, h: Any) -> None:
    """Feed what determines the robot's geometry into hash ``h``."""
    q_min = np.asarray(robot.q_min, dtype=np.float64)
    q_max = np.asarray(robot.q_max, dtype=np.float64)
    radius = np.array(robot.capsule_radius, dtype=np.float64)
    active = np.array(robot.capsule_active, dtype=np.bool_)
    held = int(getattr(robot, "held_capsule_index", -1))
    if 0 <= held < radius.size:  # the key does not depend on whether a part is held right now
        active[held] = False
        radius[held] = _held_part_radius(robot, held)
    for a in (
        q_min, q_max, np.asarray(robot.base_in_world, dtype=np.float64), radius, active,
        np.asarray(robot.fixed_capsules, dtype=np.bool_),
        np.asarray(robot.max_point_speed_bound(), dtype=np.float64),
    ):  # fmt: skip
        h.update(np.ascontiguousarray(a).tobytes())
    h.update("|".join(robot.capsule_names).encode())
    probes = np.linspace(0.2, 0.8, 4)
    for i, p in enumerate(probes):
        q = q_min + ((p + 0.137 * np.arange(q_min.size) * (i + 1)) % 1.0) * (q_max - q_min)
        h.update(np.round(np.asarray(robot.capsules(q), dtype=np.float64), 9).tobytes())


def _statics_bytes(o: StaticObstacles) -> bytes:
    parts = [o.capsule_a, o.capsule_b, o.capsule_r, o.box_center, o.box_rot, o.box_half]
    return (
        b"".join(np.ascontiguousarray(np.round(a, 9)).tobytes() for a in parts)
        + "|".join(o.names).encode()
    )


# --------------------------------------------------------------------------- numba kernels


@numba.njit(cache=True)
def _invert_csr(
    indptr: NDArray[np.int64], ids: NDArray[np.int32], n_out: int
) -> tuple[NDArray[np.int64], NDArray[np.int32]]:
    """Transpose a CSR map (rows → ids in [0, n_out)) by counting sort; rows stay ascending."""
    out_ptr = np.zeros(n_out + 1, dtype=np.int64)
    for p in range(ids.size):
        out_ptr[ids[p] + 1] += 1
    for v in range(n_out):
        out_ptr[v + 1] += out_ptr[v]
    fill = out_ptr[:-1].copy()
    out_ids = np.empty(ids.size, dtype=np.int32)
    n_rows = indptr.size - 1
    for r in range(n_rows):
        for p in range(indptr[r], indptr[r + 1]):
            v = ids[p]
            out_ids[fill[v]] = r
            fill[v] += 1
    return out_ptr, out_ids


@numba.njit(cache=True)
def _invalidate_kernel(
    occ: NDArray[np.int64],
    v_ptr: NDArray[np.int64],
    v_ids: NDArray[np.int32],
    e_ptr: NDArray[np.int64],
    e_ids: NDArray[np.int32],
    edges: NDArray[np.int32],
    vert_static: NDArray[np.bool_],
    edge_static: NDArray[np.bool_],
    vert_blocked: NDArray[np.bool_],
    edge_blocked: NDArray[np.bool_],
    vert_valid: NDArray[np.bool_],
    edge_valid: NDArray[np.bool_],
) -> tuple[int, int, int, int]:
    """Blocked / valid flags from occupied voxel ids (gather over the inverted CSR)."""
    vert_blocked[:] = False
    edge_blocked[:] = False
    for i in range(occ.size):
        v = occ[i]
        for p in range(v_ptr[v], v_ptr[v + 1]):
            vert_blocked[v_ids[p]] = True
        for p in range(e_ptr[v], e_ptr[v + 1]):
            edge_blocked[e_ids[p]] = True
    nb_v = 0
    for j in range(vert_blocked.size):
        nb_v += vert_blocked[j]
    nb_e = 0
    for j in range(edge_blocked.size):
        nb_e += edge_blocked[j]
    n_vv = 0
    for j in range(vert_valid.size):
        ok = vert_static[j] and not vert_blocked[j]
        vert_valid[j] = ok
        if ok:
            n_vv += 1
    n_ev = 0
    for j in range(edge_valid.size):
        ok = (
            edge_static[j]
            and not edge_blocked[j]
            and vert_valid[edges[j, 0]]
            and vert_valid[edges[j, 1]]
        )
        edge_valid[j] = ok
        if ok:
            n_ev += 1
    return nb_v, nb_e, n_vv, n_ev


# --------------------------------------------------------------------------- roadmap


_ARRAYS = (
    "q",
    "vertex_ok_holding",
    "edges",
    "edge_length",
    "edge_ok_holding",
    "vert_vox_indptr",
    "vert_vox",
    "edge_vox_indptr",
    "edge_vox",
)


class Roadmap:
    """A robot's dynamic roadmap: graph, voxel-graph map, online validity and A* query.

    Construct with :meth:`build`, :meth:`load` or :meth:`load_or_build`. A Roadmap is bound to
    its robot model, grid and obstacles (it needs them for the local edges of a query).

    Attributes:
        config: the build / query parameters.
        grid: the voxel grid.
        key: the cache key (hex sha256) of what it was built for.
        q: (N, nq) vertex configurations [rad].
        edges: (E, 2) int32 vertex pairs (i < j).
        edge_length: (E,) weighted joint-space lengths.
        vertex_ok_holding / edge_ok_holding: static clearance also with the held part.
        vert_vox_indptr, vert_vox: CSR vertex → voxel ids (int64 / int32).
        edge_vox_indptr, edge_vox: CSR edge → swept voxel ids.
        vox2vert_indptr, vox2vert: CSR voxel → vertex ids (inverted map).
        vox2edge_indptr, vox2edge: CSR voxel → edge ids.
        vertex_valid / edge_valid: (N,) / (E,) bool after the last :meth:`invalidate`.
        build_stats: counters and figures of the build (JSON-able dict).
        from_cache: whether it was loaded from a cache file.
    """

    def __init__(
        self,
        robot: RobotModel,
        grid: VoxelGrid,
        obstacles: StaticObstacles,
        config: RoadmapConfig,
        key: str,
        arrays: Mapping[str, NDArray[Any]],
        build_stats: Mapping[str, Any] | None = None,
        from_cache: bool = False,
    ) -> None:
        self.robot = robot
        self.grid = grid
        self.obstacles = obstacles
        self.config = config
        self.key = key
        self.from_cache = from_cache
        self.build_stats: dict[str, Any] = dict(build_stats or {})
        self.q = np.ascontiguousarray(arrays["q"], dtype=np.float64)
        self.vertex_ok_holding = np.ascontiguousarray(arrays["vertex_ok_holding"], dtype=np.bool_)
        self.edges = np.ascontiguousarray(arrays["edges"], dtype=np.int32).reshape(-1, 2)
        self.edge_length = np.ascontiguousarray(arrays["edge_length"], dtype=np.float64)
        self.edge_ok_holding = np.ascontiguousarray(arrays["edge_ok_holding"], dtype=np.bool_)
        self.vert_vox_indptr = np.ascontiguousarray(arrays["vert_vox_indptr"], dtype=np.int64)
        self.vert_vox = np.ascontiguousarray(arrays["vert_vox"], dtype=np.int32)
        self.edge_vox_indptr = np.ascontiguousarray(arrays["edge_vox_indptr"], dtype=np.int64)
        self.edge_vox = np.ascontiguousarray(arrays["edge_vox"], dtype=np.int32)
        self._check_consistency()
        nv = grid.n_voxels
        self.vox2vert_indptr, self.vox2vert = _invert_csr(self.vert_vox_indptr, self.vert_vox, nv)
        self.vox2edge_indptr, self.vox2edge = _invert_csr(self.edge_vox_indptr, self.edge_vox, nv)

        self.step = float(config.sweep_step_m or grid.resolution)
        self.self_pairs = self_collision_pairs(robot, config.self_collision_gap)
        self._col = _Collision(robot, grid, obstacles, self.step, self.self_pairs)
        w = config.joint_weights
        lever = self._col.lever
        self.weights = (
            np.asarray(w, dtype=np.float64)
            if w is not None
            else np.maximum(lever, 0.1 * lever.max())
        )
        self._qw = self.q * self.weights
        self._tree = cKDTree(self._qw)
        # adjacency CSR for A*
        E = self.n_edges
        a = np.concatenate([self.edges[:, 0], self.edges[:, 1]]).astype(np.int64)
        b = np.concatenate([self.edges[:, 1], self.edges[:, 0]]).astype(np.int32)
        eid = np.concatenate([np.arange(E), np.arange(E)]).astype(np.int32)
        order = np.argsort(a, kind="stable")
        self._adj_ptr = np.zeros(self.n_vertices + 1, dtype=np.int64)
        np.cumsum(np.bincount(a, minlength=self.n_vertices), out=self._adj_ptr[1:])
        self._adj_nbr = np.ascontiguousarray(b[order])
        self._adj_edge = np.ascontiguousarray(eid[order])
        self._adj_len = np.ascontiguousarray(self.edge_length[eid[order]])
        N = self.n_vertices
        # online state
        self._occ_mask = np.zeros(nv, dtype=np.bool_)
        self._occ_idx = np.zeros(0, dtype=np.int64)
        self._occ_index: OccupancyIndex | None = None
        self._vert_blocked = np.zeros(N, dtype=np.bool_)
        self._edge_blocked = np.zeros(self.n_edges, dtype=np.bool_)
        self.vertex_valid = np.ones(N, dtype=np.bool_)
        self.edge_valid = np.ones(self.n_edges, dtype=np.bool_)
        self._all_true_v = np.ones(N, dtype=np.bool_)
        self._all_true_e = np.ones(self.n_edges, dtype=np.bool_)
        self.last_invalidation = self.invalidate(self._occ_idx)
        self._warmup()

    def _warmup(self) -> None:
        """Load every query kernel once (numba's first call per process costs tens of ms)."""
        N = self.n_vertices
        g_cost = np.full(N, np.inf)
        g_cost[0] = 0.0
        _astar_kernel(
            self._adj_ptr, self._adj_nbr, self._adj_edge, self._adj_len, self.edge_valid,
            np.zeros(N), np.zeros(1, dtype=np.int64), np.zeros(1), g_cost, np.empty(N, dtype=np.int64),
        )  # fmt: skip
        one = np.zeros(self.grid.n_voxels, dtype=np.bool_)
        one[0] = True
        caps = self._col.fk(self.q[:2])
        sel, radii = self._col.online_sel()
        self._col.ras.hits(caps[0, sel], radii, OccupancyIndex(self.grid, one))
        self._col.clearance(caps, sel, 0.0)
        self._col.clearance(caps, sel, 0.0, exact=True)

    # ------------------------------------------------------------------ sizes
    @property
    def n_vertices(self) -> int:
        return int(self.q.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    def vertex_voxels(self, i: int) -> NDArray[np.int32]:
        """Sorted voxel ids of vertex ``i``."""
        return self.vert_vox[self.vert_vox_indptr[i] : self.vert_vox_indptr[i + 1]]

    def edge_voxels(self, e: int) -> NDArray[np.int32]:
        """Sorted voxel ids stored for edge ``e``: its swept volume minus its end vertices' voxels."""
        return self.edge_vox[self.edge_vox_indptr[e] : self.edge_vox_indptr[e + 1]]

    def edge_swept_voxels(self, e: int) -> NDArray[np.int32]:
        """Sorted voxel ids that edge ``e`` needs: stored ones plus its end vertices' voxels."""
        a, b = int(self.edges[e, 0]), int(self.edges[e, 1])
        return np.union1d(
            self.edge_voxels(e), np.union1d(self.vertex_voxels(a), self.vertex_voxels(b))
        )

    def _check_consistency(self) -> None:
        N, E, nv = self.q.shape[0], self.edges.shape[0], self.grid.n_voxels
        ok = (
            self.q.ndim == 2
            and self.q.shape[1] == int(self.robot.nq)
            and self.vertex_ok_holding.shape == (N,)
            and self.edge_length.shape == (E,)
            and self.edge_ok_holding.shape == (E,)
            and self.vert_vox_indptr.shape == (N + 1,)
            and self.edge_vox_indptr.shape == (E + 1,)
            and int(self.vert_vox_indptr[0]) == 0
            and int(self.edge_vox_indptr[0]) == 0
            and int(self.vert_vox_indptr[-1]) == self.vert_vox.size
            and int(self.edge_vox_indptr[-1]) == self.edge_vox.size
            and bool(np.all(np.diff(self.vert_vox_indptr) >= 0))
            and bool(np.all(np.diff(self.edge_vox_indptr) >= 0))
        )
        if ok and E:
            ok = int(self.edges.min()) >= 0 and int(self.edges.max()) < N
        if ok and self.vert_vox.size:
            ok = int(self.vert_vox.min()) >= 0 and int(self.vert_vox.max()) < nv
        if ok and self.edge_vox.size:
            ok = int(self.edge_vox.min()) >= 0 and int(self.edge_vox.max()) < nv
        if not ok:
            raise RoadmapCacheError("<arrays>", "inconsistent roadmap arrays")

    # ------------------------------------------------------------------ key
    @staticmethod
    def cache_key(
        robot: RobotModel,
        grid: VoxelGrid,
        obstacles: StaticObstacles,
        config: RoadmapConfig,
        extra_configs: NDArray[np.float64] | None = None,
        description_sha256: str = "",
    ) -> str:
        """sha256 (hex) of everything a built roadmap depends on.

        Args:
            robot: the robot model (limits, capsules, base pose, FK probes).
            grid: the voxel grid.
            obstacles: all static obstacles (including the other robots' fixed parts).
            config: the build parameters (query-only fields excluded).
            extra_configs: (m, nq) extra vertices.
            description_sha256: hash of the robot description files (optional, extra safety).
        """
        h = hashlib.sha256()
        h.update(f"multiflex-roadmap-v{FORMAT_VERSION}|{description_sha256}|".encode())
        _robot_fingerprint(robot, h)
        h.update(_statics_bytes(obstacles))
        h.update(repr(grid.key()).encode())
        h.update(json.dumps(config.build_key_fields(), sort_keys=True).encode())
        if extra_configs is not None and np.asarray(extra_configs).size:
            h.update(np.round(np.asarray(extra_configs, dtype=np.float64), 9).tobytes())
        return h.hexdigest()

    # ------------------------------------------------------------------ build
    @classmethod
    def build(
        cls,
        robot: RobotModel,
        grid: VoxelGrid,
        obstacles: StaticObstacles,
        config: RoadmapConfig | None = None,
        *,
        extra_configs: ArrayLike | None = None,
        progress: ProgressFn | None = None,
        description_sha256: str = "",
    ) -> Roadmap:
        """Build a roadmap from scratch (seeded: the same inputs give the same roadmap).

        Args:
            robot: the robot model (its current holding state defines which capsules are
                "optional": inactive ones get their clearance stored separately).
            grid: the voxel grid.
            obstacles: static obstacles, including the other robots' fixed capsules
                (:func:`merge_obstacles`, :func:`fixed_capsules_of`).
            config: build parameters.
            extra_configs: (m, nq) configurations to add as vertices when valid (goals, home).
            progress: ``progress(done, total)`` callback.
            description_sha256: hash of the robot description (goes into the key).
        """
        cfg = config or RoadmapConfig()
        extra = (
            None
            if extra_configs is None
            else np.asarray(extra_configs, dtype=np.float64).reshape(-1, int(robot.nq))
        )
        key = cls.cache_key(robot, grid, obstacles, cfg, extra, description_sha256)
        step = float(cfg.sweep_step_m or grid.resolution)
        col = _Collision(
            robot, grid, obstacles, step, self_collision_pairs(robot, cfg.self_collision_gap)
        )
        rng = np.random.default_rng(cfg.seed)
        nq = int(robot.nq)
        q_min = np.asarray(robot.q_min, dtype=np.float64)
        q_max = np.asarray(robot.q_max, dtype=np.float64)
        lo = (
            np.maximum(q_min, np.asarray(cfg.sample_q_min))
            if cfg.sample_q_min is not None
            else q_min
        )
        hi = (
            np.minimum(q_max, np.asarray(cfg.sample_q_max))
            if cfg.sample_q_max is not None
            else q_max
        )
        if lo.shape != (nq,) or hi.shape != (nq,) or np.any(hi < lo):
            raise ConfigError(
                "RoadmapConfig.sample_q_min/max",
                f"sampling bounds must be ({nq},) within the limits",
            )
        lever = col.lever
        weights = (
            np.asarray(cfg.joint_weights, dtype=np.float64)
            if cfg.joint_weights is not None
            else np.maximum(lever, 0.1 * lever.max())
        )
        if weights.shape != (nq,) or np.any(weights <= 0):
            raise ConfigError("RoadmapConfig.joint_weights", f"must be {nq} positive numbers")
        N = int(cfg.n_vertices)
        k = int(cfg.k)
        est_total = N + N * k // 2 + 1
        done = 0

        def report(d: int, tot: int) -> None:
            if progress is not None:
                progress(d, tot)

        # ---- vertices
        qs: list[NDArray[np.float64]] = []
        caps_list: list[NDArray[np.float64]] = []
        opt_ok: list[bool] = []
        extra_rejected: list[int] = []
        has_opt = bool(col.build_optional.any())
        opt_radii = col.max_radii[col.build_optional] if has_opt else None

        def clear_act(caps: NDArray[np.float64]) -> NDArray[np.float64]:
            return col.clearance(caps, col.build_active, cfg.margin_m)

        def clear_opt(caps: NDArray[np.float64]) -> NDArray[np.float64]:
            return col.clearance(caps, col.build_optional, cfg.margin_m, opt_radii, with_self=False)

        def check_batch(
            Q: NDArray[np.float64],
        ) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.float64]]:
            caps = col.fk(Q)
            ok = clear_act(caps) > 0.0
            if has_opt:
                ok_h = clear_opt(caps) > 0.0
            else:
                ok_h = np.ones(Q.shape[0], dtype=bool)
            return ok, ok_h, caps

        if extra is not None and extra.shape[0]:
            within = np.all(
                (extra >= q_min - _LIMIT_TOL) & (extra <= q_max + _LIMIT_TOL), axis=1
            ) & np.all(np.isfinite(extra), axis=1)
            Qe = np.clip(np.where(np.isfinite(extra), extra, 0.0), q_min, q_max)
            ok, ok_h, caps = check_batch(Qe)
            for i in range(extra.shape[0]):
                if ok[i] and within[i]:
                    qs.append(Qe[i])
                    caps_list.append(caps[i])
                    opt_ok.append(bool(ok_h[i]))
                else:
                    extra_rejected.append(i)
        n_extra = len(qs)
        drawn = 0
        max_draws = cfg.max_attempts_factor * N
        batch = 256
        while len(qs) - n_extra < N and drawn < max_draws:
            Q = lo + rng.random((batch, nq)) * (hi - lo)
            drawn += batch
            ok, ok_h, caps = check_batch(Q)
            for ii in np.flatnonzero(ok).tolist():
                if len(qs) - n_extra >= N:
                    break
                qs.append(Q[ii])
                caps_list.append(caps[ii])
                opt_ok.append(bool(ok_h[ii]))
            report(min(len(qs) - n_extra, N), est_total)
        Qv = np.array(qs, dtype=np.float64).reshape(-1, nq)
        Cv = np.array(caps_list, dtype=np.float64).reshape(-1, col.n_caps, 2, 3)
        Nv = Qv.shape[0]
        vertex_ok_holding = np.array(opt_ok, dtype=bool)
        if Nv < 2:
            raise MultiflexError(
                f"roadmap for '{robot.name}': only {Nv} valid configurations in {drawn} draws "
                "(the cell leaves no free space for this robot?)"
            )

        # ---- vertex voxels
        vox_sel = col.vox_sel
        vox_radii = col.vox_radii
        v_lists = [
            col.ras.capsules(Cv[i][vox_sel], vox_radii, check=False).astype(np.int32)
            for i in range(Nv)
        ]
        vert_vox_indptr = np.zeros(Nv + 1, dtype=np.int64)
        vert_vox_indptr[1:] = np.cumsum([v.size for v in v_lists])
        vert_vox = np.concatenate(v_lists).astype(np.int32) if v_lists else np.zeros(0, np.int32)

        # ---- candidate edges (k nearest neighbours)
        Qw = Qv * weights
        tree = cKDTree(Qw)
        kk = min(k + 1, Nv)
        dist, nn = tree.query(Qw, k=kk)
        dist = dist.reshape(Nv, kk)
        nn = nn.reshape(Nv, kk)
        a = np.repeat(np.arange(Nv), kk)
        b = nn.reshape(-1)
        dd = dist.reshape(-1)
        keep = (b != a) & (b < Nv)
        if cfg.max_edge_length is not None:
            keep &= dd <= cfg.max_edge_length
        pairs = np.stack([np.minimum(a[keep], b[keep]), np.maximum(a[keep], b[keep])], axis=1)
        pairs = np.unique(pairs, axis=0)
        n_cand = pairs.shape[0]
        total = Nv - n_extra + n_cand
        done = Nv - n_extra
        report(done, total)

        # ---- edges
        e_keep: list[int] = []
        e_len: list[float] = []
        e_okh: list[bool] = []
        e_lists: list[NDArray[np.int32]] = []
        max_radii = col.max_radii
        for ei in range(n_cand):
            i, j = int(pairs[ei, 0]), int(pairs[ei, 1])
            qa, qb = Qv[i], Qv[j]
            dq = qb - qa
            n, dcap = col.sweeper.segment_count(qa, qb, vox_sel)
            disp = float(dcap[vox_sel].max())
            t = np.arange(n + 1, dtype=np.float64) / n
            caps = np.empty((n + 1, col.n_caps, 2, 3))
            caps[0] = Cv[i]
            caps[n] = Cv[j]
            if n > 1:
                caps[1:n] = col.fk(qa + t[1:n, None] * dq)
            if not col.certify(qa, qb, t, clear_act(caps), disp, clear_act, cfg.max_refine):
                if (ei & 63) == 0:
                    report(done + ei + 1, total)
                continue
            okh = True
            if has_opt:
                okh = bool(vertex_ok_holding[i] and vertex_ok_holding[j]) and col.certify(
                    qa, qb, t, clear_opt(caps), disp, clear_opt, cfg.max_refine
                )
            sc, sr = col.sweeper.segment_capsules(caps, dcap, vox_sel, max_radii)
            # voxels of the end vertices are left out: an edge is only valid with both ends
            ends = np.concatenate([v_lists[i], v_lists[j]])
            e_lists.append(col.ras.capsules(sc, sr, exclude=ends, check=False).astype(np.int32))
            e_keep.append(ei)
            e_len.append(float(np.linalg.norm(weights * dq)))
            e_okh.append(okh)
            if (ei & 63) == 0:
                report(done + ei + 1, total)
        report(total, total)
        edges = (
            pairs[np.asarray(e_keep, dtype=np.int64)].astype(np.int32)
            if e_keep
            else np.zeros((0, 2), np.int32)
        )
        edge_vox_indptr = np.zeros(len(e_lists) + 1, dtype=np.int64)
        edge_vox_indptr[1:] = np.cumsum([v.size for v in e_lists])
        edge_vox = np.concatenate(e_lists) if e_lists else np.zeros(0, np.int32)
        del e_lists

        n_comp = _components(Nv, edges)
        stats = {
            "robot": str(robot.name),
            "vertices": int(Nv),
            "extra_vertices": int(n_extra),
            "extra_rejected": extra_rejected,
            "draws": int(drawn),
            "acceptance": float((Nv - n_extra) / max(drawn, 1)),
            "edge_candidates": int(n_cand),
            "edges": int(edges.shape[0]),
            "components": int(n_comp),
            "largest_component": int(_largest_component(Nv, edges)),
            "fk_evals": int(col.fk_evals),
            "vertex_voxel_entries": int(vert_vox.size),
            "edge_voxel_entries": int(edge_vox.size),
            "mean_vertex_voxels": float(vert_vox.size / max(Nv, 1)),
            "mean_edge_voxels": float(edge_vox.size / max(edges.shape[0], 1)),
            "n_voxels": int(grid.n_voxels),
            "sweep_step_m": step,
        }
        arrays = {
            "q": Qv,
            "vertex_ok_holding": vertex_ok_holding,
            "edges": edges,
            "edge_length": np.asarray(e_len, dtype=np.float64),
            "edge_ok_holding": np.asarray(e_okh, dtype=bool),
            "vert_vox_indptr": vert_vox_indptr,
            "vert_vox": vert_vox,
            "edge_vox_indptr": edge_vox_indptr,
            "edge_vox": edge_vox,
        }
        return cls(robot, grid, obstacles, cfg, key, arrays, stats, from_cache=False)

    # ------------------------------------------------------------------ cache
    def save(self, path: str | Path) -> None:
        """Write the roadmap to ``path`` (.npz) atomically (temp file + ``os.replace``)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=p.name + ".", suffix=".tmp", dir=p.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(
                    f,
                    key=np.array(self.key),
                    format_version=np.array(FORMAT_VERSION),
                    build_stats=np.array(json.dumps(self.build_stats)),
                    **{name: getattr(self, name) for name in _ARRAYS},
                )
                f.flush()
                os.fsync(f.fileno())
            os.chmod(tmp, 0o644)  # mkstemp makes 0600; a cache file is shared data
            os.replace(tmp, p)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise

    @classmethod
    def load(
        cls,
        path: str | Path,
        robot: RobotModel,
        grid: VoxelGrid,
        obstacles: StaticObstacles,
        config: RoadmapConfig | None = None,
        *,
        extra_configs: ArrayLike | None = None,
        description_sha256: str = "",
    ) -> Roadmap:
        """Load a cached roadmap, checking that it was built for exactly these inputs.

        Raises:
            RoadmapCacheError: missing, unreadable, damaged, or built for other inputs.
        """
        cfg = config or RoadmapConfig()
        extra = (
            None
            if extra_configs is None
            else np.asarray(extra_configs, dtype=np.float64).reshape(-1, int(robot.nq))
        )
        want = cls.cache_key(robot, grid, obstacles, cfg, extra, description_sha256)
        p = Path(path)
        if not p.is_file():
            raise RoadmapCacheError(p, "no such file")
        try:
            with open(p, "rb") as f:
                raw = f.read()
            with np.load(io.BytesIO(raw), allow_pickle=False) as z:
                if int(z["format_version"]) != FORMAT_VERSION:
                    raise RoadmapCacheError(
                        p, f"format version {int(z['format_version'])}, expected {FORMAT_VERSION}"
                    )
                key = str(z["key"])
                if key != want:
                    raise RoadmapCacheError(
                        p, "built for another robot / cell / parameter set (key mismatch)"
                    )
                arrays = {name: z[name] for name in _ARRAYS}
                stats = json.loads(str(z["build_stats"]))
        except RoadmapCacheError:
            raise
        except Exception as exc:  # zipfile.BadZipFile, KeyError, ValueError, EOFError, OSError ...
            raise RoadmapCacheError(p, f"unreadable ({type(exc).__name__}: {exc})") from None
        try:
            return cls(robot, grid, obstacles, cfg, key, arrays, stats, from_cache=True)
        except RoadmapCacheError as exc:
            raise RoadmapCacheError(p, exc.problem) from None
        except (ValueError, IndexError, TypeError) as exc:
            raise RoadmapCacheError(p, f"inconsistent arrays ({exc})") from None

    @classmethod
    def load_or_build(
        cls,
        path: str | Path,
        robot: RobotModel,
        grid: VoxelGrid,
        obstacles: StaticObstacles,
        config: RoadmapConfig | None = None,
        *,
        extra_configs: ArrayLike | None = None,
        progress: ProgressFn | None = None,
        description_sha256: str = "",
        force: bool = False,
    ) -> Roadmap:
        """Load ``path`` if it matches, else build and save it (``force``: always rebuild).

        ``roadmap.from_cache`` tells which happened; ``roadmap.build_stats['cache_problem']``
        says why a file was not used.
        """
        problem = "forced rebuild" if force else ""
        if not force:
            try:
                return cls.load(
                    path, robot, grid, obstacles, config,
                    extra_configs=extra_configs, description_sha256=description_sha256,
                )  # fmt: skip
            except RoadmapCacheError as exc:
                problem = exc.problem
        rm = cls.build(
            robot, grid, obstacles, config,
            extra_configs=extra_configs, progress=progress, description_sha256=description_sha256,
        )  # fmt: skip
        rm.build_stats["cache_problem"] = problem
        rm.save(path)
        return rm

    # ------------------------------------------------------------------ online
    def invalidate(self, occupied: ArrayLike) -> InvalidationStats:
        """Mask the vertices and edges that need an occupied voxel.

        Args:
            occupied: boolean mask (n_voxels,) or flat voxel ids (any order; duplicates and
                ids outside the grid are tolerated — the latter ignored).

        Returns:
            counts (also kept as ``last_invalidation``). ``vertex_valid`` / ``edge_valid`` are
            updated in place; the held-part clearance flags apply while the robot holds a part.
        """
        occ = np.asarray(occupied)
        nv = self.grid.n_voxels
        if occ.dtype == np.bool_:
            if occ.shape != (nv,):
                raise MultiflexError(f"occupancy mask must have shape ({nv},), got {occ.shape}")
            np.copyto(self._occ_mask, occ)
            idx = np.flatnonzero(occ)
        else:
            idx = np.asarray(occ, dtype=np.int64).reshape(-1)
            if idx.size and (idx.min() < 0 or idx.max() >= nv):
                idx = idx[(idx >= 0) & (idx < nv)]
            self._occ_mask[:] = False
            self._occ_mask[idx] = True
        self._occ_idx = idx
        self._occ_index = None
        holding = bool(
            np.any(np.asarray(self.robot.capsule_active, dtype=bool) & self._col.build_optional)
        )
        vs = self.vertex_ok_holding if holding else self._all_true_v
        es = self.edge_ok_holding if holding else self._all_true_e
        nb_v, nb_e, n_vv, n_ev = _invalidate_kernel(
            idx, self.vox2vert_indptr, self.vox2vert, self.vox2edge_indptr, self.vox2edge, self.edges,
            vs, es, self._vert_blocked, self._edge_blocked, self.vertex_valid, self.edge_valid,
        )  # fmt: skip
        self.last_invalidation = InvalidationStats(int(idx.size), nb_v, nb_e, n_vv, n_ev)
        return self.last_invalidation

    @property
    def occupied_mask(self) -> NDArray[np.bool_]:
        """The occupancy of the last :meth:`invalidate` (read-only view)."""
        v = self._occ_mask.view()
        v.flags.writeable = False
        return v

    def _hit_index(self) -> OccupancyIndex | None:
        """The occupancy index for local hit tests (built once per invalidation; None if empty)."""
        if self._occ_idx.size == 0:
            return None
        if self._occ_index is None:
            self._occ_index = OccupancyIndex(self.grid, self._occ_mask)
        return self._occ_index

    def segment_free(self, q_a: ArrayLike, q_b: ArrayLike, margin_m: float | None = None) -> bool:
        """Whether the straight joint segment is free of statics and of the current occupancy."""
        m = self.config.margin_m if margin_m is None else float(margin_m)
        mask = self._hit_index()
        return self._col.segment_free(
            np.asarray(q_a, dtype=np.float64),
            np.asarray(q_b, dtype=np.float64),
            m,
            mask,
            self.config.max_refine,
        )

    def _check_input(self, q: ArrayLike, what: str) -> tuple[NDArray[np.float64] | None, str]:
        nq = int(self.robot.nq)
        try:
            a = np.array(q, dtype=np.float64)
        except (TypeError, ValueError):
            return None, f"{what} is not numeric"
        if a.shape != (nq,):
            return None, f"{what} must have shape ({nq},), got {a.shape}"
        if not np.all(np.isfinite(a)):
            return None, f"{what} is not finite"
        q_min = np.asarray(self.robot.q_min)
        q_max = np.asarray(self.robot.q_max)
        bad = np.flatnonzero((a < q_min - _LIMIT_TOL) | (a > q_max + _LIMIT_TOL))
        if bad.size:
            j = int(bad[0])
            return None, (
                f"{what}: joint {j + 1} = {a[j]:.4f} rad is outside its limits [{q_min[j]:.4f}, {q_max[j]:.4f}] rad"
            )
        return np.clip(a, q_min, q_max), ""

    def plan(
        self, q_start: ArrayLike, q_goal: ArrayLike, occupied: ArrayLike | None = None
    ) -> PlanResult:
        """Find a collision-free joint path from ``q_start`` to ``q_goal``.

        Args:
            q_start: (nq,) start configuration [rad] (usually the measured one).
            q_goal: (nq,) goal configuration [rad].
            occupied: occupancy (mask or ids) to :meth:`invalidate` with first; None keeps
                the last one.

        Returns:
            :class:`PlanResult`; the path (m, nq) starts at ``q_start`` and ends at ``q_goal``.
        """
        stats = PlanStats()
        nq = int(self.robot.nq)
        empty = np.zeros((0, nq))
        fk0 = self._col.fk_evals
        qs, msg = self._check_input(q_start, "start")
        if qs is None:
            return PlanResult(PlanStatus.INVALID_INPUT, empty, stats, msg)
        qg, msg = self._check_input(q_goal, "goal")
        if qg is None:
            return PlanResult(PlanStatus.INVALID_INPUT, empty, stats, msg)
        if occupied is not None:
            self.invalidate(occupied)
        stats.vertices_valid = self.last_invalidation.vertices_valid
        stats.edges_valid = self.last_invalidation.edges_valid
        mask = self._hit_index()
        col = self._col
        em = float(self.config.endpoint_margin_m)

        def done(status: PlanStatus, path: NDArray[np.float64], message: str = "") -> PlanResult:
            stats.fk_evals = col.fk_evals - fk0
            if status == PlanStatus.OK:
                stats.path_length = float(
                    np.linalg.norm(np.diff(path, axis=0) * self.weights, axis=1).sum()
                )
            return PlanResult(status, path, stats, message)

        why = col.config_check(qs, em, mask)
        if why:
            return done(PlanStatus.START_IN_COLLISION, empty, f"start configuration {why}")
        why = col.config_check(qg, em, mask)
        if why:
            return done(PlanStatus.GOAL_IN_COLLISION, empty, f"goal configuration {why}")

        def free(a: NDArray[np.float64], b: NDArray[np.float64], margin: float) -> bool:
            stats.local_checks += 1
            ok = col.segment_free(a, b, margin, mask, self.config.max_refine)
            if not ok:
                stats.local_checks_failed += 1
            return ok

        # direct connection
        if free(qs, qg, em):
            stats.direct = True
            stats.raw_waypoints = 2
            return done(PlanStatus.OK, np.stack([qs, qg]))

        path = self._astar(qs, qg, em, free, stats)
        if path is None:
            return done(
                PlanStatus.NO_PATH, empty, "no path on the roadmap under the current occupancy"
            )
        stats.raw_waypoints = path.shape[0]
        path = self._unwrap(path, em, free, stats)
        path = self._shortcut(path, em, free, stats)
        return done(PlanStatus.OK, path)

    # ------------------------------------------------------------------ search
    def _nearest_valid(self, q: NDArray[np.float64], n: int) -> list[tuple[int, float]]:
        N = self.n_vertices
        k = min(N, max(4 * n, 32))
        while True:
            d, idx = self._tree.query(q * self.weights, k=k)
            d = np.atleast_1d(d)
            idx = np.atleast_1d(idx)
            sel = [
                (int(i), float(di))
                for i, di in zip(idx, d, strict=True)
                if i < N and self.vertex_valid[i]
            ]
            if len(sel) >= n or k >= N:
                return sel[:n]
            k = min(N, 4 * k)

    def _astar(
        self,
        qs: NDArray[np.float64],
        qg: NDArray[np.float64],
        em: float,
        free: Callable[[NDArray[np.float64], NDArray[np.float64], float], bool],
        stats: PlanStats,
    ) -> NDArray[np.float64] | None:
        """A* (numba) with lazily checked start / goal connections.

        The search treats the local edges start → candidate and candidate → goal as free; only
        the two on the best path found are collision-checked, a failing one is dropped and the
        search repeated (at most ``2 · n_connect`` times).
        """
        N = self.n_vertices
        n_connect = int(self.config.n_connect)
        start_c = self._nearest_valid(qs, n_connect)
        goal_c = self._nearest_valid(qg, n_connect)
        if not start_c or not goal_c:
            return None
        h = np.linalg.norm(self._qw - qg * self.weights, axis=1)
        s_ids = np.array([v for v, _ in start_c], dtype=np.int64)
        s_cost = np.array([d for _, d in start_c], dtype=np.float64)
        g_cost = np.full(N, np.inf)
        for v, d in goal_c:
            g_cost[v] = d
        s_ok: dict[int, bool] = {}
        g_ok: dict[int, bool] = {}
        parent = np.empty(N, dtype=np.int64)
        Q = self.q
        for _ in range(2 * n_connect + 1):
            keep = np.array([s_ok.get(int(v), True) for v in s_ids], dtype=bool)
            if not keep.any() or not np.isfinite(g_cost).any():
                return None
            last, expanded, pushed = _astar_kernel(
                self._adj_ptr, self._adj_nbr, self._adj_edge, self._adj_len, self.edge_valid,
                h, s_ids[keep], s_cost[keep], g_cost, parent,
            )  # fmt: skip
            stats.expanded += int(expanded)
            stats.pushed += int(pushed)
            if last < 0:
                return None
            ids = [int(last)]
            while parent[ids[-1]] >= 0:
                ids.append(int(parent[ids[-1]]))
            ids.reverse()
            first = ids[0]
            if first not in s_ok:
                s_ok[first] = free(qs, Q[first], em)
            if not s_ok[first]:
                continue
            if last not in g_ok:
                g_ok[last] = free(Q[last], qg, em)
            if not g_ok[last]:
                g_cost[last] = np.inf
                continue
            return np.concatenate([qs[None], Q[ids], qg[None]], axis=0)
        return None

    def _unwrap(
        self,
        path: NDArray[np.float64],
        em: float,
        free: Callable[[NDArray[np.float64], NDArray[np.float64], float], bool],
        stats: PlanStats,
    ) -> NDArray[np.float64]:
        """Take each intermediate waypoint's joints by the shorter way round.

        A revolute joint at ``q`` and at ``q ± 2π`` puts every link in the same place, and a
        joint whose range exceeds a turn (a wrist) samples both; the roadmap's metric weights
        the wrist lightly, so A* may route through a vertex a turn away and wind the wrist
        out and back (17 rad of wrist travel on a 3-waypoint path, 11 s for a 2.6 s move).
        Per joint, the intermediate waypoints' values are chosen among ``q``, ``q ± 2π``
        (within the limits) to minimise the joint's total travel (a shortest path over the
        waypoints, start and goal fixed: a section of the path a whole turn away is moved
        back as one); the unwrapped path is kept only if every segment it changed is free
        (checked like the shortcuts), else the A* path stands.
        """
        m = path.shape[0]
        if m <= 2:
            return path
        lo, hi = self.robot.q_min, self.robot.q_max
        turn = 2.0 * np.pi
        P = path.copy()
        offs = (-turn, 0.0, turn)
        for j in range(P.shape[1]):
            # Viterbi over the waypoints: cost[i, s] = least travel to waypoint i at offset s
            cost = np.full((m, 3), np.inf)
            back = np.zeros((m, 3), dtype=np.int64)
            cost[0, 1] = 0.0
            for i in range(1, m):
                for si, o in enumerate(offs):
                    if i == m - 1 and si != 1:
                        continue  # the goal is fixed
                    v = path[i, j] + o
                    if not lo[j] <= v <= hi[j]:
                        continue
                    for sp, op in enumerate(offs):
                        c = cost[i - 1, sp] + abs(v - (path[i - 1, j] + op))
                        if c < cost[i, si]:
                            cost[i, si] = c
                            back[i, si] = sp
            if not np.isfinite(cost[m - 1, 1]):
                continue
            si = 1
            for i in range(m - 1, 0, -1):
                P[i, j] = path[i, j] + offs[si]
                si = int(back[i, si])
        if np.array_equal(P, path):
            return path
        for i in range(m - 1):
            if np.array_equal(P[i], path[i]) and np.array_equal(P[i + 1], path[i + 1]):
                continue
            margin = em if (i == 0 or i + 1 == m - 1) else self.config.margin_m
            if not free(P[i], P[i + 1], margin):
                return path
        stats.unwrapped = int(np.any(P != path, axis=1).sum())
        return P

    def _shortcut(
        self,
        path: NDArray[np.float64],
        em: float,
        free: Callable[[NDArray[np.float64], NDArray[np.float64], float], bool],
        stats: PlanStats,
    ) -> NDArray[np.float64]:
        """Greedy farthest-first shortcutting with a check budget (deterministic).

        From each kept waypoint, the farthest later waypoint reachable by a free straight
        segment is kept next (the direct start → goal segment is known to be blocked).
        """
        m = path.shape[0]
        budget = int(self.config.shortcut_checks)
        if m <= 2 or budget <= 0:
            return path
        keep = [0]
        i = 0
        while i < m - 1:
            nxt = i + 1
            j = m - 1
            while j > i + 1 and budget > 0:
                if i == 0 and j == m - 1:  # the direct segment, known to be blocked
                    j -= 1
                    continue
                margin = em if (i == 0 or j == m - 1) else self.config.margin_m
                budget -= 1
                stats.shortcut_checks += 1
                if free(path[i], path[j], margin):
                    nxt = j
                    break
                j -= 1
            keep.append(nxt)
            i = nxt
        stats.shortcuts = m - len(keep)
        return path[keep]


def _components(n: int, edges: NDArray[np.int32]) -> int:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if n == 0:
        return 0
    g = coo_matrix((np.ones(edges.shape[0]), (edges[:, 0], edges[:, 1])), shape=(n, n))
    return int(connected_components(g, directed=False)[0])


def _largest_component(n: int, edges: NDArray[np.int32]) -> int:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if n == 0:
        return 0
    g = coo_matrix((np.ones(edges.shape[0]), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    return int(np.bincount(lab).max())
