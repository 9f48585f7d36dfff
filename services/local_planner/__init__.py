"""The RT local-planner process: one loop thread for every robot of a cell.

* :mod:`.rt_loop` — :class:`~.rt_loop.RTLoop`, the real-time thread (absolute deadlines,
  controller links, plan slots, outbound ring, timing histograms), and
  :class:`~.rt_loop.PlanInbox`, where plans are validated on arrival;
* :mod:`.service` — :class:`~.service.LocalPlannerService`, the asyncio + Zenoh shell
  (plan subscribers, state / event / telemetry publishers, liveliness, shutdown);
* ``python -m services.local_planner`` — flags, config, RT setup, run.
"""
