"""meep_ik: inverse-kinematics solvers for games and crowd simulation.

Float32 everywhere by default; positions are ``(n, 3)``, quaternions ``(n, 4)`` in
x, y, z, w order; solvers write into caller-owned buffers.  Kernels are compiled by numba on
first use and cached on disk; call :func:`warmup` to pay that before the first frame.

* FABRIK chains: :func:`fabrik3d_solve_primitive`, :func:`fabrik_solve`,
  :func:`fabrik_solve_batch`, :func:`fabrik_solve_ragged`.
* Two-bone limbs with a pole: :func:`two_joint_ik`, :func:`two_bone_ik_batch`.
* Ground: :class:`Terrain` (Embree or heightfield raycasts), :func:`terrain_contacts`.
* One-bone surface alignment: :func:`align_bones`, :func:`align_bones_to_terrain`.
* Skeletons: :class:`HumanoidBoneType`, :class:`BoneMapping`, :class:`Skeleton`,
  :func:`forward_kinematics`, :func:`find_skeleton_bone_by_type` (``meep_ik.skeleton``).
* Motion capture: ``meep_ik.bvh.read_bvh`` / ``write_bvh``.
* Crowds: :class:`Crowd` (one rig's characters as numpy tables, a whole frame per call) with
  :class:`Adaptation` (hips, foot locking, ground-relative feet on terrain).
* The ECS layer (``meep_ik.ecs``): :class:`InverseKinematics` of :class:`IKConstraint`s,
  :class:`InverseKinematicsSystem` dispatching to the ``"2BIK"`` and ``"1BSA"`` solvers.
"""
__version__ = "0.1.0.dev0"

from .fabrik import (  # noqa: F401
    FabrikBatchResult,
    FabrikResult,
    fabrik3d_solve_primitive,
    fabrik_solve,
    fabrik_solve_batch,
    fabrik_solve_ragged,
)
from .two_bone import two_bone_ik_batch, two_joint_ik, status_names  # noqa: F401
from .terrain import RayHits, Terrain  # noqa: F401
from .contact import Contacts, terrain_contacts  # noqa: F401
from .one_bone import align_bones, align_bones_to_terrain  # noqa: F401
from .skeleton import (  # noqa: F401
    BoneMapping,
    HumanoidBoneType,
    Skeleton,
    find_skeleton_bone_by_type,
    forward_kinematics,
)
from .ecs import IKConstraint, InverseKinematics, InverseKinematicsSystem  # noqa: F401
from .adaptation import Adaptation  # noqa: F401
from .crowd import Crowd  # noqa: F401
from . import bvh  # noqa: F401


def warmup(chain_lengths=()):
    """Compile or load from numba's disk cache every kernel, ahead of the first frame.

    The first jitted call in a process also pays numba's own start-up (a few hundred ms);
    after ``warmup()`` the first call of each solver's common argument kinds, a raycast of
    either backend and an ``InverseKinematicsSystem`` frame cost what later calls cost.
    Rarer kinds compile on first use, then load from the disk cache: 1BSA with a shared x or
    z axis (``meep_ik.one_bone.warmup`` lists its kinds), and the unconstrained FABRIK batch
    kernels, compiled per chain length (joints per chain):
    pass the lengths your batches use in ``chain_lengths`` (e.g. ``(8,)``) to load those too;
    a length never seen before compiles in ~3 s once, then loads from the disk cache.
    """
    from . import ecs, fabrik, one_bone, skeleton, terrain, two_bone

    fabrik.warmup(chain_lengths)
    two_bone.warmup()
    terrain.warmup()
    one_bone.warmup()
    skeleton.warmup()
    ecs.warmup()
