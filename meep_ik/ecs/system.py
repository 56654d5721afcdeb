"""InverseKinematicsSystem: post-processes every visible animated skeleton with its IK
constraints, all entities of a frame in one batch per solver."""
from __future__ import annotations

import numpy as np

from .. import _validate as V
from ..skeleton import _levels
from .components import InverseKinematics, Mesh
from .solvers import IKFrame, IKProblem, SolveReport, default_registry

__all__ = ["InverseKinematicsSystem"]


class InverseKinematicsSystem:
    """Each :meth:`update`, for the entities of ``world`` holding both
    :class:`~meep_ik.ecs.InverseKinematics` and :class:`~meep_ik.ecs.Mesh`:

    1. takes the terrain from ``world.terrain``;
    2. skips meshes not ``in_view`` (both their poses stay untouched);
    3. checks every visible entity (poses: shapes, dtypes, finite values; solver keys;
       effector bones present with enough ancestors; no two constraints of one solver writing
       the same bone, or each writing a bone the other reads) -- a problem raises
       TypeError / ValueError naming the entity and constraint before anything is written;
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
    """

    def __init__(self, registry=None, up=(0.0, 1.0, 0.0)):
        self.registry = default_registry if registry is None else registry
        u = np.asarray(up, np.float64)
        if u.shape != (3,) or not np.isfinite(u).all() or np.linalg.norm(u) < 1e-9:
            raise ValueError(f"up: expected a finite non-zero 3-vector, got {up!r}")
        self.up = tuple(float(x) for x in u / np.linalg.norm(u))
        self.world = None
        self.queues = {}
        self.frame = None
        self._pool = []
        self._topology_key = None
        self._topology = None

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
        key = tuple(id(s) for s in skeletons)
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

    # ------------------------------------------------------------------ update
    def update(self, dt):
        """Run one frame (``dt`` seconds, finite; IK is stateless, so it is not used)."""
        V.real("dt", dt)
        world = self.world
        if world is None:
            raise RuntimeError("InverseKinematicsSystem.update: the system has no world; add it "
                               "with world.add_system(system)")
        terrain = world.terrain
        ents = [(e, ik, m) for e, ik, m in world.query(InverseKinematics, Mesh) if m.in_view]
        registry = self.registry

        # checks first: a bad entity raises before any pose is written
        resolved = []
        for e, ik, mesh in ents:
            try:
                mesh._check()
            except (TypeError, ValueError) as err:
                raise type(err)(f"entity {e}: {err}") from None
            sk = mesh.skeleton
            chains = []
            for i, c in enumerate(ik.constraints):
                try:
                    solver = registry.get(c.solver)
                except ValueError as err:
                    raise ValueError(f"entity {e}, constraint {i}: {err}") from None
                chains.append((c.solver, self._chain(sk, c, solver, e, i)))
            resolved.append(chains)

        self.queues = {k: [] for k in registry.keys()}
        if not ents:
            self.frame = None
            return
        sizes, bases, parents, levels, root_entity = self._frame_topology([m.skeleton for _, _, m in ents])
        lp = np.concatenate([m.animated.local_positions for _, _, m in ents])
        lr = np.concatenate([m.animated.local_rotations for _, _, m in ents])
        self._check_finite(ents, bases, lp, lr)
        pos = np.array([m.position for _, _, m in ents], np.float64)
        rot = np.array([m.rotation for _, _, m in ents], np.float64)
        frame = IKFrame(terrain, np.array(self.up), lp, lr, parents, levels,
                        pos[root_entity], rot[root_entity])

        # one problem per constraint under its solver key (pooled objects)
        k = 0
        pool = self._pool
        for (e, ik, mesh), chains, base in zip(ents, resolved, bases.tolist()):
            for i, (c, (key, chain)) in enumerate(zip(ik.constraints, chains)):
                if k == len(pool):
                    pool.append(IKProblem())
                self.queues[key].append(
                    pool[k]._set(e, mesh, c, i, base, tuple(base + b for b in chain)))
                k += 1

        # every queue is checked and split into dependency batches before any solver runs
        plans = {}
        for key, solver in registry.ordered():
            queue = self.queues[key]
            if queue:
                plans[key] = self._plan(key, solver, queue, parents)
                self.queues[key] = [p for batch in plans[key] for p in batch]

        if terrain is not None:
            for key, solver in registry.ordered():
                batches = plans.get(key)
                if not batches:
                    continue
                reports = [solver.solve(batch, frame) for batch in batches]
                if len(reports) == 1:
                    report = reports[0]
                elif all(isinstance(r, SolveReport) for r in reports):
                    report = SolveReport.concatenate(reports)
                else:
                    report = reports
                if report is not None:
                    frame.reports[key] = report

        # output pose = animated pose + corrections (positions are never changed by IK)
        for (_, _, mesh), base, n in zip(ents, bases.tolist(), sizes.tolist()):
            mesh.pose.local_positions[...] = mesh.animated.local_positions
            mesh.pose.local_rotations[...] = frame.local_rotations[base:base + n]
        self.frame = frame

    @staticmethod
    def _check_finite(ents, bases, lp, lr):
        """NaN / inf in an animated pose: a ValueError naming the entity and the bone (one
        vectorised test on the flat arrays; the search runs only on failure)."""
        for what, a in (("local_positions", lp), ("local_rotations", lr)):
            if np.isfinite(a).all():
                continue
            row = int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0])
            j = int(np.searchsorted(bases, row, side="right")) - 1
            e, _, mesh = ents[j]
            bone = row - int(bases[j])
            raise ValueError(f"entity {e}: animated.{what}: bone {bone} "
                             f"({mesh.skeleton.names[bone]!r}) contains NaN or inf; pass finite "
                             "values (IK wrote nothing this frame)")

    @staticmethod
    def _plan(key, solver, queue, parents):
        """Check one solver's queue and split it into batches solved one after the other.

        Two constraints of one solver writing one bone would race in the batch: refused.
        Problem Y depends on problem X when X writes a strict ancestor of Y's effector (a
        bone whose rotation moves or turns what Y reads); Y then goes in a later batch than
        X.  Problems of different entities never depend on each other (their rows differ).
        Mutual dependence is refused.  Returns a list of lists of problems (usually one).
        """
        n = len(queue)
        bones = np.array([p.bones for p in queue], np.int64)
        w = np.asarray(solver.written_bones(bones)).reshape(n, -1)
        flat = w.ravel()
        uniq, counts = np.unique(flat, return_counts=True)
        if (counts > 1).any():
            row = uniq[counts > 1][0]
            who = [queue[i] for i in range(n) if row in w[i]]
            a, b = who[0], who[1]
            raise ValueError(
                f"entity {a.entity}: constraints {a.index} and {b.index} (solver {key!r}, "
                f"effectors {a.constraint.effector.value!r} and {b.constraint.effector.value!r}) "
                "both write one bone; give each bone one constraint per solver")
        if n < 2 or w.shape[1] == 0:
            return [queue]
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
            return [queue]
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
        return [[queue[i] for i in part] for part in np.split(order, bounds)]
