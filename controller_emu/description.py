"""Joint limits for the emulator, read from a robot description TOML (``[limits]`` table).

A light reader (tomllib only: no URDF, no Pinocchio), so an emulator starts in a
fraction of a second. The table, as in ``deploy/robots/viper650.toml``::

    [limits]
    q_min_deg = [...]        # 6 values
    q_max_deg = [...]
    dq_max_deg_s = [...]
    ddq_max_deg_s2 = [...]

:class:`multiflex_core.robot.RobotModel` reads the same table (and checks it against the
URDF); the emulator and the simulation therefore share limits.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np

from multiflex_core.errors import ConfigError
from multiflex_core.plant import PlantParams

__all__ = ["DEFAULT_DESCRIPTION", "LIMIT_KEYS", "load_plant_params"]

DEFAULT_DESCRIPTION = Path(__file__).resolve().parent.parent / "deploy" / "robots" / "viper650.toml"
"""The repository's Viper 650 description."""

LIMIT_KEYS = ("q_min_deg", "q_max_deg", "dq_max_deg_s", "ddq_max_deg_s2")


def load_plant_params(
    path: str | Path,
    tau_s: float = 0.0,
    overrides_deg: dict[str, list[float] | None] | None = None,
) -> PlantParams:
    """Plant parameters from a robot description's ``[limits]`` table.

    Args:
        path: the robot description TOML.
        tau_s: servo time constant [s] (see :mod:`multiflex_core.plant`).
        overrides_deg: optional replacement values for any of :data:`LIMIT_KEYS` (degrees).

    Raises:
        ConfigError: file missing / not TOML / a limit missing or malformed.
    """
    p = Path(path)
    try:
        with p.open("rb") as fh:
            doc = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(
            str(p), f"cannot read the robot description: {exc.strerror or exc}"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(p), f"not valid TOML: {exc}") from None
    limits = doc.get("limits")
    if not isinstance(limits, dict):
        raise ConfigError(
            f"{p.name}: [limits]", "missing (q_min_deg, q_max_deg, dq_max_deg_s, ddq_max_deg_s2)"
        )
    vals: dict[str, list[float]] = {}
    for key in LIMIT_KEYS:
        v = (overrides_deg or {}).get(key)
        if v is None:
            v = limits.get(key)
        where = f"{p.name}: [limits].{key}"
        if not isinstance(v, list) or len(v) != 6:
            raise ConfigError(where, f"expected a list of 6 numbers, got {v!r}")
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(float(x)):
                raise ConfigError(where, f"element {i} is not a finite number: {x!r}")
        vals[key] = [float(x) for x in v]
    return PlantParams(
        q_min=np.radians(vals["q_min_deg"]),
        q_max=np.radians(vals["q_max_deg"]),
        dq_max=np.radians(vals["dq_max_deg_s"]),
        ddq_max=np.radians(vals["ddq_max_deg_s2"]),
        tau_s=tau_s,
    )
