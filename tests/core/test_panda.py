"""The Franka Panda description (deploy/robots/panda.toml + panda.urdf), a 7-axis arm as data.

FK against the modified-DH table computed here by hand (independently of the URDF), the
capsules enclose every link frame's origin, IK round-trips, and the limits are Franka's.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from multiflex_core.robot import IKStatus, RobotModel
from multiflex_core.robot_description import read_description, read_joint_limits
from multiflex_core.voxels import BatchFK

REPO = Path(__file__).resolve().parents[2]
DESC = REPO / "deploy" / "robots" / "panda.toml"
HP = math.pi / 2
# Franka's modified DH table (a, d, alpha), joints 1..7; flange d = 0.107
DH = [(0.0, 0.333, 0.0), (0.0, 0.0, -HP), (0.0, 0.316, HP), (0.0825, 0.0, HP),
      (-0.0825, 0.384, -HP), (0.0, 0.0, HP), (0.088, 0.0, HP)]  # fmt: skip
READY = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _tr(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def dh_frames(q: np.ndarray, base: np.ndarray) -> list[np.ndarray]:
    """World poses of DH frames 1..7, the flange and the TCP (Craig's convention)."""
    T = base.copy()
    out = []
    for (a, d, alpha), qi in zip(DH, q, strict=True):
        T = T @ _rx(alpha) @ _tr(a, 0, 0) @ _rz(qi) @ _tr(0, 0, d)
        out.append(T)
    flange = T @ _tr(0, 0, 0.107)
    out.append(flange)
    out.append(flange @ _rz(-math.pi / 4) @ _tr(0, 0, 0.1034))  # the Franka Hand's TCP
    return out


@pytest.fixture(scope="module")
def panda() -> RobotModel:
    base = np.eye(4)
    base[:3, :3] = _rz(math.pi)[:3, :3]
    base[:3, 3] = (0.41, 0.0, 0.0)
    return RobotModel.load(DESC, "panda", base)


def test_description_is_seven_axes_with_frankas_limits(panda: RobotModel) -> None:
    assert panda.nq == 7 and len(panda.joint_names) == 7
    np.testing.assert_allclose(
        panda.q_max, [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973], atol=1e-7
    )
    np.testing.assert_allclose(
        panda.q_min, [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973], atol=1e-7
    )
    np.testing.assert_allclose(panda.dq_max, [2.175] * 4 + [2.61] * 3, atol=1e-7)
    np.testing.assert_allclose(panda.ddq_max, [15, 7.5, 10, 12.5, 15, 20, 20], atol=1e-6)
    d = read_description(DESC)
    assert d.nq == 7 and d.cartesian_limits["translation_velocity_m_s"] == 1.7
    lim = read_joint_limits(DESC)  # the emulator's reader: the same numbers
    np.testing.assert_array_equal(lim.q_max, panda.q_max)
    # base and column (on the J1 axis) never move: static for the other robots
    assert [panda.capsule_names[i] for i in np.flatnonzero(panda.fixed_capsules)] == [
        "base", "column",
    ]  # fmt: skip


def test_fk_matches_the_hand_computed_dh_table(panda: RobotModel) -> None:
    base = np.asarray(panda.base_in_world)
    # q = 0: the arm stands straight up; flange at (0.088, 0, 0.926) pointing down
    F = dh_frames(np.zeros(7), np.eye(4))[7]
    np.testing.assert_allclose(F[:3, 3], [0.088, 0.0, 0.926], atol=1e-12)
    np.testing.assert_allclose(F[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    # the "ready" pose: Franka's TCP (0.307, 0, 0.487) in the robot's base frame
    T = np.linalg.inv(base) @ panda.tool_pose(READY)
    np.testing.assert_allclose(T[:3, 3], [0.307, 0.0, 0.487], atol=1e-3)
    rng = np.random.default_rng(7)
    for q in [np.zeros(7), READY, *rng.uniform(panda.q_min, panda.q_max, (20, 7))]:
        frames = dh_frames(q, base)
        np.testing.assert_allclose(panda.tool_pose(q), frames[8], atol=1e-12)
        for j in range(7):
            X = panda.link_pose(f"panda_link{j + 1}", q)
            np.testing.assert_allclose(X, frames[j], atol=1e-12)
        np.testing.assert_allclose(panda.link_pose("panda_link8", q), frames[7], atol=1e-12)


def _inside(p: np.ndarray, caps: np.ndarray, radius: np.ndarray) -> float:
    """Largest depth of point p inside any capsule (negative: outside all) [m]."""
    a, b = caps[:, 0], caps[:, 1]
    ab = b - a
    t = np.clip(
        np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0, 1
    )
    d = np.linalg.norm(a + t[:, None] * ab - p, axis=1)
    return float(np.max(radius - d))


def test_capsules_enclose_every_link_frame_origin(panda: RobotModel) -> None:
    rng = np.random.default_rng(3)
    radius = np.asarray(panda.capsule_radius)
    arm = np.asarray(panda.capsule_active)  # the held-part slot is off
    for q in [np.zeros(7), READY, *rng.uniform(panda.q_min, panda.q_max, (40, 7))]:
        caps = panda.capsules(q)[arm]
        links = ["panda_link0", *(f"panda_link{j}" for j in range(1, 9)), "panda_hand"]
        for link in links:
            o = panda.link_pose(link, q)[:3, 3]
            assert _inside(o, caps, radius[arm]) > 0.03, (link, q)  # >= 3 cm inside
        # the fingers too (the TCP lies between the fingertips: the held-part slot covers it)
        for link in ("panda_leftfinger", "panda_rightfinger"):
            assert _inside(panda.link_pose(link, q)[:3, 3], caps, radius[arm]) > 0.0
        held = panda.held_capsule_index
        tcp = panda.link_pose("panda_hand_tcp", q)[:3, 3]
        assert _inside(tcp, panda.capsules(q)[[held]], radius[[held]]) > 0.0


def test_batch_fk_kernel_serves_seven_axes(panda: RobotModel) -> None:
    fk = BatchFK(panda)
    assert fk.fast  # the one kinematics kernel, validated against Pinocchio at construction
    Q = np.random.default_rng(1).uniform(panda.q_min, panda.q_max, (16, 7))
    ref = np.stack([panda.capsules(q) for q in Q])
    np.testing.assert_allclose(fk(Q), ref, atol=1e-12)


def test_ik_round_trips(panda: RobotModel) -> None:
    rng = np.random.default_rng(5)
    n_ok = 0
    for _ in range(25):
        q = rng.uniform(panda.q_min + 0.1, panda.q_max - 0.1)
        T = panda.tool_pose(q)
        seed = np.clip(q + rng.normal(0.0, 0.3, 7), panda.q_min, panda.q_max)
        res = panda.ik(T, seed)
        assert res.status == IKStatus.OK, res
        assert panda.within_limits(res.q)
        np.testing.assert_allclose(panda.tool_pose(res.q), T, atol=1e-6)
        n_ok += 1
    assert n_ok == 25
    # the ready pose from the home seed comes back unchanged (the seed is a solution)
    res = panda.ik(panda.tool_pose(READY), READY)
    assert res.ok and res.iterations == 0
    np.testing.assert_allclose(res.q, READY, atol=1e-12)
    # far out of reach: never converges, never raises (the reach test is for 6-axis wrists)
    far = np.eye(4)
    far[:3, 3] = (3.0, 0.0, 0.5)
    assert not panda.ik(far, READY, n_restarts=4).ok
