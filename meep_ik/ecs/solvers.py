"""IK solvers of the ECS layer, their registry, and what they are handed each frame.

Each frame :class:`~meep_ik.ecs.InverseKinematicsSystem` builds one :class:`IKFrame` (the
local poses of every visible IK entity, concatenated into flat float32 arrays, and their
world transforms by forward kinematics) and hands each solver its queue of
:class:`IKProblem` (one per constraint, under the constraint's solver key; the system keeps
the problems, their rows and parameters from one frame to the next while the entities and
constraints stay the same).  Then every registered solver, in registry order, solves its
whole queue in one go: gathering rows, one :func:`~meep_ik.contact.terrain_contacts` call
(two batched raycasts) and one batched solver call for all problems, never one call per
entity.  (Only where one constraint's effector hangs below a bone another constraint of the
same solver and entity writes -- 1BSA on a foot and on its toe -- is the queue split into
batches solved one after the other, so the later ones see the earlier writes.)  Solvers
write local rotations into the frame and call :meth:`IKFrame.changed`; the system copies
them to each mesh's output pose at the end.

The built-in solvers take the system's prepared batch when they get the very list it
handed over (rows and parameters as arrays, and forward kinematics of just their chains and
the chains' ancestors); given any other list (a wrapping solver's copy, a hand-made queue)
they build the same from the problems and :meth:`IKFrame.world`, with the same results bit
for bit.

Built in (:data:`default_registry`):

* ``"2BIK"`` :class:`TwoBoneInverseKinematicsSolver`, order 0 -- legs / arms on the ground.
* ``"1BSA"`` :class:`OneBoneSurfaceAlignmentSolver`, order 10 -- feet on the ground normal,
  after 2BIK so the foot is aligned where the leg put it.
"""
from __future__ import annotations

import operator
from itertools import repeat

import numpy as np

from .. import _validate as V
from ..contact import terrain_contacts
from ..one_bone import align_bones_to_terrain
from ..quat import q_conj, q_mul, q_rotate
from ..skeleton import _fk_sorted, _normalised
from ..two_bone import NON_FINITE, two_bone_ik_batch

__all__ = [
    "IKProblem", "IKFrame", "IKSolver", "SolveReport", "TwoBoneInverseKinematicsSolver",
    "OneBoneSurfaceAlignmentSolver", "SolverRegistry", "default_registry", "register_solver",
    "clamp_rotation_delta",
]


class IKProblem:
    """One constraint of one entity, queued for its solver this frame.

    ``entity``: the entity id; ``mesh`` / ``constraint``: its Mesh and IKConstraint;
    ``index``: the constraint's position in ``InverseKinematics.constraints``; ``base``: the
    row of the entity's bone 0 in the frame's flat arrays; ``bones``: the chain's rows in
    those arrays, root-most first, effector last (``(thigh, shin, foot)`` for 2BIK,
    ``(shin, foot)`` for 1BSA).  Problems are pooled by the system: valid until the next
    ``update``.
    """

    # The system keeps one problem per constraint while its entity is unchanged; where the
    # entity sits in the frame (``base``) can move from one update to the next (another
    # entity left the view), so ``base`` / ``bones`` are read from the entity's record
    # (``_owner.base``) instead of being rewritten problem by problem.
    __slots__ = ("entity", "mesh", "constraint", "index", "_base", "_bones", "_owner", "_chain")

    def __init__(self):
        self.entity = self.mesh = self.constraint = self._owner = None
        self.index = self._base = 0
        self._bones = self._chain = ()

    def _set(self, entity, mesh, constraint, index, base, bones):
        self.entity, self.mesh, self.constraint = entity, mesh, constraint
        self.index, self._base, self._bones, self._owner = index, base, bones, None
        return self

    def _bind(self, entity, mesh, constraint, index, owner, chain):
        """Take ``base`` from ``owner.base`` and ``bones`` = base + the local ``chain``."""
        self.entity, self.mesh, self.constraint, self.index = entity, mesh, constraint, index
        self._owner, self._chain = owner, chain
        return self

    @property
    def base(self):
        return self._base if self._owner is None else self._owner.base

    @base.setter
    def base(self, v):
        self._bones, self._owner = self.bones, None
        self._base = v

    @property
    def bones(self):
        if self._owner is None:
            return self._bones
        base = self._owner.base
        return tuple(base + b for b in self._chain)

    @bones.setter
    def bones(self, v):
        self._base, self._owner = self.base, None
        self._bones = v

    def __repr__(self):
        if self.constraint is None:
            return "IKProblem()"
        return (f"IKProblem(entity={self.entity}, effector={self.constraint.effector.value!r}, "
                f"solver={self.constraint.solver!r}, bones={self.bones})")


class SolveReport:
    """What one solver did to its queue (row i = problem i of ``system.queues[key]``).

    ``contacts``: the contact step's output (:class:`~meep_ik.contact.Contacts`); ``weight``:
    (N,) float32, strength x influence; ``written``: (N,) bool, problems that wrote rotations;
    ``status``: (N,) uint8 2BIK status bits of the *unclamped* solve (None for 1BSA);
    ``clamped``: (N,) bool, 2BIK limbs whose A or B rotation delta was cut to ``limit`` -- the
    effector then stops short of the contact even where ``status`` says reached (None for 1BSA,
    whose limit is applied inside :func:`~meep_ik.one_bone.align_bones`).
    """

    __slots__ = ("contacts", "weight", "written", "status", "clamped")

    def __init__(self, contacts, weight, written, status=None, clamped=None):
        self.contacts, self.weight, self.written, self.status = contacts, weight, written, status
        self.clamped = clamped

    @classmethod
    def concatenate(cls, reports):
        """One report from the reports of consecutive parts of a queue (in queue order)."""
        def cat(field):
            parts = [getattr(r, field) for r in reports]
            return None if any(x is None for x in parts) else np.concatenate(parts)
        contacts = None if any(r.contacts is None for r in reports) else type(
            reports[0].contacts)(*(np.concatenate(f) for f in zip(*(r.contacts for r in reports))))
        return cls(contacts, cat("weight"), cat("written"), cat("status"), cat("clamped"))


class IKFrame:
    """The visible IK entities' poses for one ``update``, as flat arrays (one row per bone).

    ``local_positions`` (B, 3) and ``local_rotations`` (B, 4) float32: a copy of the animated
    pose; solvers write ``local_rotations`` (and call :meth:`changed`).  ``terrain``: the
    world's terrain.  ``up``: (3,) float64 world up.  :meth:`world` gives the world transforms
    of the current local pose (all B bones; the built-in solvers compute only the rows they
    read, with the same float64 operations, so the same bits).  ``reports``: solver key ->
    :class:`SolveReport`.
    """

    def __init__(self, terrain, up, local_positions, local_rotations, parents, levels,
                 root_positions, root_rotations):
        self.terrain = terrain
        self.up = up
        self.local_positions = local_positions
        self.local_rotations = local_rotations
        self.parents = parents
        self._levels = levels
        self._root_pos = root_positions
        self._root_rot = root_rotations
        self._world = None
        self._sub = None          # (batch, world positions, world rotations) of its bones
        self._tables = None       # (depth of each row, root slot of each row), on demand
        self._prepared = {}       # id(problem list) -> (that list, _Batch), set by the system
        self._skeletons = None    # the entities' skeletons in row order, set by the system
        self._mesh_rot = None     # (E, 4) float64 the entities' mesh rotations, set by it too
        self._bases = None        # (E,) int64 each entity's first row, set by it too
        self.reports = {}

    def world(self):
        """``(world_positions (B, 3) float64, world_rotations (B, 4) float32)`` of the current
        local pose; recomputed (float64 forward kinematics, ``_fk_sorted``) after
        :meth:`changed`.  Positions stay float64 so entities far from the world origin keep
        their precision (solvers recentre each limb before any float32 step)."""
        if self._world is None:
            rows = np.concatenate(self._levels)
            bounds = np.cumsum([0] + [len(x) for x in self._levels])
            wp, wr = self._fk(rows, bounds, self._parent_rows(rows)[0], np.arange(bounds[1]))
            out_p = np.empty((rows.size, 3))
            out_r = np.empty((rows.size, 4), np.float32)
            out_p[rows] = wp
            out_r[rows] = wr
            self._world = (out_p, out_r)
        return self._world

    def changed(self):
        """Tell the frame its local rotations were written (the next :meth:`world` recomputes)."""
        self._world = None
        self._sub = None

    # ---------------------------------------------------------------- internal
    def _fk(self, rows, bounds, parent_rows, root_slots):
        """World transforms of ``rows`` (sorted by depth, closed under parents): float64
        positions and float32 rotations, C-contiguous, bit for bit the rows :meth:`world`
        would give (the same float64 operations on each bone)."""
        wp, wr = _fk_sorted(parent_rows, bounds,
                            self.local_positions[rows].astype(np.float64),
                            _normalised(self.local_rotations[rows].astype(np.float64)),
                            self._root_pos[root_slots], self._root_rot[root_slots])
        return np.ascontiguousarray(wp), np.ascontiguousarray(wr, np.float32)

    def _parent_rows(self, rows):
        """Position in ``rows`` of each row's parent (-1 for roots)."""
        pos = np.full(self.parents.shape[0], -1, np.int64)
        pos[rows] = np.arange(rows.size)
        par = self.parents[rows]
        return np.where(par >= 0, pos[np.maximum(par, 0)], -1), pos

    def _closure(self, bones):
        """What forward kinematics needs to give the world transforms of the ``bones`` rows
        ((N, k) chains, root-most first, each bone the parent of the next) and nothing else:
        those rows and all their ancestors sorted by depth (by row within a depth), the level
        bounds, parent positions, root slots, and ``bones`` as positions in that list."""
        if self._tables is None:
            depth = np.empty(self.parents.shape[0], np.int16 if len(self._levels) < 2**15
                             else np.int64)   # int16: numpy's stable sort is a radix sort
            for d, idx in enumerate(self._levels):
                depth[idx] = d
            slot = np.full(self.parents.shape[0], -1, np.int64)
            slot[self._levels[0]] = np.arange(len(self._levels[0]))
            self._tables = (depth, slot)
        depth, slot = self._tables
        need = np.zeros(self.parents.shape[0], np.bool_)
        need[bones.ravel()] = True
        # the chains' ancestors: walk up from each chain's first bone, one level per step,
        # dropping walks that reach a marked bone (its ancestors are marked by its own walk)
        cur = self.parents[bones[:, 0]]
        while True:
            cur = cur[cur >= 0]
            cur = cur[~need[cur]]
            if not cur.size:
                break
            need[cur] = True
            cur = self.parents[cur]
        rows = np.flatnonzero(need)
        rows = rows[np.argsort(depth[rows], kind="stable")]
        d = depth[rows]
        bounds = np.searchsorted(d, np.arange(int(d[-1]) + 2, dtype=d.dtype))
        parent_rows, pos = self._parent_rows(rows)
        return rows, bounds, parent_rows, slot[rows[:bounds[1]]], pos[bones]

    def _world_of(self, batch):
        """``(world positions, world rotations, rows)`` for a prepared batch: the transforms
        of just its chains' bones and their ancestors (forward kinematics of a third of a
        humanoid, not all of it), and ``rows`` (N, k), where each problem's bones are in them.
        Kept until :meth:`changed`."""
        sub = self._sub
        if sub is not None and sub[0] is batch:
            return sub[1], sub[2], batch.closure[4]
        if batch.closure is None:
            batch.closure = self._closure(batch.bones)
        rows, bounds, parent_rows, roots, local = batch.closure
        wp, wr = self._fk(rows, bounds, parent_rows, roots)
        self._sub = (batch, wp, wr)
        return wp, wr, local


class _Batch:
    """One solve call of the system's plan (a queue or one dependency batch of it), with
    what the built-in solvers would otherwise rebuild from the problems every frame.

    Built by :class:`~meep_ik.ecs.InverseKinematicsSystem` when its queues change and kept
    while they do not: ``problems`` (the list handed to ``solve`` each frame is a copy of
    it), ``bones`` (N, k) int64 rows, ``params`` (5, N) float64 (refreshed when a
    constraint's offset / distance / strength / limit is set), ``closure`` (forward
    kinematics of just these chains, filled by the frame), ``extra`` (solver-owned: the 1BSA
    axes).  Solvers find it with :func:`_prepared` and fall back to the problems without it.
    """

    __slots__ = ("problems", "bones", "params", "closure", "extra")

    def __init__(self, problems, bones, params):
        self.problems, self.bones, self.params = problems, bones, params
        self.closure = None
        self.extra = {}


def _prepared(problems, frame):
    """The system's :class:`_Batch` for exactly this problem list, or None (a list built or
    changed by someone else, or a frame the system did not make)."""
    table = getattr(frame, "_prepared", None)
    if table:
        hit = table.get(id(problems))
        # the very list the system handed over, still holding the batch's problems (a
        # wrapping solver may have reordered or filtered it); list == compares by identity
        if hit is not None and hit[0] is problems and problems == hit[1].problems:
            return hit[1]
    return None


def _gathered(problems, frame):
    """``(batch or None, bones (N, k), params (5, N), world positions, world rotations,
    rows (N, k) into those)`` for a solve: the prepared batch when there is one (its world
    transforms cover just its chains), else built from the problems with :meth:`IKFrame.world`."""
    batch = _prepared(problems, frame)
    if batch is not None:
        wp, wr, rows = frame._world_of(batch)
        return batch, batch.bones, batch.params, wp, wr, rows
    bones, params = _rows(problems)
    wp, wr = frame.world()
    return None, bones, params, wp, wr, bones


class IKSolver:
    """Base of a registered solver.  ``chain_length``: bones per problem ending at the effector
    (3: A, B, C for a limb).  Subclasses implement :meth:`solve` and :meth:`written_bones`."""

    chain_length = 1

    def written_bones(self, bones):
        """Columns of the (N, chain_length) bone rows that :meth:`solve` writes."""
        return bones

    def solve(self, problems, frame):  # pragma: no cover - interface
        """Solve every problem of the list (the queue, or one dependency batch of it) in one
        batched pass, reading ``frame.world()``, writing ``frame.local_rotations`` (then
        calling ``frame.changed()``); return a :class:`SolveReport` (or None)."""
        raise NotImplementedError


def _rows(problems):
    """(N, k) int64 bone rows and (5, N) float64 parameters (offset, dmin, dmax, strength,
    limit; each row C-contiguous, as the batch functions want) of a queue."""
    bones = np.array([p.bones for p in problems], np.int64)
    params = np.ascontiguousarray(np.array([p.constraint._row for p in problems], np.float64).T)
    return bones, params


_AXIS = operator.attrgetter("constraint._axis")
_SKELETON = operator.attrgetter("mesh.skeleton")
_BASE = operator.attrgetter("base")


def _alignment_axes(problems, bones, up, skeletons=None):
    """(N, 3) float32 1BSA axes: each constraint's ``axis``, or the effector's rest-pose
    local direction of ``up`` (:meth:`~meep_ik.skeleton.Skeleton.rest_local_axes`), all
    looked up in one gather.  ``skeletons``: the frame's entities' skeletons in row order,
    when known (the table is then indexed by frame row), else found from the problems."""
    n = len(problems)
    axes = np.empty((n, 3), np.float32)
    own = list(map(_AXIS, problems))
    mine = np.fromiter(map(operator.is_not, own, repeat(None)), np.bool_, n)
    if mine.any():
        axes[mine] = np.stack([a for a in own if a is not None])
    if not mine.all():
        rest = ~mine
        if skeletons is not None:
            table = {sk: sk.rest_local_axes(up) for sk in dict.fromkeys(skeletons)}
            flat = np.concatenate(list(map(table.__getitem__, skeletons)))
            axes[rest] = flat[bones[rest, 1]]
        else:
            skeletons = list(map(_SKELETON, problems))
            tables, start, at = [], {}, 0
            for sk in dict.fromkeys(skeletons):      # each skeleton once, first seen first
                t = sk.rest_local_axes(up)
                tables.append(t)
                start[sk] = at
                at += t.shape[0]
            first = np.fromiter(map(start.__getitem__, skeletons), np.int64, n)
            base = np.fromiter(map(_BASE, problems), np.int64, n)
            axes[rest] = np.concatenate(tables)[(first + bones[:, 1] - base)[rest]]
    axes.setflags(write=False)
    return axes


def _placed_default_axes(axes, problems, bones, frame, batch):
    """``axes`` with the default ones (constraints without ``axis``) of meshes whose rotation
    tilts world up away from their model up -- a Z-up rig stood upright by its mesh
    rotation, a tilted mesh -- replaced by the bone-local direction that points world-up in
    the rest pose as the mesh places it.  ``_alignment_axes`` takes the rest pose in model
    space, right when model up is world up (any yaw keeps it so: returned as is, the common
    case, one vectorised test per frame)."""
    rest = None if batch is None else batch.extra.get("default_rows")
    if rest is None:
        own = map(_AXIS, problems)
        rest = np.flatnonzero(np.fromiter(map(operator.is_, own, repeat(None)), np.bool_,
                                          len(problems)))
        if batch is not None:
            batch.extra["default_rows"] = rest
    if rest.size == 0:
        return axes
    if frame._mesh_rot is not None:
        ent = np.searchsorted(frame._bases, bones[rest, 1], side="right") - 1
        rq = frame._mesh_rot[ent]
    else:                          # a frame the system did not make: from the problems
        rq = np.array([problems[i].mesh.rotation for i in rest.tolist()], np.float64)
    up = np.asarray(frame.up, np.float64)
    up = up / np.linalg.norm(up)
    model_up = q_rotate(q_conj(_normalised(np.asarray(rq, np.float64))), up)
    tilted = np.abs(model_up - up).max(axis=1) > 1e-9     # (1e-9 rad: nothing to turn for)
    if not tilted.any():
        return axes
    # only the tilted rows from here: their skeletons, and each skeleton's rest rotations
    # gathered for its rows at once
    sel = np.flatnonzero(tilted)
    if frame._mesh_rot is not None:
        sks = [frame._skeletons[e] for e in ent[sel].tolist()]
        local = bones[rest[sel], 1] - frame._bases[ent[sel]]
    else:
        mine = [problems[i] for i in rest[sel].tolist()]
        sks = [p.mesh.skeleton for p in mine]
        local = bones[rest[sel], 1] - np.fromiter(map(_BASE, mine), np.int64, sel.size)
    wr = np.empty((sel.size, 4))
    for sk in dict.fromkeys(sks):
        of_sk = np.fromiter(map(operator.is_, sks, repeat(sk)), np.bool_, sel.size)
        wr[of_sk] = sk.rest_world()[1][local[of_sk]]
    loc = q_rotate(q_conj(_normalised(wr)), model_up[sel])
    axes = axes.copy()
    axes[rest[sel]] = (loc / np.linalg.norm(loc, axis=1, keepdims=True)).astype(np.float32)
    axes.setflags(write=False)
    return axes


def clamp_rotation_delta(old, new, limit):
    """``new`` rotations limited to at most ``limit`` radians from ``old``; returns a new array.

    ``old``, ``new``: (n, 4) float32 C-contiguous unit quaternions (x, y, z, w), e.g. local
    rotations before and after a solve.  ``limit``: a number or an (n,) float32 / float64
    array, radians >= 0.  The delta ``d = old^-1 * new`` (shortest path) is cut to the limit
    about its own axis, so row i of the result is ``old * d'`` with ``angle(d') = limit``
    exactly (to float32 rounding) where the limit binds, and equal to ``new`` bit for bit
    elsewhere.  The result is always a new (n, 4) float32 array (never ``new`` itself).
    TypeError / ValueError naming the argument for a wrong type, shape or value.
    """
    V.array("old", old, (None, 4), np.float32)
    n = old.shape[0]
    V.array("new", new, (n, 4), np.float32)
    V.finite("old", old)            # (a NaN row returned new unclamped; review)
    V.finite("new", new)
    limit = _limits(limit, n)
    out, _ = _clamp(old, new, limit)
    return new.copy() if out is new else out


def _limits(limit, n):
    """A scalar or (n,) limit -> an (n,) float64 array >= 0 (checked, named ``limit``)."""
    if isinstance(limit, np.ndarray) and limit.ndim > 0:
        if limit.dtype not in (np.float32, np.float64):
            raise TypeError(f"limit: expected a number or an (n,) float32/float64 array, got "
                            f"dtype {limit.dtype}; use np.asarray(limit, dtype=np.float32)")
        if limit.shape != (n,):
            raise ValueError(f"limit: expected shape ({n},), one limit per rotation, got {limit.shape}")
        lim = limit.astype(np.float64)
    else:
        lim = np.full(n, V.real("limit", limit.item() if isinstance(limit, np.ndarray) else limit))
    if not np.isfinite(lim).all():
        raise ValueError("limit: contains NaN or inf; pass finite values")
    if (lim < 0).any():
        raise ValueError(f"limit: expected values >= 0, got min {lim.min()}")
    return lim


def _clamp(old, new, limit):
    """``(result, clamped mask)``; ``result is new`` when nothing binds (no checks: internal)."""
    o = old.astype(np.float64)
    d = q_mul(q_conj(o), new.astype(np.float64))
    d *= np.where(d[:, 3:] < 0, -1.0, 1.0)
    s = np.linalg.norm(d[:, :3], axis=1)
    ang = 2.0 * np.arctan2(s, d[:, 3])
    over = ang > limit
    if not over.any():
        return new, over
    half = 0.5 * limit[over]
    axis = d[over, :3] / s[over, None]
    dc = np.concatenate([axis * np.sin(half)[:, None], np.cos(half)[:, None]], axis=1)
    out = new.copy()
    q = q_mul(o[over], dc)
    out[over] = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)
    return out, over


def _used_normalised(q):
    """``q`` (m, 4) float32 local rotations with each row that is off unit length
    (``|q|^2`` more than 1e-6 from 1) replaced, in place, by its float64 normalisation (a
    zero row by identity): the rotations forward kinematics places the bones with.  The
    kernels take unit quaternions; raw, a norm off by d would leave ~2d rad (a lerp-blended
    animation is not unit: 7e-3 rad at norm 0.99), a norm below 1e-15 would count as a zero
    quaternion and one above ~1e19 overflow float32 products.  Unit rows keep their bits.
    Returns ``q``."""
    n2 = np.einsum("ij,ij->i", q, q)
    off = ~(np.abs(n2 - 1.0) <= 1e-6)      # (NaN / inf, of an overflowing square, too)
    if off.any():
        q[off] = _normalised(q[off].astype(np.float64)).astype(np.float32)
    return q


class TwoBoneInverseKinematicsSolver(IKSolver):
    """``"2BIK"``: a limb (A = effector's grandparent, B = parent, C = effector, e.g. thigh,
    shin, foot) reaches the ground under C.

    Per queue: :func:`~meep_ik.contact.terrain_contacts` (ray 1 from A toward C, ray 2 back
    along the normal; ``distance`` normalised by the limb length ``|AB| + |BC|``; ``offset``
    metres along the normal), then one :func:`~meep_ik.two_bone.two_bone_ik_batch` to the
    contact point weighted by ``strength x influence``, keeping each limb's current bend plane;
    then every rotation delta of A and B (local, ``old^-1 new``) is clamped to ``limit``.
    Rotations are used normalised (a zero one as identity), as forward kinematics uses them.
    Limbs with no ground hit, zero weight, a zero-length limb or non-finite pose are left
    exactly as they were.  ``eps`` (metres) keeps limbs off full extension.
    """

    chain_length = 3

    def __init__(self, eps=1e-3, soften=0.0, parallel=False):
        self.eps = V.real("eps", eps, minimum=0.0)
        self.soften = V.real("soften", soften, minimum=0.0, maximum=1.0)
        self.parallel = bool(parallel)

    def written_bones(self, bones):
        return bones[:, :2]

    def solve(self, problems, frame):
        _, bones, prm, wp, wr, rows = _gathered(problems, frame)
        ia, ib = bones[:, 0], bones[:, 1]                   # rows of the frame's arrays
        ja, jb, jc = rows[:, 0], rows[:, 1], rows[:, 2]     # rows of wp / wr
        A, B, C = wp[ja], wp[jb], wp[jc]                     # float64 world positions
        limb = np.linalg.norm(B - A, axis=1) + np.linalg.norm(C - B, axis=1)
        ok = limb > 1e-6
        contacts = terrain_contacts(frame.terrain, A, C, np.where(ok, limb, 1.0),
                                    offset=prm[0], distance=(prm[1], prm[2]), up=frame.up)
        weight = (prm[3] * contacts.influence * ok).astype(np.float32)
        lr = frame.local_rotations
        n = bones.shape[0]
        # A's and B's local rotations in one array (A rows, then B rows): one gather and one
        # clamp for both; every row is computed on its own, so the bits are those of two calls
        # (used normalised, as forward kinematics and 1BSA use them)
        ab0 = _used_normalised(lr[np.concatenate([ia, ib])])
        ab = ab0.copy()
        # the limb solve is translation invariant: recentre on A before the float32 cast, so
        # a character 10 km from the origin is solved as precisely as one at it
        f32 = np.float32
        status = two_bone_ik_batch(np.zeros_like(A, f32), (B - A).astype(f32), (C - A).astype(f32),
                                   (contacts.point - A).astype(f32), self.eps, wr[ja], wr[jb],
                                   ab[:n], ab[n:], weight=weight, soften=self.soften,
                                   parallel=self.parallel)
        ab, over = _clamp(ab0, ab, np.concatenate([prm[4], prm[4]]))
        written = contacts.hit & (weight > 0) & ((status & NON_FINITE) == 0)
        if written.any():
            lr[ia[written]] = ab[:n][written]
            lr[ib[written]] = ab[n:][written]
            frame.changed()
        return SolveReport(contacts, weight, written, status, (over[:n] | over[n:]) & written)


class OneBoneSurfaceAlignmentSolver(IKSolver):
    """``"1BSA"``: the effector bone (e.g. a foot) turns so a bone-local axis meets the ground
    normal; its parent (the shin) is where ray 1 starts.

    Per queue: one :func:`~meep_ik.one_bone.align_bones_to_terrain` (contact step with
    ``distance`` normalised by ``|parent -> bone|``, then shortest-arc alignment clamped to
    ``limit``, slerped by ``strength x influence``).  The axis is the constraint's ``axis``,
    or by default the bone-local direction that points world-up in the skeleton's rest pose
    as the mesh's rotation places it (a flat foot on flat ground stays flat, a Z-up rig stood
    upright by its mesh rotation included).  Rotations are used normalised (a zero one as
    identity), as forward kinematics and 2BIK use them.  Bones with no hit or zero weight are
    unchanged.
    """

    chain_length = 2

    def written_bones(self, bones):
        return bones[:, 1:]

    def solve(self, problems, frame):
        batch, bones, prm, wp, wr, rows = _gathered(problems, frame)
        ic = bones[:, 1]
        axes = None if batch is None else batch.extra.get("axes")
        if axes is None:
            axes = _alignment_axes(problems, bones, frame.up,
                                   None if batch is None else frame._skeletons)
            if batch is not None:       # kept with the batch: it changes only with the queue
                batch.extra["axes"] = axes
        axes = _placed_default_axes(axes, problems, bones, frame, batch)
        P, C = wp[rows[:, 0]], wp[rows[:, 1]]
        length = np.linalg.norm(C - P, axis=1)
        ok = length > 1e-6
        strength = (prm[3] * ok).astype(np.float32)
        lr = frame.local_rotations
        rot = _used_normalised(lr[ic])         # (as forward kinematics and 2BIK use them)
        # any limit >= pi is no limit (the kernel clamps it to pi): clipped first, so that a
        # huge one does not become inf in float32 (a ValueError of align_bones)
        limit = np.minimum(prm[4], np.pi).astype(np.float32)
        # positions float64 (the contact step keeps them so); alignment needs no positions
        out, contacts = align_bones_to_terrain(
            frame.terrain, rot, axes, P, C, np.where(ok, length, 1.0),
            offset=prm[0], distance=(prm[1], prm[2]), strength=strength,
            limit=limit, parent_rotations=wr[rows[:, 0]], up=frame.up)
        weight = (strength * contacts.influence).astype(np.float32)
        written = contacts.hit & (weight > 0)
        if written.any():
            lr[ic[written]] = out[written]
            frame.changed()
        return SolveReport(contacts, weight, written)


class SolverRegistry:
    """Solvers by string key, run in ``order`` (ties: registration order).

    ``register(key, solver, order=None, replace=False)``; ``get(key)`` raises a ValueError
    naming the registered keys for an unknown one.
    """

    def __init__(self):
        self._solvers = {}
        self._order = {}

    def register(self, key, solver, order=None, replace=False):
        """Add ``solver`` (an :class:`IKSolver`) under ``key``; ``order`` (int, default: after
        every registered solver; for a replaced key, its old order and place among ties)
        fixes when its queue runs."""
        if not isinstance(key, str) or not key:
            raise TypeError(f"key: expected a non-empty str, got {key!r}")
        chain = getattr(solver, "chain_length", None)
        if not (callable(getattr(solver, "solve", None)) and isinstance(chain, int) and chain >= 1):
            raise TypeError("solver: expected an IKSolver (a solve(problems, frame) method and an "
                            "int chain_length >= 1)")
        if key in self._solvers and not replace:
            raise ValueError(f"key: {key!r} is already registered; pass replace=True to replace it")
        if order is None and key in self._solvers:
            self._solvers[key] = solver          # (dict order: its place among ties kept)
            return solver
        if order is None:
            order = max(self._order.values(), default=-1) + 1
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)):
            raise TypeError(f"order: expected an int, got {type(order).__name__}")
        order = int(order)
        self._solvers.pop(key, None)
        self._order.pop(key, None)
        self._solvers[key] = solver
        self._order[key] = order
        return solver

    def check_key(self, key, name="solver"):
        """``key`` if registered; TypeError / ValueError naming the registered keys otherwise."""
        if not isinstance(key, str):
            raise TypeError(f"{name}: expected a solver key (str), got {type(key).__name__}")
        if key not in self._solvers:
            known = ", ".join(repr(k) for k in self.keys())
            raise ValueError(f"{name}: unknown solver key {key!r}; registered keys are {known} "
                             "(add one with meep_ik.ecs.register_solver)")
        return key

    def get(self, key):
        return self._solvers[self.check_key(key)]

    def keys(self):
        """Keys in run order."""
        regs = list(self._solvers)
        return sorted(regs, key=lambda k: (self._order[k], regs.index(k)))

    def ordered(self):
        """``[(key, solver), ...]`` in run order."""
        return [(k, self._solvers[k]) for k in self.keys()]

    def __reduce_ex__(self, protocol):
        # the global registry pickles by name, like a module-level function: another process
        # uses its own (with the solvers registered there) instead of a detached copy, and
        # copy.deepcopy keeps it; any other registry pickles by value
        if self is default_registry:
            return "default_registry"
        return super().__reduce_ex__(protocol)

    def copy(self):
        r = SolverRegistry()
        for k in self.keys():
            r.register(k, self._solvers[k], order=self._order[k])
        return r

    def __contains__(self, key):
        return key in self._solvers

    def __len__(self):
        return len(self._solvers)

    def __repr__(self):
        return "SolverRegistry(" + ", ".join(f"{k!r}: order {self._order[k]}" for k in self.keys()) + ")"


#: The registry constraints and systems use unless given another.
default_registry = SolverRegistry()
default_registry.register("2BIK", TwoBoneInverseKinematicsSolver(), order=0)
default_registry.register("1BSA", OneBoneSurfaceAlignmentSolver(), order=10)


def register_solver(key, solver, order=None, replace=False):
    """Register ``solver`` under ``key`` in :data:`default_registry` (see
    :meth:`SolverRegistry.register`)."""
    return default_registry.register(key, solver, order=order, replace=replace)
