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

__all__ = [
    "World", "Mesh", "Pose", "InverseKinematics", "IKConstraint", "InverseKinematicsSystem",
    "IKProblem", "IKFrame", "IKSolver", "SolveReport", "SolverRegistry", "default_registry",
    "register_solver", "TwoBoneInverseKinematicsSolver", "OneBoneSurfaceAlignmentSolver",
    "clamp_rotation_delta",
]
