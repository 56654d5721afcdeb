"""ECS components: :class:`InverseKinematics` (a list of :class:`IKConstraint`) and
:class:`Mesh` (a skeleton instance: its animated pose in, its IK pose out, a view flag).

No drift, by construction: a Mesh keeps two poses.  ``animated`` is what animation wrote this
frame (IK never writes it); ``pose`` is the output IK writes, recomputed from ``animated``
every update.  So running the IK system once or twice on the same animated pose gives the
same ``pose`` bit for bit (Meep writes the bone rotations in place, so its corrections pile
up frame after frame).
"""
from __future__ import annotations

import math

import numpy as np

from .. import _validate as V
from ..skeleton import HumanoidBoneType, Skeleton
from ._epoch import touch_buffers, touch_fields, touch_lists, touch_params, touch_view
from .solvers import default_registry

__all__ = ["IKConstraint", "InverseKinematics", "Pose", "Mesh"]

_FIELDS = ("effector", "solver", "offset", "distance", "strength", "limit", "axis")
_ONES = (1.0,) * 5
_DEFAULTS = {"solver": "2BIK", "offset": 0.0, "distance": (0.0, 0.1), "strength": 1.0,
             "limit": 0.9 * math.pi, "axis": None}


def _distance(d):
    if isinstance(d, np.ndarray):
        d = d.tolist()
    if not (isinstance(d, (tuple, list)) and len(d) == 2):
        raise TypeError(f"distance: expected a pair (min, max) of numbers, got {d!r}")
    lo = V.real("distance[0]", d[0], minimum=0.0)
    hi = V.real("distance[1]", d[1], minimum=0.0)
    if hi < lo:
        raise ValueError(f"distance: expected min <= max, got ({lo}, {hi})")
    return (lo, hi)


def _axis(a):
    if a is None:
        return None
    try:
        v = np.array(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"axis: expected 3 numbers (a bone-local direction) or None, got {a!r}") from None
    if v.shape != (3,):
        raise ValueError(f"axis: expected 3 numbers (x, y, z), got shape {v.shape}")
    big = float(np.abs(v).max())
    # a direction: scaled by its largest component first, so neither a norm beyond float64
    # (1.5e308 twice: it was refused) nor a tiny one matters; only zero has no direction
    if not (0.0 < big < math.inf):
        raise ValueError(f"axis: expected a finite non-zero direction, got {v.tolist()}")
    u = v / big
    out = (u / np.linalg.norm(u)).astype(np.float32)
    out.setflags(write=False)
    return out


class _IdentityEquality(type):
    """Metaclass of :class:`IKConstraint`: its classes keep identity equality.  Setting
    ``__eq__`` on one after it was made (as ``@dataclass`` does) is refused, as defining it is
    (``IKConstraint.__init_subclass__``): the IK system's per-frame check that the constraint
    lists are unchanged is a C-level ``==``, which is identity only for such classes."""

    def __setattr__(cls, name, value):
        if name == "__eq__":
            raise TypeError(f"{cls.__name__}: an IKConstraint subclass may not define __eq__; "
                            "constraints compare by identity (the IK system tracks each object)")
        super().__setattr__(name, value)


class IKConstraint(metaclass=_IdentityEquality):
    """One IK goal of an entity, validated on every assignment (so a frame never meets a bad
    value).  Fields (Meep's, with its ``add`` defaults):

    * ``effector``: :class:`~meep_ik.skeleton.HumanoidBoneType` (or its string) of the end bone.
      2BIK: the effector C, its parent B and grandparent A (foot, shin, thigh).  1BSA: the
      aligned bone, its parent the origin of the ground ray (foot, shin).  Required.
    * ``solver``: registry key, ``"2BIK"`` (default) or ``"1BSA"``; unknown keys are an error here.
    * ``offset``: metres along the contact normal, positive above the surface (default 0).
    * ``distance``: ``(min, max)`` hover, as a fraction of the limb length, mapped to full /
      no influence (default ``(0, 0.1)``); 0 <= min <= max.
    * ``strength``: overall influence in [0, 1] (default 1).
    * ``limit``: radians >= 0, the most any bone's rotation may change (default 0.9 pi;
      pi or more: no limit).  At partial weight the two solvers apply it in their own
      order: 2BIK clamps each bone's blended change (``min(w * turn, limit)``), 1BSA clamps
      the arc, then blends (``w * min(arc, limit)``), ``w`` = strength x influence.
    * Contacts (both solvers): ray 1 runs toward the effector from the top of its chain
      (2BIK: the thigh's joint A, the hip; 1BSA: the parent's, the knee for a foot), so an effector under the ground
      is found (up to a limb length down) only while that joint is above the ground.
    * ``axis``: 1BSA only, the bone-local axis to align with the normal (3 numbers, stored as
      a unit float32 vector); ``None`` (default) = the bone's rest-pose up.
    """

    __slots__ = ("_effector", "_solver", "_offset", "_distance", "_strength", "_limit", "_axis",
                 "_registry", "_row", "_gen")

    def __init__(self, effector, solver="2BIK", offset=0.0, distance=(0.0, 0.1), strength=1.0,
                 limit=0.9 * math.pi, axis=None, *, registry=None):
        self._registry = default_registry if registry is None else registry
        # the setters' checks, in the setters' order, without their change counters: a new
        # constraint changes nothing the IK system cached until it is added to a component
        self._effector = HumanoidBoneType.parse(effector, "effector")
        self._solver = self._registry.check_key(solver, "solver")
        self._offset = V.real("offset", offset)
        self._distance = _distance(distance)
        self._strength = V.real("strength", strength, minimum=0.0, maximum=1.0)
        self._limit = V.real("limit", limit, minimum=0.0)
        self._axis = _axis(axis)
        self._row = self._packed()
        self._gen = 0               # the fields counter at its last effector / solver / axis change

    def __init_subclass__(cls, **kw):
        # the IK system tracks each constraint object (a list compared by identity, problems
        # bound to the objects): one equal by value to another would pass for it and leave
        # the problems on the old object (found by a review: a later edit was ignored)
        # (inherited from a mixin too; one set later, as @dataclass does, is refused by the
        # metaclass, and the IK system checks each constraint's class when it plans)
        super().__init_subclass__(**kw)
        if cls.__eq__ is not object.__eq__:
            raise TypeError(f"{cls.__name__}: an IKConstraint subclass may not define __eq__; "
                            "constraints compare by identity (the IK system tracks each object)")

    def __getstate__(self):
        # every class's slots (a subclass's own __slots__ names only its new ones), and the
        # __dict__ of a subclass without __slots__
        names = [k for c in type(self).__mro__ for k in c.__dict__.get("__slots__", ())
                 if k not in ("__dict__", "__weakref__") and hasattr(self, k)]
        state = {k: getattr(self, k) for k in names}
        state["_gen"] = 0           # a change counter of this process (see _epoch): not there
        return (getattr(self, "__dict__", None) or None, state)

    def _packed(self):
        # the solver reads these five per problem: one tuple, no attribute walk
        return (self._offset, self._distance[0], self._distance[1], self._strength, self._limit)

    def _changed_fields(self):
        # another chain or axis: the IK systems re-resolve the entities holding this one
        self._gen = touch_fields()

    def _pack(self):
        row = self._packed()
        # bit for bit (0.0 and -0.0 differ): setting the same value every frame keeps the
        # IK system's parameter arrays, any other value has them rebuilt
        if list(map(math.copysign, _ONES, row)) != list(map(math.copysign, _ONES, self._row)) \
                or row != self._row:
            touch_params()
        self._row = row

    @property
    def effector(self) -> HumanoidBoneType:
        return self._effector

    @effector.setter
    def effector(self, v):
        v = HumanoidBoneType.parse(v, "effector")
        if v is not self._effector:
            self._effector = v
            self._changed_fields()

    @property
    def solver(self) -> str:
        return self._solver

    @solver.setter
    def solver(self, v):
        v = self._registry.check_key(v, "solver")
        if v != self._solver:
            self._solver = v
            self._changed_fields()

    @property
    def offset(self) -> float:
        return self._offset

    @offset.setter
    def offset(self, v):
        self._offset = V.real("offset", v)
        self._pack()

    @property
    def distance(self) -> tuple[float, float]:
        return self._distance

    @distance.setter
    def distance(self, v):
        self._distance = _distance(v)
        self._pack()

    @property
    def strength(self) -> float:
        return self._strength

    @strength.setter
    def strength(self, v):
        self._strength = V.real("strength", v, minimum=0.0, maximum=1.0)
        self._pack()

    @property
    def limit(self) -> float:
        return self._limit

    @limit.setter
    def limit(self, v):
        self._limit = V.real("limit", v, minimum=0.0)
        self._pack()

    @property
    def axis(self):
        return self._axis

    @axis.setter
    def axis(self, v):
        v = _axis(v)
        old = self._axis
        if (v is None) != (old is None) or (v is not None and v.tobytes() != old.tobytes()):
            self._changed_fields()
        self._axis = v

    def as_dict(self):
        """The fields as a dict that :meth:`InverseKinematics.add` accepts."""
        return {"effector": self._effector.value, "solver": self._solver, "offset": self._offset,
                "distance": self._distance, "strength": self._strength, "limit": self._limit,
                "axis": None if self._axis is None else self._axis.tolist()}

    def __repr__(self):
        return ("IKConstraint(" + ", ".join(f"{k}={v!r}" for k, v in self.as_dict().items()
                                            if not (k == "axis" and v is None)) + ")")


def _touching(name):
    method = getattr(list, name)

    def f(self, *args):
        out = method(self, *args)
        touch_lists()
        return out
    f.__name__ = name
    f.__doc__ = method.__doc__
    return f


class ConstraintList(list):
    """``InverseKinematics.constraints``: a list that tells the IK system's cache when it
    changes (every mutating method counts a change), so a steady frame does not compare
    every entity's constraints."""

    __slots__ = ()

    def __reduce_ex__(self, protocol):
        return (ConstraintList, (list(self),))


for _name in ("append", "extend", "insert", "remove", "pop", "clear", "sort", "reverse",
              "__setitem__", "__delitem__", "__iadd__", "__imul__"):
    setattr(ConstraintList, _name, _touching(_name))
del _name


class InverseKinematics:
    """Component: the IK constraints of one entity (``constraints``, a
    :class:`ConstraintList` in add order; edit it freely or assign any iterable of
    constraints: its items are copied into a new list).

    ``registry``: the solver registry ``add`` checks solver keys against (default: the
    global :data:`~meep_ik.ecs.solvers.default_registry`).
    """

    __slots__ = ("_constraints", "_registry")

    def __init__(self, constraints=(), *, registry=None):
        self._registry = default_registry if registry is None else registry
        self.constraints = []
        for c in constraints:
            self.add(c)

    @property
    def constraints(self):
        return self._constraints

    @constraints.setter
    def constraints(self, cons):
        # an iterable is copied into a ConstraintList; anything else is kept as it is and
        # named by the next IK update (a TypeError), as an item that is not a constraint is
        try:
            self._constraints = ConstraintList(cons)
        except TypeError:
            self._constraints = cons
        touch_lists()

    def __getstate__(self):
        return (None, {"constraints": self._constraints, "_registry": self._registry})

    def __setstate__(self, state):
        _, slots = state if isinstance(state, tuple) else (None, state)
        self._registry = slots["_registry"]
        self.constraints = slots["constraints"]

    def add(self, spec=None, /, **fields):
        """Create an :class:`IKConstraint` from a dict and/or keywords, append it, return it.

        ``ik.add({"effector": "foot-left", "solver": "2BIK", "offset": 0.05,
        "distance": (0, 0.3)})``.  Fields: effector (required), solver, offset, distance,
        strength, limit, axis, with Meep's defaults (see :class:`IKConstraint`); the seed
        page's ``distanceMin`` / ``distanceMax`` are accepted for ``distance``.  An unknown
        field name, unknown solver key or out-of-range value raises TypeError / ValueError
        naming it, and nothing is added.  An IKConstraint may be passed as ``spec`` too.
        """
        if isinstance(spec, IKConstraint):
            if fields:
                raise TypeError("add: pass either an IKConstraint or fields, not both")
            self._registry.check_key(spec.solver, "solver")
            self.constraints.append(spec)
            return spec
        if spec is None:
            spec = {}
        if not isinstance(spec, dict):
            raise TypeError(f"add: expected a dict of constraint fields, got {type(spec).__name__}")
        both = set(spec) & set(fields)
        if both:
            raise TypeError(f"add: {sorted(both)} given both in the dict and as keywords")
        f = {**spec, **fields}
        for k in f:
            if not isinstance(k, str):
                raise TypeError(f"add: field names must be str, got {k!r}")
        if "distanceMin" in f or "distanceMax" in f:
            if "distance" in f:
                raise ValueError("add: give either distance or distanceMin/distanceMax, not both")
            d0 = _DEFAULTS["distance"]
            f["distance"] = (f.pop("distanceMin", d0[0]), f.pop("distanceMax", d0[1]))
        unknown = sorted(set(f) - set(_FIELDS))
        if unknown:
            raise ValueError(f"add: unknown field(s) {unknown}; constraint fields are "
                             f"{', '.join(_FIELDS)}")
        if "effector" not in f:
            raise ValueError("add: 'effector' is required (a HumanoidBoneType such as 'foot-left')")
        c = IKConstraint(**{**_DEFAULTS, **f}, registry=self._registry)
        self.constraints.append(c)
        return c

    def __len__(self):
        return len(self.constraints)

    def __iter__(self):
        return iter(self.constraints)

    def __repr__(self):
        return f"InverseKinematics({self.constraints!r})"


class Pose:
    """Local pose of one skeleton instance: ``local_positions`` (n, 3) and ``local_rotations``
    (n, 4) float32 C-contiguous arrays (x, y, z, w), caller-owned and never copied.  They
    may be read-only in a mesh's ``animated`` pose (IK only reads it), not in its output
    ``pose``."""

    __slots__ = ("_local_positions", "_local_rotations")

    def __init__(self, local_positions, local_rotations):
        V.array("local_positions", local_positions, (None, 3))
        V.array("local_rotations", local_rotations, (local_positions.shape[0], 4))
        V.no_alias([("local_rotations", local_rotations)], [("local_positions", local_positions)])
        self._local_positions = local_positions
        self._local_rotations = local_rotations

    # Assigning another array is checked by the next IK update, as before; it also tells the
    # IK system's cache that this buffer (and the checks it passed) changed.  Writing into
    # the arrays needs no notice: the system reads their values every update.
    @property
    def local_positions(self):
        return self._local_positions

    @local_positions.setter
    def local_positions(self, a):
        if a is not self._local_positions:
            self._local_positions = a
            touch_buffers()

    @property
    def local_rotations(self):
        return self._local_rotations

    @local_rotations.setter
    def local_rotations(self, a):
        if a is not self._local_rotations:
            self._local_rotations = a
            touch_buffers()

    @classmethod
    def rest(cls, skeleton):
        """A new pose holding a copy of ``skeleton``'s rest pose."""
        return cls(skeleton.rest_positions.copy(), skeleton.rest_rotations.copy())

    def copy(self):
        return Pose(self.local_positions.copy(), self.local_rotations.copy())

    def _check(self, name, n, writable):
        V.array(f"{name}.local_positions", self.local_positions, (n, 3), writable=writable)
        V.array(f"{name}.local_rotations", self.local_rotations, (n, 4), writable=writable)


def _vec(name, v, k, unit=False):
    try:
        a = np.array(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected {k} numbers, got {v!r}") from None
    if a.shape != (k,):
        raise ValueError(f"{name}: expected {k} numbers, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or inf; pass finite values")
    if unit:
        n = float(np.linalg.norm(a))
        if abs(n - 1.0) > 1e-3:
            raise ValueError(f"{name}: expected a unit quaternion (x, y, z, w), got length {n:.6g}")
        a /= n
    a.setflags(write=False)
    return a


class Mesh:
    """Component: one instance of a skeleton in the world.

    ``skeleton``: its :class:`~meep_ik.skeleton.Skeleton`.  ``animated``: the input
    :class:`Pose` (default: a copy of the rest pose) that animation writes each frame; IK
    only reads it.  ``pose``: the output Pose that :class:`InverseKinematicsSystem` writes
    (animated pose + IK corrections; starts as a copy of ``animated``); it must not share
    memory with ``animated``.  Write into the poses' arrays, or assign other Poses / arrays
    (checked by the next update): the IK system sees both.  ``position`` (3,) / ``rotation``
    (4,, x, y, z, w): the model-to-world transform of the skeleton's roots (float64, read-only
    arrays; assign new values).  ``in_view``: Meep's ``MeshFlags.InView``; the IK system
    skips a mesh that is not in view and leaves both its poses untouched (unless
    its arrays are also a visible mesh's: those are written for that mesh).
    """

    __slots__ = ("_skeleton", "_animated", "_pose", "_position", "_rotation", "_in_view")

    def __init__(self, skeleton, animated=None, *, pose=None, position=(0.0, 0.0, 0.0),
                 rotation=(0.0, 0.0, 0.0, 1.0), in_view=True):
        if not isinstance(skeleton, Skeleton):
            raise TypeError(f"skeleton: expected a meep_ik.skeleton.Skeleton, got {type(skeleton).__name__}")
        self._skeleton = skeleton
        n = len(skeleton)
        # the slots directly: a new mesh is in no world yet, no IK cache to tell
        self._animated = Pose.rest(skeleton) if animated is None else animated
        if not isinstance(self._animated, Pose):
            raise TypeError(f"animated: expected a Pose, got {type(self._animated).__name__}")
        self._animated._check("animated", n, False)
        self._pose = self._animated.copy() if pose is None else pose
        if not isinstance(self._pose, Pose):
            raise TypeError(f"pose: expected a Pose, got {type(self._pose).__name__}")
        self._check()
        self.position = position
        self.rotation = rotation
        if not isinstance(in_view, (bool, np.bool_)):
            raise TypeError(f"in_view: expected a bool, got {type(in_view).__name__}")
        self._in_view = bool(in_view)

    @property
    def skeleton(self):
        return self._skeleton

    # Assigning another Pose is checked by the next IK update (as before) and tells the IK
    # system's cache that this mesh's buffers changed.
    @property
    def animated(self):
        return self._animated

    @animated.setter
    def animated(self, p):
        if p is not self._animated:
            self._animated = p
            touch_buffers()

    @property
    def pose(self):
        return self._pose

    @pose.setter
    def pose(self, p):
        if p is not self._pose:
            self._pose = p
            touch_buffers()

    @property
    def position(self):
        return self._position

    @position.setter
    def position(self, v):
        self._position = _vec("position", v, 3)

    @property
    def rotation(self):
        return self._rotation

    @rotation.setter
    def rotation(self, v):
        self._rotation = _vec("rotation", v, 4, unit=True)

    @property
    def in_view(self) -> bool:
        return self._in_view

    @in_view.setter
    def in_view(self, v):
        if not isinstance(v, (bool, np.bool_)):
            raise TypeError(f"in_view: expected a bool, got {type(v).__name__}")
        if bool(v) != self._in_view:          # engines often set the flag every frame
            self._in_view = bool(v)
            touch_view()

    def _check(self):
        """Shapes/dtypes of both poses and no aliasing between them (run by every update
        before anything is written)."""
        n = len(self._skeleton)
        if not isinstance(self.animated, Pose) or not isinstance(self.pose, Pose):
            raise TypeError("Mesh.animated and Mesh.pose must be Pose objects")
        self.animated._check("animated", n, False)
        self.pose._check("pose", n, True)
        V.no_alias([("pose.local_positions", self.pose.local_positions),
                    ("pose.local_rotations", self.pose.local_rotations)],
                   [("animated.local_positions", self.animated.local_positions),
                    ("animated.local_rotations", self.animated.local_rotations)])

    def world_pose(self, animated=False, dtype=np.float32):
        """World transforms ``((n, 3), (n, 4))`` of the output pose (or of the animated pose
        with ``animated=True``), by forward kinematics; ``dtype`` float32 or float64."""
        p = self.animated if animated else self.pose
        return self._skeleton.forward_kinematics(p.local_positions, p.local_rotations,
                                                 self._position, self._rotation, dtype=dtype)

    def __repr__(self):
        return f"Mesh({self._skeleton!r}, in_view={self._in_view})"
