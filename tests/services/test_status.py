"""``multiflex status`` rendering: the running job's coordination counts are shown."""

from __future__ import annotations

from services.cli.status import render


def _report(counters: dict[str, int]) -> dict:
    return {
        "cell": "deburr",
        "alive": ["planner"],
        "robots": {},
        "telemetry": {"planner": {"stats": {}, "counters": counters}},
        "monitor": None,
        "jobs": [],
    }


def test_status_shows_waits_standoffs_and_deadlocks_of_the_running_job() -> None:
    text = render(
        _report(
            {
                "job.waits": 3,
                "job.standoffs_detected": 2,
                "job.standoffs_resolved": 1,
                "job.standoffs_unresolved": 1,
                "job.deadlocks_detected": 4,
                "job.escalations": 5,
            }
        )
    )
    line = next(ln for ln in text.splitlines() if "coordination" in ln)
    assert "waits 3" in line and "deadlocks 4" in line and "escalations 5" in line
    assert "detected 2 / resolved 1 / unresolved 1" in line


def test_status_without_a_running_job_has_no_coordination_line() -> None:
    assert "coordination" not in render(_report({"ready": 1}))
