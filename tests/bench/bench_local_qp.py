"""Benchmark: the local one-step QP — our 6-variable OSQP form vs the paper's 12-variable form.

Problems are the recorded-like ones of ``tests/core/test_local_qp.py`` (Viper 650 limits,
T = 4 ms) with 0, 4 and 12 collision rows; the reference is quadprog on the paper's
12-variable form. Solvers, each on the same problems, in one run:

* ``ours``: ``LocalQP.solve`` — 0 rows: closed form; otherwise OSQP (eps 1e-3, fixed rho)
  plus the exact active-set finish. Whole call, Python glue included.
* ``osqp6 1e-6`` / ``osqp6 1e-6+polish``: OSQP alone on the same scaled 6-variable problem
  at eps 1e-6, without / with OSQP's polishing (the time cost of polishing, and whether
  OSQP alone reaches 1e-6).
* ``osqp12 default`` / ``osqp12 1e-6+polish``: OSQP on the paper's 12-variable form
  (H = diag(ε·1₆, 1₆), ε = 1e-4, equality row), default settings / eps 1e-6 + polishing — the
  conditioning finding (DESIGN.md: 4000 iterations, ~4 ms).
* ``quadprog12``: the reference active-set solver itself.
* ``ours closed loop``: 12 rows drifting slowly from period to period (warm start at work).

Error: max over problems and joints of |x - x_ref| / max(1, |x_ref|) for q̇[k+1] and q̈[k+1].
Times are per call [µs], median / p99; never fails on absolute time.

Run: ``python tests/bench/bench_local_qp.py [--json] [--n N] [--seed S]``
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import osqp
import scipy.sparse as sp

from multiflex_core.local_qp import LocalQP, LocalQPConfig, QPStatus

_spec = importlib.util.spec_from_file_location(
    "_local_qp_problems", Path(__file__).resolve().parents[1] / "core" / "test_local_qp.py"
)
assert _spec is not None and _spec.loader is not None
tq = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tq)

CFG: LocalQPConfig = tq.CFG
T = CFG.period_s
MR = CFG.max_rows


@contextlib.contextmanager
def c_stdout_silenced() -> Iterator[None]:
    """OSQP's polish prints to the C stdout even with verbose off; keep the report clean."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(devnull)
        os.close(saved)


def pct(a: list[float] | np.ndarray, q: float) -> float:
    return float(np.quantile(np.asarray(a, dtype=float), q)) if len(a) else float("nan")


class Row:
    """Accumulates one solver's figures over one group of problems."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.us: list[float] = []
        self.iters: list[int] = []
        self.err_v = 0.0
        self.err_a = 0.0
        self.n_bad = 0
        self.extra: dict[str, float] = {}

    def add(self, us: float, x: np.ndarray, ref: np.ndarray, dq: np.ndarray, it: int = -1) -> None:
        self.us.append(us)
        if it >= 0:
            self.iters.append(it)
        ev = tq.rel_err(x, ref[:6])
        ea = tq.rel_err((x - dq) / T, ref[6:])
        self.err_v = max(self.err_v, ev)
        self.err_a = max(self.err_a, ea)
        self.n_bad += max(ev, ea) > 1e-6

    def summary(self) -> dict[str, float | int | str]:
        out: dict[str, float | int | str] = {
            "solver": self.name, "n": len(self.us),
            "us_p50": pct(self.us, 0.5), "us_p90": pct(self.us, 0.9), "us_p99": pct(self.us, 0.99),
            "max_rel_err_dq": self.err_v, "max_rel_err_ddq": self.err_a, "n_err_gt_1e-6": self.n_bad,
        }  # fmt: skip
        if self.iters:
            out.update(
                it_p50=pct(self.iters, 0.5), it_p99=pct(self.iters, 0.99), it_max=max(self.iters)
            )
        out.update(self.extra)
        return out


def osqp6(qp: LocalQP, **settings: object) -> osqp.OSQP:
    """A raw OSQP on our scaled 6-variable problem (same A structure as LocalQP's)."""
    m = 6 + MR
    indptr = np.arange(0, 6 * (1 + MR) + 1, 1 + MR)
    indices = np.empty((6, 1 + MR), dtype=np.int64)
    indices[:, 0] = np.arange(6)
    indices[:, 1:] = 6 + np.arange(MR)
    A = sp.csc_matrix((qp._Ax.copy(), indices.reshape(-1), indptr), shape=(m, 6))
    prob = osqp.OSQP()
    prob.setup(sp.identity(6, format="csc"), np.zeros(6), A, -np.ones(m), np.ones(m),
               verbose=False, scaling=0, **settings)  # fmt: skip
    return prob


class Osqp12:
    """OSQP on the paper's 12-variable form, u = [q̇⁺, q̈⁺], fixed sparsity."""

    def __init__(self, **settings: object) -> None:
        I, Z = np.eye(6), np.zeros((6, 6))
        pattern = np.vstack([np.hstack([I, -T * I]), np.hstack([I, Z]), np.hstack([Z, I]),
                             np.hstack([np.ones((MR, 6)), Z[:1].repeat(MR, 0)])])  # fmt: skip
        self.A = sp.csc_matrix(pattern)
        self.rows = self.A.indices.copy()
        self.cols = np.repeat(np.arange(12), np.diff(self.A.indptr))
        P = sp.csc_matrix(np.diag(np.r_[np.full(6, 2 * CFG.eps), np.full(6, 2.0)]))
        self.prob = osqp.OSQP()
        m = 18 + MR
        self.prob.setup(P, np.zeros(12), self.A, -np.ones(m), np.ones(m), verbose=False,
                        **settings)  # fmt: skip
        self.dense = pattern * 0.0
        self.dense[:18] = pattern[:18]

    def solve(
        self, p: dict[str, np.ndarray], G: np.ndarray, h: np.ndarray, n: int
    ) -> tuple[np.ndarray, int, float]:
        q, dq = p["q"], p["dq"]
        c = CFG.kp * (p["q_d"] - q) + CFG.kd * (p["dq_d"] - dq)
        self.dense[18:, :6] = 0.0
        self.dense[18 : 18 + n, :6] = G[:n]
        Ax = self.dense[self.rows, self.cols]
        inf = 1e30
        l = np.r_[dq, np.maximum((tq.Q_MIN - q) / T, -tq.DQ_MAX), -tq.DDQ_MAX, np.full(MR, -inf)]
        u = np.r_[dq, np.minimum((tq.Q_MAX - q) / T, tq.DQ_MAX), tq.DDQ_MAX,
                  np.r_[h[:n], np.full(MR - n, inf)]]  # fmt: skip
        qlin = np.r_[np.zeros(6), -c]
        t0 = time.perf_counter()
        s = self.prob._solver
        s.update_data_vec(qlin, l, u)
        s.update_data_mat(None, None, Ax, None)
        s.solve()
        us = (time.perf_counter() - t0) * 1e6
        return s.solution.x[:6].copy(), int(s.info.iter), us


def run_group(n_rows: int, n: int, rng: np.random.Generator) -> list[dict[str, float | int | str]]:
    problems = []
    while len(problems) < n:
        p = tq.make_problem(rng, m=n_rows)
        G, h, k = tq.rows_of(p)
        ref = tq.paper_qp(p, G[:k], h[:k])
        if ref is not None:
            problems.append((p, G, h, k, ref))
    qp = LocalQP(CFG, tq.Q_MIN, tq.Q_MAX, tq.DQ_MAX, tq.DDQ_MAX)
    out = np.zeros(6)

    ours = Row("ours")
    pivots, right, active = [], 0, []
    by_active: dict[int, list[float]] = {}
    for p, G, h, k, ref in problems:
        t0 = time.perf_counter()
        status = qp.solve(p["q"], p["dq"], p["q_d"], p["dq_d"], G, h, k, out)
        us = (time.perf_counter() - t0) * 1e6
        assert status >= 0, status
        ours.add(us, out, ref, p["dq"], qp.stats.osqp_iterations if k else -1)
        if k:
            pivots.append(qp.stats.refine_iterations)
            right += qp.stats.refine_iterations == 0
        active.append(qp.stats.active_rows)
        by_active.setdefault(qp.stats.active_rows, []).append(us)
    if pivots:
        ours.extra.update(finish_pivots_mean=float(np.mean(pivots)), finish_pivots_max=max(pivots),
                          osqp_active_set_right=right / len(pivots))  # fmt: skip
    ours.extra["active_rows_mean"] = float(np.mean(active))
    for a in sorted(by_active):
        ours.extra[f"us_p50_{a}_active"] = pct(by_active[a], 0.5)
    rows = [ours]

    def raw6(name: str, prob: osqp.OSQP, count_polish: bool = False) -> Row:
        row = Row(name)
        s = prob._solver
        fails = 0
        for p, G, h, k, ref in problems:
            qp.solve(p["q"], p["dq"], p["q_d"], p["dq_d"], G, h, k, out)  # fills the buffers
            t0 = time.perf_counter()
            s.update_data_vec(qp._qv, qp._l, qp._u)
            s.update_data_mat(None, None, qp._Ax, None)
            s.solve()
            us = (time.perf_counter() - t0) * 1e6
            x = np.clip(s.solution.x, *qp.box())
            row.add(us, x, ref, p["dq"], int(s.info.iter))
            fails += count_polish and s.info.status_polish != 1
        if count_polish:
            row.extra["polish_not_successful"] = fails
        return row

    rows.append(
        raw6(
            "osqp6 ours, no finish",
            osqp6(
                qp,
                eps_abs=CFG.osqp_eps_abs,
                eps_rel=CFG.osqp_eps_rel,
                max_iter=CFG.osqp_max_iter,
                rho=CFG.osqp_rho,
                alpha=CFG.osqp_alpha,
                adaptive_rho=CFG.osqp_adaptive_rho,
                check_termination=CFG.osqp_check_termination,
            ),
        )
    )
    if n_rows:
        rows.append(raw6("osqp6 1e-6", osqp6(qp, eps_abs=1e-6, eps_rel=1e-6, max_iter=4000)))
        with c_stdout_silenced():
            rows.append(raw6("osqp6 1e-6+polish", osqp6(qp, eps_abs=1e-6, eps_rel=1e-6,
                                                        max_iter=4000, polishing=True), True))  # fmt: skip

    n12 = min(len(problems), 300)  # ~4 ms each
    for name, settings in (("osqp12 default", {}),
                           ("osqp12 1e-6+polish", {"eps_abs": 1e-6, "eps_rel": 1e-6, "polishing": True})):  # fmt: skip
        solver = Osqp12(**settings)
        row = Row(name)
        with c_stdout_silenced():
            for p, G, h, k, ref in problems[:n12]:
                x, it, us = solver.solve(p, G, h, k)
                row.add(us, x, ref, p["dq"], it)
        rows.append(row)

    row = Row("quadprog12")
    for p, G, h, k, ref in problems:
        t0 = time.perf_counter()
        tq.paper_qp(p, G[:k], h[:k])
        row.add((time.perf_counter() - t0) * 1e6, ref[:6], ref, p["dq"])
    row.extra["note"] = "includes building its dense matrices in numpy"  # type: ignore[assignment]
    rows.append(row)
    return [dict(r.summary(), n_rows=n_rows) for r in rows]


def run_closed_loop(n: int, rng: np.random.Generator) -> dict[str, float | int | str]:
    """12 rows whose data drift slowly, as in consecutive periods: warm start helps.

    When a drifted problem becomes infeasible, the sequence restarts from a new problem.
    """

    def fresh() -> dict[str, np.ndarray]:
        while True:
            p = tq.make_problem(rng, m=12)
            G, h, k = tq.rows_of(p)
            if tq.paper_qp(p, G[:k], h[:k]) is not None:
                return p

    qp = LocalQP(CFG, tq.Q_MIN, tq.Q_MAX, tq.DQ_MAX, tq.DDQ_MAX)
    p = fresh()
    out = np.zeros(6)
    row = Row("ours closed loop")
    pivots = []
    restarts = 0
    while len(row.us) < n:
        q = dict(p)
        q["dist"] = np.clip(p["dist"] + rng.normal(scale=1e-4, size=12), 0.0, CFG.d_react * 0.99)
        q["J"] = p["J"] + rng.normal(scale=1e-3, size=p["J"].shape)
        q["q_d"] = p["q_d"] + rng.normal(scale=1e-5, size=6)
        G, h, k = tq.rows_of(q)
        ref = tq.paper_qp(q, G[:k], h[:k])
        if ref is None:
            p = fresh()
            restarts += 1
            continue
        p = q
        t0 = time.perf_counter()
        status = qp.solve(p["q"], p["dq"], p["q_d"], p["dq_d"], G, h, k, out)
        us = (time.perf_counter() - t0) * 1e6
        assert status == QPStatus.OK, status
        row.add(us, out, ref, p["dq"], qp.stats.osqp_iterations)
        pivots.append(qp.stats.refine_iterations)
    row.extra.update(finish_pivots_mean=float(np.mean(pivots)), restarts=restarts)
    row.extra["n_rows"] = 12
    return row.summary()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    ap.add_argument("--n", type=int, default=1000, help="problems per group")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    LocalQP(CFG, tq.Q_MIN, tq.Q_MAX, tq.DQ_MAX, tq.DDQ_MAX)  # numba cache load / compile
    setup_s = time.perf_counter() - t0
    results: list[dict[str, float | int | str]] = []
    for n_rows in (0, 4, 12):
        results.extend(run_group(n_rows, args.n, rng))
    results.append(run_closed_loop(args.n, rng))
    if args.json:
        print(json.dumps({"config": repr(CFG), "first_setup_s": setup_s,
                          "load_average": os.getloadavg()[0], "results": results}, indent=1))  # fmt: skip
        return 0
    print(
        f"local QP bench (T = {T * 1e3:.0f} ms, max_rows = {MR}); first LocalQP() {setup_s:.2f} s; "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )
    hdr = (f"{'rows':>4} {'solver':<22} {'n':>5} {'p50 us':>8} {'p90 us':>8} {'p99 us':>8} {'it p50':>6} "
           f"{'it p99':>6} {'it max':>6} {'err dq':>9} {'err ddq':>9} {'>1e-6':>5}  extra")  # fmt: skip
    print(hdr)
    keys = {"solver", "n", "us_p50", "us_p90", "us_p99", "it_p50", "it_p99", "it_max", "max_rel_err_dq",
            "max_rel_err_ddq", "n_err_gt_1e-6", "n_rows"}  # fmt: skip
    for r in results:
        extra = ", ".join(
            f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
            for k, v in r.items()
            if k not in keys
        )
        it = [r.get(k, float("nan")) for k in ("it_p50", "it_p99", "it_max")]
        print(f"{r['n_rows']:>4} {r['solver']:<22} {r['n']:>5} {r['us_p50']:>8.1f} {r['us_p90']:>8.1f} {r['us_p99']:>8.1f} "
              f"{it[0]:>6.0f} {it[1]:>6.0f} {it[2]:>6.0f} {r['max_rel_err_dq']:>9.1e} "
              f"{r['max_rel_err_ddq']:>9.1e} {r['n_err_gt_1e-6']:>5}  {extra}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
