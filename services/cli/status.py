"""``multiflex status``: robots, current sub-tasks, waits, loop statistics, faults, health.

Listens to the running stack for ``--listen`` seconds (robot states, every service's
telemetry, the cell monitor), asks the liveliness of every process and the planner's
job statuses, reads the supervisor's state file when the run directory is local, and
prints one report (``--json`` for a machine-readable one).

Exit status: 0 the stack answered; 3 nothing of the cell is alive.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from services.cli.submit import add_common
from services.client import EXIT_OK, EXIT_UNREACHABLE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common(parser)
    parser.add_argument(
        "--listen", type=float, default=1.5, help="how long to collect messages [s] (default 1.5)"
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def _drain(subs: dict[str, Any], report: dict[str, Any]) -> None:
    """Take every waiting message of the subscriptions into the report (latest wins)."""
    from multiflex_core.errors import ProtocolError
    from multiflex_core.protocol import messages as m

    for kind, sub in subs.items():
        while (item := sub.get_nowait()) is not None:
            try:
                if kind == "state":
                    s = m.RobotStateMsg.decode(item.payload)
                    report["robots"][s.robot] = {
                        "status": s.status.value,
                        "plan_seq": s.plan_seq,
                        "progress": round(s.progress, 3),
                        "waiting": s.waiting,
                        "q_deg": [round(math.degrees(v), 2) for v in s.q],
                        "speed_rad_s": round(float(max(abs(v) for v in s.dq)), 4),
                    }
                elif kind == "telemetry":
                    t = m.Telemetry.decode(item.payload)
                    report["telemetry"][t.service] = {"stats": t.stats, "counters": t.counters}
                else:
                    mm = m.MonitorMsg.decode(item.payload)
                    report["monitor"] = {
                        "min_separation_m": mm.min_separation_m,
                        "min_clearance_m": mm.min_clearance_m,
                        "separation_pair": mm.separation_pair,
                        "clearance_pair": mm.clearance_pair,
                        "violations": mm.violations,
                    }
            except ProtocolError:
                continue


async def collect(bridge: Any, cell: str, listen_s: float, extra_s: float = 3.0) -> dict[str, Any]:
    """Gather the report's raw data from the stack.

    Listens ``listen_s``; a process that is alive but has not been heard from yet (a new
    session meshes with each peer directly, which takes a moment) gets up to ``extra_s``
    more.
    """
    import asyncio

    from multiflex_core.errors import ProtocolError
    from multiflex_core.protocol import keys
    from multiflex_core.protocol import messages as m

    subs = {
        "state": bridge.subscribe(keys.robot_state_all(cell)),
        "telemetry": bridge.subscribe(keys.telemetry_all(cell)),
        "monitor": bridge.subscribe(keys.monitor(cell)),
    }
    alive_task = asyncio.ensure_future(
        bridge.alive_tokens(keys.alive_all(cell), timeout_s=min(2.0, listen_s + 0.5))
    )
    jobs_task = asyncio.ensure_future(
        bridge.get(keys.job_status_all(cell), timeout_s=min(3.0, listen_s + 1.0))
    )
    report: dict[str, Any] = {"robots": {}, "telemetry": {}, "monitor": None}
    await asyncio.sleep(listen_s)
    alive = sorted(k.rsplit("/", 1)[-1] for k in await alive_task)
    for _ in range(int(extra_s / 0.25) + 1):
        _drain(subs, report)
        if all(n in report["telemetry"] for n in alive):
            break
        await asyncio.sleep(0.25)
    _drain(subs, report)
    for sub in subs.values():
        sub.undeclare()
    jobs = []
    for rep in await jobs_task:
        if rep.ok:
            try:
                st = m.JobStatus.decode(rep.payload)
            except ProtocolError:
                continue
            jobs.append(
                {
                    "job_id": st.job_id,
                    "state": st.state.value,
                    "progress": round(st.progress, 3),
                    "running": sorted(t for t, s in st.tasks.items() if s is m.TaskState.RUNNING),
                    "waiting": sorted(t for t, s in st.tasks.items() if s is m.TaskState.WAITING),
                    "failed": sorted(t for t, s in st.tasks.items() if s is m.TaskState.FAILED),
                    "reason": st.reason,
                }
            )
    jobs.sort(key=lambda j: j["job_id"])
    report.update(alive=alive, jobs=jobs)
    return report


def planner_view(telemetry: dict[str, Any], planner: str = "planner") -> dict[str, dict[str, Any]]:
    """Per robot: the planner's current task / sub-task / wait (from its telemetry counters)."""
    out: dict[str, dict[str, Any]] = {}
    counters = telemetry.get(planner, {}).get("counters", {})
    for k, v in counters.items():
        parts = k.split(".", 3)
        if len(parts) < 3 or parts[0] != "robot":
            continue
        r = parts[1]
        d = out.setdefault(r, {"task": "", "subtask": -1, "waiting": False})
        if parts[2] == "task" and len(parts) == 4:
            d["task"] = parts[3]
            d["subtask"] = int(v)
        elif parts[2] == "waiting":
            d["waiting"] = bool(v)
        elif parts[2] == "subtask":
            d["subtask"] = int(v)
    return out


def faults_of(report: dict[str, Any]) -> list[str]:
    """Everything that looks like a fault, in words."""
    out = []
    for r, s in sorted(report["robots"].items()):
        if s["status"] in ("fault", "disconnected"):
            out.append(f"robot {r}: {s['status']}")
    for svc, t in sorted(report["telemetry"].items()):
        for k, v in sorted(t["counters"].items()):
            if v and any(w in k for w in ("fault", "fail", "overrun", "miss", "lost", "violation")):
                out.append(f"{svc}: {k} = {v}")
    for j in report["jobs"]:
        if j["state"] == "failed":
            out.append(f"job {j['job_id']} failed: {j['reason']}")
    for name, c in sorted((report.get("supervisor") or {}).get("children", {}).items()):
        if c.get("state") == "failed" or (c.get("last_status") not in (None, 0)):
            out.append(
                f"process {name}: {c.get('state')} (last exit status {c.get('last_status')})"
            )
    return out


def render(report: dict[str, Any]) -> str:
    """The human-readable report."""
    lines = [f"cell {report['cell']}"]
    sup = report.get("supervisor") or {}
    children = sup.get("children", {})
    names = sorted(set(children) | set(report["alive"]))
    lines.append("processes:")
    if sup:
        lines.append(
            f"  supervisor pid {sup.get('pid')} running {sup.get('running')} port {sup.get('port')}"
        )
    for n in names:
        c = children.get(n, {})
        lines.append(
            f"  {n:<16} alive {'yes' if n in report['alive'] else 'NO ':<3}  state {c.get('state', '?'):<9}"
            f" pid {c.get('pid')}  starts {c.get('starts', '?')}  last exit {c.get('last_status')}"
        )
    pv = planner_view(report["telemetry"])
    lines.append("robots:")
    for r in sorted(set(report["robots"]) | set(pv)):
        s = report["robots"].get(r, {})
        p = pv.get(r, {})
        task = f"{p.get('task')}[{p.get('subtask')}]" if p.get("task") else "-"
        lines.append(
            f"  {r:<6} {s.get('status', 'no state'):<12} plan {s.get('plan_seq', '-')!s:<6}"
            f" progress {s.get('progress', '-')!s:<6} task {task:<18}"
            f" wait {'yes' if p.get('waiting') or s.get('waiting') else 'no'}"
            f"  q[deg] {s.get('q_deg', '-')}"
        )
    lines.append("jobs:")
    if not report["jobs"]:
        lines.append("  (none answered)")
    for j in report["jobs"]:
        extra = ""
        if j["running"]:
            extra += f" running {', '.join(j['running'])}"
        if j["waiting"]:
            extra += f" waiting {', '.join(j['waiting'])}"
        lines.append(f"  {j['job_id']} {j['state']:<9} {100 * j['progress']:5.1f} %{extra}")
    jc = {
        k.split(".", 1)[1]: v
        for k, v in report["telemetry"].get("planner", {}).get("counters", {}).items()
        if k.startswith("job.")
    }
    if jc:
        lines.append(
            f"  coordination (running job): waits {jc.get('waits', 0)}, standoffs detected "
            f"{jc.get('standoffs_detected', 0)} / resolved {jc.get('standoffs_resolved', 0)} / "
            f"unresolved {jc.get('standoffs_unresolved', 0)}, deadlocks {jc.get('deadlocks_detected', 0)}, "
            f"escalations {jc.get('escalations', 0)}"
        )
    lines.append("loop statistics:")
    for svc, t in sorted(report["telemetry"].items()):
        stats = ", ".join(f"{k} {v:g}" for k, v in sorted(t["stats"].items()))
        lines.append(f"  {svc}: {stats or '-'}")
    mon = report.get("monitor")
    if mon:

        def fmt(x: Any) -> str:
            return "-" if x is None else f"{x:.4f}"

        lines.append(
            f"monitor (last window): min separation {fmt(mon['min_separation_m'])} m "
            f"({mon.get('separation_pair') or '-'}), min clearance {fmt(mon['min_clearance_m'])} m "
            f"({mon.get('clearance_pair') or '-'}), violations so far {mon['violations']}"
        )
    faults = faults_of(report)
    lines.append("faults:" + ("" if faults else " none"))
    lines += [f"  {f}" for f in faults]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import asyncio

    from services.client import DEFAULT_RUN_DIR, resolve_cell_name, resolve_zenoh_config

    try:
        cell = resolve_cell_name(args.cell, args.run_dir)
    except ValueError as exc:
        print(f"multiflex status: {exc}", file=sys.stderr)
        return 2
    zcfg = resolve_zenoh_config(args.zenoh_config, args.run_dir)
    listen = max(0.2, min(float(args.listen), 60.0))

    async def main() -> dict[str, Any]:
        from services.common.bridge import Bridge

        async with Bridge.open(zcfg) as bridge:
            await asyncio.sleep(0.3)  # let the session join the mesh
            return await collect(bridge, cell, listen)

    report = asyncio.run(main())
    report["cell"] = cell
    rd = args.run_dir if args.run_dir is not None else DEFAULT_RUN_DIR
    try:
        from deploy.supervisor import read_control

        report["supervisor"] = read_control(rd)
    except Exception:
        report["supervisor"] = None
    report["faults"] = faults_of(report)
    print(json.dumps(report, indent=2) if args.json else render(report))
    return EXIT_OK if report["alive"] else EXIT_UNREACHABLE


__all__ = ["add_arguments", "collect", "faults_of", "planner_view", "render", "run"]
