"""The Global Planner's graph search: A* over the roadmap's valid edges (numba).

Split out of :mod:`multiflex_core.roadmap`: a binary heap on preallocated arrays and
:func:`_astar_kernel` (weighted joint metric, admissible straight-line heuristic, two virtual
nodes for start and goal). :meth:`multiflex_core.roadmap.Roadmap.plan` drives it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:  # pragma: no cover
    pass

__all__: list[str] = []


@numba.njit(cache=True)
def _heap_push(hk: NDArray[np.float64], hv: NDArray[np.int64], n: int, key: float, val: int) -> int:
    i = n
    hk[i] = key
    hv[i] = val
    while i > 0:
        p = (i - 1) >> 1
        if hk[p] <= hk[i]:
            break
        hk[p], hk[i] = hk[i], hk[p]
        hv[p], hv[i] = hv[i], hv[p]
        i = p
    return n + 1


@numba.njit(cache=True)
def _heap_pop(hk: NDArray[np.float64], hv: NDArray[np.int64], n: int) -> int:
    n -= 1
    hk[0] = hk[n]
    hv[0] = hv[n]
    i = 0
    while True:
        l = 2 * i + 1
        if l >= n:
            break
        c = l
        if l + 1 < n and hk[l + 1] < hk[l]:
            c = l + 1
        if hk[i] <= hk[c]:
            break
        hk[c], hk[i] = hk[i], hk[c]
        hv[c], hv[i] = hv[i], hv[c]
        i = c
    return n


@numba.njit(cache=True)
def _astar_kernel(
    adj_ptr: NDArray[np.int64],
    adj_nbr: NDArray[np.int32],
    adj_edge: NDArray[np.int32],
    adj_len: NDArray[np.float64],
    edge_valid: NDArray[np.bool_],
    h: NDArray[np.float64],
    start_ids: NDArray[np.int64],
    start_cost: NDArray[np.float64],
    goal_cost: NDArray[np.float64],
    parent: NDArray[np.int64],
) -> tuple[int, int, int]:
    """A* from a virtual start (edges to ``start_ids``) to a virtual goal (node N, reached from
    every vertex ``v`` with ``goal_cost[v] < inf``). Returns (last vertex before the goal or
    -1, expanded, pushed); ``parent`` (N,) gets the tree (-1 = from the virtual start)."""
    N = h.size
    g = np.full(N + 1, np.inf)
    closed = np.zeros(N + 1, dtype=np.bool_)
    cap = adj_nbr.size + start_ids.size + N + 2
    hk = np.empty(cap)
    hv = np.empty(cap, dtype=np.int64)  # node * 1 (the goal entry encodes its parent: N + 1 + v)
    n = 0
    pushed = 0
    for k in range(start_ids.size):
        v = start_ids[k]
        c = start_cost[k]
        if c < g[v]:
            g[v] = c
            parent[v] = -1
            n = _heap_push(hk, hv, n, c + h[v], v)
            pushed += 1
    expanded = 0
    while n > 0:
        key = hk[0]
        code = hv[0]
        n = _heap_pop(hk, hv, n)
        if code > N:  # the goal, via vertex code - N - 1
            return code - N - 1, expanded, pushed
        v = code
        if closed[v]:
            continue
        if key - h[v] > g[v] + 1e-12:  # stale entry
            continue
        closed[v] = True
        expanded += 1
        gv = g[v]
        if goal_cost[v] < np.inf:
            n = _heap_push(hk, hv, n, gv + goal_cost[v], N + 1 + v)
            pushed += 1
        for p in range(adj_ptr[v], adj_ptr[v + 1]):
            if not edge_valid[adj_edge[p]]:
                continue
            u = adj_nbr[p]
            if closed[u]:
                continue
            g2 = gv + adj_len[p]
            if g2 < g[u]:
                g[u] = g2
                parent[u] = v
                n = _heap_push(hk, hv, n, g2 + h[u], u)
                pushed += 1
    return -1, expanded, pushed
