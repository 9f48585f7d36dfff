"""The randomized safety / liveness campaign (``multiflex bench safety``).

Fast unit tests of its parts (the coal checker against the core geometry, the swept check,
deterministic fault injection, the generated jobs) and a campaign subset — 100 safety
(reference) episodes and 50 liveness (job) episodes over the deburr, tri and quad cells at
1, 4 and 16 ms — that must show no clearance violation (core monitor and coal) and no
stalled job. The subset uses the roadmaps in ``.cache/roadmaps`` (built once, here, when
missing).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from multiflex_core.geometry import capsule_capsule
from multiflex_core.sim import FaultConfig, TimingFaults
from services.bench.coal_check import CoalChecker, capsule_distance

REPO = Path(__file__).resolve().parents[2]


# --------------------------------------------------------------------------- coal vs core


def test_coal_capsule_distance_agrees_with_core_geometry() -> None:
    rng = np.random.default_rng(7)
    n = 400
    a0 = rng.uniform(-0.4, 0.4, (n, 3))
    a1 = a0 + rng.normal(0.0, 0.15, (n, 3))
    b0 = rng.uniform(-0.4, 0.4, (n, 3))
    b1 = b0 + rng.normal(0.0, 0.15, (n, 3))
    ra = rng.uniform(0.01, 0.1, n)
    rb = rng.uniform(0.01, 0.1, n)
    d_core, _, _ = capsule_capsule(a0, a1, ra, b0, b1, rb)
    d_coal = np.array([capsule_distance(a0[k], a1[k], ra[k], b0[k], b1[k], rb[k]) for k in range(n)])
    sep = d_core > 1e-9
    assert sep.sum() > 100 and (~sep).sum() > 10  # both separated and penetrating pairs
    np.testing.assert_allclose(d_coal[sep], d_core[sep], atol=1e-9)
    assert np.all(d_coal[~sep] <= 1e-9)  # penetration is penetration for both


def test_coal_capsule_box_distance_agrees_with_core_geometry() -> None:
    import coal

    from multiflex_core.geometry import capsule_box, rpy_to_matrix

    rng = np.random.default_rng(11)
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    worst = 0.0
    for _ in range(200):
        a0 = rng.uniform(-0.4, 0.4, 3)
        a1 = a0 + rng.normal(0.0, 0.15, 3)
        r = float(rng.uniform(0.01, 0.08))
        c = rng.uniform(-0.1, 0.1, 3)
        R = rpy_to_matrix(*rng.uniform(-np.pi, np.pi, 3))
        h = rng.uniform(0.02, 0.2, 3)
        d_core, _, _ = capsule_box(a0[None], a1[None], np.array([r]), c[None], R[None], h[None])
        tf = coal.Transform3s()
        tf.setRotation(R)
        tf.setTranslation(c)
        seg = a1 - a0
        u = seg / np.linalg.norm(seg)
        from services.bench.coal_check import _rot_z

        ta = coal.Transform3s()
        ta.setRotation(_rot_z(*u))
        ta.setTranslation(0.5 * (a0 + a1))
        res.clear()
        d_coal = coal.distance(coal.Capsule(r, float(np.linalg.norm(seg))), ta, coal.Box(*(2 * h)), tf, req, res)
        if d_core[0] > 1e-6:
            worst = max(worst, abs(d_coal - float(d_core[0])))
        else:
            assert d_coal <= 1e-6
    assert worst < 1e-6


@pytest.fixture(scope="module")
def tri() -> tuple:
    from multiflex_core.cell import load_cell

    cell = load_cell(REPO / "deploy" / "cells" / "tri.toml")
    return cell, CoalChecker(cell, cell.robot_names, 0.04, 0.005)


def test_coal_robot_distances_agree_with_the_core_monitor(tri: tuple) -> None:
    from multiflex_core.monitor import ClearanceMonitor

    cell, ch = tri
    models = [cell.build_robot(n) for n in cell.robot_names]
    mon = ClearanceMonitor(models, cell.build_statics(), 0.04, 0.005, d_react=0.30)
    rng = np.random.default_rng(3)
    homes = np.array([cell.robot(n).home_q() for n in cell.robot_names])
    for _ in range(30):
        q = homes + rng.normal(0.0, 0.6, homes.shape)
        q = np.clip(q, models[0].q_min, models[0].q_max)
        sep_core, _ = mon.distances(q, np.zeros(3, dtype=bool))
        caps = [g.model.capsules(q[i]) for i, g in enumerate(ch.geoms)]
        act = [g.active(False) for g in ch.geoms]
        sep_coal = min(ch.robot_robot(i, caps[i], act[i], j, caps[j], act[j]) for i in range(3) for j in range(i + 1, 3))
        assert sep_coal == pytest.approx(sep_core, abs=1e-7)
        for i in range(3):
            reactive = np.zeros(3, dtype=bool)
            reactive[i] = True
            _, clr_core = mon.distances(q, reactive)
            clr_coal = ch.robot_static(i, caps[i], act[i])
            # the monitor leaves out pairs that stay within its d_react over the whole joint
            # range (e.g. the upper arm over the table); the checker only pairs whose distance
            # cannot change at all: the checker is never the more lenient one
            assert clr_coal <= clr_core + 1e-6


def test_swept_check_catches_a_pass_through_two_samples_miss(tri: tuple) -> None:
    from multiflex_core.cell import pose_from_xyz_rpy
    from multiflex_core.monitor import ClearanceMonitor

    cell, ch = tri
    m = cell.build_robot("r1")
    homes = np.array([cell.robot(n).home_q() for n in cell.robot_names])
    # r1's tool just over the hub post, then the same arm swung 0.5 rad either side of it
    res = m.ik(pose_from_xyz_rpy([0.0, 0.0, 0.14], np.radians([180, 0, 0])), homes[0])
    assert res.ok
    q_mid = np.asarray(res.q)
    qa, qb = q_mid.copy(), q_mid.copy()
    qa[0] -= 0.5
    qb[0] += 0.5
    mon = ClearanceMonitor([cell.build_robot(n) for n in cell.robot_names], cell.build_statics(), 0.04, 0.005, d_react=0.30)
    reactive = np.ones(3, dtype=bool)
    Q = np.array([homes, homes, homes])
    Q[0, 0], Q[1, 0], Q[2, 0] = qa, qb, q_mid
    d = [mon.distances(Q[k], reactive)[1] for k in range(3)]
    assert d[0] > 0.035 and d[1] > 0.035  # both samples are clear ...
    assert d[2] < 0.035  # ... the configuration between them is not
    rep = ch.check(Q[:2], np.ones((2, 3), dtype=bool), np.zeros((2, 3), dtype=bool))
    assert rep.clearance_violations == 1
    assert rep.min_clearance_m < 0.035
    assert rep.clearance_lower_bound_m <= rep.min_clearance_m
    assert "between samples" in rep.worst["where"]
    # the same two samples, checked only at the samples, look clear
    assert min(d[0], d[1]) > 0.035


def test_swept_check_is_quiet_on_a_clear_motion(tri: tuple) -> None:
    cell, ch = tri
    homes = np.array([cell.robot(n).home_q() for n in cell.robot_names])
    Q = np.repeat(homes[None], 50, axis=0)
    Q[:, 0, 0] = np.linspace(-0.3, 0.3, 50)  # r1 turns its base, nothing near
    rep = ch.check(Q, np.ones((50, 3), dtype=bool), np.zeros((50, 3), dtype=bool))
    assert rep.violations == 0
    assert rep.separation_lower_bound_m <= rep.min_separation_m <= rep.separation_lower_bound_m + 5e-3 + 1e-9


# --------------------------------------------------------------------------- faults


def test_fault_config_spec_round_trip() -> None:
    cfg = FaultConfig(0.25, 3, 0.05, 0.01, 4, 2)
    assert FaultConfig.parse(cfg.spec()) == cfg
    assert FaultConfig.parse("none") == FaultConfig()
    assert not FaultConfig().active
    from multiflex_core.errors import ConfigError

    with pytest.raises(ConfigError):
        FaultConfig.parse("jitter=3")
    with pytest.raises(ConfigError):
        FaultConfig.parse("drop=1.5")


def _draw(seed: int, drop: float = 0.1) -> tuple:
    tf = TimingFaults(FaultConfig(0.3, 4, drop, 0.05, 3, 3), np.random.default_rng(seed), 2)
    seen, runs, delays = [], [], []
    for k in range(300):
        q = np.full((2, 6), float(k))
        tf.push_state(q, q)
        qs, _ = tf.delivered()
        seen.append(qs[:, 0].copy())
        runs.append(tf.loop_runs())
        delays.append(tf.plan_delay())
    return np.array(seen), runs, delays, tf.counters()


def test_fault_injection_is_deterministic_for_a_seed() -> None:
    a, b, c = _draw(5), _draw(5), _draw(6)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1:] == b[1:]
    assert a[1] != c[1] or not np.array_equal(a[0], c[0])
    seen, runs, delays, counters = a
    k = np.arange(300)[:, None]
    assert np.all(seen <= k) and np.any(seen < k)  # never from the future, some old
    seen_nodrop = _draw(5, drop=0.0)[0]
    assert np.all(seen_nodrop >= k - 4)  # without drops: at most state_delay_max old
    assert counters["missed_periods"] == runs.count(False) > 0
    assert max(delays) == 3 and min(delays) == 0


def test_reference_episode_replays_exactly() -> None:
    from services.bench import safety
    from services.bench.episodes import EpisodeSpec, run_episode

    safety._init(str(REPO / ".cache" / "roadmaps"))
    ctx = safety._ctx("deburr")
    spec = EpisodeSpec.parse("ref-deburr-4ms-11")
    r1 = run_episode(ctx, spec)
    r2 = run_episode(ctx, spec)
    assert r1 == r2
    assert r1["faults"] != "none" or r1["servo_tau_s"] == 0.0


def test_generated_jobs_are_valid_and_reproducible() -> None:
    import tomllib

    from multiflex_core.tasks import parse_job
    from services.bench import safety
    from services.bench.episodes import EpisodeSpec, generate_job, to_toml

    safety._init(str(REPO / ".cache" / "roadmaps"))
    for cell in ("deburr", "tri", "quad"):
        ctx = safety._ctx(cell)
        for seed in range(6):
            spec = EpisodeSpec("job", cell, 16.0, seed)
            m1, job, _, st1 = generate_job(ctx, spec)
            m2, _, _, st2 = generate_job(ctx, spec)
            assert m1 == m2 and st1 == st2
            # the TOML written for `multiflex simulate` is the same job
            again = parse_job(tomllib.loads(to_toml(m1)), ctx.info)
            assert [t.id for t in again.tasks] == [t.id for t in job.tasks]
            assert st1["max_time_s"] > 0 and math.isfinite(st1["max_time_s"])


#: reference episodes the campaign found violating, with the cause each exposed (they must
#: stay clear: the joint-line stop barrier, its drift term, the proportional-stop relaxation
#: and the other robot's braking credit were each needed for some of them)
FOUND_BY_THE_CAMPAIGN = (
    "ref-deburr-4ms-39",  # two capsules closing on a fixture: per-row braking directions conflict
    "ref-deburr-4ms-1191",  # full-speed line, 2.5 mm clearance: the path's curvature (J̇q̇)
    "ref-quad-4ms-221",  # -3.6 mm: penetrated
    "ref-quad-4ms-77",  # relaxation braked joint-wise, the stop barrier needs the proportional stop
    "ref-deburr-16ms-285",
    "ref-quad-16ms-773",
    "ref-tri-16ms-475",
    "ref-quad-16ms-3422",  # head-on into a robot standing at a fixture: no braking credit for it
    "ref-quad-16ms-1808",  # 16 ms: the stop horizon needs periods for its linearisation
    "ref-tri-16ms-1735",
    "ref-tri-16ms-844",  # -12.6 mm with one extra period: a wrist turning at 5 rad/s
)


@pytest.mark.parametrize("episode", FOUND_BY_THE_CAMPAIGN)
def test_reference_episodes_the_campaign_found_stay_clear(episode: str) -> None:
    from services.bench import safety
    from services.bench.episodes import EpisodeSpec, run_episode

    safety._init(str(REPO / ".cache" / "roadmaps"))
    spec = EpisodeSpec.parse(episode)
    r = run_episode(safety._ctx(spec.cell), spec)
    assert r["monitor"]["violations"] == 0, r["monitor"]
    assert r["coal"]["violations"] == 0, r["coal"]
    assert r["qp_failures"] == 0


# --------------------------------------------------------------------------- the campaign subset


@pytest.mark.slow
@pytest.mark.campaign
def test_campaign_subset_has_no_violation_and_no_stall() -> None:
    """100 safety + 50 liveness episodes: 0 violations (monitor and coal), 0 stalled, 0 errors.

    Part of ``make test`` (marker ``campaign``: ``make campaign`` runs it alone); the full
    campaign (``multiflex bench safety``, 3,000 episodes) is the benchmark behind it."""
    from services.bench.episodes import CELLS, CellContext
    from services.bench.safety import run_campaign

    cache = REPO / ".cache" / "roadmaps"
    for c in CELLS:  # build missing roadmaps once, before the workers start
        CellContext(c, cache).planners  # noqa: B018
    a = run_campaign(100, 50, workers=2, seed0=0, cache_dir=cache, progress=False)
    assert a["episodes"] == 150
    failing = "\n".join(f"{f['id']}: {f['outcome']} {f['why']} viol {f['monitor_violations']}/{f['coal_violations']} -> {f['replay']}" for f in a["failing"])
    assert a["errors"] == 0, failing
    assert a["violations"]["monitor"] == 0, failing
    assert a["violations"]["coal"] == 0, failing
    assert a["stalled"] == 0, failing


#: job episodes the campaign found stalled (issue 11), with the cause each exposed; each must
#: now complete (the generated job can be done)
STALLED_JOBS_FOUND = (
    # a tucked idle robot next to a station another robot descends to: its only clearing
    # paths were 18-vertex roadmap detours (51 rad, 14 s); now the waiting robot retreats and
    # the blocker clears on a direct path
    "job-tri-16ms-67",
    # two bundles whose volumes each touch the other robot's park body: the deadlock
    # resolver parked the two robots in turn (a re-entering robot's bundle volume was not
    # held against the robot parked for it), then a 43 rad clearing detour
    "job-tri-16ms-967",
    # 4 ms: the episode's budget (12.5 s) was shorter than the time the job needs (14.6 s:
    # an idle robot parks back into the path a moving robot's RM was planned on, a standoff
    # follows); it runs to the liveness bound now
    "job-tri-4ms-808",
    # a wrist-spinning RM crawling past an idle robot for 11.6 s: the standoff monitor (the
    # ∞-norm distance to the goal) makes the idle robot yield; a progress measure along the
    # dispatched path (tried, reverted) saw progress and let it crawl
    "job-deburr-16ms-2252",
    # a refused idle park (not into a moving robot's planned path: tried, dropped) changed
    # the clearing poses that followed, and a three-robot RM detour ended in standoffs
    "job-tri-16ms-5109",
    # 4 ms: A* routed a move from the discard station through roadmap vertices a whole wrist
    # turn away (17 rad of joint-6 travel on a 3-waypoint path, 11 s for a 2.6 s move); the
    # Global Planner now unwraps such a section by 2π
    "job-deburr-4ms-5039",
    "job-deburr-4ms-5465",
    "job-deburr-4ms-201",
)


@pytest.mark.parametrize("episode", STALLED_JOBS_FOUND)
def test_job_episodes_the_campaign_found_stalled_complete(episode: str) -> None:
    from services.bench import safety
    from services.bench.episodes import EpisodeSpec, run_job

    safety._init(str(REPO / ".cache" / "roadmaps"))
    spec = EpisodeSpec.parse(episode)
    r = run_job(safety._ctx(spec.cell), spec, check=False)
    assert r["outcome"] == "completed", (r["outcome"], r["why"])
    assert r["monitor"]["violations"] == 0, r["monitor"]
    assert r["sim_time_s"] < 30.0, r["sim_time_s"]


def test_job_episode_runs_to_the_liveness_bound_not_the_budget() -> None:
    """The episode budget (3 s + 1.5 x serial estimate) was shorter than the planner's own
    liveness bound: job-tri-16ms-967 needs 22 s of its 16 s budget (its bound: 74 s) and was
    classified 'stalled' while it progressed. It runs to the bound now, and is reported as
    over budget."""
    from services.bench import safety
    from services.bench.episodes import EpisodeSpec, run_job

    safety._init(str(REPO / ".cache" / "roadmaps"))
    spec = EpisodeSpec.parse("job-tri-16ms-967")
    r = run_job(safety._ctx(spec.cell), spec, check=False)
    assert r["liveness_bound_s"] > r["budget_s"]
    assert r["outcome"] == "completed"
    assert r["over_budget"] == (r["sim_time_s"] > r["budget_s"])
    t_limit = float(r["simulate_args"].split("--max-time ")[1].split()[0])
    assert t_limit >= r["liveness_bound_s"], r["simulate_args"]  # the replay runs as long
