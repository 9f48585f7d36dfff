"""``multiflex soak``: the whole stack under the supervisor for a while, with a timing report.

Its histograms are :class:`multiflex_core.histogram.Histogram` s with 0.78 % resolution
(``Histogram(8, 44)``, memory independent of duration); figures from them are
``summary_us(MIN_FIELDS, ndigits=3)``.

Modules:

* :mod:`.emu` — ``python -m services.soak.emu``: the controller emulator of
  :mod:`controller_emu` with a recording tap (high-resolution inter-arrival histogram,
  status / session timeline, setpoint-jump figures, periodic snapshots);
* :mod:`.manifest` — the soak's process manifest, derived from ``deploy/manifest.toml``;
* :mod:`.jobs` — the soak job (reactive tours, crossing routes, a shared station);
* :mod:`.runner` — start the stack, keep it busy, sample it, stop it, collect;
* :mod:`.report` — ``report.json``, the one-line JSON figures, PNG plots;
* :mod:`.fuzz` — bad-input generators shared by the decoder fuzz tests and bench.
"""
