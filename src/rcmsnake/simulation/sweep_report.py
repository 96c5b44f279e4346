"""What a sweep removed: ``coverage.json`` and the printed summary, from the segments' runs.

This module's one job is measuring and reporting a finished sweep: the cutter sphere's
swept volume on the true tip of every tick with the cutter on (per segment, then their
union), against what the holes used can reach and cut; the lesion's parts (the
components of the admissible set), the transits and every piece left out, each with its
volume and reason, so that nothing the planner dropped goes unmentioned.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import InputError
from ..planning.lesion import Lesion
from ..planning.sweep import LesionField, SweepPlan, swept_volume

__all__ = ["COVERAGE_KEYS", "Segment", "coverage_report", "sweep_summary"]

COVERAGE_KEYS = (
    "hole_index",
    "cutter_radius_mm",
    "spacing_mm",
    "overcut_tolerance_mm",
    "min_hole_gain",
    "lesion_volume_ml",
    "reachable_fraction",
    "cuttable_fraction",
    "planned_fraction",
    "achieved_fraction",
    "achieved_over_reachable",
    "achieved_over_cuttable",
    "overcut_ml",
    "missed_reachable_ml",
    "missed_cuttable_ml",
    "margin_band_ml",
    "path_length_mm",
    "transit_length_mm",
    "duration_s",
    "ticks",
    "transit_ticks",
    "tip_error_p50_mm",
    "tip_error_p95_mm",
    "tip_error_max_mm",
    "infeasible_ticks",
    "rcm_dist_max_mm",
    "holes_used",
    "components",
    "transits",
    "skipped_lanes",
    "warnings",
)
_ML = 1e6  # m^3 -> mL
_WARN_EFFICIENCY = 0.9  # below this share of the cuttable volume removed, the summary warns
_WARN_BAND = 0.01  # a margin band above this share of the cuttable volume is warned about
_TARGET_EFFICIENCY = 0.97  # achieved / cuttable below it: the summary says what of the rest no plan can reach


@dataclass(frozen=True, eq=False)
class Segment:
    """One hole's part of a sweep: its plan and its run (times run on across segments)."""

    plan: SweepPlan
    metrics: dict[str, Any]
    tips: np.ndarray  # (ticks + 1, 3) true tip [m], the start first (empty in a result)
    times: np.ndarray  # (ticks + 1,) [s] (the first and last in a result)
    errors: np.ndarray  # (ticks,) tip error [m] (empty in a result: see its tip_errors)
    cut: np.ndarray  # (ticks,) bool: the cutter was on during the tick
    ticks: int


@dataclass(frozen=True, eq=False)
class Report:
    coverage: dict[str, Any]
    removed_at: np.ndarray
    planned_removed_at: np.ndarray
    reachable: np.ndarray
    cuttable: np.ndarray
    component: np.ndarray  # per voxel: its part, 1.. as ``coverage["components"]`` (0: outside the lesion)
    segment: np.ndarray  # per voxel: the segment that removed it first, 1.. as ``holes_used`` (0: never)


def coverage_report(scenario, lesion: Lesion, field: LesionField, report, segments: list[Segment], *,
                    free_cuttable: np.ndarray | None = None) -> Report:
    """``coverage.json`` of the segments (see :data:`COVERAGE_KEYS` and the README).
    ``free_cuttable``: with collisions, the collision-free cuttable voxels (grid shape): a
    component's ``reason`` is then given when it removed less than its share of those
    (or when the planner gave one), not of the tip-only cuttable."""
    from scipy import ndimage
    from scipy.spatial import cKDTree

    mask = lesion.mask
    count = max(1, int(np.count_nonzero(mask)))
    vox = lesion.voxel_volume
    first = segments[0].plan
    r, tol = first.cutter_radius, first.overcut_tolerance
    removed_by = []
    for s in segments:
        removed_by.append(swept_volume(field, s.tips, s.times, r, s.cut))
    removed = np.minimum.reduce(removed_by)
    # The segment that cut each voxel first (a tie, e.g. a segment's start pose on the last
    # one's end time: the earlier segment, which was there first).
    segment = np.where(np.isfinite(removed), np.argmin(np.stack(removed_by), axis=0) + 1, 0).astype(np.int8)
    offsets = [float(s.times[0]) for s in segments]
    from .sweep import planned_removed_at

    planned = np.minimum.reduce([planned_removed_at(field, s.plan) + o for s, o in zip(segments, offsets)])
    inside = tuple(lesion.indices.T)
    used = list(dict.fromkeys(s.plan.hole_index for s in segments))
    reachable = np.zeros(mask.shape, dtype=bool)
    cuttable = np.zeros(mask.shape, dtype=bool)
    for i in used:
        reachable[inside] |= report.holes[i].reachable
        cuttable[inside] |= report.holes[i].cuttable
    cut = np.isfinite(removed)
    achieved = cut & mask
    n_ach, n_reach, n_cut = (int(np.count_nonzero(x)) for x in (achieved, reachable, cuttable))
    overcut = cut & ~mask & (field.sdf < -tol)
    uncut = cuttable & ~cut
    band = uncut & ~_plannable(scenario, field, used, r, tol, segments, uncut)  # left where no plan may go

    # Components: of the union of the holes' admissible sets; lesion voxels go to the nearest.
    adm = np.zeros(mask.shape, dtype=bool)
    for s in segments:
        adm |= admissible_labels(s.plan) > 0
    labels, n_comp = ndimage.label(adm, structure=np.ones((3, 3, 3), dtype=bool))
    parts, n_parts = ndimage.label(mask, structure=np.ones((3, 3, 3), dtype=bool))
    owner = np.zeros(mask.shape, dtype=np.int32)
    if n_comp == 1:
        owner[:] = 1  # every lesion voxel is nearest to the one component
    elif n_comp:
        nearest = ndimage.distance_transform_edt(
            labels == 0, sampling=field.spacing, return_indices=True, return_distances=False
        )
        owner = labels[tuple(nearest)]
    with_adm = np.unique(parts[adm & mask]) if n_comp else np.zeros(0, dtype=int)
    owner[~np.isin(parts, with_adm)] = 0
    owner[~mask] = 0

    firsts: dict[int, dict[int, int]] = {}  # per plan: its label -> the union's label

    def union_label(plan: SweepPlan, label: int) -> int:
        if id(plan) not in firsts:
            flat = admissible_labels(plan).reshape(-1)
            own, at = np.unique(flat, return_index=True)
            firsts[id(plan)] = {int(k): int(labels.reshape(-1)[i]) for k, i in zip(own, at) if k}
        return firsts[id(plan)].get(int(label), 0)

    reasons: dict[int, list[str]] = {}
    for s in segments:
        p = s.plan
        for c in p.components:
            if c["reason"] and c["reason"] != "nothing of it is left to remove":
                reasons.setdefault(union_label(p, c["label"]), []).append(
                    f"hole {p.hole_index}: {c['reason']}"
                )
    components = []
    sizes: list[tuple[int, int]] = []  # (cuttable, volume) voxels of each part
    for k in range(1, n_comp + 1):
        own = owner == k
        vol, cut_k, ach_k = (int(np.count_nonzero(x)) for x in (own, own & cuttable, own & achieved))
        sizes.append((cut_k, vol))
        per_hole = [int(np.count_nonzero(own & mask & np.isfinite(rb))) for rb in removed_by]
        best = int(np.argmax(per_hole)) if any(per_hole) else None  # counts: >= 0
        reason = None
        ref_k = cut_k if free_cuttable is None else int(np.count_nonzero(own & free_cuttable))
        if ach_k < _WARN_EFFICIENCY * ref_k or (free_cuttable is not None and reasons.get(k)
                                                 and ach_k < _WARN_EFFICIENCY * cut_k):
            reason = "; ".join(reasons.get(k, [])) or "not swept"
        comp: dict[str, Any] = {
            "volume_ml": vol * vox * _ML,
            "cuttable_ml": cut_k * vox * _ML,
            "achieved_ml": ach_k * vox * _ML,
            "hole_index": None if best is None else segments[best].plan.hole_index,
            "reason": reason,
        }
        if free_cuttable is not None:  # what the reason is measured against
            comp["collision_free_cuttable_ml"] = ref_k * vox * _ML
        components.append(comp)
    for part in range(1, n_parts + 1):
        if part in with_adm:
            continue
        own = parts == part
        components.append(
            {
                "volume_ml": int(np.count_nonzero(own)) * vox * _ML,
                "cuttable_ml": int(np.count_nonzero(own & cuttable)) * vox * _ML,
                "achieved_ml": int(np.count_nonzero(own & achieved)) * vox * _ML,
                "hole_index": None,
                "reason": "no point of it is deep enough inside the lesion and reachable for the "
                "cutter centre through the holes used",
            }
        )

    transits = []
    for s in segments:
        p = s.plan
        t_tick = s.times[1:] - s.times[0]
        for t in p.transits:
            t0, t1 = p.times[t["first"]], p.times[t["last"]]
            ticks = int(np.count_nonzero((t_tick > t0) & (t_tick <= t1) & ~s.cut))
            transits.append(
                {
                    "hole_index": p.hole_index,
                    "from": union_label(p, t["from"]) or None if t["from"] else None,
                    "to": union_label(p, t["to"]) or None if t["to"] else None,
                    "length_mm": t["length"] * 1e3,
                    "ticks": ticks,
                }
            )
    skipped = []
    centres = field.centres(mask)
    tree = cKDTree(centres) if centres.shape[0] else None
    flat_missed = (mask & ~cut)[mask]
    for s in segments:
        for sk in s.plan.skipped:
            near: set[int] = set()
            if tree is not None:
                for h in tree.query_ball_point(sk["points"][::2], r):
                    near.update(h)
            idx = np.fromiter(near, dtype=np.int64, count=len(near))
            missed = int(np.count_nonzero(flat_missed[idx])) if idx.size else 0
            skipped.append(
                {
                    "hole_index": s.plan.hole_index,
                    "component": union_label(s.plan, sk["component"]),
                    "volume_ml": missed * vox * _ML,
                    "reason": sk["reason"],
                }
            )

    # Parts are numbered by the lesion volume they can remove (cuttable), largest first, as
    # the planner orders its components; the parts with no admissible point stay last.
    rank = sorted(range(n_comp), key=lambda k: (-sizes[k][0], -sizes[k][1]))
    components[:n_comp] = [components[k] for k in rank]
    new_label = {old + 1: new + 1 for new, old in enumerate(rank)}
    # Every lesion voxel's part, numbered as ``components`` (for the figures and the viewer).
    component = np.zeros(mask.shape, dtype=np.int16)
    for old, new in new_label.items():
        component[owner == old] = new
    extra = n_comp
    for part in range(1, n_parts + 1):
        if part not in with_adm:
            extra += 1
            component[parts == part] = extra
    for entry in transits:
        entry["from"], entry["to"] = (new_label.get(entry[k], entry[k]) for k in ("from", "to"))
    for entry in skipped:
        entry["component"] = new_label.get(entry["component"], entry["component"])

    e = np.concatenate([s.errors for s in segments]) * 1e3
    e = e if e.size else np.zeros(1)
    holes_used = []
    for k, s in enumerate(segments, start=1):
        mine = achieved & (segment == k)
        se = s.errors * 1e3 if s.errors.size else np.zeros(1)
        holes_used.append(
            {
                "hole_index": s.plan.hole_index,
                "achieved_ml": int(np.count_nonzero(mine)) * vox * _ML,
                "ticks": int(s.ticks),
                "transit_ticks": int(np.count_nonzero(~s.cut)),
                "duration_s": float(s.metrics["duration_s"]),
                "path_length_mm": s.plan.length * 1e3,
                "tip_error_p95_mm": float(np.percentile(se, 95)),
                "rcm_dist_max_mm": float(s.metrics["rcm_dist_max_mm"]),
            }
        )
    transit_length = sum(
        float(np.linalg.norm(np.diff(s.plan.points, axis=0), axis=1)[~s.plan.cutting].sum()) for s in segments
    )
    c = {
        "hole_index": first.hole_index,
        "cutter_radius_mm": r * 1e3,
        "spacing_mm": first.spacing * 1e3,
        "overcut_tolerance_mm": tol * 1e3,
        "min_hole_gain": float(scenario.settings.lesion.min_hole_gain),
        "lesion_volume_ml": lesion.volume * _ML,
        "reachable_fraction": n_reach / count,
        "cuttable_fraction": n_cut / count,
        "planned_fraction": int(np.count_nonzero(np.isfinite(planned) & mask)) / count,
        "achieved_fraction": n_ach / count,
        "achieved_over_reachable": n_ach / n_reach if n_reach else None,
        "achieved_over_cuttable": n_ach / n_cut if n_cut else None,
        "overcut_ml": int(np.count_nonzero(overcut)) * vox * _ML,
        "missed_reachable_ml": int(np.count_nonzero(reachable & ~cut)) * vox * _ML,
        "missed_cuttable_ml": int(np.count_nonzero(cuttable & ~cut)) * vox * _ML,
        "margin_band_ml": int(np.count_nonzero(band)) * vox * _ML,
        "path_length_mm": sum(s.plan.length for s in segments) * 1e3,
        "transit_length_mm": transit_length * 1e3,
        "duration_s": float(sum(s.metrics["duration_s"] for s in segments)),
        "ticks": int(sum(s.ticks for s in segments)),
        "transit_ticks": int(sum(np.count_nonzero(~s.cut) for s in segments)),
        "tip_error_p50_mm": float(np.percentile(e, 50)),
        "tip_error_p95_mm": float(np.percentile(e, 95)),
        "tip_error_max_mm": float(e.max()),
        "infeasible_ticks": int(sum(s.metrics["infeasible_ticks"] for s in segments)),
        "rcm_dist_max_mm": float(max(s.metrics["rcm_dist_max_mm"] for s in segments)),
        "holes_used": holes_used,
        "components": components,
        "transits": transits,
        "skipped_lanes": skipped,
    }
    c["warnings"] = _warnings(c, segments)
    return Report(c, removed, planned, reachable, cuttable, component, segment)


def _plannable(scenario, field: LesionField, used: list[int], r: float, tol: float,
               segments: Sequence[Segment] = (), where: np.ndarray | None = None) -> np.ndarray:
    """What the holes used can cut with the cutter centre kept inside the plan's margins to
    the limits (``Margins``: cone, insertion, cable; the controller needs them to track):
    the cuttable set's definition with the plan's reach instead of the tip set's. The
    cuttable voxels outside it (a band along the reach boundary) no plan can remove.
    A segment's plan of the hole on this field that kept its reach margin table
    (:attr:`~rcmsnake.planning.sweep_components.Components.margin`: the model's sign, at
    a fraction of the cost near the reach boundary) lends it; else the model is built.
    ``where``: decide only those voxels (``cuttable_voxels``' argument; the others False)."""
    from ..planning.sweep_field import cuttable_voxels
    from ..planning.throughhole import Margins, ThroughHoleModel

    out = np.zeros(field.mask.shape, dtype=bool)
    for i in used:
        sc = scenario.through_hole(i)
        hole = sc.hole()  # the frame sc.build() gives its run
        margin = next((s.plan.admissible.margin for s in segments if s.plan.hole_index == i
                       and s.plan.admissible is not None and s.plan.admissible.margin is not None
                       and s.plan.admissible.field is field), None)
        if margin is None:  # the model (a build: the robot and the start configuration)
            setup = sc.build()
            margin = ThroughHoleModel.from_scenario(sc, setup.robot, setup.hole, Margins()).reach_margin

        def reachable(p: np.ndarray, m: Callable[[np.ndarray], np.ndarray] = margin,
                      h: Any = hole) -> np.ndarray:
            return np.asarray(m(h.to_hole(p)) >= 0.0)

        out |= cuttable_voxels(field, reachable, r, min(tol, 0.999 * r), where)
    return out


def admissible_labels(plan: SweepPlan) -> np.ndarray:
    """The plan's admissible component of every voxel: a fresh plan has them, a result's has not."""
    if plan.admissible is None:
        raise InputError(f"the plan of hole {plan.hole_index} has no admissible grid (a sweep "
                         "result's plans drop it): give the plan that plan_sweep returned")
    return plan.admissible.labels


def _warnings(c: dict[str, Any], segments: list[Segment]) -> list[str]:
    out = []
    for k, comp in enumerate(c["components"], start=1):
        if comp["reason"]:
            out.append(
                f"part {k} ({comp['volume_ml']:.3f} mL, {comp['cuttable_ml']:.3f} mL cuttable) "
                f"left at {comp['achieved_ml']:.3f} mL removed: {comp['reason']}"
            )
    by_reason: dict[str, list[float]] = {}
    for sk in c["skipped_lanes"]:
        by_reason.setdefault(f"hole {sk['hole_index']}: {sk['reason']}", []).append(sk["volume_ml"])
    for reason, vols in by_reason.items():
        out.append(
            f"{len(vols)} lane(s) or part(s) of lanes left out ({sum(vols) * 1e3:.1f} mm^3 of the lesion "
            f"near them not removed): {reason}"
        )
    for s in segments:
        if s.plan.link_budget_hits:
            out.append(
                f"hole {s.plan.hole_index}: {s.plan.link_budget_hits} link search(es) hit the A* budget "
                "(transits took their place)"
            )
    n_cut = c["cuttable_fraction"] * c["lesion_volume_ml"]
    eff = c["achieved_over_cuttable"]
    low = eff is not None and eff < _TARGET_EFFICIENCY
    if n_cut > 0 and c["margin_band_ml"] > 0 and (low or c["margin_band_ml"] > _WARN_BAND * n_cut):
        out.append(
            f"{c['margin_band_ml'] * 1e3:.0f} mm^3 ({100 * c['margin_band_ml'] / n_cut:.1f} % of the "
            "cuttable volume) left uncut lies only within the plan's margins to the limits (shaft cone, "
            "insertion, cable) along the reach boundary: no plan removes it"
        )
    eff = c["achieved_over_cuttable"]
    if eff is not None and eff < _WARN_EFFICIENCY:
        out.append(
            f"removed {100 * eff:.1f} % of what the holes used can cut (below {100 * _WARN_EFFICIENCY:.0f} %)"
        )
    return out


def sweep_summary(result) -> str:
    """The printed summary: the coverage figures against the targets, and every warning."""
    c = result.coverage

    def ratio(x):
        return math.nan if x is None else x

    holes = ", ".join(f"{h['hole_index']} ({h['achieved_ml']:.2f} mL, {h['ticks']} ticks)"
                      for h in c["holes_used"])
    holes = ("hole " if len(c["holes_used"]) == 1 else "holes ") + holes
    lines = [
        f"sweep through {holes}: lesion {c['lesion_volume_ml']:.2f} mL, cutter "
        f"{c['cutter_radius_mm']:g} mm, spacing {c['spacing_mm']:.2f} mm, path {c['path_length_mm']:.0f} mm "
        f"({c['transit_length_mm']:.0f} mm of it transits, cutter off), {c['duration_s']:.1f} s "
        f"({c['ticks']} ticks)",
        f"  reachable {100 * c['reachable_fraction']:.1f} %   "
        f"cuttable {100 * c['cuttable_fraction']:.1f} %   "
        f"planned {100 * c['planned_fraction']:.1f} %   achieved {100 * c['achieved_fraction']:.1f} %",
        f"  achieved / cuttable {ratio(c['achieved_over_cuttable']):.3f} (target >= 0.97)   "
        f"achieved / reachable {ratio(c['achieved_over_reachable']):.3f}   "
        f"{len(c['components'])} part(s), {len(c['transits'])} transit(s)",
        f"  over-cut {c['overcut_ml'] * 1e3:.1f} mm^3 "
        f"({100 * c['overcut_ml'] / c['lesion_volume_ml']:.2f} % of the lesion, target <= 1 %)   "
        f"missed cuttable {c['missed_cuttable_ml'] * 1e3:.0f} mm^3",
        f"  tip error p50 {c['tip_error_p50_mm']:.4f} / p95 {c['tip_error_p95_mm']:.4f} / max "
        f"{c['tip_error_max_mm']:.4f} mm (target p95 <= 0.2)   infeasible ticks {c['infeasible_ticks']}   "
        f"RCM distance max {c['rcm_dist_max_mm']:.3f} mm",
    ]
    lines += [f"  WARNING: {w}" for w in c["warnings"]]
    # "infeasible ticks 0" alone hid a run whose plant left the RCM tolerance (e.g. a MuJoCo
    # arm too weak to follow): the controller was in recovery, not infeasible.
    eps = result.metrics.get("rcm_radius_mm", math.inf)
    recovery = result.metrics.get("status_counts", {}).get("recovery", 0)
    if c["rcm_dist_max_mm"] > eps or recovery:
        lines.append(
            f"  WARNING: the true shaft axis came {c['rcm_dist_max_mm']:.3f} mm from the RCM point "
            f"(epsilon {eps:g} mm); {recovery} ticks in recovery"
        )
    return "\n".join(lines)
