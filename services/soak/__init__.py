"""``multiflex soak``: the whole stack under the supervisor for a while, with a timing report.

Modules:

* :mod:`.hist` — a fixed-size HdrHistogram-style histogram (memory independent of duration);
* :mod:`.emu` — ``python -m services.soak.emu``: the controller emulator of
  :mod:`controller_emu` with a recording tap (high-resolution inter-arrival histogram,
  status / session timeline, setpoint-jump figures, periodic snapshots);
* :mod:`.manifest` — the soak's process manifest, derived from ``deploy/manifest.toml``;
* :mod:`.jobs` — the soak job (reactive tours, crossing routes, a shared station);
* :mod:`.runner` — start the stack, keep it busy, sample it, stop it, collect;
* :mod:`.report` — ``report.json``, the one-line JSON figures, PNG plots;
* :mod:`.fuzz` — bad-input generators shared by the decoder fuzz tests and bench.
"""
