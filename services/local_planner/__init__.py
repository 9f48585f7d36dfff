"""The RT local-planner process: one loop thread for every robot of a cell.

* :mod:`.rt_loop` — :class:`~.rt_loop.RTLoop`, the real-time thread (absolute deadlines or
  a controller's pace, plan slots, outbound ring, timing histograms);
* :mod:`.drivers` — the hardware-interface seam (``activate``, ``read``, ``write``,
  ``health``, ``deactivate``; a registry by name) and the ``emu_udp`` driver, which owns the
  controller datagram protocol and each robot's connection lifecycle;
* :mod:`.inbox` — :class:`~.inbox.PlanInbox`, where plans are validated on arrival;
* :mod:`.rt_setup` — CPU affinity, SCHED_FIFO, gc freeze, switch interval, mlock;
* :mod:`.service` — :class:`~.service.LocalPlannerService`, the asyncio + Zenoh shell
  (polled plan subscriptions, state / event / telemetry publishers, liveliness, shutdown);
* ``python -m services.local_planner`` — flags, config, drivers from the cell, run.
"""
