"""The non-real-time planner process: Task Planner, Motion Coordinator and Global Planners
behind a Zenoh job queryable, with a durable job journal (``python -m services.planner``)."""

from services.planner.service import PlannerService, PlannerServiceConfig

__all__ = ["PlannerService", "PlannerServiceConfig"]
