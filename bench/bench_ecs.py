"""ECS layer speed: one ``InverseKinematicsSystem.update`` for a crowd of humanoids, each with
2BIK and 1BSA on both feet (4 constraints), on procedural rolling ground, vs the time spent
inside the batched solvers themselves (contacts, two-bone, alignment) in the same update.

    pytest bench/bench_ecs.py --benchmark-only -s

``test_update``: a steady crowd (the system's cached plan is reused: per update only the pose
copies, the finite-value check and the solvers).  No issue sets a target for the ECS layer
yet; the limit line below is the team's own aim (<= 8 us per entity at 1000 entities).
``test_update_after_a_change``: the same crowd with one change before every update (one
``in_view`` flag toggled, one constraint's strength set, one animated buffer replaced), so
every update re-plans: what a frame with such a change costs.
"""
import gc
import os
import sys
import time

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from conftest import RESULTS, limit, ratio  # noqa: E402

from meep_ik import Terrain, warmup  # noqa: E402
from meep_ik.demo import procedural_heights  # noqa: E402
from meep_ik.ecs import (  # noqa: E402
    IKConstraint, IKSolver, InverseKinematics, InverseKinematicsSystem, Mesh, World,
    default_registry,
)
from meep_ik.skeleton import humanoid_skeleton  # noqa: E402


class Timed(IKSolver):
    """Wraps a registered solver and adds up the seconds spent in its ``solve``."""

    def __init__(self, inner):
        self.inner, self.chain_length, self.seconds = inner, inner.chain_length, 0.0

    def written_bones(self, bones):
        return self.inner.written_bones(bones)

    def solve(self, problems, frame):
        t0 = time.perf_counter()
        try:
            return self.inner.solve(problems, frame)
        finally:
            self.seconds += time.perf_counter() - t0


def crowd(n, registry=None):
    warmup()
    h = procedural_heights(120, 120, 0.5)
    world = World(terrain=Terrain.from_heightfield(h, spacing=0.5))
    system = world.add_system(InverseKinematicsSystem(registry=registry))
    rig = humanoid_skeleton()
    rng = np.random.default_rng(0)
    xz = rng.uniform(3.0, 56.0, (n, 2))
    top = world.terrain.raycast(np.column_stack([xz[:, 0], np.full(n, 100.0), xz[:, 1]]),
                                np.tile([0.0, -1.0, 0.0], (n, 1)))
    for i in range(n):
        ik = InverseKinematics([IKConstraint(f"foot-{side}", solver, offset=0.06, distance=(0, 0.3))
                                for side in ("left", "right") for solver in ("2BIK", "1BSA")])
        y = top.point[i, 1]                 # the rig stands with its feet at its origin
        world.create_entity(Mesh(rig, position=(xz[i, 0], y, xz[i, 1])), ik)
    return world, system


@pytest.mark.parametrize("n", [100, 1000])
def test_update(benchmark, record, n):
    reg = default_registry.copy()
    timed = {k: Timed(s) for k, s in reg.ordered()}
    for k, s in timed.items():
        reg.register(k, s, replace=True, order=reg._order[k])
    world, system = crowd(n, reg)
    world.update(1 / 60)                                    # warm-up
    assert system.frame.reports["2BIK"].written.mean() > 0.9
    for s in timed.values():
        s.seconds = 0.0
    # the crowd's construction leaves a full garbage collection due; run it now rather than
    # inside a timed round (one 30-40 ms round in ten at 1000 entities otherwise)
    gc.collect()
    rounds = 10
    benchmark.pedantic(world.update, args=(1 / 60,), rounds=rounds, warmup_rounds=0)
    record(f"ECS update, {n} humanoids x 4 constraints, per entity", benchmark, n)
    # the solvers' share, averaged over the same rounds (mean, not min: a ratio of the two)
    solver_ns = sum(s.seconds for s in timed.values()) / rounds * 1e9 / n
    mean_ns = benchmark.stats.stats.mean * 1e9 / n
    RESULTS[f"ECS {n}: inside the batched solvers, per entity (mean)"] = solver_ns
    RESULTS[f"ECS {n}: whole update, per entity (mean)"] = mean_ns
    print(f"\nECS {n} entities: {mean_ns / 1e3:.1f} us per entity per update, "
          f"{solver_ns / 1e3:.1f} us of it in the batched solvers "
          f"({100 * solver_ns / mean_ns:.0f}%)")


for _n in (100, 1000):
    ratio(f"ECS {_n}: whole update / batched solvers (report only)",
          f"ECS {_n}: whole update, per entity (mean)",
          f"ECS {_n}: inside the batched solvers, per entity (mean)")


limit("ECS 1000: steady update per entity (own aim, no issue)",
      "ECS update, 1000 humanoids x 4 constraints, per entity", 8000)


@pytest.mark.parametrize("n", [1000, 10_000])
def test_update_tables(benchmark, record, n):
    """The default registry: the system runs its crowd tables (``meep_ik.ecs.tables``)."""
    world, system = crowd(n)
    world.update(1 / 60)
    assert system._state.tables and system.frame.reports["2BIK"].written.mean() > 0.9
    gc.collect()
    benchmark.pedantic(world.update, args=(1 / 60,), rounds=10, warmup_rounds=1)
    record(f"ECS update on crowd tables, {n} humanoids, per entity", benchmark, n)


limit("ECS 10k on crowd tables: steady update per entity",
      "ECS update on crowd tables, 10000 humanoids, per entity", 300)


def _toggle(world, i):
    m = world.get_component(i % len(world), Mesh)
    m.in_view = not m.in_view


def _strength(world, i):
    c = world.get_component(i % len(world), InverseKinematics).constraints[0]
    c.strength = 0.5 if c.strength == 1.0 else 1.0


def _buffer(world, i):
    p = world.get_component(i % len(world), Mesh).animated
    p.local_rotations = p.local_rotations.copy()


@pytest.mark.parametrize("change", ["in_view", "strength", "buffer"])
def test_update_after_a_change(benchmark, record, change):
    n = 1000
    world, system = crowd(n)
    world.update(1 / 60)
    gc.collect()
    edit = {"in_view": _toggle, "strength": _strength, "buffer": _buffer}[change]
    step = iter(range(10**9))

    def one():
        edit(world, 7 * next(step))
        world.update(1 / 60)

    benchmark.pedantic(one, rounds=10, warmup_rounds=1)
    ns = record(f"ECS {n}: update after one {change} change, per entity", benchmark, n)
    if ns is not None:
        print(f"\nECS {n} entities, one {change} change per update: {ns / 1e3:.1f} us per entity")
