"""Bench: RobotModel hot path — update(q) + capsules_cached() + 8 point Jacobians.

Prints median / p99 [us] per cycle for the library path (one pin.computeJointJacobians,
numba kernels over zero-copy views of data.oMi / data.J, no allocation) next to a plain
Pinocchio + numpy path computing the same numbers (per-capsule SE3.act, getJointJacobian
per point, J_p = J_v - [p - o]x J_w), and the ik() time for comparison. Never fails on
absolute time.

Run: .venv/bin/python tests/bench/bench_robot.py [--cycles N]
"""

from __future__ import annotations

import argparse
import gc
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

from multiflex_core.robot import RobotModel

DESC = Path(__file__).resolve().parents[2] / "deploy" / "robots" / "viper650.toml"


def _stats(ns: np.ndarray) -> str:
    us = ns / 1e3
    return f"median {np.median(us):7.2f} us   p99 {np.percentile(us, 99):7.2f} us"


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=20000)
    args = ap.parse_args()

    robot = RobotModel.load(DESC, "r1", np.eye(4))
    rng = np.random.default_rng(0)
    qs = rng.uniform(robot.q_min, robot.q_max, size=(args.cycles, 6))
    idx = rng.integers(0, robot.n_capsules, size=8).astype(np.int64)
    pts = np.zeros((8, 3))
    out = np.zeros((8, 3, 6))

    # warm-up (numba compile / cache load)
    for q in qs[:100]:
        robot.update(q)
        caps = robot.capsules_cached()
        np.copyto(pts, caps[idx, 0])
        robot.point_jacobians(idx, pts, out)

    gc.disable()
    t_lib = np.empty(args.cycles)
    for k, q in enumerate(qs):
        t0 = time.perf_counter_ns()
        robot.update(q)
        caps = robot.capsules_cached()
        robot.point_jacobians(idx, pts, out)
        t_lib[k] = time.perf_counter_ns() - t0
        pts[:] = caps[idx, 0]  # next cycle's witness points (outside the timed region)
    t_upd = np.empty(args.cycles)
    t_pj = np.empty(args.cycles)
    for k, q in enumerate(qs):
        t0 = time.perf_counter_ns()
        robot.update(q)
        t1 = time.perf_counter_ns()
        robot.point_jacobians(idx, pts, out)
        t_pj[k] = time.perf_counter_ns() - t1
        t_upd[k] = t1 - t0
    gc.enable()

    # the same numbers with plain Pinocchio + numpy
    model = robot.pin_model
    data = model.createData()
    specs = robot.capsule_specs
    fids = [model.getFrameId(s.link, pin.BODY) for s in specs]
    jids = [model.frames[f].parentJoint for f in fids]
    local = [
        (
            model.frames[f].placement.act(np.array(s.p0)),
            model.frames[f].placement.act(np.array(s.p1)),
        )
        for f, s in zip(fids, specs, strict=True)
    ]
    caps_np = np.zeros((robot.n_capsules, 2, 3))
    out_np = np.zeros((8, 3, 6))
    n_np = min(args.cycles, 5000)
    t_np = np.empty(n_np)
    gc.disable()
    for k, q in enumerate(qs[:n_np]):
        t0 = time.perf_counter_ns()
        pin.computeJointJacobians(model, data, q)
        for c, (j, (a, b)) in enumerate(zip(jids, local, strict=True)):
            caps_np[c, 0] = data.oMi[j].act(a)
            caps_np[c, 1] = data.oMi[j].act(b)
        for i, c in enumerate(idx):
            j = jids[c]
            Jj = pin.getJointJacobian(model, data, j, pin.LOCAL_WORLD_ALIGNED)
            o = data.oMi[j].translation
            out_np[i] = Jj[:3] - _skew(pts[i] - o) @ Jj[3:]
        t_np[k] = time.perf_counter_ns() - t0
    gc.enable()
    robot.update(qs[n_np - 1])
    robot.point_jacobians(idx, pts, out)
    err = max(
        float(np.abs(caps_np - robot.capsules_cached()).max()), float(np.abs(out_np - out).max())
    )

    t_ik = []
    for q in qs[:300]:
        T = robot.tool_pose(q)
        seed = robot.clip(q + rng.normal(0.0, 0.3, 6))
        t0 = time.perf_counter_ns()
        robot.ik(T, seed, rng=rng)
        t_ik.append(time.perf_counter_ns() - t0)

    print(
        f"RobotModel hot path, {args.cycles} cycles, {robot.n_capsules} capsules, 8 point Jacobians"
    )
    print(f"  library (pin + numba kernels)    {_stats(t_lib)}")
    print(f"    of which update(q)             {_stats(t_upd)}")
    print(f"    of which point_jacobians (8)   {_stats(t_pj)}")
    print(f"  plain pinocchio + numpy ({n_np}) {_stats(t_np)}   (max |diff| {err:.1e})")
    print(f"  speed-up (median)                {np.median(t_np) / np.median(t_lib):.1f}x")
    print(f"ik() from a perturbed seed (300)   {_stats(np.array(t_ik))}")


if __name__ == "__main__":
    main()
