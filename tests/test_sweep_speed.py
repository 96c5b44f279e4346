"""The sweep's fast paths give the results of the plain ones (issue 16, speed): the compiled
swept volume against the numpy path and a brute-force capsule distance, the batched IK
against the sequential one, the hole ranking. Speed itself is measured by
benchmarks/bench_sweep_time.py, never asserted here.
"""

from __future__ import annotations

import numpy as np
import pytest

from rcmsnake.planning import sweep_kernel
from rcmsnake.planning.sweep_field import LesionField, swept_volume

KERNEL = sweep_kernel.kernel
needs_compiled = pytest.mark.skipif(KERNEL is None, reason="the compiled sweep kernel is not built (no C "
                                    "compiler) or is switched off (RCMSNAKE_FAST=0)")


def _rotated_field(seed: int) -> LesionField:
    """A lesion on a grid with rotated, anisotropic voxels (0.4-0.6 mm), off the origin."""
    rng = np.random.default_rng(seed)
    mask = np.zeros((34, 30, 26), dtype=bool)
    mask[8:24, 6:20, 5:20] = True
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    affine = np.eye(4)
    affine[:3, :3] = rot @ np.diag([5e-4, 4e-4, 6e-4])
    affine[:3, 3] = [0.01, -0.02, 0.03]
    return LesionField(mask, affine)


def _brute_force(field: LesionField, pts: np.ndarray, ts: np.ndarray, radius: float,
                 cutting: np.ndarray | None) -> np.ndarray:
    """First contact time of every voxel centre with the cutting segments, one segment at a time."""
    centres = field.centres()
    best = np.full(centres.shape[0], np.inf)
    for i, (a, b) in enumerate(zip(pts[:-1], pts[1:])):
        if cutting is not None and not cutting[i]:
            continue
        ab = b - a
        den = float(ab @ ab)
        raw = (centres - a) @ ab / den if den > 0 else np.zeros(centres.shape[0])
        u = np.clip(raw, 0.0, 1.0)
        hit = np.linalg.norm(a + u[:, None] * ab - centres, axis=1) <= radius
        line = np.linalg.norm(a + raw[:, None] * ab - centres, axis=1)
        back = np.sqrt(np.maximum(radius ** 2 - line ** 2, 0.0) / den) if den > 0 else 0.0
        first = np.clip(raw - back, 0.0, 1.0)
        best = np.where(hit, np.minimum(best, ts[i] + first * (ts[i + 1] - ts[i])), best)
    return best.reshape(field.mask.shape)


@needs_compiled
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_compiled_swept_volume_equals_the_numpy_path_and_the_brute_force(seed, monkeypatch):
    field = _rotated_field(seed)
    rng = np.random.default_rng(10 + seed)
    centre = field.centres(field.mask).mean(axis=0)
    n = 40
    # A wandering path: short steps (a tick log) on even seeds, long ones (a plan) on odd.
    steps = rng.normal(scale=3e-4 if seed % 2 == 0 else 1.5e-3, size=(n, 3))
    pts = centre + np.cumsum(steps, axis=0)
    ts = np.cumsum(rng.uniform(0.0, 1.0, n))
    cutting = rng.uniform(size=n - 1) > 0.25
    radius = float(rng.uniform(0.8e-3, 2.2e-3))
    fast = swept_volume(field, pts, ts, radius, cutting)
    monkeypatch.setattr(sweep_kernel, "kernel", None)
    slow = swept_volume(field, pts, ts, radius, cutting)
    np.testing.assert_array_equal(np.isfinite(fast), np.isfinite(slow))
    hit = np.isfinite(fast)
    assert hit.sum() > 100
    np.testing.assert_allclose(fast[hit], slow[hit], rtol=0, atol=1e-9)
    # The thinning of a tick log may move the swept set by 2 um: compare away from the rim.
    brute = _brute_force(field, pts, ts, radius, cutting)
    inner = _brute_force(field, pts, ts, radius - 3e-6, cutting)
    outer = _brute_force(field, pts, ts, radius + 3e-6, cutting)
    assert np.all(np.isfinite(fast) >= np.isfinite(inner)) and np.all(np.isfinite(fast) <= np.isfinite(outer))
    sure = np.isfinite(inner) & hit
    np.testing.assert_allclose(fast[sure], brute[sure], rtol=0, atol=2e-3 * (ts[-1] - ts[0]))


@needs_compiled
def test_the_compiled_swept_volume_keeps_single_points_and_the_grid_edges(monkeypatch):
    field = _rotated_field(5)
    # A path that leaves the grid: the voxels at the edges are cut, nothing wraps around.
    corner = field.centres()[0]
    far = field.centres()[-1]
    pts = np.vstack((corner - 2e-3, corner, far, far + 2e-3))
    ts = np.array([0.0, 1.0, 2.0, 3.0])
    fast = swept_volume(field, pts, ts, 1e-3, np.array([True, False, True]))
    # A single cutting point (one tick): the sphere around it, at its time (a radius that no
    # voxel centre lies at exactly, where rounding would decide).
    one = swept_volume(field, pts[1:2], ts[1:2], 1.37e-3)
    monkeypatch.setattr(sweep_kernel, "kernel", None)
    np.testing.assert_allclose(fast, swept_volume(field, pts, ts, 1e-3, np.array([True, False, True])),
                               rtol=0, atol=1e-12)
    np.testing.assert_array_equal(one, swept_volume(field, pts[1:2], ts[1:2], 1.37e-3))
    assert np.isfinite(fast[0, 0, 0]) and np.isfinite(fast[-1, -1, -1])
    assert np.isfinite(one).sum() > 10 and np.all(one[np.isfinite(one)] == 1.0)


@needs_compiled
def test_the_compiled_kernel_refuses_bad_buffers():
    out = np.full((3, 3, 3), np.inf)
    a = np.zeros((2, 3))
    t = np.zeros(2)
    with pytest.raises(ValueError, match="must agree"):
        KERNEL.first_contact(out, a, a, t, np.zeros(3), (1e-3, 1e-3, 1e-3), 1e-3)
    with pytest.raises(TypeError, match="float64"):
        KERNEL.first_contact(out.astype(np.float32), a, a, t, t, (1e-3, 1e-3, 1e-3), 1e-3)
    with pytest.raises(ValueError, match="positive"):
        KERNEL.first_contact(out, a, a, t, t, (1e-3, 0.0, 1e-3), 1e-3)
    with pytest.raises(ValueError, match="3-D"):
        KERNEL.first_contact(np.full(27, np.inf), a, a, t, t, (1e-3, 1e-3, 1e-3), 1e-3)


def test_running_stats_in_blocks_equal_one_at_a_time():
    """The run statistics fold buffered ticks a block at a time (RunStatistics): the same
    mean, std, min, max and time of the (first) max as tick by tick, NaN included."""
    from rcmsnake.simulation.metrics import RunningStats, TimeHistogram

    rng = np.random.default_rng(4)
    xs = np.round(rng.gamma(2.0, 1e-4, size=9000), 7)  # rounded: equal maxima occur
    xs[4000] = xs.max()  # a second, later maximum: the first one's time is kept
    ts = np.arange(xs.shape[0]) * 0.008
    for values in (xs, np.concatenate((xs[:10], [np.nan], xs[10:]))):
        times = np.arange(values.shape[0]) * 0.008
        one, block = RunningStats(), RunningStats()
        for x, t in zip(values.tolist(), times.tolist()):
            one.add(x, t)
        cuts = [0, 1, 700, 4096, 4097, values.shape[0]]
        for a, b in zip(cuts[:-1], cuts[1:]):
            block.add_many(values[a:b], times[a:b])
        assert block.n == one.n
        assert block.max == one.max and block.min == one.min and block.max_at == one.max_at
        if np.isnan(one.mean):
            assert np.isnan(block.mean)
        else:
            assert block.mean == pytest.approx(one.mean, rel=1e-12)
            assert block.std == pytest.approx(one.std, rel=1e-9)
    assert one.max_at != ts[4000] or xs[:4000].max() < xs[4000]
    h1, h2 = TimeHistogram(), TimeHistogram()
    durations = rng.uniform(1e-6, 1e-4, size=500)
    for d in durations.tolist():
        h1.add(d)
    h2.add_many(durations)
    assert h2.n == h1.n and abs(h2.quantile(0.5) / h1.quantile(0.5) - 1) < 0.006


def _model_and_path():
    """The default scenario's through-hole model and a ring of waypoints in its reach."""
    import math

    from rcmsnake.planning.throughhole import Margins, ThroughHoleModel
    from rcmsnake.scenario.schema import load_scenario

    sc = load_scenario()
    setup = sc.build()
    model = ThroughHoleModel.from_scenario(sc, setup.robot, setup.hole, Margins())
    phi = np.linspace(0.0, 1.5 * math.pi, 240)
    ring = np.column_stack((8e-3 * np.cos(phi), 8e-3 * np.sin(phi), np.full(phi.shape, 0.06)))
    return model, setup, ring


@needs_compiled
def test_the_compiled_arm_path_and_cables_equal_the_model_s_own(monkeypatch):
    from rcmsnake.planning.sweep_ik import configurations

    model, setup, ring = _model_and_path()
    cables = model.choose_cables(ring)
    first = model.configurations(ring[:1], cables[:1], setup.q0)[0]
    fast = configurations(model, ring[1:], cables[1:], first, continuing=True)
    monkeypatch.setattr(sweep_kernel, "kernel", None)
    np.testing.assert_array_equal(cables, model.choose_cables(ring))
    reference = model.configurations(ring[1:], cables[1:], first, continuing=True)
    np.testing.assert_allclose(fast, reference, rtol=0, atol=1e-8)


@needs_compiled
def test_the_compiled_arm_path_raises_the_model_s_errors(monkeypatch):
    """A jump (a path that leaves the ring for the far side at once) and a point out of the
    arm's reach give the model's own errors, compiled or not."""
    from rcmsnake.errors import UnreachableError
    from rcmsnake.planning.sweep_ik import configurations

    model, setup, ring = _model_and_path()
    cables = model.choose_cables(ring)
    first = model.configurations(ring[:1], cables[:1], setup.q0)[0]
    jump = np.vstack((ring[1:20], -ring[20:40]))
    cj = np.concatenate((cables[1:20], cables[20:40]))
    messages = []
    for kernel in (KERNEL, None):
        monkeypatch.setattr(sweep_kernel, "kernel", kernel)
        with pytest.raises(UnreachableError) as err:
            configurations(model, jump, cj, first, continuing=True)
        messages.append(str(err.value))
    assert messages[0] == messages[1] and "jump" in messages[0]


def test_the_hole_ranking_s_estimate_is_the_plan_s_lanes():
    """estimate_sweep is plan_sweep's first stage: executing it gives plan_sweep's plan (twice
    the same), and what its lanes sweep is what the executed plan sweeps, to the links and
    fillets."""
    from pathlib import Path

    from rcmsnake.planning.lesion_classes import class_lesion
    from rcmsnake.planning.sweep import estimate_sweep, plan_sweep
    from rcmsnake.scenario.schema import load_scenario

    cup = load_scenario(Path(__file__).resolve().parents[1] / "examples" / "cup_3holes.toml")
    lesion = class_lesion("ellipsoid", cup.hole(), seed=2, voxel_mm=1.0, scale=0.8)
    field = LesionField.of(lesion)
    assert field.fits(lesion) and not field.fits(class_lesion("ellipsoid", cup.hole(), seed=3, voxel_mm=1.0))
    mask = lesion.mask
    est = estimate_sweep(cup, field, hole_index=1, speed=0.05)
    plan, again, direct = est.plan(), est.plan(), plan_sweep(cup, field, hole_index=1, speed=0.05)
    for other in (again, direct):
        np.testing.assert_array_equal(plan.points, other.points)
        assert plan.components == other.components
    planned = np.isfinite(swept_volume(field, plan.points, plan.times, plan.cutter_radius, plan.cutting)) & mask
    lanes = est.cut & mask
    assert est.lanes == plan.lanes + plan.skipped_lanes and est.wrist_turn > 0
    assert lanes.sum() > 0.9 * mask.sum()
    # 1 mm voxels, 0.5 mL: a few rim voxels (on 0.5 mm voxels and 10 mL, within 0.04 %).
    assert np.count_nonzero(lanes ^ planned) <= 0.01 * mask.sum()


def test_the_sweep_reference_s_blocks_equal_its_scalar_formulas():
    """With the run's tick, the reference serves tick-grid times from blocks interpolated at
    once: the same targets and posture targets as one at a time, bit for bit, off-grid
    times and the ends included; the targets it hands out are read-only."""
    from rcmsnake.control.tasks import PostureTask
    from rcmsnake.planning.sweep import SweepPlan

    rng = np.random.default_rng(8)
    n = 300
    times = np.concatenate(([0.0], np.cumsum(rng.uniform(0.0, 0.05, n - 1))))
    times[50] = times[49]  # a zero-length segment
    plan = SweepPlan(np.cumsum(rng.normal(scale=1e-4, size=(n, 3)), axis=0), rng.normal(size=(n, 7)), times,
                     np.zeros(n, dtype=np.int8), 0, 2e-3, 3e-3, 5e-4, 5e-3, 1, 1)
    dt = 0.008
    ticks = (np.arange(int(times[-1] / dt) + 20) + 1) * dt  # past the end too
    queries = np.concatenate((ticks, [0.0, -1.0, 0.5 * dt, times[-1], 1e9])).tolist()
    pa, pb = PostureTask(), PostureTask()
    scalar, block = plan.reference(pa), plan.reference(pb, dt)
    for t in queries:
        a, b = scalar.at(t), block.at(t)
        assert np.array_equal(a, b) and np.array_equal(pa.target, pb.target), t
    served = block.at(ticks[3])
    assert not served.flags.writeable


def test_the_hole_ranking_executes_a_hole_only_when_its_lanes_could_beat_the_executed_plans(monkeypatch):
    """plan_holes ranks by the lanes (ties within RANK_TIE: less wrist turn first), executes
    the best, and executes another hole only if its lanes would sweep more than every plan
    executed so far: here the tied best (A, least wrist turn) drops lanes when executed,
    so B is executed too and goes first; C (lanes well below) is never executed."""
    from pathlib import Path
    from types import SimpleNamespace

    from rcmsnake.scenario.schema import load_scenario
    from rcmsnake.simulation import sweep as sweep_job

    cup = load_scenario(Path(__file__).resolve().parents[1] / "examples" / "cup_3holes.toml")
    mask = np.ones((20, 20, 20), dtype=bool)  # 8000 voxels: RANK_TIE is 4 of them
    lesion = SimpleNamespace(mask=mask, source="test")

    def share(f: float) -> np.ndarray:
        out = np.zeros(mask.size, dtype=bool)
        out[: int(round(f * mask.size))] = True
        return out.reshape(mask.shape)

    executed = []

    class Fake:
        def __init__(self, index, lanes, turn, swept):
            self.hole_index, self.cut, self.wrist_turn, self._swept = index, share(lanes), turn, swept

        def plan(self):
            executed.append(self.hole_index)
            return SimpleNamespace(hole_index=self.hole_index, swept=share(self._swept),
                                   q=np.zeros((2, 7)))

    def run(fakes):
        executed.clear()
        monkeypatch.setattr(sweep_job, "estimate_sweep", lambda sc, field, hole_index, speed, **_: fakes[hole_index])
        monkeypatch.setattr(sweep_job, "_planned", lambda field, plan: plan.swept)
        holes = [SimpleNamespace(arm_reachable=True, reachable=np.ones(1, dtype=bool)) for _ in fakes]
        report = SimpleNamespace(ranking=(0, 1, 2), holes=holes)
        return [p.hole_index for p in sweep_job.plan_holes(cup, lesion, None, "auto", report)]

    # A and B tie (within RANK_TIE), A turns the wrist less but its plan drops lanes.
    assert run([Fake(0, 1.0, 10.0, 0.80), Fake(1, 0.9997, 20.0, 0.9997), Fake(2, 0.90, 5.0, 0.90)]) == [1]
    assert executed == [0, 1]
    # The same, A executing all its lanes: only A is executed.
    assert run([Fake(0, 1.0, 10.0, 1.0), Fake(1, 0.9997, 20.0, 0.9997), Fake(2, 0.90, 5.0, 0.90)]) == [0]
    assert executed == [0]
    # Outside the tie, the lanes' volume decides before the wrist turn.
    assert run([Fake(0, 0.95, 1.0, 0.95), Fake(1, 0.999, 20.0, 0.999), Fake(2, 0.90, 5.0, 0.90)]) == [1]
    assert executed == [1]


@needs_compiled
def test_the_compiled_arm_path_raises_the_model_s_limit_error(monkeypatch):
    """A ring of 2.5 turns about the axis winds the wrist past its 2 pi: the compiled path
    raises the model's own error (the same joint, waypoint and angle) without re-running it."""
    import math

    from rcmsnake.errors import UnreachableError
    from rcmsnake.planning.sweep_ik import configurations

    model, setup, _ = _model_and_path()
    phi = np.linspace(0.0, 5.0 * math.pi, 900)
    ring = np.column_stack((8e-3 * np.cos(phi), 8e-3 * np.sin(phi), np.full(phi.shape, 0.06)))
    cables = model.choose_cables(ring)
    first = model.configurations(ring[:1], cables[:1], setup.q0)[0]
    messages = []
    for kernel in (KERNEL, None):
        monkeypatch.setattr(sweep_kernel, "kernel", kernel)
        with pytest.raises(UnreachableError) as err:
            configurations(model, ring[1:], cables[1:], first, continuing=True)
        messages.append(str(err.value))
    assert messages[0] == messages[1] and "needs joint 6" in messages[0]


@needs_compiled
def test_the_compiled_reach_margin_and_cable_scores_equal_the_numpy_path(monkeypatch):
    """The reach margin's maximum over the cables (which skips cables that cannot be the
    maximum) and choose_cables' scores: the numpy path's at random points, along a path, on
    the axis and at NaN / infinite points, to rounding; the cable row loop in C: bit for bit
    the Python loop's on the same scores.

    Rounding, not bits, for the margins and the scores: numpy's SIMD kernels of sin, cos and
    atan2 (SVML on AVX-512 CPUs) round a few ulps from libm's, which the C path calls, so
    on such a CPU the two differ in the last bits (3.5e-18 m seen). 1e-14 m and 1e-12 of a
    log-barrier score are far below anything a plan can resolve (its grids are 0.1 mm)."""
    import math

    model, _, ring = _model_and_path()
    rng = np.random.default_rng(3)
    pts = np.vstack((rng.uniform([-0.03, -0.03, 0.0], [0.03, 0.03, 0.11], (4000, 3)), ring,
                     [[0.0, 0.0, 0.0], [0.0, 0.0, 0.06], [math.nan, 0.0, 0.06], [0.01, 0.0, math.nan],
                      [math.inf, 0.0, 0.06]]))
    fast_scores: list[np.ndarray] = []
    slow_scores: list[np.ndarray] = []

    def record(p, s):
        fast_scores.append(s.copy())
        return s

    def replay(p, s):  # the numpy path's scores recorded, the C path's handed on
        slow_scores.append(s.copy())
        return fast_scores[len(slow_scores) - 1].copy()

    model.cable_score = record
    fast, fast_cables = model.reach_margin(pts), model.choose_cables(pts)
    monkeypatch.setattr(sweep_kernel, "kernel", None)
    model.cable_score = replay
    with np.errstate(invalid="ignore"):
        slow, slow_cables = model.reach_margin(pts), model.choose_cables(pts)
    np.testing.assert_array_equal(np.isfinite(fast), np.isfinite(slow))
    np.testing.assert_allclose(fast, slow, rtol=0.0, atol=1e-14)
    np.testing.assert_array_equal(fast_cables, slow_cables)
    assert len(fast_scores) == len(slow_scores) > 1
    for a, b in zip(fast_scores, slow_scores):
        np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b))
        np.testing.assert_allclose(a, b, rtol=0.0, atol=1e-12)
    assert 0.2 < np.mean(fast >= 0) < 0.8 and np.all(fast[-3:] == -math.inf)  # no reach at NaN, inf


def _grid_linker(ok: np.ndarray, budget: int):
    from rcmsnake.planning.sweep_links import Linker

    linker = Linker.__new__(Linker)
    linker.step, linker.budget, linker.budget_hits = 1e-3, budget, 0
    linker._grid = (np.array([0.01, -0.02, 0.03]), np.array(ok.shape), ok)
    return linker


@needs_compiled
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_compiled_link_search_finds_the_python_a_star_s_path(seed, monkeypatch):
    """The link search in C expands the cells in heapq's order: the same path as the Python
    A* on random grids (found, none, or the budget hit, counted the same)."""
    rng = np.random.default_rng(seed)
    found = {KERNEL: 0, None: 0}
    for trial in range(12):
        shape = tuple(int(x) for x in rng.integers(6, 30, 3))
        ok = rng.uniform(size=shape) > rng.uniform(0.2, 0.65)
        budget = 40 if trial % 4 == 0 else 2_000_000
        lo = np.array([0.01, -0.02, 0.03])
        ends = lo + rng.uniform(0.0, 1.0, (2, 2, 3)) * (np.array(shape) - 1) * 1e-3
        paths, hits = {}, {}
        for kernel in (KERNEL, None):
            monkeypatch.setattr(sweep_kernel, "kernel", kernel)
            linker = _grid_linker(ok, budget)
            paths[kernel] = [linker._astar(p, q) for p, q in ends]
            hits[kernel] = linker.budget_hits
            found[kernel] += sum(p is not None for p in paths[kernel])
        assert hits[KERNEL] == hits[None]
        for a, b in zip(paths[KERNEL], paths[None]):
            assert (a is None) == (b is None)
            if a is not None:
                np.testing.assert_array_equal(a, b)
    assert found[KERNEL] == found[None] > 5


@needs_compiled
def test_the_compiled_link_search_refuses_bad_input():
    ok = np.ones((4, 4, 4), dtype=np.uint8)
    with pytest.raises(ValueError, match="cells of the grid"):
        KERNEL.grid_astar(ok, (0, 0, 0), (4, 0, 0), 10)
    with pytest.raises(TypeError, match="3-D"):
        KERNEL.grid_astar(np.ones((4, 16), dtype=np.uint8), (0, 0, 0), (1, 1, 1), 10)
    with pytest.raises(ValueError, match="must agree"):
        KERNEL.reach_margin(np.zeros(3), np.zeros(2), np.zeros(4), np.zeros(4), np.zeros(3),
                            0.0, 1.0, 0.1, 0.0)


def test_reach_takes_the_lesion_s_field_as_a_value_and_refuses_another():
    """run_sweep computes the lesion's signed distance field once and hands it to reach (an
    explicit value, no cache keyed by the lesion object): the same report as reach computing
    it itself; another lesion's field is refused with the project's error."""
    from rcmsnake.errors import InputError
    from rcmsnake.planning.lesion_classes import class_lesion
    from rcmsnake.planning.reach import reach
    from rcmsnake.scenario.schema import load_scenario

    sc = load_scenario()
    lesion = class_lesion("ellipsoid", sc.hole(), seed=1, voxel_mm=1.0, scale=0.6)
    other = class_lesion("ellipsoid", sc.hole(), seed=2, voxel_mm=1.0, scale=0.6)
    given, own = reach(sc, lesion, lesion_field=LesionField.of(lesion)), reach(sc, lesion)
    assert given.to_json() == own.to_json()
    with pytest.raises(InputError, match="not the lesion's"):
        reach(sc, lesion, lesion_field=LesionField.of(other))


@needs_compiled
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_compiled_tip_workspace_rows_equal_the_numpy_path(seed, monkeypatch):
    """The tip workspace's phi intervals per row (the compiled loop takes asin once per run
    of segments, of the extreme sin beta): the numpy path's, to rounding (1e-14 rad; asin
    rounds a few ulps apart in numpy's SIMD and libm), the same rows and intervals, the
    same volume. Seeded limits around the scenario's (the cone, the insertion window and the
    cable range, the rigid tool and a coarse sampling among them)."""
    from rcmsnake.planning.tip_workspace import ReachLimits, TipWorkspace
    from rcmsnake.scenario.schema import load_scenario

    sc = load_scenario()
    base = ReachLimits.from_scenario(sc)
    rng = np.random.default_rng(seed)
    span = base.cable_hi - base.cable_lo
    lo = base.cable_lo + rng.uniform(0.0, 0.3) * span
    limits = ReachLimits(base.min_depth * rng.uniform(0.5, 1.5), base.max_depth * rng.uniform(0.8, 1.2),
                         base.cone * rng.uniform(0.3, 1.5), lo, lo + rng.uniform(0.2, 0.7) * span)
    sdm = sc.sdm()
    cases = [dict(), dict(rigid=True), dict(cables=int(rng.integers(5, 60)), row_step=1e-4)]
    for options in cases:
        fast = TipWorkspace(sdm, limits, **options)
        monkeypatch.setattr(sweep_kernel, "kernel", None)
        slow = TipWorkspace(sdm, limits, **options)
        monkeypatch.setattr(sweep_kernel, "kernel", KERNEL)
        assert fast.phi_lo.shape == slow.phi_lo.shape
        for a, b in ((fast.phi_lo, slow.phi_lo), (fast.phi_hi, slow.phi_hi)):
            np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
            np.testing.assert_allclose(a, b, rtol=0.0, atol=1e-14, equal_nan=True)
        assert fast.volume == pytest.approx(slow.volume, rel=1e-12)
        assert np.isfinite(fast.phi_lo).sum() > 100


@needs_compiled
def test_the_compiled_tip_workspace_rows_refuse_bad_buffers():
    r, x = np.linspace(0.05, 0.1, 5), np.linspace(0.0, 0.01, 4)
    out = np.zeros(8)
    with pytest.raises(ValueError, match="K >= 2"):
        KERNEL.row_intervals(r, x[:1], x[:1], x[:1], 0.1, out, out.copy(), out.copy())
    with pytest.raises(ValueError, match="cap"):
        KERNEL.row_intervals(r, x, x, x, 0.1, out, out[:4].copy(), out.copy())
    with pytest.raises(TypeError, match="float64"):
        KERNEL.row_intervals(r.astype(np.float32), x, x, x, 0.1, out, out.copy(), out.copy())
    # Fewer slots than intervals: the count tells, nothing is written past the slots.
    few = np.zeros(1)
    count = KERNEL.row_intervals(r, x, x + 0.04, x + 0.2, 0.1, few, few.copy(), few.copy())
    assert count == 5


def test_the_initial_pose_s_memo_gives_the_solve_s_pose(monkeypatch):
    """initial_configuration remembers solved poses by their inputs' values: a repeated call
    gives the pose a fresh solve gives (bit for bit), as a copy the caller may change; another
    depth is solved anew."""
    from rcmsnake.scenario import pose
    from rcmsnake.scenario.schema import load_scenario

    sc = load_scenario()
    robot, hole, st = sc.robot(), sc.hole(), sc.settings
    args = (robot, hole.origin, hole.axis, st.insertion.initial_depth, np.array(st.robot.seed_joints),
            st.fixtures.cable_min)
    monkeypatch.setattr(pose, "_SOLVED", {})
    first = pose.initial_configuration(*args)
    first[0] += 1.0  # the caller's copy
    again = pose.initial_configuration(*args)
    monkeypatch.setattr(pose, "_SOLVED", {})
    np.testing.assert_array_equal(again, pose.initial_configuration(*args))
    deeper = pose.initial_configuration(*args[:3], args[3] + 2e-3, *args[4:])
    assert len(pose._SOLVED) == 2 and not np.array_equal(deeper, again)


@pytest.mark.parametrize("kind", ["partly-out", "deadzone-shell", "partly-far"])
def test_the_cuttable_voxels_decided_only_where_asked_are_those_of_the_whole_grid(kind):
    """cuttable_voxels(where=W) (the coverage's margin band asks only about the uncut
    cuttable voxels) is the whole grid's verdict on W, bit for bit, for W the whole lesion,
    a seeded random subset and the voxels near the reach boundary; lesions that the reach
    boundary crosses (the sub-voxel centres beside it decide there)."""
    from rcmsnake.planning.lesion_classes import class_lesion
    from rcmsnake.planning.reach import controller_limits
    from rcmsnake.planning.sweep_field import cuttable_voxels
    from rcmsnake.planning.tip_workspace import TipWorkspace
    from rcmsnake.scenario.schema import load_scenario

    sc = load_scenario()
    hole = sc.hole()
    lesion = class_lesion(kind, hole, seed=3, scale=0.6, voxel_mm=0.5)
    field = LesionField.of(lesion)
    ws = TipWorkspace(sc.sdm(), controller_limits(sc))
    calls = []

    def reachable(p):
        calls.append(p.shape[0])
        return ws.contains(hole.to_hole(p))

    radius, tol = 1e-3, 5e-4
    full = cuttable_voxels(field, reachable, radius, tol)
    asked_full = sum(calls)
    assert 0 < full.sum() < field.mask.sum()
    rng = np.random.default_rng(5)
    ok = np.zeros(field.mask.shape, dtype=bool)
    ok[tuple(lesion.indices[ws.contains(hole.to_hole(lesion.points()))].T)] = True
    from scipy.ndimage import binary_dilation

    edge = binary_dilation(ok, iterations=2) & ~binary_dilation(~ok, iterations=2) | \
        (binary_dilation(~ok, iterations=2) & ok)
    near = np.argwhere(edge & field.mask)
    corner = np.zeros(field.mask.shape, dtype=bool)  # the edge voxels of a small box (a cut-out grid)
    c0 = near[len(near) // 2]
    corner[tuple(slice(max(int(c) - 4, 0), int(c) + 5) for c in c0)] = True
    for where in (field.mask, rng.uniform(size=field.mask.shape) < 0.02, edge & field.mask,
                  edge & corner, np.zeros(field.mask.shape, dtype=bool)):
        calls.clear()
        got = cuttable_voxels(field, reachable, radius, tol, where)
        np.testing.assert_array_equal(got, full & where)
        if where.sum() < 0.05 * field.mask.sum():
            assert sum(calls) < asked_full  # the reach was asked about the zone only
    with pytest.raises(Exception, match="shape"):
        cuttable_voxels(field, reachable, radius, tol, np.zeros((2, 2, 2), dtype=bool))


@pytest.mark.parametrize("kind", ["torus", "two-parts", "partly-out"])
def test_the_signed_distance_s_inside_part_on_the_lesion_s_box_is_the_whole_grid_s(kind):
    """LesionField's inside distances are taken on the mask's bounding box grown by a voxel:
    bit for bit the whole grid's distance transform, also for a lesion at the grid's edge."""
    from scipy.ndimage import distance_transform_edt

    from rcmsnake.planning.lesion_classes import class_lesion
    from rcmsnake.planning.sweep_field import _inside_distance
    from rcmsnake.scenario.schema import load_scenario

    lesion = class_lesion(kind, load_scenario().hole(), seed=2, scale=0.7, voxel_mm=0.5)
    spacing = np.linalg.norm(lesion.affine[:3, :3], axis=0)
    middle = int(np.argwhere(lesion.mask)[:, 2].mean())
    for mask in (lesion.mask, lesion.mask[:, :, middle:]):  # the lesion whole, and cut at the grid's edge
        np.testing.assert_array_equal(_inside_distance(mask, spacing), distance_transform_edt(mask, sampling=spacing))
        assert mask.any()


@needs_compiled
@pytest.mark.parametrize("seed", [0, 1])
def test_the_compiled_signed_distance_equals_map_coordinates(seed, monkeypatch):
    """LesionField.distance's compiled interpolation: map_coordinates' (order 1, constant
    beyond the grid) bit for bit, at random points in and around a rotated anisotropic grid,
    on its faces (an index of exactly 0 or len - 1: the mirrored corner), just past them,
    at voxel centres and at NaN."""
    field = _rotated_field(seed)
    rng = np.random.default_rng(seed)
    shape = np.array(field.mask.shape)
    idx = rng.uniform(-1.5, shape + 0.5, size=(20000, 3))
    idx[:2000] = np.round(idx[:2000])
    idx[2000:3000, 0] = shape[0] - 1
    idx[3000:3100, 1] = np.nextafter(shape[1] - 1, np.inf)
    idx[3100:3200, 2] = np.nextafter(0.0, -1.0)
    idx[3200:3300, 2] = 0.0
    pts = idx @ field.affine[:3, :3].T + field.affine[:3, 3]
    pts[3300:3310, 1] = np.nan
    fast = field.distance(pts)
    monkeypatch.setattr(sweep_kernel, "kernel", None)
    slow = field.distance(pts)
    np.testing.assert_array_equal(fast, slow)
    assert np.isnan(fast[3300:3310]).sum() == 0 and (fast > 0).sum() > 100
    with pytest.raises(ValueError, match="3-D"):
        KERNEL.trilinear(np.zeros((3, 3)), np.zeros((1, 3)), np.zeros(1), 0.0)


def test_the_cuttable_voxels_on_the_lesion_s_box_are_those_of_the_whole_grid():
    """cuttable_voxels works on the box around the centres deep enough in the lesion: the
    verdicts of the whole grid (_cuttable on the field itself), bit for bit, for lesions the
    reach boundary crosses and one at the grid's edge."""
    from rcmsnake.planning.lesion_classes import class_lesion
    from rcmsnake.planning.reach import controller_limits
    from rcmsnake.planning.sweep_field import _cuttable, cuttable_voxels
    from rcmsnake.planning.tip_workspace import TipWorkspace
    from rcmsnake.scenario.schema import load_scenario

    sc = load_scenario()
    hole = sc.hole()
    ws = TipWorkspace(sc.sdm(), controller_limits(sc))

    def reachable(p):
        return ws.contains(hole.to_hole(p))

    for kind in ("partly-out", "deadzone-shell", "two-parts"):
        lesion = class_lesion(kind, hole, seed=4, scale=0.6, voxel_mm=0.5)
        middle = int(np.argwhere(lesion.mask)[:, 0].mean())
        for mask in (lesion.mask, lesion.mask[middle:]):
            affine = lesion.affine.copy()
            affine[:3, 3] += affine[:3, :3] @ [lesion.mask.shape[0] - mask.shape[0], 0, 0]
            field = LesionField(mask, affine)
            got = cuttable_voxels(field, reachable, 1e-3, 5e-4)
            np.testing.assert_array_equal(got, _cuttable(field, reachable, 1e-3, 5e-4, None))
            assert got.any()


@pytest.mark.parametrize("kind", ["two-parts", "partly-out"])
def test_the_components_owners_and_near_labels_on_the_box_are_the_whole_grid_s(kind):
    """components() measures the distances to the admissible centres on the box around them:
    the owners and near labels of the whole grid's distance transform, bit for bit."""
    from scipy import ndimage

    from rcmsnake.planning.lesion_classes import class_lesion
    from rcmsnake.planning.sweep_components import components
    from rcmsnake.planning.throughhole import Margins, ThroughHoleModel
    from rcmsnake.scenario.schema import load_scenario

    sc = load_scenario()
    setup = sc.build()
    model = ThroughHoleModel.from_scenario(sc, setup.robot, setup.hole, Margins())
    lesion = class_lesion(kind, setup.hole, seed=5, scale=0.6, voxel_mm=0.5)
    field = LesionField.of(lesion)
    radius, inner = 1e-3, 5e-4
    parts = components(field, model.reach_margin, setup.hole, inner, radius)
    assert parts.count >= 1
    dist, nearest = ndimage.distance_transform_edt(parts.labels == 0, sampling=field.spacing, return_indices=True)
    nearest = tuple(nearest)
    excess = np.clip(field.sdf - inner, 0.0, float(field.spacing.min()))
    owner = np.where(field.mask & (dist <= radius + excess[nearest] + 1e-12), parts.labels[nearest], 0)
    near = parts.labels[nearest]
    near[dist > 2.0 * float(field.spacing.max())] = 0
    np.testing.assert_array_equal(parts.owner, owner)
    np.testing.assert_array_equal(parts.near, near)
    assert parts.owner.dtype == owner.dtype and (parts.owner > 0).sum() > 100


@needs_compiled
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_compiled_waypoint_choice_equals_the_python_loop(seed, monkeypatch):
    """sweep_path._waypoints' kept samples in C: the Python loop's, on seeded paths (rings
    about the axis, whose azimuth decides, and zigzags, whose vertices and spacing decide),
    and on a path of one repeated point."""
    from rcmsnake.planning.sweep_path import _waypoints

    rng = np.random.default_rng(seed)
    phi = np.linspace(0.0, rng.uniform(1.0, 7.0), 40)
    radius = rng.uniform(2e-4, 8e-3)
    ring = np.column_stack((radius * np.cos(phi), radius * np.sin(phi), np.full(40, 0.06)))
    zigzag = np.cumsum(rng.normal(scale=rng.uniform(1e-4, 2e-3), size=(30, 3)), axis=0) + [0.004, 0.0, 0.06]
    for path in (ring, zigzag, np.vstack((ring, zigzag)), np.repeat(ring[:1], 3, axis=0)):
        kinds = rng.integers(0, 3, size=path.shape[0])
        fast = _waypoints(path, kinds)
        monkeypatch.setattr(sweep_kernel, "kernel", None)
        slow = _waypoints(path, kinds)
        monkeypatch.setattr(sweep_kernel, "kernel", KERNEL)
        np.testing.assert_array_equal(fast[0], slow[0])
        np.testing.assert_array_equal(fast[1], slow[1])
        assert fast[0].shape[0] >= 2


@needs_compiled
def test_the_compiled_margin_table_equals_its_numpy_interpolation(monkeypatch):
    """MarginTable's bilinear values and its choice of the points computed exactly, in C:
    the numpy expression's bit for bit (the exact values from the same compiled
    reach_margin), at random points in and beyond the table, on the axis and at NaN."""
    from rcmsnake.planning.sweep_lattice import MarginTable

    model, _, ring = _model_and_path()
    table = MarginTable(model, 0.03, 0.02, 0.12)
    rng = np.random.default_rng(4)
    pts = np.vstack((rng.uniform([-0.035, -0.035, 0.0], [0.035, 0.035, 0.13], (20000, 3)), ring,
                     [[0.0, 0.0, 0.06], [np.nan, 0.0, 0.06], [0.01, 0.0, np.nan]]))
    asked: list[int] = []
    exact = model.reach_margin

    def compiled_margin(p, *args, **kwargs):  # the compiled reach margin on both paths
        asked.append(np.asarray(p).reshape(-1, 3).shape[0])
        saved, sweep_kernel.kernel = sweep_kernel.kernel, KERNEL
        try:
            return exact(p, *args, **kwargs)
        finally:
            sweep_kernel.kernel = saved

    monkeypatch.setattr(model, "reach_margin", compiled_margin)
    fast = table(pts)
    fast_asked = sum(asked)
    asked.clear()
    monkeypatch.setattr(sweep_kernel, "kernel", None)
    with np.errstate(invalid="ignore"):
        slow = table(pts)
    np.testing.assert_array_equal(fast, slow)
    assert fast_asked == sum(asked) > 0 and np.isfinite(fast[:20000]).all()
