"""Ethernet-style robot-controller emulator (UDP): it knows only datagrams.

- :mod:`.controller` — the controller logic without I/O (sessions, setpoint limit
  checks, watchdog / protective stop, servo model :mod:`multiflex_core.plant`, counters,
  receive-side fault injection); runs in virtual time too.
- :mod:`.emulator` — :class:`~.emulator.ControllerEmulator`: that logic behind a UDP
  socket on 127.0.0.1, in its own steady-period thread.
- :mod:`.link` — :class:`~.link.ControllerLink`: the non-blocking UDP client the RT
  local-planner service uses.
- :mod:`.description` — joint limits from a robot description TOML.
- ``python -m controller_emu`` — one robot's emulator as a process.

The datagram layout lives in :mod:`multiflex_core.protocol.datagram`.
"""
