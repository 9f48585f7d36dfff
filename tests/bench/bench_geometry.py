"""Benchmark: capsule distances for the real-time loop, numpy-vectorized vs numba kernels.

Scene: two 6-axis arms with 12 capsules each, reaching into a shared space,
and 10 static objects (table, 5 boxes, 2 spheres, 2 capsules). Figures:

* "12x12 + 12x10": one arm against the other arm and the statics (the brief's figure);
* "two-arm period": 12x12 robot-robot plus each arm's 12x10 statics.

Every timed call sees a different (pre-generated) pose, copied into the
preallocated input buffer outside the timed region. Prints median / p99 [us];
never fails on absolute time.

Run: ``python tests/bench/bench_geometry.py [--reps N]``
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

t_import = time.perf_counter()
from multiflex_core import geometry as g  # noqa: E402

t_import = time.perf_counter() - t_import


def make_scene(rng: np.random.Generator, n_poses: int):  # type: ignore[no-untyped-def]
    """Arm capsule chains (n_poses, 12, 2, 3) for two arms, radii, and the statics."""

    def arm(base: np.ndarray, n_poses: int) -> np.ndarray:
        # a random-walk chain of 6 links (0.15-0.3 m), two capsules per link (link + offset)
        out = np.empty((n_poses, 12, 2, 3))
        for k in range(n_poses):
            p = base.copy()
            for j in range(6):
                step = rng.normal(size=3)
                step[2] = abs(step[2]) if j < 2 else step[2]
                step *= rng.uniform(0.15, 0.3) / np.linalg.norm(step)
                q = p + step
                out[k, 2 * j] = (p, q)
                off = rng.normal(scale=0.04, size=3)
                out[k, 2 * j + 1] = (p + off, q + off)
                p = q
        return out

    A = arm(np.array([-0.4, 0.0, 0.0]), n_poses)
    B = arm(np.array([0.4, 0.0, 0.0]), n_poses)
    ra = rng.uniform(0.03, 0.07, 12)
    rb = rng.uniform(0.03, 0.07, 12)
    specs = [
        {"name": "table", "type": "box", "center": [0, 0, -0.025], "size": [2.0, 1.2, 0.05]},
        {"name": "feeder", "type": "box", "center": [0.0, 0.45, 0.1], "size": [0.3, 0.2, 0.2]},
        {
            "name": "wheel_guard",
            "type": "box",
            "center": [0.0, -0.45, 0.2],
            "size": [0.2, 0.2, 0.4],
            "rpy_deg": [0, 0, 30],
        },
        {
            "name": "camera_post_1",
            "type": "box",
            "center": [-0.7, 0.4, 0.4],
            "size": [0.05, 0.05, 0.8],
        },
        {
            "name": "camera_post_2",
            "type": "box",
            "center": [0.7, 0.4, 0.4],
            "size": [0.05, 0.05, 0.8],
        },
        {
            "name": "discard",
            "type": "box",
            "center": [0.0, 0.0, 0.05],
            "size": [0.2, 0.2, 0.1],
            "rpy_deg": [0, 10, 45],
        },
        {"name": "camera_1", "type": "sphere", "center": [-0.7, 0.4, 0.85], "radius": 0.06},
        {"name": "camera_2", "type": "sphere", "center": [0.7, 0.4, 0.85], "radius": 0.06},
        {
            "name": "brush_1",
            "type": "capsule",
            "p0": [-0.3, -0.5, 0.3],
            "p1": [-0.3, -0.3, 0.3],
            "radius": 0.05,
        },
        {
            "name": "brush_2",
            "type": "capsule",
            "p0": [0.3, -0.5, 0.3],
            "p1": [0.3, -0.3, 0.3],
            "radius": 0.05,
        },
    ]
    return A, ra, B, rb, g.StaticObstacles.from_specs(specs)


def numpy_pairs(A, ra, B, rb, obs):  # type: ignore[no-untyped-def]
    """The same outputs with the numpy functions (allocating)."""
    dcc, pacc, pbcc, ncc = g.capsule_capsule(
        A[:, None, 0],
        A[:, None, 1],
        ra[:, None],
        B[None, :, 0],
        B[None, :, 1],
        rb[None, :],
        return_normal=True,
    )
    dc, pac, pbc, nc = g.capsule_capsule(
        A[:, None, 0], A[:, None, 1], ra[:, None],
        obs.capsule_a[None], obs.capsule_b[None], obs.capsule_r[None], return_normal=True,
    )  # fmt: skip
    db, pab, pbb, nb = g.capsule_box(
        A[:, None, 0], A[:, None, 1], ra[:, None],
        obs.box_center[None], obs.box_rot[None], obs.box_half[None], return_normal=True,
    )  # fmt: skip
    return dcc, np.concatenate([dc, db], axis=1)


def stats(samples_ns: np.ndarray) -> str:
    us = samples_ns / 1000.0
    return f"median {np.median(us):8.1f} us   p99 {np.quantile(us, 0.99):8.1f} us   max {us.max():8.1f} us"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3000, help="timed calls per variant (numba)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    t0 = time.perf_counter()
    g.warmup()
    t_warm = time.perf_counter() - t0
    print(
        f"import geometry: {t_import * 1e3:.0f} ms; warmup (compile or load cache): {t_warm * 1e3:.0f} ms"
    )

    rng = np.random.default_rng(args.seed)
    n_poses = 64
    A_all, ra, B_all, rb, obs = make_scene(rng, n_poses)
    m = obs.n
    A = np.empty((12, 2, 3))
    B = np.empty((12, 2, 3))
    d_cc, pa_cc, pb_cc, n_cc = (
        np.empty((12, 12)),
        np.empty((12, 12, 3)),
        np.empty((12, 12, 3)),
        np.empty((12, 12, 3)),
    )
    d_s, pa_s, pb_s, n_s = (
        np.empty((12, m)),
        np.empty((12, m, 3)),
        np.empty((12, m, 3)),
        np.empty((12, m, 3)),
    )
    d_s2, pa_s2, pb_s2, n_s2 = (
        np.empty((12, m)),
        np.empty((12, m, 3)),
        np.empty((12, m, 3)),
        np.empty((12, m, 3)),
    )

    # correctness of what is timed: numba == numpy on every pose
    for k in range(n_poses):
        g.all_pairs_capsule_capsule(A_all[k], ra, B_all[k], rb, d_cc, pa_cc, pb_cc, n_cc)
        g.all_pairs_capsule_static(A_all[k], ra, obs, d_s, pa_s, pb_s, n_s)
        ref_cc, ref_s = numpy_pairs(A_all[k], ra, B_all[k], rb, obs)
        assert np.allclose(d_cc, ref_cc, atol=1e-12) and np.allclose(d_s, ref_s, atol=1e-12)
    pen = sum(
        int((numpy_pairs(A_all[k], ra, B_all[k], rb, obs)[1] < 0).sum()) for k in range(n_poses)
    )
    print(f"scene: 12 + 12 capsules, {obs.n_capsules} static capsules/spheres + {obs.n_boxes} boxes; "
          f"{pen / n_poses:.1f} penetrating static pairs per pose (table contact)")  # fmt: skip

    def run(fn, reps: int) -> np.ndarray:  # type: ignore[no-untyped-def]
        out = np.empty(reps, dtype=np.int64)
        for r in range(reps):
            k = r % n_poses
            A[:] = A_all[k]
            B[:] = B_all[k]
            t = time.perf_counter_ns()
            fn()
            out[r] = time.perf_counter_ns() - t
        return out

    def nb_cc() -> None:
        g.all_pairs_capsule_capsule(A, ra, B, rb, d_cc, pa_cc, pb_cc, n_cc)

    def nb_static() -> None:
        g.all_pairs_capsule_static(A, ra, obs, d_s, pa_s, pb_s, n_s)

    def nb_brief() -> None:
        g.all_pairs_capsule_capsule(A, ra, B, rb, d_cc, pa_cc, pb_cc, n_cc)
        g.all_pairs_capsule_static(A, ra, obs, d_s, pa_s, pb_s, n_s)

    def nb_period() -> None:
        g.all_pairs_capsule_capsule(A, ra, B, rb, d_cc, pa_cc, pb_cc, n_cc)
        g.all_pairs_capsule_static(A, ra, obs, d_s, pa_s, pb_s, n_s)
        g.all_pairs_capsule_static(B, rb, obs, d_s2, pa_s2, pb_s2, n_s2)

    cap_a, cap_b, cap_r = obs.capsule_a, obs.capsule_b, obs.capsule_r
    box_c, box_R, box_h = obs.box_center, obs.box_rot, obs.box_half

    def nb_raw_brief() -> None:  # the njit kernels directly (no Python wrapper)
        g.all_pairs_capsule_capsule_kernel(A, ra, B, rb, d_cc, pa_cc, pb_cc, n_cc)
        g.all_pairs_capsule_static_kernel(
            A, ra, cap_a, cap_b, cap_r, box_c, box_R, box_h, d_s, pa_s, pb_s, n_s
        )

    def np_cc() -> None:
        g.capsule_capsule(
            A[:, None, 0],
            A[:, None, 1],
            ra[:, None],
            B[None, :, 0],
            B[None, :, 1],
            rb[None, :],
            return_normal=True,
        )

    def np_brief() -> None:
        numpy_pairs(A, ra, B, rb, obs)

    def np_period() -> None:
        numpy_pairs(A, ra, B, rb, obs)
        numpy_pairs(B, rb, A, ra, obs)  # (robot-robot twice: upper bound of the numpy variant)

    reps = args.reps
    reps_np = max(200, reps // 5)
    print(f"\n{'variant':44s} (numba: {reps} calls, numpy: {reps_np} calls; outputs incl. normals)")
    rows = [
        ("numpy   12x12 capsule-capsule", np_cc, reps_np),
        ("numba   12x12 capsule-capsule", nb_cc, reps),
        ("numba   12x10 capsule-static", nb_static, reps),
        ("numpy   12x12 + 12x10  (brief)", np_brief, reps_np),
        ("numba   12x12 + 12x10  (brief)", nb_brief, reps),
        ("numba   12x12 + 12x10  raw njit kernels", nb_raw_brief, reps),
        ("numpy   two-arm period (~2x 12x12 + 2x 12x10)", np_period, reps_np),
        ("numba   two-arm period (12x12 + 2x 12x10)", nb_period, reps),
    ]
    med = {}
    for name, fn, n in rows:
        run(fn, min(n, 100))  # settle
        s = run(fn, n)
        med[name] = float(np.median(s))
        print(f"{name:44s} {stats(s)}")

    # reference: coal (hpp-fcl) through its Python binding, one call per pair
    try:
        import coal
    except ImportError:
        coal = None
    if coal is not None:
        req = coal.DistanceRequest()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            req.enable_signed_distance = True
        res = coal.DistanceResult()
        shapes_a = [coal.Capsule(float(r), 0.2) for r in ra]
        shapes_b = [coal.Capsule(float(r), 0.2) for r in rb]
        tf = [coal.Transform3s() for _ in range(24)]
        statics = [coal.Box(*(2 * h)) for h in obs.box_half] + [
            coal.Sphere(float(r)) for r in obs.capsule_r
        ]
        tfs = [coal.Transform3s(R, c) for R, c in zip(obs.box_rot, obs.box_center, strict=True)]
        tfs += [coal.Transform3s(np.eye(3), c) for c in obs.capsule_a]

        def coal_brief() -> None:
            for i in range(12):
                for j in range(12):
                    coal.distance(shapes_a[i], tf[i], shapes_b[j], tf[12 + j], req, res)
                for j in range(len(statics)):
                    coal.distance(shapes_a[i], tf[i], statics[j], tfs[j], req, res)

        # fixed, separated poses (cost indication only; shapes not updated per call)
        for i in range(12):
            tf[i].setTranslation(np.array([-1.0, 0.0, 0.1 * i]))
            tf[12 + i].setTranslation(np.array([1.0, 0.0, 0.1 * i]))
        s = run(coal_brief, 200)
        print(f"{'coal    12x12 + 12x10  python loop (reference)':44s} {stats(s)}")

    speed = med["numpy   12x12 + 12x10  (brief)"] / med["numba   12x12 + 12x10  (brief)"]
    print(f"\nnumba / numpy speed-up (brief figure, medians): {speed:.0f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
