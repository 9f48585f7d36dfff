"""Shared infrastructure of the services: the asyncio <-> Zenoh bridge (one floor below the services)."""
