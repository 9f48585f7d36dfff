"""The soak job: short reactive tours that keep both arms moving, one shared station.

Each robot visits the approach pose above its own brush (8 cm up), an offset joint
configuration, and returns home, with short holds; then both visit the shared feeder (the
robot of lower priority waits for the other: a goal overlap) and return home. All
sub-tasks are RM / Idle (collision constraints on), so the loop computes collision rows
the whole time and the Motion Coordinator reserves goals and makes a robot wait. In
simulation on the deburring cell (``multiflex simulate``): 8.4 s per job, one wait,
minimum separation 0.20 m (tours through the camera stations, whose horizontal tool
poses flip the wrist, came within 2 cm of the other arm and are avoided).

For a cell without brush stations the tour uses joint-space goals near home only.
"""

from __future__ import annotations

from typing import Any

__all__ = ["soak_job"]

_OFFSETS_DEG = ((25.0, 12.0, -18.0, 20.0, -15.0, 30.0), (-20.0, 8.0, -12.0, -15.0, 10.0, -25.0))


def soak_job(cell: Any, approach_z: float = 0.08, hold_s: float = 0.3) -> dict[str, Any]:
    """The soak job for ``cell`` (a :class:`multiflex_core.cell.CellConfig`) as a job map.

    Args:
        cell: the loaded cell (robots with ``home_deg``, stations).
        approach_z: height of the approach poses above the stations [m].
        hold_s: hold at each tour stop [s].
    """
    stations = set(cell.station_names)
    tasks: list[dict[str, Any]] = []
    tour_ids = []
    for r in cell.robots:
        home = [float(x) for x in r.home_deg]
        goals: list[dict[str, Any]] = []
        if f"brush_{r.name}" in stations:
            goals.append({"station": f"brush_{r.name}", "offset_z": approach_z})
        for off in _OFFSETS_DEG[: 3 - len(goals) - 1]:
            goals.append({"joints_deg": [h + d for h, d in zip(home, off, strict=True)]})
        subtasks: list[dict[str, Any]] = []
        for g in goals:
            subtasks.append({"type": "RM", "goal": g})
            subtasks.append({"type": "Idle", "duration_s": hold_s})
        subtasks.append({"type": "RM", "goal": {"joints_deg": home}})
        tid = f"{r.name}_tour"
        tour_ids.append(tid)
        tasks.append({"id": tid, "robots": [r.name], "subtasks": subtasks})
    if "feeder" in stations:
        for r in cell.robots:  # both want the feeder: the coordinator makes one wait
            tasks.append(
                {
                    "id": f"{r.name}_feeder",
                    "robots": [r.name],
                    "depends_on": tour_ids,
                    "subtasks": [
                        {"type": "RM", "goal": {"station": "feeder", "offset_z": approach_z}},
                        {"type": "Idle", "duration_s": hold_s},
                        {"type": "RM", "goal": {"joints_deg": [float(x) for x in r.home_deg]}},
                    ],
                }
            )
    return {
        "job": {"name": "soak", "description": "soak: reactive tours and a shared station"},
        "tasks": tasks,
    }
