"""Pure-Python reference solvers: the slow, obvious truth.

No numba and no numpy in the inner loops: plain floats, tuples and the ``math`` module, written
for readability.  Tests compare the njit kernels against these; benchmarks race them.  Each
solver family lives in its own module (``fabrik``, ``two_bone``, ``one_bone``); the main entry
points are re-exported here with a ``_reference`` suffix where a name would clash.
"""
from . import crowd, fabrik, one_bone, two_bone  # noqa: F401
from .fabrik import fabrik_reference, fabrik_rotations_reference  # noqa: F401
from .two_bone import two_bone_ik_batch as two_bone_ik_batch_reference  # noqa: F401
from .two_bone import two_joint_ik as two_joint_ik_reference  # noqa: F401
from .one_bone import align_bones as align_bones_reference  # noqa: F401
from .crowd import crowd_frame as crowd_frame_reference  # noqa: F401
