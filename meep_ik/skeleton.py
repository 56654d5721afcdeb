"""Skeletons: humanoid bone types, rig-name mapping, bones and batched forward kinematics.

* :class:`HumanoidBoneType` -- the humanoid bone tags, valued exactly as Meep's strings
  (``"foot-left"``, ``"hips"`` ...).  IK constraints name their effector by these.
* :class:`BoneMapping` -- a rig's own bone names -> :class:`HumanoidBoneType`, from an
  explicit dict or recognised from the names of real rigs (Mixamo / CMU BVH ``LeftUpLeg``,
  Biovision BVH ``LeftHip``, Unreal ``thigh_l``, ``B_Knee_Left``, 3ds Max ``Bip01 L Thigh``,
  Blender ``thigh.L``, DAZ ``lShin`` ...).
* :class:`Skeleton` -- bone names, parent indices (parents before children), the rest pose as
  local positions ``(n, 3)`` and local rotations ``(n, 4)`` (x, y, z, w), float32; and the
  humanoid tag of each bone.
* :func:`forward_kinematics` -- local -> world transforms of any number of poses (a crowd
  sharing a rig), computed in float64 in one njit pass.
* :func:`find_skeleton_bone_by_type` -- bone index by tag, ``None`` when the rig has none.
* :func:`humanoid_skeleton` -- a small ready-made humanoid (Mixamo names), for examples/tests.

A bone's position is the position of the joint it starts at (BVH and glTF convention): the
bone tagged ``foot-left`` sits at the ankle, its parent ``shin-left`` at the knee.
World rotation of a child = ``parent_world * child_local``; world position of a child =
``parent_world_position + rotate(parent_world, child_local_position)``.
"""
from __future__ import annotations

import difflib
import enum
import math
import re
from typing import Iterable, Mapping

import numpy as np

from . import _validate as V
from ._kernels import skeleton as _SK
from .quat import q_conj, q_mul, q_rotate

__all__ = [
    "HumanoidBoneType", "BoneMapping", "Skeleton", "forward_kinematics",
    "find_skeleton_bone_by_type", "humanoid_skeleton",
]


class HumanoidBoneType(str, enum.Enum):
    """Humanoid bone tags; each value is Meep's string (``HumanoidBoneType("foot-left")``)."""

    HIPS = "hips"
    SPINE = "spine"
    CHEST = "chest"
    NECK = "neck"
    HEAD = "head"
    SHOULDER_LEFT = "shoulder-left"
    SHOULDER_RIGHT = "shoulder-right"
    UPPER_ARM_LEFT = "upper-arm-left"
    UPPER_ARM_RIGHT = "upper-arm-right"
    FOREARM_LEFT = "forearm-left"
    FOREARM_RIGHT = "forearm-right"
    HAND_LEFT = "hand-left"
    HAND_RIGHT = "hand-right"
    THIGH_LEFT = "thigh-left"
    THIGH_RIGHT = "thigh-right"
    SHIN_LEFT = "shin-left"
    SHIN_RIGHT = "shin-right"
    FOOT_LEFT = "foot-left"
    FOOT_RIGHT = "foot-right"
    TOE_LEFT = "toe-left"
    TOE_RIGHT = "toe-right"

    def __str__(self):
        return self.value

    @classmethod
    def parse(cls, value, name="type"):
        """A member from a member or its string value; clear TypeError / ValueError otherwise."""
        if isinstance(value, cls):
            return value
        if not isinstance(value, str):
            raise TypeError(f"{name}: expected a HumanoidBoneType or its string value, got "
                            f"{type(value).__name__}")
        try:
            return cls(value)
        except ValueError:
            valid = ", ".join(repr(m.value) for m in cls)
            raise ValueError(f"{name}: unknown humanoid bone type {value!r}; "
                             f"expected one of {valid}") from None


# ---------------------------------------------------------------- name recognition

# Part keys: the lower-cased name with the side token and known prefixes removed.  Exact
# matches only, so "LeftHandIndex1" (a finger) is not a hand and "LHipJoint" (CMU's pelvis
# offset bone) is not a thigh.
_SIDED = {
    # legs: segment names (upleg, leg, calf ...) and joint names (hip, knee, ankle): a
    # joint-named rig's bone starts at that joint, so its "Knee" bone is the shin
    "upleg": "thigh", "thigh": "thigh", "upperleg": "thigh", "hip": "thigh", "femur": "thigh",
    "thighbend": "thigh",
    "leg": "shin", "knee": "shin", "calf": "shin", "shin": "shin", "lowerleg": "shin",
    "tibia": "shin",
    "foot": "foot", "ankle": "foot",
    "toebase": "toe", "toe": "toe", "toes": "toe", "toe0": "toe", "ball": "toe",
    # arms
    "collar": "shoulder", "clavicle": "shoulder",
    "shoulder": "shoulder?", "shldr": "shoulder?", "shldrbend": "shoulder?",  # see below
    "arm": "upper-arm", "upperarm": "upper-arm", "uparm": "upper-arm", "humerus": "upper-arm",
    "forearm": "forearm", "lowerarm": "forearm", "elbow": "forearm", "forearmbend": "forearm",
    "hand": "hand", "wrist": "hand",
    # German (3ds Max Biped exported in German, umlauts and sharp s spelled out first)
    "oberschenkel": "thigh", "unterschenkel": "shin", "fuss": "foot", "fu": "foot",
    "zeh": "toe", "zeh0": "toe", "zehen": "toe", "schluesselbein": "shoulder",
    "schulter": "shoulder?", "oberarm": "upper-arm", "unterarm": "forearm",
}
_UNSIDED = {
    "hips": "hips", "hip": "hips", "pelvis": "hips", "lowerpelvis": "hips", "becken": "hips",
    "chest": "chest", "brust": "chest",
    "ab": "spine", "abdomen": "spine", "lwaist": "spine", "waist": "spine",
    "head": "head", "kopf": "head", "hals": "neck",
}
# spine, spine1, spine01, spine_02, Wirbelsaeule2 ...: in rig order
_SPINE_RE = re.compile(r"(?:spine|wirbelsaeule)(\d*)")
_NECK_RE = re.compile(r"neck(\d*)")
_SIDES = {"left": "left", "l": "left", "right": "right", "r": "right"}
_CENTRE = {"c", "center", "centre", "mid"}       # VRoid's J_Bip_C_Hips: no side
_TOKEN_RE = re.compile(r"[A-Z]+(?=[A-Z][a-z])|[A-Z]?[a-z]+|[A-Z]+|\d+")
_PREFIX_RE = re.compile(r"^(?:bip\d*[\s_]+|def[-_]|org[-_]|b_|j_bip_|j_)", re.IGNORECASE)
_SPELL = (("ß", "ss"), ("ä", "ae"), ("ö", "oe"), ("ü", "ue"), ("Ä", "Ae"), ("Ö", "Oe"),
          ("Ü", "Ue"))


def _split(name):
    """``(side or None, part key)`` of one bone name; side 'ambiguous' when it names two."""
    s = name.rsplit(":", 1)[-1].rsplit("|", 1)[-1].strip()   # namespaces: mixamorig:, Armature|
    for a, b in _SPELL:
        s = s.replace(a, b)
    s = _PREFIX_RE.sub("", s, count=1)
    tokens = [t for t in _TOKEN_RE.findall(s) if t.lower() not in _CENTRE]
    sides = [t for t in tokens if t.lower() in _SIDES]
    rest = [t.lower() for t in tokens if t.lower() not in _SIDES]
    if len(sides) > 1 or not rest:
        return "ambiguous", ""
    return (_SIDES[sides[0].lower()] if sides else None), "".join(rest)


class BoneMapping:
    """A rig's bone names -> :class:`HumanoidBoneType`.

    ``BoneMapping({"LeftFoot": "foot-left", ...})``: an explicit mapping (values are members
    or their strings; each type may be given to one name only).
    ``BoneMapping.from_names(names, overrides=None)``: recognised from a whole rig's names, in
    rig order (parents first).  Rules, so real naming schemes map the same bones:

    * side from a ``Left``/``Right``/``L``/``R``/``l``/``r`` token anywhere in the name
      (``LeftFoot``, ``foot_l``, ``foot.L``, ``Bip01 L Foot``, ``B_Ankle_Left``, ``lFoot``);
      namespaces (``mixamorig:``), ``Bip01``, ``DEF-`` and ``B_`` prefixes are ignored;
    * legs: ``UpLeg``/``Thigh``/``Hip`` -> thigh, ``Leg``/``Knee``/``Calf``/``Shin`` -> shin,
      ``Foot``/``Ankle`` -> foot, ``ToeBase``/``Toe``/``Toes``/``Ball`` -> toe;
    * arms: ``Collar``/``Clavicle`` -> shoulder, ``Arm``/``UpperArm`` -> upper arm,
      ``ForeArm``/``LowerArm``/``Elbow`` -> forearm, ``Hand``/``Wrist`` -> hand; ``Shoulder``
      is the shoulder, except in a rig that also has a collar/clavicle on that side
      (Biovision ``LeftCollar``, ``LeftShoulder``, ``LeftElbow``), where it is the upper arm;
    * trunk: ``Hips``/``Pelvis`` -> hips, ``Head`` -> head, ``Chest`` -> chest; the spine
      bones (``Spine``, ``Spine1``, ``spine_01`` ...) in rig order give spine then chest (the
      first only, when the rig has a ``Chest``); the first ``Neck``/``neck_01`` is the neck;
    * a type claimed by several names goes to the first in rig order; the others, and any
      name not recognised (fingers, ``LHipJoint``, end sites), stay unmapped.

    ``overrides`` (a dict like the explicit form) wins over what was recognised.
    """

    __slots__ = ("_by_name", "_how", "_unmapped")

    def __init__(self, mapping: Mapping[str, HumanoidBoneType | str] | None = None):
        if mapping is None:
            mapping = {}
        if not isinstance(mapping, Mapping):
            raise TypeError(f"mapping: expected a dict of bone name -> HumanoidBoneType, got "
                            f"{type(mapping).__name__}")
        by_name = {}
        seen = {}
        for name, t in mapping.items():
            if not isinstance(name, str):
                raise TypeError(f"mapping: bone names must be str, got {type(name).__name__}")
            t = HumanoidBoneType.parse(t, f"mapping[{name!r}]")
            if t in seen:
                raise ValueError(f"mapping: {t.value!r} is given to both {seen[t]!r} and {name!r}; "
                                 "map each humanoid type to one bone")
            seen[t] = name
            by_name[name] = t
        self._by_name = by_name

    @classmethod
    def from_names(cls, names: Iterable[str], overrides=None) -> "BoneMapping":
        """Recognise the humanoid bones among ``names`` (rig order; see the class doc);
        ``overrides``: a dict of bone name -> type that wins over what is recognised."""
        names = _names_list(names)
        for n in names:
            if not isinstance(n, str):
                raise TypeError(f"names: expected str bone names, got {type(n).__name__}")
        split = [_split(n) for n in names]
        has_collar = {side for side, key in split if side in ("left", "right")
                      and _SIDED.get(key) == "shoulder"}
        has_chest = any(side is None and key == "chest" for side, key in split)
        found = {}
        spine_seen = 0
        for name, (side, key) in zip(names, split):
            part = None
            if side in ("left", "right"):
                part = _SIDED.get(key)
                if part == "shoulder?":
                    part = "upper-arm" if side in has_collar else "shoulder"
                t = f"{part}-{side}" if part else None
            elif side is None:
                t = _UNSIDED.get(key)
                if t is None and _SPINE_RE.fullmatch(key):
                    order = ("spine",) if has_chest else ("spine", "chest")
                    t = order[spine_seen] if spine_seen < len(order) else None
                    spine_seen += 1
                elif t is None and _NECK_RE.fullmatch(key):
                    t = "neck"
            else:
                t = None
            if t is not None:
                found.setdefault(HumanoidBoneType(t), name)   # the first in rig order wins
        by_name = {name: t for t, name in found.items()}
        if overrides is not None and not isinstance(overrides, Mapping):
            raise TypeError(f"overrides: expected a dict of bone name -> HumanoidBoneType, got "
                            f"{type(overrides).__name__}")
        if overrides:
            try:
                over = cls(overrides)._by_name
            except (TypeError, ValueError) as err:
                raise type(err)(str(err).replace("mapping", "overrides", 1)) from None
            taken = set(over.values())
            by_name = {n: t for n, t in by_name.items() if t not in taken and n not in over}
            by_name.update(over)
        return cls(by_name)

    @classmethod
    def from_hierarchy(cls, names, parents, overrides=None) -> "BoneMapping":
        """Recognise the humanoid bones of a rig from its names **and its hierarchy**
        (``parents``: (n,) parent indices, -1 for a root): :meth:`from_names` first, then
        the structure settles what names leave open or get wrong:

        * the hips are the lowest common ancestor of the two thighs (Rigify's ``spine`` that
          is the pelvis, a robot's ``root``); the spine and chest are the spine-named bones
          after it;
        * each leg is a chain: the foot's parent is the shin and the shin's parent the thigh
          when those are leg-named bones (``Hip.L`` before ``Thigh.L``: the thigh is the one
          above the shin; a lone ``LeftLeg`` above a ``LeftShin`` is the thigh); a shin with
          one child and no foot gives the foot, a foot with one child and no toe the toe
          (``UpperFoot.L`` / ``LowerFoot.L``);
        * a shoulder-named bone whose child is the forearm is the upper arm.

        :attr:`report` says for each mapped bone how it was found and how sure that is.
        ``overrides`` win over everything."""
        names = _names_list(names)
        par = [int(p) for p in np.asarray(parents).reshape(-1)]
        if len(par) != len(names):
            raise ValueError(f"parents: expected {len(names)} parent indices, got {len(par)}")
        base = cls.from_names(names)
        by_name = dict(base._by_name)
        how = {n: ("name", 0.9) for n in by_name}
        index = {n: i for i, n in enumerate(names)}
        split = [_split(n) for n in names]
        T = HumanoidBoneType
        children = [[] for _ in names]
        for b, p in enumerate(par):
            if 0 <= p < len(names):
                children[p].append(b)

        def named_as(b):                     # the leg part a name claims, if any
            side, key = split[b]
            return _SIDED.get(key) if side in ("left", "right") else None

        def bone_of(t):
            for n, u in by_name.items():
                if u is t:
                    return index[n]
            return None

        def put(b, t, why, conf):
            for n in [n for n, u in by_name.items() if u is t]:
                del by_name[n]
                how.pop(n, None)
            by_name.pop(names[b], None)
            by_name[names[b]] = t
            how[names[b]] = (why, conf)

        def ancestors(b):
            out = []
            while 0 <= par[b]:
                b = par[b]
                out.append(b)
            return out

        for side in ("left", "right"):
            foot, shin, thigh = (bone_of(T(f"{k}-{side}")) for k in ("foot", "shin", "thigh"))
            if foot is None and shin is not None:
                kids = [c for c in children[shin] if not names[c].lower().startswith("end")]
                if len(kids) == 1:
                    foot = kids[0]
                    put(foot, T(f"foot-{side}"), "structure (the shin's child)", 0.6)
            if foot is None:
                continue
            p = par[foot]
            if p >= 0 and named_as(p) in ("shin", "thigh") and p != shin:
                put(p, T(f"shin-{side}"), "name and structure (the foot's parent)", 0.8)
                shin = p
            elif shin is not None and p == shin:
                how[names[shin]] = ("name and structure", 1.0)
            if shin is not None:
                q = par[shin]
                if q >= 0 and named_as(q) in ("shin", "thigh") and q != thigh:
                    put(q, T(f"thigh-{side}"), "name and structure (the shin's parent)", 0.8)
                elif thigh is not None and q == thigh:
                    how[names[thigh]] = ("name and structure", 1.0)
            toe = bone_of(T(f"toe-{side}"))
            kids = [c for c in children[foot] if not names[c].lower().startswith("end")]
            if toe is None and len(kids) == 1:
                put(kids[0], T(f"toe-{side}"), "structure (the foot's child)", 0.6)
        for side in ("left", "right"):
            fa, ua = bone_of(T(f"forearm-{side}")), bone_of(T(f"upper-arm-{side}"))
            sh = bone_of(T(f"shoulder-{side}"))
            if fa is not None and ua is None and sh is not None and par[fa] == sh:
                put(sh, T(f"upper-arm-{side}"), "structure (the forearm's parent)", 0.7)
        thighs = [bone_of(T("thigh-left")), bone_of(T("thigh-right"))]
        if None not in thighs:
            common = [b for b in ancestors(thighs[0]) if b in set(ancestors(thighs[1]))]
            if common:
                lca = common[0]
                hips = bone_of(T.HIPS)
                if hips != lca:
                    was = by_name.get(names[lca])
                    put(lca, T.HIPS, "structure (above both thighs)", 0.8)
                    if was in (T.SPINE, T.CHEST):
                        # the spine-named bones after the hips are the spine, then the chest
                        spine = [b for b in range(len(names)) if b != lca and
                                 split[b][0] is None and _SPINE_RE.fullmatch(split[b][1])
                                 and lca in ancestors(b)]
                        for b, t in zip(spine, (T.SPINE, T.CHEST)):
                            if bone_of(T.CHEST) is None or t is T.SPINE:
                                put(b, t, "name and structure (the spine above the hips)", 0.8)
                else:
                    how[names[hips]] = ("name and structure", 1.0)
        if overrides is not None and not isinstance(overrides, Mapping):
            raise TypeError(f"overrides: expected a dict of bone name -> HumanoidBoneType, got "
                            f"{type(overrides).__name__}")
        if overrides:
            over = cls(overrides)._by_name
            taken = set(over.values())
            by_name = {n: t for n, t in by_name.items() if t not in taken and n not in over}
            by_name.update(over)
            how.update({n: ("override", 1.0) for n in over})
        out = cls(by_name)
        out._how = {n: how.get(n, ("name", 0.9)) for n in out._by_name}
        out._unmapped = tuple(n for n in names if n not in out._by_name)
        return out

    @property
    def report(self):
        """How each bone was mapped: ``{type string: (bone name, how, confidence)}`` (how:
        ``"name"``, ``"structure ..."``, ``"name and structure ..."``, ``"override"``,
        ``"given"``; confidence in (0, 1]) and ``"unmapped"``: the names left untagged (not
        a humanoid part, or a part another bone took)."""
        how = getattr(self, "_how", {})
        out = {t.value: (n, *how.get(n, ("given", 1.0))) for n, t in self._by_name.items()}
        out["unmapped"] = getattr(self, "_unmapped", ())
        return out

    def type_of(self, name: str) -> HumanoidBoneType | None:
        """The humanoid type of bone ``name``, or ``None`` when it is not mapped."""
        return self._by_name.get(name)

    def name_of(self, type) -> str | None:
        """The rig bone name mapped to ``type`` (member or string), or ``None``."""
        t = HumanoidBoneType.parse(type)
        for n, u in self._by_name.items():
            if u is t:
                return n
        return None

    def __getitem__(self, name):
        return self._by_name[name]

    def __contains__(self, name):
        return name in self._by_name

    def __len__(self):
        return len(self._by_name)

    def __iter__(self):
        return iter(self._by_name)

    def items(self):
        return self._by_name.items()

    def as_dict(self) -> dict[str, str]:
        """``{bone name: type string}``, e.g. to save with a rig."""
        return {n: t.value for n, t in self._by_name.items()}

    def __eq__(self, other):
        return isinstance(other, BoneMapping) and self._by_name == other._by_name

    def __repr__(self):
        return f"BoneMapping({self.as_dict()!r})"


# ---------------------------------------------------------------- forward kinematics

def _depths(parents):
    """Depth of every bone (roots 0), vectorised by pointer jumping (max-depth passes)."""
    depth = np.zeros(parents.shape[0], np.int64)
    p = parents.astype(np.int64)
    while True:
        has = p >= 0
        if not has.any():
            return depth
        depth += has
        p = np.where(has, parents[np.maximum(p, 0)], -1)


def _levels(depth):
    """Bone indices grouped by depth, roots first: a list of int64 arrays."""
    if depth.size == 0:
        return []
    # int16 keys when they fit: numpy sorts them stably by radix (the same order, faster)
    key = depth.astype(np.int16) if depth.max() < 2**15 else depth
    order = np.argsort(key, kind="stable")
    counts = np.bincount(depth)
    return np.split(order, np.cumsum(counts)[:-1])


def _normalised(q):
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    pos = n > 0
    if pos.all():                 # the common case: the same values, without the selects
        return q / n
    # a zero quaternion counts as identity (as the solvers do)
    return np.where(pos, q / np.where(pos, n, 1.0), np.array([0.0, 0.0, 0.0, 1.0]))


def _fk(parents, levels, lp, lr, root_pos, root_rot):
    """Forward kinematics in float64 on (m, n, 3) / (m, n, 4) arrays, per depth level in
    numpy: the reference the njit kernels (``_kernels/skeleton.py``) are tested against, bit
    for bit.

    ``root_pos`` (m, k, 3) and ``root_rot`` (m, k, 4), k = 1 or the number of roots
    (``levels[0]`` order): the transform every root bone is placed in.  Each depth level is
    one vectorised step over all its bones of all m poses.
    """
    lr = _normalised(lr)
    wp = np.empty_like(lp)
    wr = np.empty_like(lr)
    for d, idx in enumerate(levels):
        if d == 0:
            pr, pp = root_rot, root_pos
        else:
            par = parents[idx]
            pr, pp = wr[:, par], wp[:, par]
        wr[:, idx] = q_mul(pr, lr[:, idx])
        wp[:, idx] = pp + q_rotate(pr, lp[:, idx])
    return wp, wr


def _fk_sorted(parent_rows, bounds, lp, lr, root_pos, root_rot):
    """Forward kinematics of K bones sorted by depth, bit for bit what :func:`_fk` gives.

    ``bounds``: K-row level boundaries (level d = rows ``bounds[d]:bounds[d + 1]``, level 0
    the roots); ``parent_rows`` (K,): the row of each bone's parent (in an earlier level; any
    value for roots).  ``lp`` (K, 3) and ``lr`` (K, 4) float64 local transforms, ``lr``
    already :func:`_normalised`; ``root_pos`` (r, 3) / ``root_rot`` (r, 4) float64: the
    transform of each level-0 bone.  Returns ``(world_positions (K, 3), world_rotations
    (K, 4))`` float64, C-contiguous.

    The IK system runs this on just the bones its solvers read and their ancestors (a third
    of a humanoid), every frame, so it is one njit loop over the rows
    (:func:`meep_ik._kernels.skeleton.fk_sorted`) with the same float64 operations in the
    same order as :func:`~meep_ik.quat.q_mul` and :func:`~meep_ik.quat.q_rotate` (cross
    products as numpy's ``np.cross`` forms them): the results are identical to
    :func:`_fk`'s (tests compare them bit for bit).
    """
    k = lp.shape[0]
    nroots = int(bounds[1]) if len(bounds) > 1 else 0
    # the kernel indexes without bounds checks: the shapes are checked here, the parent rows
    # (each an earlier row) are the callers' construction
    if not (lr.shape[0] == k == parent_rows.shape[0] and nroots <= k
            and root_pos.shape[0] >= nroots and root_rot.shape[0] >= nroots):
        raise ValueError("_fk_sorted: inconsistent row counts")
    wp = np.empty((k, 3))
    wr = np.empty((k, 4))
    f8 = np.float64
    _SK.fk_sorted(np.ascontiguousarray(parent_rows, np.int64), nroots,
                  np.ascontiguousarray(lp, f8), np.ascontiguousarray(lr, f8),
                  np.ascontiguousarray(root_pos, f8), np.ascontiguousarray(root_rot, f8), wp, wr)
    return wp, wr


def warmup():
    """Compile (or load from the disk cache) the forward-kinematics kernels (the IK
    system's :func:`_fk_sorted` and :func:`forward_kinematics`'s) on a two-bone chain."""
    _fk_sorted(np.array([0, 0]), np.array([0, 1, 2]), np.zeros((2, 3)),
               np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)), np.zeros((1, 3)),
               np.array([[0.0, 0.0, 0.0, 1.0]]))
    forward_kinematics(np.array([-1, 0]), np.zeros((2, 3), np.float32),
                       np.tile(np.array([0, 0, 0, 1], np.float32), (2, 1)))


def _check_parents(parents, n=None):
    if not isinstance(parents, np.ndarray) or parents.dtype.kind not in "iu":
        try:
            parents = np.asarray(parents)
        except Exception:  # pragma: no cover
            raise TypeError("parents: expected an int array (n,)") from None
        if parents.size and parents.dtype.kind not in "iu":
            raise TypeError(f"parents: expected an int array (n,), got dtype {parents.dtype}; "
                            "use np.asarray(parents, dtype=np.int32)")
    if parents.dtype.kind == "u" and parents.size:
        raise TypeError(f"parents: unsigned ints ({parents.dtype}) cannot hold -1 for a root; "
                        "use np.asarray(parents, dtype=np.int32)")
    if parents.ndim != 1:
        raise ValueError("parents: expected a 1-D int array (n,), one parent index per bone")
    parents = parents.astype(np.int64)
    if n is not None and parents.shape[0] != n:
        raise ValueError(f"parents: has {parents.shape[0]} bones but the pose has {n}")
    idx = np.arange(parents.shape[0])
    bad = (parents < -1) | (parents >= idx)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"parents: bone {i} has parent {int(parents[i])}; each parent must come "
                         "before its child (parents[i] < i) and roots use -1")
    return parents


def forward_kinematics(parents, local_positions, local_rotations, root_position=None,
                       root_rotation=None, out=None, dtype=np.float32):
    """World transforms of every bone from local ones.

    ``parents``: (n,) int, ``parents[i] < i``, -1 for a root.
    ``local_positions``: (..., n, 3) float32 and ``local_rotations``: (..., n, 4) float32
    (x, y, z, w; used normalised, a zero quaternion as identity); leading axes are poses, e.g.
    (m, n, 3) for m characters sharing the rig.  Their values are not checked: NaN / inf in
    a bone's local pose give NaN / inf at that bone and the bones below it.
    ``root_position`` (..., 3) / ``root_rotation`` (..., 4): the model-to-world transform every
    root bone is placed in (default: identity); any float dtype, broadcast over the poses.
    ``out``: optional ``(world_positions, world_rotations)`` buffers of the inputs' shapes and
    ``dtype``.  ``dtype``: float32 (default) or float64 output (world positions far from the
    origin keep sub-millimetre precision only in float64).  Returns ``(world_positions,
    world_rotations)``, computed in float64 (one njit pass over the poses, each bone after
    its parent).
    """
    dtype = np.dtype(dtype)
    if dtype not in (np.float32, np.float64):
        raise TypeError(f"dtype: expected np.float32 or np.float64, got {dtype}")
    if not (isinstance(local_positions, np.ndarray) and local_positions.ndim >= 2):
        V.array("local_positions", local_positions, (None, 3))   # raises, naming the fix
    lead = local_positions.shape[:-2]
    V.array("local_positions", local_positions, lead + (None, 3))
    n = local_positions.shape[-2]
    V.array("local_rotations", local_rotations, lead + (n, 4))
    parents = _check_parents(parents, n)
    m = int(np.prod(lead)) if lead else 1
    lp = local_positions.reshape(m, n, 3).astype(np.float64)
    lr = local_rotations.reshape(m, n, 4).astype(np.float64)
    rp = np.zeros((m, 1, 3)) if root_position is None else _root(
        "root_position", root_position, lead, 3).reshape(m, 1, 3)
    rr = np.tile([0.0, 0.0, 0.0, 1.0], (m, 1, 1)) if root_rotation is None else _normalised(
        _root("root_rotation", root_rotation, lead, 4).reshape(m, 1, 4))
    wp = np.empty((m, n, 3))
    wr = np.empty((m, n, 4))
    # one njit pass, bit for bit the per-level numpy form (_fk; tests compare them)
    _SK.fk_poses(parents, lp, _normalised(lr), np.ascontiguousarray(rp.reshape(m, 3)),
                 np.ascontiguousarray(rr.reshape(m, 4)), wp, wr)
    if out is None:
        return (wp.astype(dtype, copy=False).reshape(lead + (n, 3)),
                wr.astype(dtype, copy=False).reshape(lead + (n, 4)))
    if not (isinstance(out, tuple) and len(out) == 2):
        raise TypeError("out: expected a tuple (world_positions, world_rotations) of arrays")
    V.array("out[0]", out[0], lead + (n, 3), dtype, writable=True)
    V.array("out[1]", out[1], lead + (n, 4), dtype, writable=True)
    V.no_alias([("out[0]", out[0]), ("out[1]", out[1])],
               [("local_positions", local_positions), ("local_rotations", local_rotations)])
    out[0][...] = wp.reshape(lead + (n, 3))
    out[1][...] = wr.reshape(lead + (n, 4))
    return out


def _root(name, x, lead, k):
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected numbers of shape (..., {k})") from None
    try:
        a = np.broadcast_to(a, lead + (k,))
    except ValueError:
        raise ValueError(f"{name}: shape {a.shape} does not broadcast to {lead + (k,)}") from None
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or inf; pass finite values")
    return a


# ---------------------------------------------------------------- skeleton

def _names_list(names):
    """``names`` as a list, for an iterable of bone names (a bare str is one name, not a
    list of its characters: a TypeError)."""
    if isinstance(names, str):
        raise TypeError(f"names: expected a list of bone names, got the str {names!r}; wrap it "
                        "in a list")
    try:
        return list(names)
    except TypeError:
        raise TypeError(f"names: expected a list of bone names, got {type(names).__name__}") from None


def _readonly(a):
    a.setflags(write=False)
    return a


class Skeleton:
    """Bone hierarchy, rest pose and humanoid tags of one rig (shared by all its instances).

    ``names``: n unique str.  ``parents``: (n,) ints, ``parents[i] < i``, -1 for a root.
    ``local_positions``: (n, 3) rest-pose offsets from the parent (metres; root: in model
    space).  ``local_rotations``: (n, 4) rest local rotations (x, y, z, w, unit), default
    identity.  ``mapping``: a :class:`BoneMapping` or a dict (explicit), ``None`` (default)
    recognises the humanoid bones from ``names`` (:meth:`BoneMapping.from_names`); pass
    ``BoneMapping()`` for no tags.  Array-likes are converted to float32 once (set-up time) and
    stored read-only, so caches built from them stay valid.

    Read-only fields (lookups by type, depth levels and the rest-pose world transforms are
    derived from them once): ``names`` (tuple of str), ``parents`` (n,) int32, ``rest_positions``
    (n, 3) and ``rest_rotations`` (n, 4) float32, ``mapping``, ``bone_types`` (tuple of
    :class:`HumanoidBoneType` or None per bone), ``depth`` (n,) int64 (roots 0).  To change
    any of them, build a new Skeleton.
    """

    def __init__(self, names, parents, local_positions, local_rotations=None, mapping=None):
        names = tuple(_names_list(names))
        for nm in names:
            if not isinstance(nm, str):
                raise TypeError(f"names: expected str bone names, got {type(nm).__name__}")
        if len(set(names)) != len(names):
            dup = next(nm for nm in names if names.count(nm) > 1)
            raise ValueError(f"names: bone name {dup!r} is used twice; bone names must be unique")
        n = len(names)
        if n == 0:
            raise ValueError("names: a skeleton needs at least one bone")
        self._names = names
        self._parents = _readonly(_check_parents(parents, n).astype(np.int32))
        self._rest_positions = _readonly(_vectors("local_positions", local_positions, n, 3))
        if local_rotations is None:
            rot = np.tile(np.array([0, 0, 0, 1], np.float32), (n, 1))
        else:
            rot = _vectors("local_rotations", local_rotations, n, 4)
            norm = np.linalg.norm(rot.astype(np.float64), axis=1)
            if (np.abs(norm - 1.0) > 1e-3).any():
                i = int(np.flatnonzero(np.abs(norm - 1.0) > 1e-3)[0])
                raise ValueError(f"local_rotations: row {i} has length {norm[i]:.6g}; pass unit "
                                 "quaternions (x, y, z, w)")
        self._rest_rotations = _readonly(rot)
        if mapping is None:
            mapping = BoneMapping.from_hierarchy(names, parents)
        elif isinstance(mapping, Mapping):
            mapping = BoneMapping(mapping)
        elif not isinstance(mapping, BoneMapping):
            raise TypeError(f"mapping: expected a BoneMapping, a dict or None, got {type(mapping).__name__}")
        unknown = [nm for nm in mapping if nm not in set(names)]
        if unknown:
            raise ValueError(f"mapping: names {unknown} are not bones of this skeleton")
        self._mapping = mapping
        self._bone_types = tuple(mapping.type_of(nm) for nm in names)
        self._by_type = {t: i for i, t in enumerate(self._bone_types) if t is not None}
        self._index = {nm: i for i, nm in enumerate(names)}
        self._depth = _readonly(_depths(self._parents))
        self._levels = _levels(self._depth)
        self._rest_world = None
        self._cache = {}          # per-skeleton derived data (e.g. the ECS layer's chains)

    names = property(lambda self: self._names, doc="Bone names, a tuple of str (n).")
    parents = property(lambda self: self._parents,
                       doc="(n,) int32 parent indices, -1 for a root (read-only array).")
    rest_positions = property(lambda self: self._rest_positions,
                              doc="(n, 3) float32 rest local positions (read-only array).")
    rest_rotations = property(lambda self: self._rest_rotations,
                              doc="(n, 4) float32 rest local rotations, x, y, z, w (read-only).")
    mapping = property(lambda self: self._mapping, doc="The :class:`BoneMapping` of the rig.")
    bone_types = property(lambda self: self._bone_types,
                          doc="Per bone its :class:`HumanoidBoneType` or None (a tuple).")
    depth = property(lambda self: self._depth, doc="(n,) int64 depth of each bone, roots 0.")

    def __len__(self):
        return len(self._names)

    @property
    def n_bones(self) -> int:
        """Number of bones (``len(skeleton)``)."""
        return len(self._names)

    def __repr__(self):
        return f"Skeleton({len(self.names)} bones, {len(self._by_type)} humanoid)"

    def index(self, name: str) -> int:
        """Index of the bone called ``name`` (ValueError naming close matches otherwise)."""
        try:
            return self._index[name]
        except (KeyError, TypeError):
            close = difflib.get_close_matches(str(name), self._names, n=3)
            hint = (f"did you mean {' or '.join(repr(c) for c in close)}?" if close
                    else f"bones are {list(self._names)}")
            raise ValueError(f"name: no bone called {name!r}; {hint}") from None

    def bone_by_type(self, type) -> int | None:
        """Index of the bone tagged ``type`` (member or string), or ``None``."""
        return self._by_type.get(HumanoidBoneType.parse(type))

    def chain(self, bone: int, length: int) -> tuple[int, ...]:
        """``length`` bones ending at ``bone``, root-most first (``(thigh, shin, foot)`` for a
        foot and 3).  ValueError when ``bone`` has fewer than ``length - 1`` ancestors."""
        bone = V.integer("bone", bone, minimum=0)
        length = V.integer("length", length, minimum=1)
        if bone >= len(self):
            raise ValueError(f"bone: {bone} is out of range; the skeleton has {len(self)} bones")
        out = [bone]
        while len(out) < length:
            p = int(self.parents[out[-1]])
            if p < 0:
                raise ValueError(f"bone {self.names[bone]!r} has {len(out) - 1} ancestors; "
                                 f"a chain of {length} bones needs {length - 1}")
            out.append(p)
        return tuple(reversed(out))

    def forward_kinematics(self, local_positions=None, local_rotations=None, root_position=None,
                           root_rotation=None, out=None, dtype=np.float32):
        """:func:`forward_kinematics` with this skeleton's parents; omitted local arrays are the
        rest pose.  Shapes (n, ·) or (m, n, ·) float32; returns world transforms of ``dtype``."""
        lp = self.rest_positions if local_positions is None else local_positions
        lr = self.rest_rotations if local_rotations is None else local_rotations
        if isinstance(lp, np.ndarray) and isinstance(lr, np.ndarray) and lp.ndim != lr.ndim:
            lead = lp.shape[:-2] if lp.ndim > lr.ndim else lr.shape[:-2]
            lp = np.ascontiguousarray(np.broadcast_to(lp, lead + lp.shape[-2:]))
            lr = np.ascontiguousarray(np.broadcast_to(lr, lead + lr.shape[-2:]))
        return forward_kinematics(self.parents, lp, lr, root_position, root_rotation, out=out,
                                  dtype=dtype)

    def rest_world(self):
        """Rest-pose world (model-space) transforms ``((n, 3), (n, 4))`` float32, cached."""
        if self._rest_world is None:
            wp, wr = self.forward_kinematics()
            self._rest_world = (_readonly(wp), _readonly(wr))
        return self._rest_world

    def rest_local_axes(self, world_axis=(0.0, 1.0, 0.0)):
        """(n, 3) float32: per bone, the bone-local unit direction that points along
        ``world_axis`` in the rest pose (the default 1BSA axis: a flat foot stays flat)."""
        try:
            ax = np.array(world_axis, np.float64)
        except (TypeError, ValueError):
            raise TypeError(f"world_axis: expected 3 numbers, got {world_axis!r}") from None
        key = ("rest_axes", ax.shape) + tuple(ax.reshape(-1).tolist())
        if key not in self._cache:
            ln = float(np.linalg.norm(ax)) if ax.shape == (3,) else 0.0
            if not (ln > 0.0 and math.isfinite(ln)):
                raise ValueError(f"world_axis: expected a finite non-zero 3-vector, got "
                                 f"{ax.tolist()}")
            ax = ax / ln
            _, wr = self.rest_world()
            loc = q_rotate(q_conj(wr.astype(np.float64)), np.broadcast_to(ax, (len(self), 3)))
            loc /= np.linalg.norm(loc, axis=1, keepdims=True)
            self._cache[key] = _readonly(loc.astype(np.float32))
        return self._cache[key]


def _vectors(name, a, n, k):
    try:
        arr = np.array(a, dtype=np.float32)      # a copy: the skeleton owns its rest pose
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected numbers of shape ({n}, {k})") from None
    if arr.shape != (n, k):
        raise ValueError(f"{name}: expected shape ({n}, {k}), one row per bone, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or inf; pass finite values")
    return np.ascontiguousarray(arr)


def find_skeleton_bone_by_type(skeleton: Skeleton, type) -> int | None:
    """Index of the bone of ``skeleton`` tagged ``type`` (a :class:`HumanoidBoneType` or its
    string), or ``None`` when the skeleton has no such bone.  An unknown type string is a
    ValueError (a typo must not read as "bone missing"); a non-Skeleton a TypeError."""
    if not isinstance(skeleton, Skeleton):
        raise TypeError(f"skeleton: expected a meep_ik.skeleton.Skeleton, got {_type_name(skeleton)}")
    return skeleton.bone_by_type(type)


def _type_name(x):
    return type(x).__name__


def humanoid_skeleton(hip_height=1.0):
    """A 21-bone humanoid with Mixamo names (``Hips``, ``LeftUpLeg``, ``LeftLeg``, ``LeftFoot``
    ...), standing in model space with the ground at y = 0, facing +Z, Y up.

    Legs: thigh 0.44 m, shin 0.44 m, knees 3 cm forward (a bend plane), ankles 6 cm above
    the ground (about) when ``hip_height`` is 1.0 (scaled with it); feet flat (their rest local up is
    +Y).  Every tag is recognised by :meth:`BoneMapping.from_names`.
    """
    s = float(V.real("hip_height", hip_height, minimum=1e-6, maximum=1e30))
    bones = [  # name, parent, offset (metres at hip_height 1)
        ("Hips", None, (0, 1.0, 0)),
        ("Spine", "Hips", (0, 0.10, 0)), ("Spine1", "Spine", (0, 0.15, 0)),
        ("Neck", "Spine1", (0, 0.25, 0)), ("Head", "Neck", (0, 0.10, 0)),
    ]
    for side, sx in (("Left", 1.0), ("Right", -1.0)):
        bones += [
            (f"{side}Shoulder", "Spine1", (0.05 * sx, 0.20, 0)),
            (f"{side}Arm", f"{side}Shoulder", (0.13 * sx, 0, 0)),
            (f"{side}ForeArm", f"{side}Arm", (0.28 * sx, 0, 0)),
            (f"{side}Hand", f"{side}ForeArm", (0.25 * sx, 0, 0)),
        ]
    for side, sx in (("Left", 1.0), ("Right", -1.0)):
        bones += [
            (f"{side}UpLeg", "Hips", (0.1 * sx, -0.06, 0)),
            (f"{side}Leg", f"{side}UpLeg", (0, -0.44 * 0.99768, 0.03)),
            (f"{side}Foot", f"{side}Leg", (0, -0.44 * 0.99768, -0.03)),
            (f"{side}ToeBase", f"{side}Foot", (0, -0.05, 0.12)),
        ]
    names = [b[0] for b in bones]
    parents = [-1 if b[1] is None else names.index(b[1]) for b in bones]
    offsets = np.array([b[2] for b in bones], np.float64) * s
    return Skeleton(names, parents, offsets.astype(np.float32))
