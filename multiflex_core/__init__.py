"""multiflex_core — the pure planning library of multiflex (the Multi-FLEX architecture).

Pure: arrays, config and state in, results out. Never imports asyncio, zenoh or
socket, never reads the wall clock (time comes from :mod:`multiflex_core.clock`),
draws random numbers only from an ``np.random.Generator`` it is handed.

The paper's boxes, as modules:

- Task Planner ........ :mod:`tasks` (job spec) and :mod:`task_planner` (DAG, BFS allocation)
- Motion Coordinator .. :mod:`coordinator`
- Global Planner ...... :mod:`roadmap` (dynamic roadmap) and :mod:`global_planner`
- Local Planner ....... :mod:`trajectory` (LSPB), :mod:`local_qp` (one-step QP), :mod:`local_planner`
- controller model .... :mod:`plant`
"""

__version__ = "0.1.0"
