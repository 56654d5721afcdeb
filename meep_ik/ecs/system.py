"""InverseKinematicsSystem: post-processes every visible animated skeleton with its IK
constraints, all entities of a frame in one batch per solver."""
from __future__ import annotations

import math
import operator
from collections import deque
from itertools import chain, repeat

import numpy as np

from .. import _validate as V
from ..skeleton import _levels
from ._epoch import EPOCH
from .components import IKConstraint, InverseKinematics, Mesh
from .solvers import IKFrame, IKProblem, SolveReport, SolverRegistry, _Batch, default_registry
from .tables import CrowdTables
from .world import World

__all__ = ["InverseKinematicsSystem"]

_CONSTRAINTS = operator.attrgetter("constraints")
_POSITION = operator.attrgetter("_position")
_ROTATION = operator.attrgetter("_rotation")
_IN_VIEW = operator.attrgetter("_in_view")
_SKELETON = operator.attrgetter("_skeleton")
_ANIMATED = operator.attrgetter("animated")
_POSE = operator.attrgetter("pose")
_GEN = operator.attrgetter("_gen")
_ROW = operator.attrgetter("constraint._row")
_BY_KEY = operator.attrgetter("by_key")
_BUFFERS = ("local_positions", "local_rotations")


def _same_basis(a, b):
    """Whether two ``(world, registry, [(key, solver, chain_length)], up)`` are the same:
    objects by identity (a replacement solver that compares equal to the old one is still
    another solver, and a solver's ``==`` may be elementwise), keys, lengths and up by value."""
    return (a[0] is b[0] and a[1] is b[1] and a[3] == b[3] and len(a[2]) == len(b[2])
            and all(k == k2 and s is s2 and c == c2
                    for (k, s, c), (k2, s2, c2) in zip(a[2], b[2])))


class _NotAList(tuple):
    """An empty stand-in for a ``constraints`` that is not iterable (``got``: what it was):
    equal to nothing, so the entity is checked again, and ``_resolve`` names it (a hidden
    entity is not checked, as ever)."""

    def __new__(cls, got):
        t = super().__new__(cls)
        t.got = got
        return t

    __hash__ = tuple.__hash__

    def __eq__(self, other):
        return False

    def __ne__(self, other):
        return True


def _constraint_lists(iks):
    """Every component's ``constraints`` as a tuple (one C-level pass), a :class:`_NotAList`
    for one that is not iterable."""
    try:
        return list(map(tuple, map(_CONSTRAINTS, iks)))
    except TypeError:
        out = []
        for ik in iks:
            try:
                out.append(tuple(ik.constraints))
            except TypeError:
                out.append(_NotAList(type(ik.constraints).__name__))
        return out


def _same_objects(a, b):
    """Whether two constraint tuples hold the same objects, by identity (never equal to a
    :class:`_NotAList` or None)."""
    return (type(a) is tuple and type(b) is tuple and len(a) == len(b)
            and all(map(operator.is_, a, b)))


def _pick(items, idx):
    """``[items[i] for i in idx]`` as one C-level loop."""
    return list(map(items.__getitem__, idx))


class InverseKinematicsSystem:
    """Each :meth:`update`, for the entities of ``world`` holding both
    :class:`~meep_ik.ecs.InverseKinematics` and :class:`~meep_ik.ecs.Mesh`:

    1. takes the terrain from ``world.terrain``;
    2. skips meshes not ``in_view`` (both their poses stay untouched);
    3. checks every visible entity (poses: shapes, dtypes, finite values; solver keys;
       effector bones present with enough ancestors; no two constraints of one solver writing
       the same bone, or each writing a bone the other reads; no output pose array sharing
       memory with another visible entity's output or animated pose, while one animated pose
       may be read by many) -- a problem raises TypeError / ValueError naming the entity and
       constraint before anything is written;
    4. copies each animated pose into one flat frame (:class:`~meep_ik.ecs.IKFrame`) and
       queues one :class:`~meep_ik.ecs.IKProblem` per constraint under its solver key;
    5. runs each solver of the registry, in its order (2BIK, then 1BSA), on its whole queue
       at once; a solver sees the pose the solvers before it produced.  Within one queue, a
       problem whose effector has an ancestor written by another problem of the same entity
       (1BSA on a foot and on its toe) is solved after it, in a later batch call, so it sees
       that write; ``queues[key]`` lists the problems in that solve order (add order when
       no constraint depends on another, the common case: one call per solver);
    6. writes each entity's ``mesh.pose`` = animated pose + corrections.

    IK never reads ``mesh.pose``: update twice on the same animated pose gives the same output
    pose bit for bit (no drift).  Without terrain the output pose is the animated pose.
    ``registry``: a :class:`~meep_ik.ecs.SolverRegistry` (default: the global one).  ``up``:
    the world up axis (the default 1BSA axis is each bone's rest-pose direction along it).
    After an update, ``queues`` (key -> list of problems) and ``frame`` (its
    ``reports[key]``: contacts, weights, what was written; row i = ``queues[key][i]``) show
    what was done.  A solver that returns something other than a
    :class:`~meep_ik.ecs.SolveReport` and runs in several batches gets a list of its
    returns, one per batch.

    Caching (the results are the same bits as without it): what steps 2-4 build from the
    components -- the checks of step 3 except the finite values, the chains, the queues and
    their dependency batches, the bone-row and parameter arrays, the buffer lists -- is kept
    from one update to the next while nothing it was built from changes, so a steady crowd
    pays per update for the pose copies, the finite-value check and the solvers only.  It is
    redone when an entity or component is added or removed, an ``in_view`` flag changes,
    ``Mesh.animated`` / ``Mesh.pose`` or a Pose array is assigned, a constraint field is set
    to another value, a constraint list's contents change (compared each update), or the
    registry's solvers, ``up`` or the world change; then only the entities whose own objects
    changed are checked and resolved again (a parameter change only refreshes the parameter
    arrays).  Values are read every update: the animated poses, ``Mesh.position`` /
    ``rotation``, ``world.terrain``.  A pose buffer is checked when it is first used; one
    changed in place other than in its values (its flags, say) is not noticed: assign a
    new array instead.
    """

    def __init__(self, registry=None, up=(0.0, 1.0, 0.0), adaptation=None):
        self.registry = registry
        self.up = up
        self.adaptation = adaptation
        self.world = None
        self.queues = {}
        self.frame = None
        self._state = None        # the _Plan of the last update, reused while it is current
        self._last = None         # the last plan made (even one with a conflict): its blocks
        self._topology_key = None
        self._topology = None
        self._prev_tables = None  # the crowd tables of the last plan: adaptation state

    @property
    def adaptation(self):
        """A :class:`~meep_ik.Adaptation` to run the built-in 2BIK / 1BSA constraints as the
        terrain-adapted crowd frame (``docs/adaptation.md``; the constraints' strength and
        limit apply, their offset lifts the sole, their distance windows do not enter), or
        None (the default): Meep's frame.  Per-entity adaptation state (hips, locks, foot
        tilt) is kept while the entity stays visible, across other entities' changes."""
        return self._adaptation

    @adaptation.setter
    def adaptation(self, a):
        from ..adaptation import Adaptation
        if a is not None and not isinstance(a, Adaptation):
            raise TypeError(f"adaptation: expected a meep_ik.Adaptation or None, got "
                            f"{type(a).__name__}")
        self._adaptation = a
        self._state = None                   # plan (and build the tables) again
        self._prev_tables = None

    @property
    def registry(self):
        """The :class:`~meep_ik.ecs.SolverRegistry` it runs (assign another, or None for the
        global one)."""
        return self._registry

    @registry.setter
    def registry(self, registry):
        if registry is not None and not isinstance(registry, SolverRegistry):
            raise TypeError(f"registry: expected a SolverRegistry or None, got "
                            f"{type(registry).__name__}")
        self._registry = default_registry if registry is None else registry

    @property
    def up(self):
        """The world up axis, a unit 3-tuple of floats (assign any non-zero 3-vector)."""
        return self._up

    @up.setter
    def up(self, up):
        # stored as a tuple: the plan compares it by value (an array's == is elementwise;
        # found by a review, an array assigned here made the next update raise)
        try:
            u = np.array(up, np.float64)
        except (TypeError, ValueError):
            raise TypeError(f"up: expected 3 numbers, got {up!r}") from None
        big = float(np.abs(u).max()) if u.shape == (3,) else 0.0
        if u.shape != (3,) or not (0.0 < big < math.inf):
            raise ValueError(f"up: expected a finite non-zero 3-vector, got {up!r}")
        u = u / big              # (its norm may overflow float64: 1e308 twice gave zeros)
        self._up = tuple(float(x) for x in u / np.linalg.norm(u))

    _CACHES = dict(_state=None, _last=None, _topology_key=None, _topology=None,
                   _prev_tables=None)

    def __getstate__(self):
        # the caches are current while this process's change counters (_epoch) and object
        # ids say so; in another process they could pass as current for a world changed
        # since (a new Pose ignored): a pickled or copied system plans again on its next
        # update.  (object's state: a subclass's slots come along as (dict, slots).)
        state = super().__getstate__()
        d, slots = state if isinstance(state, tuple) else (state, None)
        d = dict(d or {}, **self._CACHES)
        return d if slots is None else (d, slots)

    def __setstate__(self, state):
        d, slots = state if isinstance(state, tuple) else (state, None)
        d = dict(d or {})
        for old in ("registry", "up"):       # pickles made before these were properties
            if old in d:
                d["_" + old] = d.pop(old)
        d.setdefault("_adaptation", None)
        d.update(self._CACHES)               # (older pickles carried the caches too)
        self.__dict__.update(d)
        for k, v in (slots or {}).items():
            setattr(self, k, v)

    # ------------------------------------------------------------------ helpers
    def _chain(self, skeleton, constraint, solver, entity, index):
        """The chain's local bone indices for a constraint, cached on the skeleton."""
        key = ("ik_chain", constraint.effector, solver.chain_length)
        chain = skeleton._cache.get(key)
        if chain is None:
            where = (f"entity {entity}, constraint {index} (effector "
                     f"{constraint.effector.value!r}, solver {constraint.solver!r})")
            bone = skeleton.bone_by_type(constraint.effector)
            if bone is None:
                raise ValueError(f"{where}: the skeleton has no bone tagged "
                                 f"{constraint.effector.value!r}; tag one with a BoneMapping "
                                 "(Skeleton(..., mapping=...))")
            try:
                chain = skeleton.chain(bone, solver.chain_length)
            except ValueError as e:
                raise ValueError(f"{where}: {e}") from None
            skeleton._cache[key] = chain
        return chain

    def _frame_topology(self, skeletons):
        """Flat parents, depth levels and the entity of each root, cached while the visible
        entities' skeletons stay the same."""
        key = tuple(map(id, skeletons))
        if key != self._topology_key:
            sizes = np.array([len(s) for s in skeletons], np.int64)
            bases = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
            base_of = np.repeat(bases, sizes)
            par = np.concatenate([s.parents for s in skeletons]).astype(np.int64)
            parents = np.where(par >= 0, par + base_of, -1)
            levels = _levels(np.concatenate([s.depth for s in skeletons]))
            root_entity = np.repeat(np.arange(len(skeletons)), sizes)[levels[0]]
            self._topology = (list(skeletons), sizes, bases, parents, levels, root_entity)
            self._topology_key = key
        return self._topology[1:]

    def _resolve(self, e, ik, mesh, cons, registry):
        """Check one entity and resolve its constraints into a :class:`_Block` (step 3 but the
        finite values; errors name the entity and constraint, in the order they always ran)."""
        try:
            mesh._check()
        except (TypeError, ValueError) as err:
            raise type(err)(f"entity {e}: {err}") from None
        if isinstance(cons, _NotAList):
            raise TypeError(f"entity {e}: InverseKinematics.constraints is a {cons.got}; set it "
                            "to a list of IKConstraint (ik.add(...) makes them)")
        sk = mesh.skeleton
        items = {}
        for i, c in enumerate(cons):
            if not isinstance(c, IKConstraint):
                raise TypeError(f"entity {e}, constraint {i}: expected an IKConstraint, got "
                                f"{type(c).__name__}; ik.add(...) makes one from fields")
            if type(c).__eq__ is not object.__eq__:
                # (one added after its class was made, e.g. by @dataclass: see IKConstraint)
                raise TypeError(f"entity {e}, constraint {i}: {type(c).__name__} defines __eq__; "
                                "constraints compare by identity (the IK system tracks each object)")
            try:
                solver = registry.get(c.solver)
            except ValueError as err:
                raise ValueError(f"entity {e}, constraint {i}: {err}") from None
            items.setdefault(c.solver, []).append((i, c, self._chain(sk, c, solver, e, i)))
        block = _Block()
        for key, its in items.items():
            block.by_key[key] = (
                [IKProblem()._bind(e, mesh, c, i, block, ch) for i, c, ch in its],
                np.array([ch for _, _, ch in its], np.int64).reshape(len(its), -1))
        return block

    # ------------------------------------------------------------------ update
    def update(self, dt):
        """Run one frame (``dt`` seconds, finite; Meep's frame is stateless and does not use
        it; with an ``adaptation``, ``dt >= 0`` drives its smoothing and rates, 0 a cut)."""
        V.real("dt", dt, minimum=None if self._adaptation is None else 0.0)
        world = self.world
        if world is None:
            raise RuntimeError("InverseKinematicsSystem.update: the system has no world; add it "
                               "with world.add_system(system)")
        terrain = world.terrain
        registry = self.registry
        solvers = [(k, s, s.chain_length) for k, s in registry.ordered()]
        plan = self._state
        if plan is None or not plan.current(world, registry, solvers, self.up):
            self._state = None
            plan = self._make_plan(world, registry, solvers)     # raises on a bad entity
            if plan.error is None:
                self._state = plan
        self.queues = {k: [] for k, _, _ in solvers}
        if not plan.meshes:
            self.frame = None
            return
        if terrain is not None and plan.error is None:
            if plan.tables is None:
                plan.tables = CrowdTables.build(plan, solvers, terrain, self.up,
                                                self._adaptation, self._prev_tables) or False
            if plan.tables:
                self._prev_tables = plan.tables
                self._update_tables(plan, plan.tables, terrain, dt)
                return
            if self._adaptation is not None:
                raise ValueError("adaptation: the terrain-adapted frame runs the built-in 2BIK "
                                 "/ 1BSA solvers only (2BIK first, no constraint depending on "
                                 "another, independent legs); this world's constraints need "
                                 "the registry: set system.adaptation = None")
        # the registry's solvers read the batches' parameter arrays (the tables keep their own)
        if plan.params_at != EPOCH.params:
            plan.refresh_params()
        lp = np.concatenate(plan.anim_positions)
        lr = np.concatenate(plan.anim_rotations)
        self._check_finite(plan.entities, plan.bases, lp, lr)
        if plan.error is not None:
            # two constraints in conflict: raised after the pose checks, as always, with the
            # queues as far as they were planned
            self.queues, msg = plan.error
            raise ValueError(msg)
        pos = np.concatenate(list(map(_POSITION, plan.meshes))).reshape(-1, 3)
        rot = np.concatenate(list(map(_ROTATION, plan.meshes))).reshape(-1, 4)
        frame = IKFrame(terrain, np.array(self.up), lp, lr, plan.parents, plan.levels,
                        pos[plan.root_entity], rot[plan.root_entity])
        frame._skeletons = plan.skeletons
        frame._mesh_rot, frame._bases = rot, plan.bases
        # copies: a solver or the caller may change these lists, the plan keeps its own
        self.queues = {k: list(q) for k, q in plan.queues.items()}

        if terrain is not None:
            for key, solver, batches in plan.solves:
                reports = []
                for batch in batches:
                    problems = list(batch.problems)
                    frame._prepared[id(problems)] = (problems, batch)
                    reports.append(solver.solve(problems, frame))
                if len(reports) == 1:
                    report = reports[0]
                elif all(isinstance(r, SolveReport) for r in reports):
                    report = SolveReport.concatenate(reports)
                else:
                    report = reports
                if report is not None:
                    frame.reports[key] = report

        # output pose = animated pose + corrections (positions are never changed by IK), in
        # entity order as before; C-level loops over the cached buffer lists, one reshape of
        # the frame per run of same-sized skeletons
        deque(map(operator.setitem, plan.pose_positions, repeat(Ellipsis),
                  plan.anim_positions), 0)
        flat = frame.local_rotations
        for start, stop, n, targets in plan.runs:
            deque(map(operator.setitem, targets, repeat(Ellipsis),
                      flat[start:stop].reshape(-1, n, 4)), 0)
        self.frame = frame

    def _update_tables(self, plan, tables, terrain, dt):
        """A frame on the crowd tables (``ecs.tables``): gather, check, solve, report."""
        if tables.params_at != EPOCH.params:
            tables.refresh_params(plan)
        tables.gather(terrain)
        if not tables.finite():
            self._check_finite(plan.entities, plan.bases, np.concatenate(plan.anim_positions),
                               np.concatenate(plan.anim_rotations))
        tables.solve(dt)
        self.queues = {k: list(q) for k, q in plan.queues.items()}
        if len(tables.groups) == 1:      # rows in visible order: the tables as they are
            crowd = tables.groups[0][0]
            m, n = len(crowd), len(crowd.skeleton)
            lp = crowd._t["pose_positions"][:m].reshape(m * n, 3)
            lr = crowd._t["pose_rotations"][:m].reshape(m * n, 4)
            pos, rot = crowd.root_positions, crowd.root_rotations
        else:
            lp = np.concatenate(plan.pose_positions)
            lr = np.concatenate([m.pose._local_rotations for m in plan.meshes])
            pos = np.concatenate(list(map(_POSITION, plan.meshes))).reshape(-1, 3)
            rot = np.concatenate(list(map(_ROTATION, plan.meshes))).reshape(-1, 4)
        frame = IKFrame(terrain, np.array(self.up), lp, lr, plan.parents, plan.levels,
                        pos[plan.root_entity], rot[plan.root_entity])
        frame._skeletons = plan.skeletons
        frame._mesh_rot, frame._bases = rot, plan.bases
        frame.reports = tables.reports(plan)
        self.frame = frame

    def _make_plan(self, world, registry, solvers):
        """Steps 2-4 of the class doc but the finite-value check, as a :class:`_Plan`.

        An entity keeps the block it had in the previous plan when its objects are the same
        ones (components, constraints in the same order, Pose objects and their arrays) and
        none of its constraints had its effector / solver / axis set since: no checks, no
        chain look-ups.  The comparisons run column by column over all entities (C-level
        loops), the checks only for entities that changed.  Raises the first bad visible
        entity's error, in entity order as the checks always ran; a conflict between
        constraints goes to ``plan.error`` (:meth:`update` raises it after the finite-value
        check, as before).
        """
        basis = (world, registry, solvers, self.up)
        prev = self._last
        if prev is not None and not _same_basis(prev.basis, basis):
            prev = None                   # other solvers or another up: every block is redone
        same_world = (prev is not None and prev.world_at == EPOCH.world
                      and type(world) is World)
        if same_world:
            eids, iks, meshes = prev.eids, prev.all_iks, prev.all_meshes
        else:
            found = world.query(InverseKinematics, Mesh)
            eids = [f[0] for f in found]
            iks = [f[1] for f in found]
            meshes = [f[2] for f in found]
        n = len(eids)
        if same_world and prev.buffers_at == EPOCH.buffers:
            cols = prev.cols              # the same meshes with the same Pose objects and arrays
        else:
            anim, pose = list(map(_ANIMATED, meshes)), list(map(_POSE, meshes))
            cols = [iks, meshes, anim, pose]
            for poses in (anim, pose):
                for name in _BUFFERS:
                    try:
                        cols.append(list(map(operator.attrgetter(name), poses)))
                    except AttributeError:     # not a Pose: Mesh._check names it below
                        cols.append([getattr(x, name, None) for x in poses])
        cons = _constraint_lists(iks)

        blocks = [None] * n
        if prev is not None:
            if eids is prev.eids:
                old_blocks, old_cols, old_cons = prev.blocks, prev.cols, prev.all_cons
            else:                          # entities came or went: line the old ones up
                at = dict(zip(prev.eids, range(len(prev.eids))))
                where = [at.get(e) for e in eids]
                old_blocks = [None if k is None else prev.blocks[k] for k in where]
                old_cols = [[None if k is None else c[k] for k in where] for c in prev.cols]
                old_cons = [None if k is None else prev.all_cons[k] for k in where]
            same = list(map(_same_objects, cons, old_cons))
            if cols is not old_cols:
                for new, old in zip(cols, old_cols):
                    same = list(map(operator.and_, same, map(operator.is_, new, old)))
            blocks = [b if ok else None for b, ok in zip(old_blocks, same)]
            if EPOCH.fields != prev.fields_at:
                try:
                    gens = np.fromiter(map(_GEN, chain.from_iterable(cons)), np.int64)
                except AttributeError:   # not an IKConstraint: _resolve names it (if visible)
                    gens = np.fromiter((getattr(c, "_gen", -1) for c in chain.from_iterable(cons)),
                                       np.int64)
                newer = gens > prev.fields_at
                if newer.any():
                    owner = np.repeat(np.arange(n), np.fromiter(map(len, cons), np.int64, n))
                    for k in np.unique(owner[newer]).tolist():
                        blocks[k] = None
        vis = np.flatnonzero(np.fromiter(map(_IN_VIEW, meshes), np.bool_, n)).tolist()
        for j in vis:                      # the checks, for the entities that changed only
            if blocks[j] is None:
                blocks[j] = self._resolve(eids[j], iks[j], meshes[j], cons[j], registry)

        if prev is None or cols is not prev.cols or vis != prev.vis:
            tables = self._prev_tables.buffers() if self._prev_tables else frozenset()
            _check_shared_buffers(eids, cols, vis, tables)
        plan = _Plan(basis, eids, iks, meshes, cols, cons, blocks)
        plan.vis = vis
        self._last = plan
        plan.iks, plan.cons = _pick(iks, vis), _pick(cons, vis)
        plan.meshes = _pick(meshes, vis)
        plan.queues = {k: [] for k, _, _ in solvers}
        if not vis:
            return plan
        ents = _pick(blocks, vis)
        plan.entities = list(zip(_pick(eids, vis), plan.meshes))
        plan.skeletons = list(map(_SKELETON, plan.meshes))
        sizes, bases, parents, levels, root_entity = self._frame_topology(plan.skeletons)
        plan.bases, plan.parents, plan.levels = bases, parents, levels
        plan.root_entity = root_entity
        base_list = bases.tolist()
        for b, base in zip(ents, base_list):     # the problems read their rows from here
            b.base = base
        plan.anim_positions, plan.anim_rotations = _pick(cols[4], vis), _pick(cols[5], vis)
        plan.pose_positions = _pick(cols[6], vis)
        pose_rotations = _pick(cols[7], vis)
        # runs of consecutive entities with one bone count: one reshape each for the copy-out
        cut = (np.flatnonzero(np.diff(sizes)) + 1).tolist()
        plan.runs = [(base_list[a], base_list[a] + int(sizes[a]) * (b - a), int(sizes[a]),
                      pose_rotations[a:b]) for a, b in zip([0] + cut, cut + [len(ents)])]

        # one problem per constraint under its solver key, entity by entity in add order;
        # each key's rows in one array: the blocks' local chains plus their entity's base
        parts = list(map(_BY_KEY, ents))
        queues, rows = {}, {}
        for key, _, _ in solvers:
            got = list(map(operator.methodcaller("get", key), parts))
            sel = [k for k, g in enumerate(got) if g is not None]
            if not sel:
                queues[key] = []
                continue
            got = _pick(got, sel)
            queues[key] = list(chain.from_iterable(g[0] for g in got))
            local = np.concatenate([g[1] for g in got])
            rows[key] = local + np.repeat(bases[sel], [g[1].shape[0] for g in got])[:, None]

        # every queue is checked and split into dependency batches before any solver runs
        plan.queues = dict(queues)
        orders = {}
        for key, solver, _ in solvers:
            queue = queues[key]
            if not queue:
                continue
            try:
                orders[key] = self._plan(key, solver, queue, rows[key], parents)
            except ValueError as err:
                plan.error = ({k: list(q) for k, q in plan.queues.items()}, str(err))
                return plan
            order = orders[key][0]
            if order is not None:
                plan.queues[key] = _pick(queue, order.tolist())
        for key, solver, _ in solvers:
            if key not in orders:
                continue
            order, bounds = orders[key]
            q = plan.queues[key]
            r = rows[key] if order is None else rows[key][order]
            plan.solves.append((key, solver, [_Batch(q[a:b], r[a:b], None)
                                              for a, b in zip(bounds[:-1], bounds[1:])]))
        plan.refresh_params()
        return plan

    @staticmethod
    def _check_finite(ents, bases, lp, lr):
        """NaN / inf in an animated pose: a ValueError naming the entity and the bone (one
        vectorised test on the flat arrays; the search runs only on failure)."""
        for what, a in (("local_positions", lp), ("local_rotations", lr)):
            if np.isfinite(a).all():
                continue
            row = int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0])
            j = int(np.searchsorted(bases, row, side="right")) - 1
            e, mesh = ents[j]
            bone = row - int(bases[j])
            raise ValueError(f"entity {e}: animated.{what}: bone {bone} "
                             f"({mesh.skeleton.names[bone]!r}) contains NaN or inf; pass finite "
                             "values (IK wrote nothing this frame)")

    @staticmethod
    def _plan(key, solver, queue, bones, parents):
        """Check one solver's queue and split it into batches solved one after the other.

        Two constraints of one solver writing one bone would race in the batch: refused.
        Problem Y depends on problem X when X writes a strict ancestor of Y's effector (a
        bone whose rotation moves or turns what Y reads); Y then goes in a later batch than
        X.  Problems of different entities never depend on each other (their rows differ).
        Mutual dependence is refused.  ``bones``: the queue's (N, k) rows.  Returns
        ``(order, bounds)``: the solve order (None: the queue's own order, one batch) and
        the batch bounds in it.
        """
        n = len(queue)
        w = np.asarray(solver.written_bones(bones)).reshape(n, -1)
        flat = w.ravel()
        counts = np.bincount(flat, minlength=parents.shape[0])
        if (counts > 1).any():
            row = np.flatnonzero(counts > 1)[0]          # the lowest row written twice
            who = [queue[i] for i in range(n) if row in w[i]]
            a, b = who[0], who[1]
            raise ValueError(
                f"entity {a.entity}: constraints {a.index} and {b.index} (solver {key!r}, "
                f"effectors {a.constraint.effector.value!r} and {b.constraint.effector.value!r}) "
                "both write one bone; give each bone one constraint per solver")
        if n < 2 or w.shape[1] == 0:
            return None, [0, n]
        writer = np.full(parents.shape[0], -1, np.int64)
        writer[flat] = np.repeat(np.arange(n), w.shape[1])
        # walk every effector's strict ancestors at once, one depth level per step
        idx = np.arange(n)
        cur = parents[bones[:, -1]]
        ys, xs = [], []
        while True:
            alive = cur >= 0
            if not alive.any():
                break
            x = np.where(alive, writer[np.maximum(cur, 0)], -1)
            dep = (x >= 0) & (x != idx)
            if dep.any():
                ys.append(idx[dep])
                xs.append(x[dep])
            cur = np.where(alive, parents[np.maximum(cur, 0)], -1)
        if not ys:
            return None, [0, n]
        ys, xs = np.concatenate(ys), np.concatenate(xs)
        wave = np.zeros(n, np.int64)
        for _ in range(n):
            new = wave.copy()
            np.maximum.at(new, ys, wave[xs] + 1)
            if np.array_equal(new, wave):
                break
            wave = new
        else:
            y = int(ys[np.argmax(wave[ys])])
            x = int(xs[ys == y][0])
            a, b = sorted((queue[x], queue[y]), key=lambda p: p.index)
            raise ValueError(
                f"entity {a.entity}: constraints {a.index} and {b.index} (solver {key!r}, "
                f"effectors {a.constraint.effector.value!r} and {b.constraint.effector.value!r}) "
                "each write a bone the other reads (directly or through a chain of constraints); "
                "no solve order satisfies both: drop one or shorten its chain")
        order = np.argsort(wave, kind="stable")
        bounds = np.flatnonzero(np.diff(wave[order])) + 1
        return order, [0, *bounds.tolist(), n]


class _Block:
    """One entity as the system last checked and resolved it: per solver key its problems
    (bound to this block) and their local chains, (m, k) int64; ``base``: where the entity
    starts in the current plan's frame (the problems read their rows from it)."""

    __slots__ = ("base", "by_key")

    def __init__(self):
        self.base, self.by_key = 0, {}


_POSE_BUFFERS = ("animated.local_positions", "animated.local_rotations",
                 "pose.local_positions", "pose.local_rotations")     # cols[4:8], in this order


_OWNDATA = operator.attrgetter("flags.owndata")


def _check_shared_buffers(eids, cols, vis, tables=frozenset()):
    """Across the visible entities, no output pose array may share memory with another
    entity's animated or output pose array.

    ``update`` writes every output pose, so such sharing would make one entity's result the
    next frame's animated input of another (drift between entities) or let two entities'
    results overwrite each other.  One animated pose shared by many entities is fine (it is
    only read).  Distinct arrays that own their memory cannot overlap, so the common case is
    one identity test per array; when some array is a view (of any buffer: another array, a
    memoryview, an mmap) or is used twice, every byte range is compared (the arrays are
    C-contiguous, checked before, so sharing is overlap).  ``tables``: ids of the crowd
    tables' output arrays (``ecs.tables``): an output pose that is a row of one of them is a
    disjoint view of memory the table owns, so it counts as an owning array here (an
    animated pose that is a view of a table does not: it takes the full check).
    """
    arrs, who = [], []
    ents = _pick(eids, vis)
    for c, name in enumerate(_POSE_BUFFERS):
        arrs.extend(_pick(cols[4 + c], vis))
        who.extend(zip(ents, repeat(name), repeat(c >= 2)))
    if (all(a.flags.owndata or (w[2] and id(a.base) in tables) for a, w in zip(arrs, who))
            and len(set(map(id, arrs))) == len(arrs)):
        return
    # one array read by many entities is one range; an array that is written stays in once
    # per use, so that a second use of it overlaps
    written = {id(a) for a, w in zip(arrs, who) if w[2]}
    seen, keep = set(), []
    for k, a in enumerate(arrs):
        i = id(a)
        if a.nbytes and (i in written or i not in seen):
            keep.append(k)
            seen.add(i)
    if len(keep) > 1:
        _overlaps([arrs[k] for k in keep], [who[k] for k in keep])


def _overlaps(arrs, who):
    """Raise for the first output range that overlaps another range (input or output)."""
    m = len(arrs)
    start = np.fromiter((a.__array_interface__["data"][0] for a in arrs), np.int64, m)
    end = start + np.fromiter((a.nbytes for a in arrs), np.int64, m)
    out = np.fromiter((w[2] for w in who), np.bool_, m)
    order = np.argsort(start, kind="stable")
    s, e, o = start[order], end[order], out[order]
    low = np.iinfo(np.int64).min
    # furthest end of any earlier range, and of any earlier output range (sorted by start)
    any_end = np.concatenate(([low], np.maximum.accumulate(e)[:-1]))
    out_end = np.concatenate(([low], np.maximum.accumulate(np.where(o, e, low))[:-1]))
    bad = np.flatnonzero(np.where(o, s < any_end, s < out_end))
    if not bad.size:
        return
    k = int(bad[0])
    for q in range(k):           # the earlier range it overlaps (an output one for an input)
        if e[q] > s[k] and (o[k] or o[q]):
            break
    (ea, na, oa), (eb, nb, ob) = who[order[q]], who[order[k]]
    if not oa:                   # name the output first
        (ea, na, oa), (eb, nb, ob) = (eb, nb, ob), (ea, na, oa)
    why = ("both get IK results written into them" if ob else
           "IK writes the first every update while the second is read as animation input")
    raise ValueError(f"entity {ea}: {na}: shares memory with entity {eb}'s {nb}; {why}; "
                     "give each entity its own output pose (Pose.rest(skeleton) or copies)")


class _Plan:
    """What :meth:`InverseKinematicsSystem.update` repeats each frame for one set of entities:
    their buffers (lists of arrays, for one C-level concatenate / copy each), the flat
    topology, the queues and the solve batches (:class:`~meep_ik.ecs.solvers._Batch`); and,
    for the next plan, every IK entity's objects (``cols``, ``cons``) and block.  Current
    while the change counters, world, solvers, ``up`` and the visible entities' constraint
    lists are those it was made with."""

    def __init__(self, basis, eids, iks, meshes, cols, cons, blocks):
        self.basis = basis
        self.world_at, self.view_at = EPOCH.world, EPOCH.view
        self.buffers_at, self.fields_at = EPOCH.buffers, EPOCH.fields
        self.lists_at = EPOCH.lists
        self.params_at = None
        # every IK entity of the world (for the next plan), then the visible ones
        self.eids, self.all_iks, self.all_meshes = eids, iks, meshes
        self.cols, self.all_cons, self.blocks = cols, cons, blocks
        self.iks = self.meshes = self.cons = ()
        self.queues = {}
        self.solves = []
        self.error = None
        self.tables = None        # CrowdTables, False (not on that path) or None (not asked)

    def current(self, world, registry, solvers, up):
        return (self.view_at == EPOCH.view and self.buffers_at == EPOCH.buffers
                and self.fields_at == EPOCH.fields and self.world_at == EPOCH.world
                and type(world) is World
                and _same_basis(self.basis, (world, registry, solvers, up))
                # a constraint list changed (somewhere): compared element by element
                # (identity); the same contents keep the plan
                and (self.lists_at == EPOCH.lists or self._same_constraints()))

    def _same_constraints(self):
        # == on tuples is identity for constraints (IKConstraint has no __eq__, nor may its
        # subclasses get one: see components._IdentityEquality): the C-level compare, twice
        # as fast as an explicit identity walk
        try:
            same = list(map(tuple, map(_CONSTRAINTS, self.iks))) == self.cons
        except Exception:            # not a list any more, or an item whose == raises (an
            return False             # array's): the new plan's checks name it
        if same:
            self.lists_at = EPOCH.lists
        return same

    def refresh_params(self):
        """(5, N) parameter arrays of every batch from its constraints (after one was set):
        one C-level gather per batch, the same values as :func:`~meep_ik.ecs.solvers._rows`."""
        for _, _, batches in self.solves:
            for b in batches:
                n = len(b.problems)
                b.params = np.ascontiguousarray(np.fromiter(
                    chain.from_iterable(map(_ROW, b.problems)), np.float64, 5 * n).reshape(n, 5).T)
        self.params_at = EPOCH.params
