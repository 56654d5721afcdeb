"""The IK system's crowd tables: a plan's visible entities as :class:`~meep_ik.crowd.Crowd`
tables, one per rig and leg layout, solved by the crowd frame (see ``docs/crowd.md``).

A plan takes this path when its solvers are the built-in ``"2BIK"`` / ``"1BSA"`` (the very
classes, as registered by default or replaced by instances of them, 2BIK run first), every queue is one
batch (no constraint depends on another of its solver) and each entity's legs pass
:class:`~meep_ik.crowd.Crowd`'s checks; otherwise the system solves through the registry's
solvers as before.  On this path:

* each visible entity is one row of its group's table; its ``Mesh.pose`` arrays become views
  of that row (the values they held copied in), so the frame writes the output in place;
* the animated poses and root transforms are gathered into the tables each update (one
  C-level concatenate per group and array: they are the caller's buffers);
* constraint fields fill the parameter tables (again after a parameter is set);
* each frame's :class:`~meep_ik.ecs.SolveReport` per key is gathered from the crowd results
  in queue order.  The 1BSA report's contact is the leg's contact (the crowd casts one per
  leg: 2BIK and 1BSA share it), its point offset by the 1BSA constraint's offset.
"""
from __future__ import annotations

import operator

import numpy as np

from ..contact import Contacts
from ..crowd import Crowd
from ._epoch import EPOCH
from .solvers import OneBoneSurfaceAlignmentSolver, SolveReport, TwoBoneInverseKinematicsSolver

__all__ = ["CrowdTables"]

_KINDS = {"2BIK": TwoBoneInverseKinematicsSolver, "1BSA": OneBoneSurfaceAlignmentSolver}
_POSITION = operator.attrgetter("_position")
_ROTATION = operator.attrgetter("_rotation")


class CrowdTables:
    """What one plan's frames run on this path (built by :meth:`build`, kept with the plan)."""

    def __init__(self):
        self.groups = []        # (Crowd, visible indices, meshes, anim positions, anim rotations)
        self.where = {}         # key -> (group, row, leg) int arrays in queue order
        self.whole = set()      # keys whose queue is every leg of the one table, in row order
        self.params_at = None

    @classmethod
    def build(cls, plan, solvers, terrain, up, adaptation=None, previous=None):
        """The tables for ``plan``, or None when it does not take this path.  With an
        ``adaptation``, the crowds run the adapted frame, and each entity that had a row in
        the ``previous`` tables (same rig and legs) keeps its adaptation state."""
        keys = {k for k, q in plan.queues.items() if q}
        if terrain is None or not keys or not keys <= set(_KINDS):
            return None
        by_key = {k: s for k, s, _ in solvers}
        order = [k for k, _, _ in solvers if k in keys]
        if order != [k for k in ("2BIK", "1BSA") if k in keys]:
            return None                    # the crowd frame runs 2BIK before 1BSA
        for key, solver, batches in plan.solves:
            if type(solver) is not _KINDS.get(key) or len(batches) != 1:
                return None
        tb = by_key.get("2BIK")
        vis_blocks = [plan.blocks[k] for k in plan.vis]
        row_of_block = {id(b): j for j, b in enumerate(vis_blocks)}
        # each entity's legs: foot bone -> [2BIK problem, 1BSA problem]
        legs = [dict() for _ in vis_blocks]
        for key in ("2BIK", "1BSA"):
            for p in plan.queues.get(key, ()):
                j = row_of_block[id(p._owner)]
                legs[j].setdefault(p._chain[-1], [None, None])[key == "1BSA"] = p
        groups = {}
        for j, lg in enumerate(legs):
            layout = tuple(sorted((f, a is not None, b is not None) for f, (a, b) in lg.items()))
            groups.setdefault((id(plan.meshes[j].skeleton), layout), []).append(j)
        self = cls()
        # the 2BIK solver's options (no 2BIK queue: no leg reads them)
        opts = {} if tb is None else dict(eps=tb.eps, parallel=tb.parallel)
        if tb is not None and adaptation is None:
            opts["soften"] = tb.soften
        elif tb is not None and tb.soften != 0.0:
            raise ValueError("soften: the 2BIK solver's soften does not apply to the adapted "
                             "frame; damp the knee with Adaptation(knee_soften=...) and pass "
                             "soften=0")
        where = {k: {} for k in keys}
        for (_, layout), rows in groups.items():
            sk = plan.meshes[rows[0]].skeleton
            try:
                crowd = Crowd(sk, len(rows), legs=[f for f, _, _ in layout],
                              two_bone=[a for _, a, _ in layout],
                              one_bone=[b for _, _, b in layout], terrain=terrain, up=up,
                              adaptation=adaptation, **opts)
            except ValueError:
                if adaptation is not None:
                    raise
                return None
            g = len(self.groups)
            for r, j in enumerate(rows):
                for leg, (f, _, _) in enumerate(layout):
                    for k, p in zip(("2BIK", "1BSA"), legs[j][f]):
                        if p is not None:
                            where[k][id(p)] = (g, r, leg)
            meshes = [plan.meshes[j] for j in rows]
            self.groups.append((crowd, rows, meshes,
                                [plan.anim_positions[j] for j in rows],
                                [plan.anim_rotations[j] for j in rows]))
        self.where = {k: tuple(np.array(x, np.int64) for x in zip(*(where[k][id(p)]
                                                                    for p in plan.queues[k])))
                      for k in keys}
        # a key whose queue is every leg of one table in row order reads the results whole
        self.whole = set()
        if len(self.groups) == 1:
            crowd = self.groups[0][0]
            L = len(crowd.legs)
            for k, (g, r, leg) in self.where.items():
                if np.array_equal(r * L + leg, np.arange(len(crowd) * L)):
                    self.whole.add(k)
        self.refresh_params(plan)
        self._adopt(plan)
        if adaptation is not None and previous:
            self._carry_state(previous)
        return self

    def _carry_state(self, previous):
        """Adaptation state rows of the entities that had one in ``previous``."""
        old = {}
        for crowd, _, meshes, _, _ in previous.groups:
            for r, mesh in enumerate(meshes):
                old[id(mesh)] = (crowd, r)
        for crowd, _, meshes, _, _ in self.groups:
            new = crowd._t["state"]
            for r, mesh in enumerate(meshes):
                hit = old.get(id(mesh))
                if hit is None:
                    continue
                was, r0 = hit
                if (was.skeleton is not crowd.skeleton or was.legs != crowd.legs
                        or not np.array_equal(was._rig.has2, crowd._rig.has2)
                        or not np.array_equal(was._rig.has1, crowd._rig.has1)):
                    continue
                for a, b in zip(new, was._t["state"]):
                    a[r] = b[r0]

    def refresh_params(self, plan):
        """Parameter tables from the constraints (their offset, distance, strength, limit,
        axis)."""
        for key, (g, r, leg) in self.where.items():
            cons = [p.constraint for p in plan.queues[key]]
            rows = np.array([c._row for c in cons], np.float64).reshape(-1, 5)
            for gi, (crowd, *_rest) in enumerate(self.groups):
                sel = g == gi
                tab = crowd.two_bone if key == "2BIK" else crowd.one_bone
                rr, ll = r[sel], leg[sel]
                for col, name in enumerate(("offset", "distance_min", "distance_max",
                                            "strength", "limit")):
                    tab._arrays[name][rr, ll] = rows[sel, col]
                if key == "1BSA":
                    axes = [c._axis for c, s in zip(cons, sel) if s]
                    own = np.array([a is not None for a in axes], np.bool_)
                    tab._arrays["default_axis"][rr, ll] = ~own
                    if own.any():
                        tab._arrays["axis"][rr[own], ll[own]] = np.stack(
                            [a for a in axes if a is not None])
        self.params_at = EPOCH.params

    def _adopt(self, plan):
        """Each visible mesh's output pose arrays become views of its table row (the values
        they hold copied in first); the plan's buffer lists follow."""
        for crowd, rows, meshes, _, _ in self.groups:
            pp, pr = crowd._t["pose_positions"], crowd._t["pose_rotations"]
            for r, (j, mesh) in enumerate(zip(rows, meshes)):
                pose = mesh.pose
                pp[r] = pose._local_positions
                pr[r] = pose._local_rotations
                pose._local_positions = pp[r]
                pose._local_rotations = pr[r]
                plan.pose_positions[j] = pose._local_positions
        # the general path's copy-out lists (a frame without terrain takes it) follow too
        at = 0
        for run in plan.runs:
            targets = run[3]
            for k in range(len(targets)):
                targets[k] = plan.meshes[at + k].pose._local_rotations
            at += len(targets)
        # every entity's entry (a hidden one may hold the same Pose object): the next plan
        # checks sharing on these
        poses = [getattr(m, "pose", None) for m in plan.all_meshes]
        plan.cols[6][:] = [getattr(x, "local_positions", None) for x in poses]
        plan.cols[7][:] = [getattr(x, "local_rotations", None) for x in poses]

    def buffers(self):
        """Ids of the tables' output pose arrays (the visible meshes' ``pose`` arrays are
        row views of them)."""
        return frozenset(id(c._t[k]) for c, *_ in self.groups
                         for k in ("pose_positions", "pose_rotations"))

    def finite(self):
        """Whether every gathered animated pose is finite (NaN / inf: the caller names it)."""
        return all(np.isfinite(c._t["animated_positions"][:len(c)]).all()
                   and np.isfinite(c._t["animated_rotations"][:len(c)]).all()
                   for c, *_ in self.groups)

    def gather(self, terrain):
        """This frame's animated poses and root transforms into the tables."""
        for crowd, _, meshes, ap, ar in self.groups:
            m, n = len(crowd), len(crowd.skeleton)
            t = crowd._t
            np.concatenate(ap, out=t["animated_positions"][:m].reshape(m * n, 3))
            np.concatenate(ar, out=t["animated_rotations"][:m].reshape(m * n, 4))
            np.concatenate(list(map(_POSITION, meshes)), out=t["root_positions"][:m].reshape(-1))
            np.concatenate(list(map(_ROTATION, meshes)), out=t["root_rotations"][:m].reshape(-1))
            crowd.terrain = terrain

    def solve(self, dt=None):
        for crowd, *_ in self.groups:
            crowd.update(dt)

    def reports(self, plan):
        """Per key, a :class:`SolveReport` in queue order from the crowd results."""
        out = {}
        res = [c.results for c, *_ in self.groups]
        for key, (g, r, leg) in self.where.items():
            whole = key in self.whole

            def take(arrays):
                if whole:                  # one table, its legs in row order: one copy
                    a = arrays[0]
                    return a.reshape((-1,) + a.shape[2:]).copy()
                if len(arrays) == 1:
                    return arrays[0][r, leg]
                o = np.empty((g.shape[0],) + arrays[0].shape[2:], arrays[0].dtype)
                for i, a in enumerate(arrays):
                    sel = g == i
                    o[sel] = a[r[sel], leg[sel]]
                return o

            def field(name):
                return take([getattr(x, name) for x in res])
            point, normal, hit = field("point"), field("normal"), field("hit")
            if key == "2BIK":
                out[key] = SolveReport(Contacts(point, normal, hit, field("two_bone_influence")),
                                       field("two_bone_weight"), field("two_bone_written"),
                                       field("two_bone_status"), field("two_bone_clamped"))
            else:
                # the leg's contact point carries its 2BIK offset (its own for a 1BSA-only
                # leg): moved along the normal to the 1BSA offset
                crowds = [c for c, *_ in self.groups]
                shift = take([np.where(c._rig.has2, c.one_bone.offset - c.two_bone.offset, 0.0)
                              for c in crowds])
                out[key] = SolveReport(Contacts(point + shift[:, None] * normal, normal, hit,
                                                field("one_bone_influence")),
                                       field("one_bone_weight"), field("one_bone_written"))
        return out
