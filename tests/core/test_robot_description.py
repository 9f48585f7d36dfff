"""multiflex_core.robot_description: the one reader of robot description TOML (no Pinocchio)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from multiflex_core.errors import ConfigError
from multiflex_core.robot_description import MAX_NQ, read_description, read_joint_limits

ROBOTS = Path(__file__).resolve().parents[2] / "deploy" / "robots"


def test_reads_both_repository_robots() -> None:
    v = read_description(ROBOTS / "viper650.toml")
    p = read_description(ROBOTS / "panda.toml")
    assert (v.nq, p.nq) == (6, 7)
    assert v.urdf == (ROBOTS / "viper650.urdf").resolve() and v.tool_link == "tcp"
    assert p.held_part is not None and p.held_max_radius == 0.05
    assert [c.name for c in v.capsules][:2] == ["base", "column"]
    np.testing.assert_allclose(np.degrees(v.limits.q_max[:2]), [170.0, 45.0])
    assert v.cartesian_limits == {} and p.cartesian_limits["rotation_velocity_rad_s"] == 2.5
    # the emulator's fast path reads the same limits
    lim = read_joint_limits(ROBOTS / "panda.toml")
    assert lim.nq == 7
    np.testing.assert_array_equal(lim.ddq_max, p.limits.ddq_max)


def _variant(tmp_path: Path, edit) -> Path:
    text = (ROBOTS / "panda.toml").read_text()
    out = tmp_path / "robot.toml"
    out.write_text(edit(text))
    return out


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        # a joint list and limits of different lengths
        (lambda t: t.replace('"panda_joint7",\n]', "]"), "expected 6 finite numbers"),
        (lambda t: t.replace("q_max_deg = [166.003062,", "q_max_deg = ["), "expected 7 finite"),
        (lambda t: t.replace("[limits]", "[limitz]"), "limits"),
        (lambda t: t.replace("joints = [", 'joints = ["j0", "j00", "j000", "j0000", "j00000", "j000000", '), f"1..{MAX_NQ} joint names"),
        (lambda t: t.replace("translation_velocity_m_s = 1.7", "translation_velocity_m_s = -1.7"), "cartesian"),
        (lambda t: t.replace('name = "wrist"', 'name = "flange"'), "duplicate"),
        (lambda t: t.replace("radius = 0.070", "radius = true"), "radius"),
        (lambda t: t.replace("max_radius = 0.050", "max_radius = 0.030"), "max_radius"),
        (lambda t: t.replace('tool_link = "panda_hand_tcp"', "tool_link = 3"), "tool_link"),
        (lambda t: t + "\n[[[", "TOML"),
    ],
)  # fmt: skip
def test_malformed_descriptions_are_config_errors(tmp_path: Path, edit, match: str) -> None:
    p = _variant(tmp_path, edit)
    with pytest.raises(ConfigError, match=match):
        read_description(p)


def test_limits_reader_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read the robot description: file not found"):
        read_joint_limits(tmp_path / "missing.toml")
    p = tmp_path / "limits.toml"
    # no [robot] table: nq from q_min_deg; every list must match it
    p.write_text(
        "[limits]\nq_min_deg = [-1, -1]\nq_max_deg = [1, 1]\n"
        "dq_max_deg_s = [1, 1]\nddq_max_deg_s2 = [1, 1, 1]\n"
    )
    with pytest.raises(ConfigError, match="ddq_max_deg_s2.*expected 2 finite"):
        read_joint_limits(p)
    assert read_joint_limits(p, {"ddq_max_deg_s2": [5.0, 5.0]}).nq == 2
    p.write_text("[limits]\nq_min_deg = []\n")
    with pytest.raises(ConfigError, match=f"1..{MAX_NQ} numbers"):
        read_joint_limits(p)
