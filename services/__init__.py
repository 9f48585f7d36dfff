"""The processes of multiflex: thin asyncio + Zenoh shells around multiflex_core objects.

One package per process (``planner``, ``local_planner``, ``monitor``; ``recorder``), the
shared Zenoh plumbing one floor below them (``common``), the job client (``client``)
and the supervised-stack helper (``stack``) that the command line (``cli``), the soak
and the tests share, and the tools (``soak``, ``bench``, ``report``). Which may import
which: README "Architecture", held by ``tests/test_architecture.py``.
"""
