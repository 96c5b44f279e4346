"""What a collision-aware sweep did to bone, checked from the executed ticks.

This module's one job is the bone part of a sweep's ``coverage.json`` (the ``collision``
block, :func:`collision_coverage`), from the plans' bone models
(:mod:`rcmsnake.planning.sweep_collision`) and the plant's **true** configuration of every
executed tick (:class:`BodyTicks`, a recorder):

* **the body check**: every tick's shaft and SDM body, from the true configuration by the
  one body model (kinematics/body.py: balls of the tube's radius on the constant-curvature
  backbone, the rim of its end; the shaft's balls every 1 mm from the cup's outer face to
  the snake base), against F's distance field; and the shaft in the bore (its axis at the
  cup's two faces plus its elliptic half-width within the bore's radius). The largest
  penetration over all ticks and samples is ``body_penetration_max_mm`` (0: none);
* **the cutter and bone**: ``bone_cut_mm3``, the voxels (the sweep's padded grid) swept by
  the cutter sphere on the true tip with the cutter on whose centres lie outside F, and
  ``bone_contact_max_mm``, the deepest the cutter sphere reached into bone on any cutting
  tick (the distance field; <= 0: it kept that far away);
* **the volume left, by cause**, for the lesion voxels not removed, as successive rules:
  ``out_of_workspace`` (not cuttable tip-only), ``blocked_by_cup`` (not cuttable within the
  bore's tilt limit), ``blocked_by_bone`` (not cuttable with the shaft and body in F, and
  the cutter off bone unless ``allow_bone_cut``), ``not_cut`` (collision-free cuttable but
  not removed); with ``collision_free_cuttable_fraction`` (within the cutter radius of the
  plan's admissible set with bone, sampled at the voxel centres: the sweep's branch) and
  ``achieved_over_collision_free_cuttable``, the share of that volume removed; and the
  same on the whole 2-D family of collision-aware reach, ``family_cuttable_fraction`` (within
  the cutter radius of a voxel centre of the plan's lesion rule, the cutter off bone, at
  which some configuration (cable, gamma) keeps the shaft and the body in the static F:
  reach's search, its distance and limits without the plan's margins, so a bound on what a
  sweep on the family could cut) and ``achieved_over_family_cuttable``; and the same with the
  controller's distance (F's certified field, which never lies above the exact distance to
  the voxelised bone: what the fixture certifies), ``certified_family_cuttable_fraction`` and
  ``achieved_over_certified_family_cuttable``: the share a planner could reach under the
  controller's guarantee, which separates the planner's losses from the distance's.

With ``body_in = "cleared"`` (the growing cavity, :mod:`.sweep_cavity`) each segment is a
wave whose bone model's F is the cavity cut before it: the body check is against that F
(inside the true cavity of every tick of the wave); bone (the cutter's contact, the bone
cut) is measured against the static F of the hole (the lesion free); and between
``blocked_by_bone`` and ``not_cut`` comes ``blocked_by_uncut_lesion``: collision-free
cuttable with the body through uncut lesion (a static bone model of the hole, built for
this), not by the growing cavity.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..planning.sweep_collision import bone_of

__all__ = ["BodyTicks", "body_penetration", "cause_grid", "collision_coverage", "collision_masks",
           "collision_summary", "left_causes"]

_ML = 1e6
_SHAFT_SPACING = 1e-3  # [m]


class BodyTicks:
    """A recorder keeping the true configuration (7,) of every tick, per segment."""

    def __init__(self) -> None:
        self.segments: list[tuple[int, list[np.ndarray]]] = []

    def segment(self, offset: float, hole: int, tips: object) -> BodyTicks:
        self.segments.append((int(hole), []))
        return self

    def record(self, rec: Any) -> None:
        if not self.segments:
            self.segments.append((-1, []))
        self.segments[-1][1].append(np.array(rec.true_state.q, dtype=float))

    def record_block(self, block: Any) -> None:  # the compiled tick loop's ticks (recorders.TickBlock)
        if not self.segments:
            self.segments.append((-1, []))
        self.segments[-1][1].extend(np.array(block.q, dtype=float))

    def close(self) -> None:
        pass

    def arrays(self) -> list[np.ndarray]:
        return [np.array(qs).reshape(-1, 7) for _, qs in self.segments]


def body_penetration(bone: Any, robot: Any, qs: np.ndarray, chunk: int = 2048) -> dict[str, Any]:
    """The largest penetration [m] into bone of the body, the shaft (from the cup's outer
    face) and the shaft in the bore, over configurations ``qs`` (M, 7), and the ticks with
    any beyond 0.05 mm."""
    qs = np.asarray(qs, dtype=float).reshape(-1, 7)
    hole, space, body = bone.hole, bone.space, bone.body
    out = {"body": -math.inf, "shaft": -math.inf, "bore": -math.inf}
    bad = 0
    if qs.shape[0] == 0:
        return {**out, "ticks_beyond_0.05mm": 0, "ticks": 0}
    rot_h = hole.rotation.T  # world -> hole
    face, rs, rb = space.half_thickness, bone.shaft_radius, space.bore_radius
    tips = np.array([robot.sdm.tip(float(c)) for c in qs[:, 6]])
    pts_b, need = body.samples_from_tips(tips[:, 0], tips[:, 2])  # (M, S, 3) snake-base frame
    poses = np.array([robot.snake_base_pose(q) for q in qs])
    rot = np.einsum("ij,mjk->mik", rot_h, poses[:, :3, :3])  # snake base in the hole frame
    org = (poses[:, :3, 3] - hole.origin) @ rot_h.T
    n_shaft = int(math.ceil(0.3 / _SHAFT_SPACING))
    for a in range(0, qs.shape[0], chunk):
        sl = slice(a, a + chunk)
        r, o = rot[sl], org[sl]
        pts = np.einsum("mij,msj->msi", r, pts_b[sl]) + o[:, None, :]
        pen_body = np.max(need[None, :] - space.clearance(pts), axis=1)
        d = r[:, :, 2]  # shaft direction (hole frame)
        # Shaft balls from the snake base back to the cup's outer face, every 1 mm.
        length = np.maximum((o[:, 2] - face) / np.maximum(d[:, 2], 1e-9), 0.0)
        t = np.minimum(np.arange(n_shaft)[None, :] * _SHAFT_SPACING, length[:, None])
        sp = o[:, None, :] - t[..., None] * d[:, None, :]
        pen_shaft = np.max(rs - space.clearance(sp), axis=1)
        # In the bore: the axis at z = +-t/2, plus the shaft's elliptic half-width.
        pen_bore = np.full(r.shape[0], -math.inf)
        for z in (-face, face):
            s = (o[:, 2] - z) / np.maximum(d[:, 2], 1e-9)
            at = o - s[:, None] * d
            half = rs / np.maximum(d[:, 2], 1e-9)
            pen_bore = np.maximum(pen_bore, np.hypot(at[:, 0], at[:, 1]) + half - rb)
        out["body"] = max(out["body"], float(pen_body.max()))
        out["shaft"] = max(out["shaft"], float(pen_shaft.max()))
        out["bore"] = max(out["bore"], float(pen_bore.max()))
        worst = np.maximum(np.maximum(pen_body, pen_shaft), pen_bore)
        bad += int(np.count_nonzero(worst > 5e-5))
    return {**out, "ticks_beyond_0.05mm": bad, "ticks": int(qs.shape[0])}


def collision_masks(lesion: Any, field: Any, report: Any, segments: list) -> dict[str, Any] | None:
    """The cuttable sets of the segments' bone models (grid shape): ``tip`` (tip-only
    cuttable), ``cup`` (within the bore's tilt limit), ``free`` (collision-free cuttable:
    within the cutter radius of a plan's admissible set with bone, less the components no
    transit reaches) and, for ``body_in = "cleared"``, ``lesion_free`` (the same with the
    body through uncut lesion); None when the plans were made without collisions."""
    found = [bone_of(s.plan) for s in segments]
    bones = [b for b in found if b is not None]
    if not bones or len(bones) != len(found):
        return None
    mask = lesion.mask
    r = segments[0].plan.cutter_radius
    inside = tuple(lesion.indices.T)
    centres = field.centres(mask)
    tip_cut = np.zeros(mask.shape, dtype=bool)
    cup_cut = np.zeros(mask.shape, dtype=bool)
    free_cut = np.zeros(mask.shape, dtype=bool)

    def within(points: np.ndarray) -> np.ndarray:
        from scipy.spatial import cKDTree

        out = np.zeros(mask.shape, dtype=bool)
        if points.shape[0]:
            d, _ = cKDTree(points).query(centres, distance_upper_bound=r * (1 + 1e-9))
            out[mask] = np.isfinite(d)
        return out

    def free_of(b: Any, plan: Any) -> np.ndarray:
        free = b.admissible_points(with_bone=True)
        # A component that no collision-free transit reaches is blocked by bone, not cuttable.
        blocked = [c["label"] for c in plan.components
                   if (c.get("reason") or "").startswith("blocked by bone")]
        if blocked and free.shape[0] and plan.admissible is not None:
            free = free[~np.isin(plan.admissible.label_at(free), blocked)]
        return within(free)

    def family_of(b: Any) -> tuple[np.ndarray, np.ndarray]:
        # The cutter centres of the plan's lesion rule (and off bone) at which some
        # configuration of reach's 2-D family keeps shaft and body in the static F: by
        # reach's field, and by the controller's distance (the certified field).
        world = b.cutter_centres()
        if not world.shape[0]:
            return within(world), within(world)
        p = b.hole.to_hole(world)
        free = b.family_search().free_tips(p)
        certified = b.bone_space.certified_view()
        sure = np.zeros_like(free)
        if free.any():
            sure[free] = b.family_search(certified).free_tips(p[free])
        return within(world[free]), within(world[sure])

    family_cut = np.zeros(mask.shape, dtype=bool)
    certified_cut = np.zeros(mask.shape, dtype=bool)
    done: set[int] = set()
    for s, b in zip(segments, bones):
        tip_cut[inside] |= report.holes[s.plan.hole_index].cuttable
        cup_cut |= within(b.admissible_points(with_bone=False))
        free_cut |= free_of(b, s.plan)
        if b.index not in done:  # one static bound per hole (waves share it)
            done.add(b.index)
            fam, sure = family_of(b)
            family_cut |= fam
            certified_cut |= sure
    cup_cut &= tip_cut
    free_cut &= cup_cut
    family_cut |= free_cut
    certified_cut = (certified_cut | free_cut) & family_cut
    # Bone is measured against the static F (lesion free) of each segment's hole.
    out: dict[str, Any] = {"tip": tip_cut, "cup": cup_cut, "free": free_cut, "family": family_cut,
                           "certified": certified_cut,
                           "bones": bones, "bone_spaces": [b.space for b in bones]}
    if bones[0].cavity is not None:  # the growing cavity: what the body through the lesion allows
        from ..planning.sweep_collision import SweepBone

        lesion_free = np.zeros(mask.shape, dtype=bool)
        static_of: dict[int, Any] = {}
        for b in bones:
            if b.index in static_of:
                continue
            hook = b.model.cable_score
            try:
                static = SweepBone(b.settings, b.index, b.model, b.space.lesion, b.field,
                                   cutter_radius=b.cutter_radius, inner=b.inner,
                                   allow_bone_cut=b.allow_bone_cut, free_space=b.free_space, cavity=None)
                static.reach_without_bone = b.reach_without_bone
                static_of[b.index] = static
                lesion_free |= within(static.admissible_points(with_bone=True))
            finally:
                b.model.cable_score = hook
        out["lesion_free"] = (lesion_free & cup_cut) | free_cut
        out["bone_spaces"] = [b.bone_space for b in bones]
    return out


def left_causes(masks: dict[str, Any], mask: np.ndarray, removed: np.ndarray) -> dict[str, np.ndarray]:
    """The lesion voxels ``mask`` not removed (``removed``: inf), by cause (grid-shaped
    boolean masks, disjoint, in the order of ``coverage.json``'s ``collision.left``): the
    module doc's successive rules on :func:`collision_masks`' ``masks``."""
    tip_cut, cup_cut, free_cut = masks["tip"], masks["cup"], masks["free"]
    left = mask & ~np.isfinite(removed)
    if "lesion_free" in masks:  # cleared: bone, then the body's need for uncut lesion
        lesion_free = masks["lesion_free"]
        return {"out_of_workspace": left & ~tip_cut, "blocked_by_cup": left & tip_cut & ~cup_cut,
                "blocked_by_bone": left & cup_cut & ~lesion_free,
                "blocked_by_uncut_lesion": left & lesion_free & ~free_cut, "not_cut": left & free_cut}
    return {"out_of_workspace": left & ~tip_cut, "blocked_by_cup": left & tip_cut & ~cup_cut,
            "blocked_by_bone": left & cup_cut & ~free_cut, "not_cut": left & free_cut}


def cause_grid(causes: dict[str, np.ndarray]) -> np.ndarray:
    """:func:`left_causes` as one grid (int8): ``k`` for the ``k``-th cause (1..), 0 for a
    voxel removed or outside the lesion (``SweepResult.left_cause``, ``lesion.npz``)."""
    masks = list(causes.values())
    out = np.zeros(masks[0].shape if masks else (0, 0, 0), dtype=np.int8)
    for k, m in enumerate(masks, start=1):
        out[m] = k
    return out


def collision_coverage(scenario: Any, lesion: Any, field: Any, report: Any, segments: list,
                       removed: np.ndarray, ticks: BodyTicks | None,
                       masks: dict[str, Any] | None = None,
                       causes: dict[str, np.ndarray] | None = None) -> dict[str, Any] | None:
    """The ``collision`` block of ``coverage.json`` (see the module doc); None when the
    plans were made without collisions. ``masks``: :func:`collision_masks`, ``causes``:
    :func:`left_causes` of them (each computed if not given)."""
    masks = collision_masks(lesion, field, report, segments) if masks is None else masks
    if masks is None:
        return None
    bones = masks["bones"]
    mask = lesion.mask
    count = max(1, int(np.count_nonzero(mask)))
    vox = lesion.voxel_volume
    r = segments[0].plan.cutter_radius
    free_cut = masks["free"]
    achieved = np.isfinite(removed) & mask
    causes = left_causes(masks, mask, removed) if causes is None else causes
    # The cutter and bone: swept voxels outside every used hole's F; the deepest contact.
    swept = np.isfinite(removed)
    world = field.centres(swept)
    in_f = np.zeros(world.shape[0], dtype=bool)
    for b, space in zip(bones, masks["bone_spaces"]):
        in_f |= space.contains(b.hole.to_hole(world))
    bone_cut = int(np.count_nonzero(~in_f)) * vox * 1e9
    contact = -math.inf
    for s, b, space in zip(segments, bones, masks["bone_spaces"]):
        tips = s.tips[1:][s.cut] if s.tips.shape[0] > 1 else np.zeros((0, 3))
        if tips.shape[0]:
            contact = max(contact, float(np.max(r - space.clearance(b.hole.to_hole(tips)))))
    # Every executed tick's body and shaft against F.
    check = {"body": -math.inf, "shaft": -math.inf, "bore": -math.inf, "ticks_beyond_0.05mm": 0, "ticks": 0}
    if ticks is not None:
        for s, b, qs in zip(segments, bones, ticks.arrays()):
            robot = scenario.through_hole(s.plan.hole_index).build().robot
            one = body_penetration(b, robot, qs)
            for k in ("body", "shaft", "bore"):
                check[k] = max(check[k], one[k])
            check["ticks_beyond_0.05mm"] += one["ticks_beyond_0.05mm"]
            check["ticks"] += one["ticks"]
    reach_free = rigid_free = None
    if getattr(report, "collision", None) is not None:  # the 2-D family of collision-aware reach
        used = {s.plan.hole_index for s in segments}
        any_, rig = np.zeros(count, dtype=bool), np.zeros(count, dtype=bool)
        for h in report.collision.holes:
            if h.index in used:
                any_ |= h.reachable
                rig |= h.rigid_reachable
        reach_free, rigid_free = float(any_.mean()), float(rig.mean())
    n_free = int(np.count_nonzero(free_cut))
    n_ach = int(np.count_nonzero(achieved & free_cut))
    family = masks["family"]
    n_fam = int(np.count_nonzero(family))
    n_ach_fam = int(np.count_nonzero(achieved & family))
    certified = masks["certified"]
    n_cert = int(np.count_nonzero(certified))
    n_ach_cert = int(np.count_nonzero(achieved & certified))
    settings = bones[0].settings

    def mm(v: float) -> float | None:
        return None if not math.isfinite(v) else v * 1e3

    worst = max(check["body"], check["shaft"], check["bore"])
    return {
        "body_in": settings.body_in,
        "allow_bone_cut": bones[0].allow_bone_cut,
        "bone_cut_mm3": bone_cut,
        "bone_contact_max_mm": mm(contact),
        "collision_free_reachable_fraction": reach_free,
        "collision_free_rigid_reachable_fraction": rigid_free,
        "collision_free_cuttable_fraction": n_free / count,
        "achieved_over_collision_free_cuttable": n_ach / n_free if n_free else None,
        "family_cuttable_fraction": n_fam / count,
        "achieved_over_family_cuttable": n_ach_fam / n_fam if n_fam else None,
        "certified_family_cuttable_fraction": n_cert / count,
        "achieved_over_certified_family_cuttable": n_ach_cert / n_cert if n_cert else None,
        "left": {k: {"ml": int(np.count_nonzero(m)) * vox * _ML, "fraction": int(np.count_nonzero(m)) / count}
                 for k, m in causes.items()},
        "body_penetration_max_mm": max(0.0, worst) * 1e3 if math.isfinite(worst) else None,
        "body_clearance_min_mm": {k: mm(-check[k]) for k in ("body", "shaft", "bore")},
        "ticks_checked": check["ticks"],
        "ticks_beyond_0.05mm": check["ticks_beyond_0.05mm"],
        "tilt_limit_deg": math.degrees(bones[0].cup_limit),
        "epsilon_mm": settings.epsilon(segments[0].plan.hole_index) * 1e3,
    }


def collision_summary(coverage: dict[str, Any]) -> str | None:
    """The printed lines of a collision-aware sweep (None without collisions)."""
    c = coverage.get("collision")
    if c is None:
        return None
    left = c["left"]
    ratio = c["achieved_over_collision_free_cuttable"]
    pen = c["body_penetration_max_mm"]
    fam = c["achieved_over_family_cuttable"]
    cert = c["achieved_over_certified_family_cuttable"]
    return (f"bone: collision-free cuttable {100 * c['collision_free_cuttable_fraction']:.1f} % on the "
            f"sweep's branch, {100 * c['family_cuttable_fraction']:.1f} % on the whole family "
            f"(collision-aware reach {100 * (c['collision_free_reachable_fraction'] or 0.0):.1f} %), "
            f"removed {'—' if ratio is None else f'{100 * ratio:.1f} %'} of the branch's, "
            f"{'—' if fam is None else f'{100 * fam:.1f} %'} of the family's "
            f"({'—' if cert is None else f'{100 * cert:.1f} %'} of what the family can cut "
            f"within the controller's distance, {100 * c['certified_family_cuttable_fraction']:.1f} %); bone cut "
            f"{c['bone_cut_mm3']:.1f} mm^3; body and shaft {'—' if pen is None else f'{pen:.3f}'} mm into "
            f"bone at most over {c['ticks_checked']} ticks\n"
            f"left: {100 * left['out_of_workspace']['fraction']:.1f} % out of the workspace, "
            f"{100 * left['blocked_by_cup']['fraction']:.1f} % blocked by the cup, "
            f"{100 * left['blocked_by_bone']['fraction']:.1f} % by bone, "
            + (f"{100 * left['blocked_by_uncut_lesion']['fraction']:.1f} % by uncut lesion (the body cannot "
               "follow the cutter), " if "blocked_by_uncut_lesion" in left else "")
            + f"{100 * left['not_cut']['fraction']:.1f} % not cut"
            + (f"\ngrowing cavity: {c['waves']['count']} wave(s), stopped: {c['waves']['stopped']}"
               if "waves" in c else ""))
