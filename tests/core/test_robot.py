"""Tests of multiflex_core.robot (Viper 650 description, kinematics, capsules, IK).

DH <-> URDF convention checked here (viper650.md, standard DH
T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)):
    theta_i = q_i + offset_i,  offset = (0, 0, -pi, 0, 0, 0)   (URDF joint zero = DH zero),
    T6_DH(q) = T_link6(q) @ Rz(pi)   (DH flange frame vs the URDF link6 / flange frame),
    tool (TCP) = link6 @ Tz(0.120).
"""

from __future__ import annotations

import shutil
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from multiflex_core.errors import ConfigError, MultiflexError
from multiflex_core.robot import CapsuleSpec, IKResult, IKStatus, RobotModel

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "robots"
DESC = DEPLOY / "viper650.toml"
URDF = DEPLOY / "viper650.urdf"

DH_A = (0.075, 0.270, 0.090, 0.0, 0.0, 0.0)
DH_D = (0.335, 0.0, 0.0, 0.295, 0.0, 0.080)
DH_ALPHA = (-np.pi / 2, 0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, 0.0)
DH_OFFSET = (0.0, 0.0, -np.pi, 0.0, 0.0, 0.0)
TCP_Z = 0.120

Q_MIN_DEG = (-170, -190, -29, -190, -120, -360)
Q_MAX_DEG = (170, 45, 256, 190, 120, 360)
DQ_MAX_DEG = (328, 300, 375, 375, 375, 600)


def rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    T = np.eye(4)
    T[1:3, 1:3] = [[c, -s], [s, c]]
    return T


def trans(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def dh_flange(q: np.ndarray) -> np.ndarray:
    """Independent standard-DH forward kinematics of viper650.md (base frame -> DH frame 6)."""
    T = np.eye(4)
    for i in range(6):
        th = q[i] + DH_OFFSET[i]
        T = T @ rz(th) @ trans(0.0, 0.0, DH_D[i]) @ trans(DH_A[i], 0.0, 0.0) @ rx(DH_ALPHA[i])
    return T


def random_base(rng: np.random.Generator) -> np.ndarray:
    a = rng.uniform(-np.pi, np.pi)
    T = rz(a) @ trans(*rng.uniform(-1.0, 1.0, 3))
    return T


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.load(DESC, "r1", np.eye(4))


@pytest.fixture(scope="module")
def robot_moved() -> RobotModel:
    base = rz(0.7) @ trans(0.41, -0.2, 0.05)
    return RobotModel.load(DESC, "r2", base)


def seg_dist_upper(a0, a1, b0, b1, n: int = 60) -> float:
    """Upper bound (sampled) of the distance between two segments."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    pa = a0 + t * (a1 - a0)
    pb = b0 + t * (b1 - b0)
    return float(np.min(np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=2)))


# ------------------------------------------------------------------------ description


def test_load_limits_and_counts(robot: RobotModel) -> None:
    assert robot.name == "r1" and robot.nq == 6
    np.testing.assert_allclose(robot.q_min, np.deg2rad(Q_MIN_DEG))
    np.testing.assert_allclose(robot.q_max, np.deg2rad(Q_MAX_DEG))
    np.testing.assert_allclose(robot.dq_max, np.deg2rad(DQ_MAX_DEG))
    assert np.all(robot.ddq_max > np.deg2rad(300)) and np.all(robot.ddq_max < np.deg2rad(3000))
    # the URDF carries the same limits (rad)
    m = robot.pin_model
    np.testing.assert_allclose(m.lowerPositionLimit, robot.q_min, atol=1e-9)
    np.testing.assert_allclose(m.upperPositionLimit, robot.q_max, atol=1e-9)
    np.testing.assert_allclose(m.velocityLimit, robot.dq_max, atol=1e-9)
    assert robot.n_capsules == len(robot.capsule_names) == robot.capsule_radius.shape[0] == 12
    assert {"finger_left", "finger_right", "gripper_body", "held_part"} <= set(robot.capsule_names)
    assert robot.capsule_names[robot.held_capsule_index] == "held_part"
    assert all(isinstance(s, CapsuleSpec) for s in robot.capsule_specs)
    fixed = {n for n, f in zip(robot.capsule_names, robot.fixed_capsules, strict=True) if f}
    assert fixed == {"base", "column"}
    assert not robot.capsule_active[robot.held_capsule_index]
    assert robot.capsule_active.sum() == robot.n_capsules - 1
    for arr in (robot.q_min, robot.capsule_radius, robot.capsule_active, robot.fixed_capsules):
        assert not arr.flags.writeable


def test_within_limits_and_clip(robot: RobotModel) -> None:
    q = np.zeros(6)
    assert robot.within_limits(q)
    q[2] = -0.6  # below -29 deg
    assert not robot.within_limits(q)
    assert robot.within_limits(q, tol=0.1)
    c = robot.clip(q)
    assert robot.within_limits(c) and c[2] == pytest.approx(np.deg2rad(-29))


# ------------------------------------------------------------------------ kinematics


def test_fk_zero_pose(robot: RobotModel) -> None:
    T = robot.tool_pose(np.zeros(6))
    # q = 0: upper arm forward, forearm and flange up; wrist centre (0.255, 0, 0.630)
    np.testing.assert_allclose(T[:3, 3], [0.255, 0.0, 0.630 + 0.080 + TCP_Z], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-12)


def test_fk_matches_dh_table(robot: RobotModel, robot_moved: RobotModel) -> None:
    rng = np.random.default_rng(1)
    C = rz(np.pi)  # DH frame 6 in the URDF link6 frame
    base = robot_moved.base_in_world
    for _ in range(200):
        q = rng.uniform(robot.q_min, robot.q_max)
        T_dh = dh_flange(q)
        np.testing.assert_allclose(robot.link_pose("link6", q) @ C, T_dh, atol=1e-12)
        np.testing.assert_allclose(robot.tool_pose(q), T_dh @ C.T @ trans(0, 0, TCP_Z), atol=1e-12)
        np.testing.assert_allclose(
            robot_moved.tool_pose(q), base @ T_dh @ C.T @ trans(0, 0, TCP_Z), atol=1e-12
        )


def test_tool_frame_between_fingertips(robot: RobotModel) -> None:
    q = np.array([0.3, -0.8, 1.9, 0.4, -0.7, 1.1])
    T = robot.tool_pose(q)
    caps = robot.capsules(q)
    i_l = robot.capsule_names.index("finger_left")
    i_r = robot.capsule_names.index("finger_right")
    mid0 = 0.5 * (caps[i_l, 0] + caps[i_r, 0])
    mid1 = 0.5 * (caps[i_l, 1] + caps[i_r, 1])
    approach = T[:3, 2]
    # TCP on the line between the finger axes, z from the finger roots towards the tips
    np.testing.assert_allclose(np.cross(T[:3, 3] - mid0, mid1 - mid0), 0.0, atol=1e-12)
    s = (T[:3, 3] - mid0) @ (mid1 - mid0) / np.sum((mid1 - mid0) ** 2)
    assert 0.0 < s <= 1.0
    np.testing.assert_allclose(approach, (mid1 - mid0) / np.linalg.norm(mid1 - mid0), atol=1e-12)


def test_base_pose_moves_everything(robot: RobotModel, robot_moved: RobotModel) -> None:
    q = np.array([0.2, -1.0, 2.0, -0.3, 0.8, 0.1])
    B = robot_moved.base_in_world
    np.testing.assert_allclose(robot_moved.tool_pose(q), B @ robot.tool_pose(q), atol=1e-12)
    c0 = robot.capsules(q)
    c1 = robot_moved.capsules(q)
    np.testing.assert_allclose(c1, c0 @ B[:3, :3].T + B[:3, 3], atol=1e-12)


# ------------------------------------------------------------------------ capsules


def test_capsules_follow_link_frames(robot_moved: RobotModel) -> None:
    r = robot_moved
    rng = np.random.default_rng(2)
    for _ in range(20):
        q = rng.uniform(r.q_min, r.q_max)
        caps = r.capsules(q)
        for c, s in enumerate(r.capsule_specs):
            X = r.link_pose(s.link, q)
            np.testing.assert_allclose(caps[c, 0], X[:3, :3] @ s.p0 + X[:3, 3], atol=1e-12)
            np.testing.assert_allclose(caps[c, 1], X[:3, :3] @ s.p1 + X[:3, 3], atol=1e-12)
        r.update(q)
        np.testing.assert_allclose(r.capsules_cached(), caps, atol=0.0)


def test_capsules_move_with_q_and_base_is_fixed(robot_moved: RobotModel) -> None:
    r = robot_moved
    rng = np.random.default_rng(3)
    qs = rng.uniform(r.q_min, r.q_max, size=(50, 6))
    caps = np.array([r.capsules(q) for q in qs])
    spread = np.ptp(caps, axis=0).max(axis=(1, 2))  # per capsule, over configurations
    assert np.all(spread[r.fixed_capsules] < 1e-12)
    assert np.all(spread[~r.fixed_capsules] > 0.05)
    # a capsule on link k moves with some joint <= k and never with the joints beyond k
    q0 = np.clip(qs[0], r.q_min + 0.3, r.q_max - 0.3)
    c0 = r.capsules(q0)
    link_joint = {"base_link": 0, **{f"link{j}": j for j in range(1, 7)}}
    for c, s in enumerate(r.capsule_specs):
        k = link_joint.get(s.link, 6)  # gripper, fingers, tcp hang on link6
        moved = []
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = 0.2
            moved.append(np.abs(r.capsules(q0 + dq)[c] - c0[c]).max() > 1e-9)
        assert not any(moved[k:]), s.name
        assert any(moved) != bool(r.fixed_capsules[c]), s.name
    # capsules_cached is the same array every call, read-only
    r.update(q0)
    a = r.capsules_cached()
    assert a is r.capsules_cached() and not a.flags.writeable


def test_held_part_toggles() -> None:
    r = RobotModel.load(DESC, "r1", np.eye(4))
    h = r.held_capsule_index
    active_view = r.capsule_active  # other components keep views: they must stay current
    radius_view = r.capsule_radius
    assert not r.holding and not active_view[h]
    r.set_holding(True)
    assert r.holding and active_view[h]
    assert radius_view[h] == pytest.approx(r.held_radius_default)
    r.set_holding(True, part_radius=0.032)
    assert radius_view[h] == pytest.approx(0.032)
    r.set_holding(False)
    assert not r.holding and not active_view[h]
    assert active_view.sum() == r.n_capsules - 1
    with pytest.raises(ConfigError):
        r.set_holding(True, part_radius=r.held_radius_max + 0.01)
    with pytest.raises(ConfigError):
        r.set_holding(True, part_radius=0.0)
    # the held part sits between the fingers, on the TCP
    q = np.array([0.1, -0.5, 1.5, 0.2, 0.3, -0.4])
    caps = r.capsules(q)
    centre = 0.5 * (caps[h, 0] + caps[h, 1])
    np.testing.assert_allclose(centre, r.tool_pose(q)[:3, 3], atol=1e-12)


def test_adjacent_capsules_overlap_no_self_collision_model(robot: RobotModel) -> None:
    """The chain has no gaps: neighbouring capsules overlap at the joints.

    This is by design — multiflex computes no self-collision (the module documents it), so
    overlapping capsules of one robot are never a collision.
    """
    chain = [
        "base",
        "column",
        "shoulder",
        "upper_arm",
        "elbow",
        "forearm",
        "wrist",
        "flange",
        "gripper_body",
    ]
    idx = [robot.capsule_names.index(n) for n in chain]
    rng = np.random.default_rng(4)
    for q in [np.zeros(6), *rng.uniform(robot.q_min, robot.q_max, size=(20, 6))]:
        caps = robot.capsules(q)
        for a, b in zip(idx[:-1], idx[1:], strict=True):
            d = seg_dist_upper(caps[a, 0], caps[a, 1], caps[b, 0], caps[b, 1])
            assert d < robot.capsule_radius[a] + robot.capsule_radius[b]
        for f in ("finger_left", "finger_right"):
            i = robot.capsule_names.index(f)
            g = robot.capsule_names.index("gripper_body")
            d = seg_dist_upper(caps[i, 0], caps[i, 1], caps[g, 0], caps[g, 1])
            assert d < robot.capsule_radius[i] + robot.capsule_radius[g]
    assert not hasattr(robot, "self_collision")
    np.testing.assert_array_equal(robot.capsule_parent_joint, [0, 1, 1, 2, 3, 4, 5, 6, 6, 6, 6, 6])


# ------------------------------------------------------------------------ Jacobians


def _attached_point_fd(r: RobotModel, c: int, p_world: np.ndarray, q: np.ndarray) -> np.ndarray:
    link = r.capsule_specs[c].link
    X = r.link_pose(link, q)
    p_link = X[:3, :3].T @ (p_world - X[:3, 3])
    J = np.zeros((3, 6))
    h = 1e-6
    for k in range(6):
        dq = np.zeros(6)
        dq[k] = h
        Xp = r.link_pose(link, q + dq)
        Xm = r.link_pose(link, q - dq)
        J[:, k] = (Xp[:3, :3] @ p_link + Xp[:3, 3] - Xm[:3, :3] @ p_link - Xm[:3, 3]) / (2 * h)
    return J


def test_point_jacobians_match_finite_differences(robot_moved: RobotModel) -> None:
    r = robot_moved
    rng = np.random.default_rng(5)
    for _ in range(30):
        q = rng.uniform(r.q_min, r.q_max)
        r.update(q)
        caps = r.capsules_cached()
        m = 8
        cidx = rng.integers(0, r.n_capsules, size=m).astype(np.int64)
        t = rng.uniform(0.0, 1.0, size=(m, 1))
        pts = caps[cidx, 0] + t * (caps[cidx, 1] - caps[cidx, 0]) + rng.normal(0, 0.05, (m, 3))
        out = np.full((m, 3, 6), np.nan)
        r.point_jacobians(cidx, pts, out)
        for i in range(m):
            J_fd = _attached_point_fd(r, int(cidx[i]), pts[i], q)
            np.testing.assert_allclose(out[i], J_fd, atol=1e-8)
            np.testing.assert_allclose(r.point_jacobian(int(cidx[i]), pts[i]), out[i], atol=0.0)
    base = r.capsule_names.index("base")
    np.testing.assert_array_equal(r.point_jacobian(base, np.ones(3)), 0.0)
    with pytest.raises(IndexError):
        r.point_jacobian(r.n_capsules, np.zeros(3))


def test_point_drift_accelerations_match_finite_differences(robot_moved: RobotModel) -> None:
    """J̇q̇ of attached points: the second derivative of the point along q(t) = q + q̇·t."""
    r = robot_moved
    rng = np.random.default_rng(11)
    h = 1e-4
    worst = 0.0
    for _ in range(30):
        q = rng.uniform(r.q_min + 0.1, r.q_max - 0.1)
        dq = rng.uniform(-3.0, 3.0, 6)
        r.update(q)
        caps = r.capsules_cached()
        m = 6
        cidx = rng.integers(0, r.n_capsules, size=m).astype(np.int64)
        t = rng.uniform(0.0, 1.0, size=(m, 1))
        pts = caps[cidx, 0] + t * (caps[cidx, 1] - caps[cidx, 0]) + rng.normal(0, 0.05, (m, 3))
        out = np.full((m, 3), np.nan)
        r.point_drift_accelerations(cidx, pts, dq, out)
        for i in range(m):
            link = r.capsule_specs[int(cidx[i])].link
            X = r.link_pose(link, q)
            p_link = X[:3, :3].T @ (pts[i] - X[:3, 3])

            def at(
                s: float,
                link: str = link,
                p_link: np.ndarray = p_link,
                q: np.ndarray = q,
                dq: np.ndarray = dq,
            ) -> np.ndarray:
                Xs = r.link_pose(link, q + dq * s)
                return Xs[:3, :3] @ p_link + Xs[:3, 3]

            a_fd = (at(h) - 2.0 * at(0.0) + at(-h)) / (h * h)
            np.testing.assert_allclose(out[i], a_fd, atol=2e-4 * (1.0 + np.abs(a_fd).max()))
            worst = max(worst, float(np.abs(out[i]).max()))
    assert worst > 1.0  # the test exercised real centripetal terms, not only zeros
    base = r.capsule_names.index("base")
    out = np.full((1, 3), np.nan)
    r.point_drift_accelerations(np.array([base]), np.ones((1, 3)), np.ones(6), out)
    np.testing.assert_array_equal(out, 0.0)


def test_max_point_speed_bound(robot: RobotModel) -> None:
    r = robot
    r.set_holding(False)
    lever = r.max_point_speed_bound()
    assert lever.shape == (6,) and np.all(lever > 0.0)
    assert lever[0] < 1.2 and lever[5] < 0.3  # conservative, not absurd
    rng = np.random.default_rng(6)
    worst = 0.0
    for _ in range(300):
        q = rng.uniform(r.q_min, r.q_max)
        r.update(q)
        caps = r.capsules_cached()
        c = int(rng.integers(0, r.n_capsules))
        rad = r.held_radius_max if c == r.held_capsule_index else r.capsule_radius[c]
        n = rng.normal(size=3)
        n *= rad / np.linalg.norm(n)
        p = caps[c, 0] + rng.uniform() * (caps[c, 1] - caps[c, 0]) + n  # surface point
        dq = rng.normal(size=6)
        v = np.linalg.norm(r.point_jacobian(c, p) @ dq)
        bound = lever @ np.abs(dq)
        assert v <= bound + 1e-12
        worst = max(worst, v / bound)
    assert worst > 0.3  # the bound is not vacuous


def test_hot_path_does_not_allocate(robot: RobotModel) -> None:
    r = robot
    rng = np.random.default_rng(7)
    qs = rng.uniform(r.q_min, r.q_max, size=(200, 6))
    cidx = np.arange(8, dtype=np.int64)
    pts = np.zeros((8, 3))
    out = np.zeros((8, 3, 6))
    for q in qs[:5]:  # warm-up (kernels compiled / loaded)
        r.update(q)
        r.capsules_cached()
        r.point_jacobians(cidx, pts, out)
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for q in qs:
            r.update(q)
            caps = r.capsules_cached()
            r.point_jacobians(cidx, pts, out)
        cur, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert caps.shape == (r.n_capsules, 2, 3)
    assert cur - base < 256
    assert peak - base < 1024  # no (n,2,3) / (8,3,6) temporaries


# ------------------------------------------------------------------------ IK


def test_ik_random_reachable_poses(robot_moved: RobotModel) -> None:
    r = robot_moved
    rng = np.random.default_rng(8)
    n = 1000
    ok = 0
    pos_err = []
    rot_err = []
    for i in range(n):
        q_goal = rng.uniform(r.q_min, r.q_max)
        T = r.tool_pose(q_goal)
        # half from an unrelated seed (needs restarts), half deterministic seeds (rng=None)
        seed = rng.uniform(r.q_min, r.q_max)
        res = r.ik(T, seed, rng=rng if i % 2 == 0 else None)
        assert isinstance(res, IKResult)
        if res.status == IKStatus.OK:
            ok += 1
            assert r.within_limits(res.q)
            Tq = r.tool_pose(res.q)
            pos_err.append(np.linalg.norm(Tq[:3, 3] - T[:3, 3]))
            cos = np.clip((np.trace(Tq[:3, :3].T @ T[:3, :3]) - 1) / 2, -1, 1)
            rot_err.append(np.arccos(cos))
            assert res.position_error_m == pytest.approx(pos_err[-1], abs=1e-12)
        else:
            assert res.status in (IKStatus.NOT_CONVERGED, IKStatus.OUT_OF_LIMITS)
            assert r.within_limits(res.q)
    assert ok >= 0.99 * n, f"IK success {ok}/{n}"
    assert max(pos_err) < 1e-6
    assert max(rot_err) < 1e-5


def test_ik_prefers_solution_near_seed(robot: RobotModel) -> None:
    r = robot
    rng = np.random.default_rng(9)
    for _ in range(100):
        q_goal = rng.uniform(r.q_min + 0.2, r.q_max - 0.2)
        seed = q_goal + rng.normal(0.0, 0.05, 6)
        res = r.ik(r.tool_pose(q_goal), seed, rng=rng)
        assert res.ok and res.attempts == 1
        # same branch; near a singularity other q give the same pose, hence the slack
        assert np.linalg.norm(res.q - seed) <= np.linalg.norm(q_goal - seed) + 0.05
    # joint 6 spans 720 deg: the 2*pi-equivalent closest to the seed is returned
    q_goal = np.array([0.2, -1.2, 2.0, 0.3, 0.9, -2.0])
    res = r.ik(r.tool_pose(q_goal), q_goal + np.array([0, 0, 0, 0, 0, 2 * np.pi]) + 0.03)
    assert res.ok
    assert res.q[5] == pytest.approx(q_goal[5] + 2 * np.pi, abs=1e-5)


def test_ik_restarts_are_seeded_and_deterministic(robot: RobotModel) -> None:
    r = robot
    q_goal = np.array([-1.0, -2.3, 0.4, 1.9, -1.1, 3.0])
    T = r.tool_pose(q_goal)
    seed = np.array([0.8, -2.2, -0.3, -3.2, 1.3, 5.2])
    a = r.ik(T, seed)
    b = r.ik(T, seed)
    assert a.ok and a.attempts > 1  # the first attempt fails from this seed
    np.testing.assert_array_equal(a.q, b.q)
    c = r.ik(T, seed, rng=np.random.default_rng(10))
    d = r.ik(T, seed, rng=np.random.default_rng(10))
    assert c.ok
    np.testing.assert_array_equal(c.q, d.q)


def test_ik_failures_are_statuses(robot: RobotModel) -> None:
    r = robot
    far = np.eye(4)
    far[:3, 3] = (1.6, 0.0, 0.4)
    res = r.ik(far, np.zeros(6))
    assert res.status == IKStatus.UNREACHABLE and res.iterations == 0 and not res.ok
    # forearm folded beyond the joint-3 limit: the pose exists only outside the limits
    q_bad = np.array([0.0, 0.0, -1.2, 0.0, 0.0, 0.0])
    res = r.ik(r.tool_pose(q_bad), np.zeros(6))
    assert res.status == IKStatus.OUT_OF_LIMITS
    assert r.within_limits(res.q) and res.position_error_m > 1e-3
    res = r.ik(r.tool_pose(q_bad), np.zeros(6), n_unconstrained_probes=0)
    assert res.status == IKStatus.NOT_CONVERGED
    bad = np.eye(4)
    bad[0, 0] = np.nan
    assert r.ik(bad, np.zeros(6)).status == IKStatus.INVALID_INPUT
    assert r.ik(2.0 * np.eye(4), np.zeros(6)).status == IKStatus.INVALID_INPUT
    assert r.ik(np.eye(4), np.zeros(5)).status == IKStatus.INVALID_INPUT


# ------------------------------------------------------------------------ config errors


def _write_variant(tmp_path: Path, edit) -> Path:
    text = DESC.read_text()
    text = text.replace('urdf = "viper650.urdf"', f'urdf = "{URDF.as_posix()}"')
    p = tmp_path / "robot.toml"
    p.write_text(edit(text))
    return p


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda t: t.replace('link = "link4"', 'link = "link_4"'), "link_4"),
        (lambda t: t.replace('tool_link = "tcp"', 'tool_link = "tool0"'), "tool0"),
        (lambda t: t.replace("q_max_deg = [170.0,", "q_max_deg = [160.0,"), "disagrees"),
        (lambda t: t.replace('name = "elbow"', 'name = "forearm"'), "duplicate"),
        (lambda t: t.replace("radius = 0.055", "radius = -0.055"), "radius"),
        (lambda t: t.replace("ddq_max_deg_s2 = [", "ddq_max_deg_s2 = [0.0, "), "6 finite"),
        (lambda t: t.replace('"joint_1", "joint_2"', '"joint_2", "joint_1"'), "joint 1"),
        (lambda t: t.replace("viper650.urdf", "missing.urdf"), "not found"),
        (lambda t: t.replace("[limits]", "[limitz]"), "limits"),
        (lambda t: t + "\n[[[", "TOML"),
        (lambda t: t.replace("max_radius = 0.050", "max_radius = 0.010"), "max_radius"),
    ],
)
def test_bad_description_is_config_error(tmp_path: Path, edit, match: str) -> None:
    p = _write_variant(tmp_path, edit)
    with pytest.raises(ConfigError, match=match) as info:
        RobotModel.load(p, "r1", np.eye(4))
    assert isinstance(info.value, MultiflexError)


def test_missing_file_and_bad_base(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        RobotModel.load(tmp_path / "nope.toml", "r1", np.eye(4))
    with pytest.raises(ConfigError, match="rigid"):
        RobotModel.load(DESC, "r1", 2.0 * np.eye(4))
    with pytest.raises(ConfigError, match="4x4"):
        RobotModel.load(DESC, "r1", np.eye(3))
    # a copy next to its URDF loads (urdf path is relative to the TOML)
    shutil.copy(DESC, tmp_path / "viper650.toml")
    shutil.copy(URDF, tmp_path / "viper650.urdf")
    assert RobotModel.load(tmp_path / "viper650.toml", "r9", np.eye(4)).name == "r9"


def test_ik_kernel_chain_matches_pinocchio(robot_moved: RobotModel) -> None:
    """The IK iterates on a numba copy of the chain; it must be Pinocchio's model exactly."""
    from multiflex_core.kinematics import fk_tool_kernel

    r = robot_moved
    rng = np.random.default_rng(11)
    Z = np.empty((6, 3))
    O = np.empty((6, 3))
    R = np.empty((3, 3))
    p = np.empty(3)
    for _ in range(50):
        q = rng.uniform(r.q_min, r.q_max)
        fk_tool_kernel(q, r._ik.kin, Z, O, R, p)
        T = r.tool_pose(q)
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-12)
        np.testing.assert_allclose(p, T[:3, 3], atol=1e-12)
        for j in range(6):
            X = r.link_pose(f"link{j + 1}", q)
            np.testing.assert_allclose(O[j], X[:3, 3], atol=1e-12)
