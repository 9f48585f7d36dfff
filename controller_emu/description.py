"""Joint limits for the emulator, read from a robot description TOML (``[limits]`` table).

The reader is the core's one light reader, :func:`multiflex_core.robot_description.read_joint_limits`
(tomllib only: no URDF, no Pinocchio), so an emulator starts in a fraction of a second. The
table, as in ``deploy/robots/viper650.toml`` (``nq`` values each; ``nq`` is the length of
``[robot].joints``)::

    [limits]
    q_min_deg = [...]
    q_max_deg = [...]
    dq_max_deg_s = [...]
    ddq_max_deg_s2 = [...]

:class:`multiflex_core.robot.RobotModel` reads the same table with the same reader (and checks
it against the URDF); the emulator and the simulation therefore share limits.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from multiflex_core.plant import PlantParams
from multiflex_core.robot_description import LIMIT_KEYS, read_joint_limits

__all__ = ["DEFAULT_DESCRIPTION", "LIMIT_KEYS", "load_plant_params"]

DEFAULT_DESCRIPTION = Path(__file__).resolve().parent.parent / "deploy" / "robots" / "viper650.toml"
"""The repository's Viper 650 description."""


def load_plant_params(
    path: str | Path,
    tau_s: float = 0.0,
    overrides_deg: Mapping[str, list[float] | None] | None = None,
) -> PlantParams:
    """Plant parameters from a robot description's ``[limits]`` table.

    Args:
        path: the robot description TOML.
        tau_s: servo time constant [s] (see :mod:`multiflex_core.plant`).
        overrides_deg: optional replacement values for any of :data:`LIMIT_KEYS` (degrees).

    Raises:
        ConfigError: file missing / not TOML / a limit missing or malformed.
    """
    lim = read_joint_limits(path, overrides_deg)
    return PlantParams(
        q_min=lim.q_min, q_max=lim.q_max, dq_max=lim.dq_max, ddq_max=lim.ddq_max, tau_s=tau_s
    )
