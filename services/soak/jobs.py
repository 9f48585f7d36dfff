"""The soak job: reactive tours that keep every arm moving, shared stations, crossing routes.

Each robot tours its own side — the approach pose above its brush (8 cm up), its camera
station (a horizontal tool pose: the wrist flips on the way), an offset joint
configuration — and returns home, with short holds. Then the robots *cross*: the first
one goes to the wheel while the second goes to the feeder (their routes pass each other
over the middle of the table), then they swap (each now reaches for the station the other
just left), then both want the feeder at once (the robot of lower priority waits for the
other: a goal overlap) and return home. Every sub-task is RM / Idle (collision constraints
on), so the loop computes collision rows the whole time, the robots avoid each other
reactively where their routes cross, and the Motion Coordinator reserves goals and makes a
robot wait.

History: an earlier version left out the camera stations (those tours came within 2 cm of
the other arm) and the crossing routes (two arms on crossing paths held each other at d_eq
for ever, a standoff the coordinator could not see). Both are back: a soak that steers
around what it found proves nothing. For a cell without these stations the tour uses
joint-space goals near home only.
"""

from __future__ import annotations

from typing import Any

__all__ = ["soak_job"]

_OFFSETS_DEG = ((25.0, 12.0, -18.0, 20.0, -15.0, 30.0), (-20.0, 8.0, -12.0, -15.0, 10.0, -25.0))


def _rm(goal: dict[str, Any]) -> dict[str, Any]:
    return {"type": "RM", "goal": goal}


def soak_job(cell: Any, approach_z: float = 0.08, hold_s: float = 0.3) -> dict[str, Any]:
    """The soak job for ``cell`` (a :class:`multiflex_core.cell.CellConfig`) as a job map.

    Args:
        cell: the loaded cell (robots with ``home_deg``, stations).
        approach_z: height of the approach poses above the stations [m].
        hold_s: hold at each tour stop [s].
    """
    stations = set(cell.station_names)
    hold = {"type": "Idle", "duration_s": hold_s}
    tasks: list[dict[str, Any]] = []
    tour_ids = []
    for r in cell.robots:
        home = [float(x) for x in r.home_deg]
        goals: list[dict[str, Any]] = []
        if f"brush_{r.name}" in stations:
            goals.append({"station": f"brush_{r.name}", "offset_z": approach_z})
        if f"camera_{r.name}" in stations:
            goals.append({"station": f"camera_{r.name}"})
        for off in _OFFSETS_DEG[: max(1, 3 - len(goals))]:
            goals.append({"joints_deg": [h + d for h, d in zip(home, off, strict=True)]})
        subtasks: list[dict[str, Any]] = []
        for g in goals:
            subtasks += [_rm(g), hold]
        subtasks.append(_rm({"joints_deg": home}))
        tid = f"{r.name}_tour"
        tour_ids.append(tid)
        tasks.append({"id": tid, "robots": [r.name], "subtasks": subtasks})
    shared = [s for s in ("wheel", "feeder") if s in stations]
    last = {r.name: tour_ids for r in cell.robots}
    if len(shared) == 2 and len(cell.robots) >= 2:
        # crossing: robot k goes to shared[k % 2] while the next goes to the other one, then
        # they swap; their routes pass each other over the middle
        for rnd in range(2):
            for k, r in enumerate(cell.robots):
                st = shared[(k + rnd) % 2]
                tid = f"{r.name}_cross{rnd + 1}"
                tasks.append(
                    {
                        "id": tid,
                        "robots": [r.name],
                        "depends_on": list(last[r.name]) if rnd == 0 else [last[r.name]],
                        "subtasks": [_rm({"station": st, "offset_z": approach_z}), hold],
                    }
                )
                last[r.name] = tid  # type: ignore[assignment]
    if "feeder" in stations:
        after = [t["id"] for t in tasks if t["id"].endswith("_cross2")] or tour_ids
        for r in cell.robots:  # all want the feeder: the coordinator makes the others wait
            tasks.append(
                {
                    "id": f"{r.name}_feeder",
                    "robots": [r.name],
                    "depends_on": after,
                    "subtasks": [
                        _rm({"station": "feeder", "offset_z": approach_z}),
                        hold,
                        _rm({"joints_deg": [float(x) for x in r.home_deg]}),
                    ],
                }
            )
    return {
        "job": {
            "name": "soak",
            "description": "soak: reactive tours, crossing routes, a shared station",
        },
        "tasks": tasks,
    }
