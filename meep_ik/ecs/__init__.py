"""The ECS layer: IK constraints on entities, solved for a whole crowd per frame.

* :class:`World` -- a minimal entity container holding the scene's ``terrain``.
* :class:`Mesh` -- a skeleton instance: ``animated`` pose in, ``pose`` out, ``in_view`` flag.
* :class:`InverseKinematics` -- the component; ``add({...})`` makes an :class:`IKConstraint`.
* :class:`InverseKinematicsSystem` -- ``update(dt)``: contacts, 2BIK, then 1BSA, batched.
* Solvers: :class:`SolverRegistry`, :data:`default_registry` (``"2BIK"``, ``"1BSA"``),
  :func:`register_solver`, :class:`IKSolver`, :class:`IKProblem`, :class:`IKFrame`.

IK post-processes the animated pose: it reads ``Mesh.animated`` and writes ``Mesh.pose``, so
it never drifts (update once or twice on one animated pose gives the same output).
"""
from .solvers import (  # noqa: F401
    IKFrame,
    IKProblem,
    IKSolver,
    OneBoneSurfaceAlignmentSolver,
    SolveReport,
    SolverRegistry,
    TwoBoneInverseKinematicsSolver,
    clamp_rotation_delta,
    default_registry,
    register_solver,
)
from .components import IKConstraint, InverseKinematics, Mesh, Pose  # noqa: F401
from .world import World  # noqa: F401
from .system import InverseKinematicsSystem  # noqa: F401


def warmup():
    """Compile (or load from the disk cache) what one :class:`InverseKinematicsSystem` frame
    runs beyond the solvers' own warm-ups (its contact step in float64, its 1BSA call on
    read-only axes): one humanoid's frame on a height grid and on a mesh."""
    import numpy as np

    from ..skeleton import humanoid_skeleton
    from ..terrain import Terrain

    rig = humanoid_skeleton()
    flat = np.zeros((8, 8), np.float32)
    quad = Terrain.from_mesh(np.array([[0, 0, 0], [4, 0, 0], [0, 0, 4], [4, 0, 4]], np.float32),
                             np.array([[0, 2, 1], [1, 2, 3]], np.int32))
    for ground in (Terrain.from_heightfield(flat, 0.5), quad):
        world = World(terrain=ground)
        world.add_system(InverseKinematicsSystem())
        ik = InverseKinematics([IKConstraint(f"foot-{side}", solver, offset=0.06, distance=(0, 0.3))
                                for side in ("left", "right") for solver in ("2BIK", "1BSA")])
        world.create_entity(Mesh(rig, position=(2.0, 0.02, 2.0)), ik)
        world.update(1 / 60)

__all__ = [
    "World", "Mesh", "Pose", "InverseKinematics", "IKConstraint", "InverseKinematicsSystem",
    "IKProblem", "IKFrame", "IKSolver", "SolveReport", "SolverRegistry", "default_registry",
    "register_solver", "TwoBoneInverseKinematicsSolver", "OneBoneSurfaceAlignmentSolver",
    "clamp_rotation_delta", "warmup",
]
