"""An independent check of collision-aware reach: a dense search over tips and configurations.

Used by tests/test_collision_reach.py. For a lesion voxel it samples tip positions in the
cutter ball around the voxel centre (the centre first), and for each tip the whole
(cable, roll) family on a grid: cables over the whole range, the shaft's angle gamma about
the tip direction over the full circle, with the insertion window and the cone. No closed
form tilt interval, distance field, ball model or search order of the library is used:
the cup is checked on the shaft's surface within the wall (rho <= bore radius), and the
shaft and the SDM tube (radius r around the constant-curvature backbone, flat end) are
checked by points on their surfaces -- the tube's wall, and its flat end's disc (circles of
``face`` radii) --, each of which must lie in F by ``FreeSpace.contains`` (the primitives
and the voxels themselves).
"""

from __future__ import annotations

import math

import numpy as np

from rcmsnake.kinematics.body import arc_points


class DenseCollisionCheck:
    def __init__(self, sdm, limits, settings, space, *, rigid=False, cables=41, gammas=96,
                 stations=48, around=32, face=3):
        from rcmsnake.planning.reach import straight_cable

        self.lim, self.space = limits, space
        self.r_t, self.r_s = settings.sdm_radius, settings.shaft_radius
        self.rb = space.bore_radius
        self.half = 0.5 * settings.cup_thickness
        if rigid:
            table = np.array([straight_cable(sdm, limits.cable_lo, limits.cable_hi)])
        else:
            table = np.linspace(limits.cable_lo, limits.cable_hi, cables)
        tips = np.array([sdm.tip(float(c)) for c in table])
        self.tx = np.zeros(1) if rigid else np.abs(tips[:, 0])
        self.tz = tips[:, 2]
        f = np.linspace(0.0, 1.0, stations)
        self.backbone = arc_points(self.tx, self.tz, f)  # (J, S, 3), bending towards +x
        # Backbone tangents by finite differences (the last one backwards).
        t = np.gradient(self.backbone, axis=1)
        self.tangent = t / np.linalg.norm(t, axis=2, keepdims=True)
        self.gammas = np.linspace(0.0, 2 * math.pi, gammas, endpoint=False)
        self.around = np.linspace(0.0, 2 * math.pi, around, endpoint=False)
        self.face = self.r_t * np.arange(face) / face  # the end disc's circles inside the rim

    def _tube(self, centres, tangents, radius):
        """Surface points (..., A, 3) of circles of ``radius`` about centres normal to tangents."""
        ref = np.where(np.abs(tangents[..., 1:2]) < 0.9, np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]))
        n1 = np.cross(tangents, ref)
        n1 /= np.linalg.norm(n1, axis=-1, keepdims=True)
        n2 = np.cross(tangents, n1)
        ca, sa = np.cos(self.around), np.sin(self.around)
        ring = ca[:, None] * n1[..., None, :] + sa[:, None] * n2[..., None, :]
        return centres[..., None, :] + radius * ring

    def tip_free(self, q):
        """Some configuration puts the tip at q (hole frame) with everything in F."""
        lim = self.lim
        r = float(np.linalg.norm(q))
        qh = q / r
        ref = np.array([1.0, 0.0, 0.0]) if abs(qh[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        a = np.cross(qh, ref)
        a /= np.linalg.norm(a)
        b = np.cross(qh, a)
        for j in range(len(self.tx)):
            x, z = self.tx[j], self.tz[j]
            if r <= x:
                continue
            d = math.sqrt(r * r - x * x) - z
            if not lim.min_depth <= d <= lim.max_depth:
                continue
            beta = math.asin(x / r)
            w = np.cos(self.gammas)[:, None] * a + np.sin(self.gammas)[:, None] * b
            u = math.cos(beta) * qh + math.sin(beta) * w
            e = math.sin(beta) * qh - math.cos(beta) * w
            keep = u[:, 2] >= math.cos(lim.cone)
            u, e = u[keep], e[keep]
            if len(u) == 0:
                continue
            # The cup: the shaft's surface within the wall stays in the bore.
            zs = np.linspace(-self.half, self.half, 5)
            s_cup = zs[None, :] / u[:, 2:3]  # (G, 5) along the shaft
            cup = self._tube(s_cup[..., None] * u[:, None, :], np.repeat(u[:, None, :], 5, axis=1), self.r_s)
            ok = np.all(np.hypot(cup[..., 0], cup[..., 1]) <= self.rb + 1e-12, axis=(1, 2))
            u, e = u[ok], e[ok]
            if len(u) == 0:
                continue
            # The tube, stations from the tip back (its end fails most often), then the shaft
            # from the wall's outer face to the snake base; failed rolls are dropped early.
            bb, tg = self.backbone[j], self.tangent[j]
            if len(self.face):  # the end's disc: circles of the face radii about the tip
                rad = np.repeat(self.face, len(self.around))
                ang = np.tile(self.around, len(self.face))
                tip = (d + bb[-1, 2]) * u + bb[-1, 0] * e
                tt = tg[-1, 2] * u + tg[-1, 0] * e
                ref = np.where(np.abs(tt[:, 1:2]) < 0.9, np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]))
                n1 = np.cross(tt, ref)
                n1 /= np.linalg.norm(n1, axis=-1, keepdims=True)
                n2 = np.cross(tt, n1)
                disc = tip[:, None, :] + rad[None, :, None] * (np.cos(ang)[None, :, None] * n1[:, None, :]
                                                               + np.sin(ang)[None, :, None] * n2[:, None, :])
                ok = self.space.contains(disc.reshape(-1, 3)).reshape(len(u), -1).all(axis=1)
                u, e = u[ok], e[ok]
                if len(u) == 0:
                    continue
            for st in np.array_split(np.arange(len(bb))[::-1], 4):
                centres = (d + bb[None, st, 2:3]) * u[:, None, :] + bb[None, st, 0:1] * e[:, None, :]
                tangents = tg[None, st, 2:3] * u[:, None, :] + tg[None, st, 0:1] * e[:, None, :]
                tube = self._tube(centres, tangents, self.r_t)
                ok = self.space.contains(tube.reshape(-1, 3)).reshape(len(u), -1).all(axis=1)
                u, e = u[ok], e[ok]
                if len(u) == 0:
                    break
            if len(u) == 0:
                continue
            s = np.linspace(self.half, d, max(2, int(math.ceil((d - self.half) / 1e-3)) + 1))
            axis = s[None, :, None] * u[:, None, :]
            shaft = self._tube(axis, np.repeat(u[:, None, :], len(s), axis=1), self.r_s)
            ok = self.space.contains(shaft.reshape(-1, 3)).reshape(len(u), -1).all(axis=1)
            if ok.any():
                return True
        return False

    def voxel_reached(self, p, cutter_radius, tips=48, seed=0):
        """Some tip in the cutter ball about p (the centre, then ``tips`` random ones) is free."""
        if self.tip_free(p):
            return True
        rng = np.random.default_rng(seed)
        v = rng.normal(size=(tips, 3))
        v *= (cutter_radius * rng.random(tips) ** (1 / 3) / np.linalg.norm(v, axis=1))[:, None]
        order = np.argsort(np.linalg.norm(v, axis=1))
        return any(self.tip_free(p + v[i]) for i in order)


def dense_check_tips(scenario, lesion, n: int, seed: int):
    """The set-up the dense check compares on: hole 0's free space around ``lesion`` and
    ``n`` tips drawn near its voxels (1 mm normal jitter) that the cup's tip set reaches
    and that lie in free space. Returns ``(space, sdm, limits, settings, tips)``; ``space``
    as collision-aware reach searches it (``FreeSpace.reach_view``)."""
    from rcmsnake.planning.freespace import CollisionSettings, FreeSpace
    from rcmsnake.planning.reach import ReachLimits, TipWorkspace

    hole = scenario.hole()
    settings = CollisionSettings.from_scenario(scenario)
    limits = ReachLimits.from_scenario(scenario)
    space = FreeSpace(settings, 0, hole, lesion).reach_view()
    sdm = scenario.sdm()
    cup = TipWorkspace(sdm, ReachLimits(limits.min_depth, limits.max_depth, settings.cup_tilt_limit(0),
                                        limits.cable_lo, limits.cable_hi))
    rng = np.random.default_rng(seed)
    pts = hole.to_hole(lesion.points())
    q = pts[rng.choice(len(pts), 4 * n)] + rng.normal(scale=1e-3, size=(4 * n, 3))
    q = q[cup.contains(q) & (space.clearance(q) > 0)][:n]
    return space, sdm, limits, settings, q
