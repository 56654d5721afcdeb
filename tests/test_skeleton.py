"""Skeletons: humanoid types, bone-name mapping of real rigs, forward kinematics."""
import os
import re

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation as R

from meep_ik.bvh import read_bvh
from meep_ik.skeleton import (
    BoneMapping,
    HumanoidBoneType,
    Skeleton,
    find_skeleton_bone_by_type,
    forward_kinematics,
    humanoid_skeleton,
)

F = np.float32
BVH_DIR = "/usr/share/assimp/models/BVH"
CMU_BVH = os.path.join(BVH_DIR, "01_01.bvh")
X_RIG = "/usr/share/assimp/models/X/BCN_Epileptic.X"
CMU_UNIT = 0.0564          # metres per BVH unit in the CMU clips


# ------------------------------------------------------------------ helpers

def fk_matrices(parents, lp, lr, root_pos=None, root_rot=None):
    """Independent forward kinematics: 4x4 homogeneous matrices from scipy, one bone at a time."""
    n = len(parents)
    base = np.eye(4)
    if root_rot is not None:
        base[:3, :3] = R.from_quat(np.asarray(root_rot, np.float64)).as_matrix()
    if root_pos is not None:
        base[:3, 3] = np.asarray(root_pos, np.float64)
    world = [None] * n
    for i in range(n):
        m = np.eye(4)
        m[:3, :3] = R.from_quat(np.asarray(lr[i], np.float64)).as_matrix()
        m[:3, 3] = np.asarray(lp[i], np.float64)
        world[i] = (base if parents[i] < 0 else world[parents[i]]) @ m
    pos = np.array([w[:3, 3] for w in world])
    mats = np.array([w[:3, :3] for w in world])
    return pos, mats


def random_tree(rng, n):
    parents = [-1] + [int(rng.integers(-1, i)) if rng.random() < 0.1 else int(rng.integers(0, i))
                      for i in range(1, n)]
    return np.array(parents, np.int32)


def unit_quats(rng, shape):
    q = rng.normal(size=shape + (4,))
    return (q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(F)


def assert_same_rotation(q, mats, atol=2e-6):
    np.testing.assert_allclose(R.from_quat(np.asarray(q, np.float64).reshape(-1, 4)).as_matrix(),
                               mats.reshape(-1, 3, 3), atol=atol)


# ------------------------------------------------------------------ HumanoidBoneType

def test_humanoid_bone_type_values_are_meeps_strings():
    assert [t.value for t in HumanoidBoneType] == [
        "hips", "spine", "chest", "neck", "head",
        "shoulder-left", "shoulder-right", "upper-arm-left", "upper-arm-right",
        "forearm-left", "forearm-right", "hand-left", "hand-right",
        "thigh-left", "thigh-right", "shin-left", "shin-right",
        "foot-left", "foot-right", "toe-left", "toe-right",
    ]
    assert HumanoidBoneType("foot-left") is HumanoidBoneType.FOOT_LEFT
    assert HumanoidBoneType.FOOT_LEFT == "foot-left" and str(HumanoidBoneType.HIPS) == "hips"
    with pytest.raises(ValueError, match="unknown humanoid bone type 'foot_left'.*'foot-left'"):
        HumanoidBoneType.parse("foot_left")
    with pytest.raises(TypeError, match="HumanoidBoneType or its string"):
        HumanoidBoneType.parse(3)


# ------------------------------------------------------------------ BoneMapping

T = HumanoidBoneType
LEGS_ARMS = ["thigh", "shin", "foot", "toe", "shoulder", "upper-arm", "forearm", "hand"]

# Each real naming scheme: rig bone name -> expected type (None: must stay unmapped).
SCHEMES = {
    "cmu_bvh": {   # CMU motion capture (assimp-testmodels 01_01.bvh), also Mixamo without prefix
        "Hips": "hips", "LHipJoint": None, "LeftUpLeg": "thigh-left", "LeftLeg": "shin-left",
        "LeftFoot": "foot-left", "LeftToeBase": "toe-left", "RHipJoint": None,
        "RightUpLeg": "thigh-right", "RightLeg": "shin-right", "RightFoot": "foot-right",
        "RightToeBase": "toe-right", "LowerBack": None, "Spine": "spine", "Spine1": "chest",
        "Neck": "neck", "Neck1": None, "Head": "head", "LeftShoulder": "shoulder-left",
        "LeftArm": "upper-arm-left", "LeftForeArm": "forearm-left", "LeftHand": "hand-left",
        "LeftFingerBase": None, "LeftHandIndex1": None, "LThumb": None,
        "RightShoulder": "shoulder-right", "RightArm": "upper-arm-right",
        "RightForeArm": "forearm-right", "RightHand": "hand-right", "RThumb": None,
    },
    "biovision_bvh": {   # joint-named BVH (assimp-testmodels Boxing_Toes.bvh)
        "Hips": "hips", "LeftHip": "thigh-left", "LeftKnee": "shin-left", "LeftAnkle": "foot-left",
        "LeftToes": "toe-left", "RightHip": "thigh-right", "RightKnee": "shin-right",
        "RightAnkle": "foot-right", "RightToes": "toe-right", "Ab": "spine", "Chest": "chest",
        "Neck": "neck", "Head": "head", "LeftCollar": "shoulder-left",
        "LeftShoulder": "upper-arm-left", "LeftElbow": "forearm-left", "LeftWrist": "hand-left",
        "RightCollar": "shoulder-right", "RightShoulder": "upper-arm-right",
        "RightElbow": "forearm-right", "RightWrist": "hand-right",
    },
    "unreal": {
        "root": None, "pelvis": "hips", "spine_01": "spine", "spine_02": "chest", "spine_03": None,
        "neck_01": "neck", "head": "head", "clavicle_l": "shoulder-left",
        "upperarm_l": "upper-arm-left", "lowerarm_l": "forearm-left", "hand_l": "hand-left",
        "index_01_l": None, "clavicle_r": "shoulder-right", "upperarm_r": "upper-arm-right",
        "lowerarm_r": "forearm-right", "hand_r": "hand-right", "thigh_l": "thigh-left",
        "calf_l": "shin-left", "foot_l": "foot-left", "ball_l": "toe-left",
        "thigh_r": "thigh-right", "calf_r": "shin-right", "foot_r": "foot-right", "ball_r": "toe-right",
    },
    "mixamo": {
        "mixamorig:Hips": "hips", "mixamorig:Spine": "spine", "mixamorig:Spine1": "chest",
        "mixamorig:Spine2": None, "mixamorig:Neck": "neck", "mixamorig:Head": "head",
        "mixamorig:HeadTop_End": None, "mixamorig:LeftShoulder": "shoulder-left",
        "mixamorig:LeftArm": "upper-arm-left", "mixamorig:LeftForeArm": "forearm-left",
        "mixamorig:LeftHand": "hand-left", "mixamorig:LeftHandThumb1": None,
        "mixamorig:RightShoulder": "shoulder-right", "mixamorig:RightArm": "upper-arm-right",
        "mixamorig:RightForeArm": "forearm-right", "mixamorig:RightHand": "hand-right",
        "mixamorig:LeftUpLeg": "thigh-left", "mixamorig:LeftLeg": "shin-left",
        "mixamorig:LeftFoot": "foot-left", "mixamorig:LeftToeBase": "toe-left",
        "mixamorig:LeftToe_End": None, "mixamorig:RightUpLeg": "thigh-right",
        "mixamorig:RightLeg": "shin-right", "mixamorig:RightFoot": "foot-right",
        "mixamorig:RightToeBase": "toe-right",
    },
    "x_file_b_prefix": {   # assimp-testmodels X/BCN_Epileptic.X
        "B_Root_Pelvis_L": None, "B_LowerPelvis": "hips", "B_Hip_Left": "thigh-left",
        "B_Knee_Left": "shin-left", "B_Ankle_Left": "foot-left", "B_Toe_Left": "toe-left",
        "B_Hip_Right": "thigh-right", "B_Knee_Right": "shin-right", "B_Ankle_Right": "foot-right",
        "B_Toe_Right": "toe-right", "B_Root_Pelvis_T": None, "B_Spine1": "spine",
        "B_Spine2": "chest", "B_Spine3": None, "B_Clavicle_Left": "shoulder-left",
        "B_UpperArm_Left": "upper-arm-left", "B_ForeArm_Left": "forearm-left",
        "B_Hand_Left": "hand-left", "B_Finger1_Left": None, "B_Thumb1_Left": None,
        "B_Clavicle_Right": "shoulder-right", "B_UpperArm_Right": "upper-arm-right",
        "B_ForeArm_Right": "forearm-right", "B_Hand_Right": "hand-right", "B_Neck": "neck",
        "B_Eye_Left": None, "B_Jaw": None, "Head": "head",
    },
    "3dsmax_biped": {
        "Bip01": None, "Bip01 Pelvis": "hips", "Bip01 Spine": "spine", "Bip01 Spine1": "chest",
        "Bip01 Neck": "neck", "Bip01 Head": "head", "Bip01 L Clavicle": "shoulder-left",
        "Bip01 L UpperArm": "upper-arm-left", "Bip01 L Forearm": "forearm-left",
        "Bip01 L Hand": "hand-left", "Bip01 L Finger0": None, "Bip01 L Thigh": "thigh-left",
        "Bip01 L Calf": "shin-left", "Bip01 L Foot": "foot-left", "Bip01 L Toe0": "toe-left",
        "Bip01 R Thigh": "thigh-right", "Bip01 R Calf": "shin-right", "Bip01 R Foot": "foot-right",
    },
    "blender_rigify": {
        "DEF-spine": "spine", "DEF-thigh.L": "thigh-left", "DEF-shin.L": "shin-left",
        "DEF-foot.L": "foot-left", "DEF-toe.L": "toe-left", "DEF-shoulder.L": "shoulder-left",
        "DEF-upper_arm.L": "upper-arm-left", "DEF-forearm.L": "forearm-left",
        "DEF-hand.L": "hand-left", "DEF-thigh.R": "thigh-right", "DEF-shin.R": "shin-right",
        "DEF-foot.R": "foot-right",
    },
    "daz": {
        "hip": "hips", "pelvis": None, "abdomen": "spine", "chest": "chest", "neck": "neck",
        "head": "head", "lCollar": "shoulder-left", "lShldr": "upper-arm-left",
        "lForeArm": "forearm-left", "lHand": "hand-left", "lThigh": "thigh-left",
        "lShin": "shin-left", "lFoot": "foot-left", "rThigh": "thigh-right", "rShin": "shin-right",
        "rFoot": "foot-right",
    },
}


@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_bone_mapping_recognises_real_naming_schemes(scheme):
    names = SCHEMES[scheme]
    m = BoneMapping.from_names(list(names))
    got = {n: (None if m.type_of(n) is None else m.type_of(n).value) for n in names}
    assert got == names
    assert len(m) == sum(v is not None for v in names.values())


def test_bone_mapping_shoulder_depends_on_a_collar_on_that_side():
    # Mixamo's LeftShoulder is the clavicle; Biovision's (beside LeftCollar) is the upper arm
    assert BoneMapping.from_names(["LeftShoulder", "LeftArm"]).type_of("LeftShoulder") is T.SHOULDER_LEFT
    m = BoneMapping.from_names(["LeftCollar", "LeftShoulder", "RightShoulder"])
    assert m.type_of("LeftShoulder") is T.UPPER_ARM_LEFT
    assert m.type_of("RightShoulder") is T.SHOULDER_RIGHT


def test_bone_mapping_first_name_in_rig_order_wins_a_type():
    m = BoneMapping.from_names(["LeftFoot", "foot_l", "LeftAnkle"])
    assert m.type_of("LeftFoot") is T.FOOT_LEFT
    assert m.type_of("foot_l") is None and m.type_of("LeftAnkle") is None


def test_bone_mapping_explicit_dict_and_overrides():
    m = BoneMapping({"Bein_L": "thigh-left", "Knie_L": T.SHIN_LEFT})
    assert m.type_of("Bein_L") is T.THIGH_LEFT and m["Knie_L"] is T.SHIN_LEFT
    assert m.as_dict() == {"Bein_L": "thigh-left", "Knie_L": "shin-left"}
    assert m.name_of("shin-left") == "Knie_L" and m.name_of(T.HEAD) is None
    assert BoneMapping(m.as_dict()) == m
    # overrides win over recognition, and the type they take is dropped from its old bone
    m2 = BoneMapping.from_names(["LeftFoot", "LeftToeBase", "Heel_L"], overrides={"Heel_L": "foot-left"})
    assert m2.type_of("Heel_L") is T.FOOT_LEFT and m2.type_of("LeftFoot") is None
    assert m2.type_of("LeftToeBase") is T.TOE_LEFT


def test_bone_mapping_errors():
    with pytest.raises(ValueError, match="'foot-left' is given to both 'a' and 'b'"):
        BoneMapping({"a": "foot-left", "b": "foot-left"})
    with pytest.raises(ValueError, match=r"mapping\['a'\]: unknown humanoid bone type 'leftfoot'"):
        BoneMapping({"a": "leftfoot"})
    with pytest.raises(TypeError, match="mapping: expected a dict"):
        BoneMapping(["LeftFoot"])
    with pytest.raises(TypeError, match="names: expected str"):
        BoneMapping.from_names(["Hips", 3])


_PARTS = {   # per scheme: part -> its word, and how a side is written into a name
    "mixamo": ({"thigh": "UpLeg", "shin": "Leg", "foot": "Foot", "toe": "ToeBase",
                "shoulder": "Shoulder", "upper-arm": "Arm", "forearm": "ForeArm", "hand": "Hand"},
               lambda side, w: ("Left" if side == "left" else "Right") + w),
    "namespaced": ({"thigh": "UpLeg", "shin": "Leg", "foot": "Foot", "toe": "ToeBase",
                    "shoulder": "Shoulder", "upper-arm": "Arm", "forearm": "ForeArm", "hand": "Hand"},
                   lambda side, w: "mixamorig1:" + ("Left" if side == "left" else "Right") + w),
    "unreal": ({"thigh": "thigh", "shin": "calf", "foot": "foot", "toe": "ball",
                "shoulder": "clavicle", "upper-arm": "upperarm", "forearm": "lowerarm", "hand": "hand"},
               lambda side, w: f"{w}_{side[0]}"),
    "blender": ({"thigh": "thigh", "shin": "shin", "foot": "foot", "toe": "toe",
                 "shoulder": "shoulder", "upper-arm": "upper_arm", "forearm": "forearm", "hand": "hand"},
                lambda side, w: f"{w}.{side[0].upper()}"),
    "b_prefix": ({"thigh": "Hip", "shin": "Knee", "foot": "Ankle", "toe": "Toe",
                  "shoulder": "Clavicle", "upper-arm": "UpperArm", "forearm": "ForeArm", "hand": "Hand"},
                 lambda side, w: f"B_{w}_{side.capitalize()}"),
    "biped": ({"thigh": "Thigh", "shin": "Calf", "foot": "Foot", "toe": "Toe0",
               "shoulder": "Clavicle", "upper-arm": "UpperArm", "forearm": "Forearm", "hand": "Hand"},
              lambda side, w: f"Bip01 {side[0].upper()} {w}"),
}


@settings(max_examples=60, deadline=None)
@given(scheme=st.sampled_from(sorted(_PARTS)),
       picks=st.lists(st.tuples(st.sampled_from(LEGS_ARMS), st.sampled_from(["left", "right"])),
                      min_size=1, max_size=16, unique=True),
       seed=st.integers(0, 2**16))
def test_bone_mapping_any_subset_in_any_order(scheme, picks, seed):
    """Whatever bones a rig of one scheme has, in whatever order, each maps to its type."""
    words, fmt = _PARTS[scheme]
    names = [fmt(side, words[part]) for part, side in picks]
    order = np.random.default_rng(seed).permutation(len(names))
    m = BoneMapping.from_names([names[i] for i in order])
    for (part, side), name in zip(picks, names):
        assert m.type_of(name) is T(f"{part}-{side}"), name


def _x_frame_names(path):
    return re.findall(r"^\s*Frame\s+([A-Za-z0-9_:]+)\s*\{", open(path).read(), flags=re.M)


@pytest.mark.skipif(not os.path.isdir(BVH_DIR), reason="assimp-testmodels not installed")
@pytest.mark.parametrize("fname", ["01_01.bvh", "01_03.bvh", "Boxing_Toes.bvh"])
def test_bone_mapping_on_installed_bvh_rigs(fname):
    path = os.path.join(BVH_DIR, fname)
    if not os.path.exists(path):
        pytest.skip(f"{path} not installed")
    clip = read_bvh(path, scale=CMU_UNIT)
    names = clip.names
    m = BoneMapping.from_names(names)
    sk = Skeleton(names, clip.parents, clip.skeleton.rest_positions, mapping=m)
    assert clip.skeleton.mapping == m
    for side in ("left", "right"):
        foot = find_skeleton_bone_by_type(sk, f"foot-{side}")
        shin, thigh = int(sk.parents[foot]), int(sk.parents[sk.parents[foot]])
        # the leg chain is the rig's own: foot <- shin <- thigh
        assert sk.bone_types[shin] is T(f"shin-{side}")
        assert sk.bone_types[thigh] is T(f"thigh-{side}")
        hand = find_skeleton_bone_by_type(sk, f"hand-{side}")
        assert sk.bone_types[sk.parents[hand]] is T(f"forearm-{side}")
        assert sk.bone_types[sk.parents[sk.parents[hand]]] is T(f"upper-arm-{side}")
    for t in ("hips", "spine", "chest", "neck", "head"):
        assert find_skeleton_bone_by_type(sk, t) is not None, t


@pytest.mark.skipif(not os.path.exists(X_RIG), reason="assimp-testmodels not installed")
def test_bone_mapping_on_installed_x_rig():
    names = [n for n in _x_frame_names(X_RIG) if n.startswith("B_") or n == "Head"]
    m = BoneMapping.from_names(names)
    for side in ("Left", "Right"):
        s = side.lower()
        assert m.type_of(f"B_Hip_{side}") is T(f"thigh-{s}")
        assert m.type_of(f"B_Knee_{side}") is T(f"shin-{s}")
        assert m.type_of(f"B_Ankle_{side}") is T(f"foot-{s}")
        assert m.type_of(f"B_Hand_{side}") is T(f"hand-{s}")


# ------------------------------------------------------------------ forward kinematics

@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 24), m=st.integers(1, 4), seed=st.integers(0, 2**32 - 1),
       with_root=st.booleans())
def test_forward_kinematics_matches_scipy_matrices(n, m, seed, with_root):
    rng = np.random.default_rng(seed)
    parents = random_tree(rng, n)
    lp = rng.uniform(-1, 1, (m, n, 3)).astype(F)
    lr = unit_quats(rng, (m, n))
    rp = rng.uniform(-50, 50, (m, 3)) if with_root else None
    rr = unit_quats(rng, (m,)) if with_root else None
    wp, wr = forward_kinematics(parents, lp, lr, rp, rr)
    assert wp.shape == (m, n, 3) and wr.shape == (m, n, 4) and wp.dtype == F and wr.dtype == F
    for k in range(m):
        pos, mats = fk_matrices(parents, lp[k], lr[k], None if rp is None else rp[k],
                                None if rr is None else rr[k])
        np.testing.assert_allclose(wp[k], pos, rtol=1e-6, atol=1e-5)
        assert_same_rotation(wr[k], mats)
    np.testing.assert_allclose(np.linalg.norm(wr, axis=-1), 1.0, atol=1e-6)
    wp64, wr64 = forward_kinematics(parents, lp, lr, rp, rr, dtype=np.float64)
    assert wp64.dtype == np.float64 and wr64.dtype == np.float64
    np.testing.assert_array_equal(wp64.astype(F), wp)
    for k in range(m):
        pos, _ = fk_matrices(parents, lp[k], lr[k], None if rp is None else rp[k],
                             None if rr is None else rr[k])
        np.testing.assert_allclose(wp64[k], pos, rtol=1e-12, atol=1e-10)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 40), seed=st.integers(0, 2**32 - 1), keep=st.floats(0.05, 1.0),
       far=st.booleans())
def test_depth_sorted_forward_kinematics_is_the_reference_bit_for_bit(n, seed, keep, far):
    """``_fk_sorted`` (the IK system's forward kinematics of just some bones and their
    ancestors, components as rows) gives the very bits of ``_fk``, for any tree, any subset,
    rotations not of unit length or zero, and roots placed anywhere."""
    from meep_ik.skeleton import _depths, _fk, _fk_sorted, _levels, _normalised

    rng = np.random.default_rng(seed)
    parents = random_tree(rng, n).astype(np.int64)
    lp = rng.uniform(-2, 2, (n, 3)).astype(F).astype(np.float64)
    lr = (unit_quats(rng, (n,)) * rng.uniform(0.5, 2.0, (n, 1))).astype(F).astype(np.float64)
    lr[rng.random(n) < 0.1] = 0.0
    levels = _levels(_depths(parents))
    roots = levels[0]
    # roots far away or near the origin (far away, a root's offset rounds off the last bits
    # of the rotated local offsets, which must match too)
    rp = rng.uniform(-1e4, 1e4, (len(roots), 3)) * (1.0 if far else 1e-4)
    rr = unit_quats(rng, (len(roots),)).astype(np.float64)
    wp, wr = _fk(parents, levels, lp[None], lr[None], rp[None], rr[None])
    # a subset closed under parents, sorted by depth
    need = rng.random(n) < keep
    for i in range(n - 1, -1, -1):
        if need[i] and parents[i] >= 0:
            need[parents[i]] = True
    depth = _depths(parents)
    rows = np.flatnonzero(need)
    rows = rows[np.argsort(depth[rows], kind="stable")]
    if rows.size == 0:
        return
    bounds = np.searchsorted(depth[rows], np.arange(depth[rows].max() + 2))
    pos = np.full(n, -1)
    pos[rows] = np.arange(rows.size)
    slot = {int(r): k for k, r in enumerate(roots)}
    sub_roots = [slot[int(r)] for r in rows[:bounds[1]]]
    gp, gr = _fk_sorted(pos[np.maximum(parents[rows], 0)], bounds, lp[rows],
                        _normalised(lr[rows]), rp[sub_roots], rr[sub_roots])
    np.testing.assert_array_equal(gp, wp[0][rows])
    np.testing.assert_array_equal(gr, wr[0][rows])



@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 40), m=st.integers(1, 4), seed=st.integers(0, 2**32 - 1),
       far=st.booleans())
def test_forward_kinematics_is_the_per_level_form_bit_for_bit(n, m, seed, far):
    """``forward_kinematics`` (one njit pass, bones in index order) gives the very bits of
    the per-level numpy form ``_fk``, for any tree, m poses, rotations not of unit length
    or zero, and root transforms per pose."""
    from meep_ik.skeleton import _depths, _fk, _levels, _normalised, forward_kinematics

    rng = np.random.default_rng(seed)
    parents = random_tree(rng, n).astype(np.int64)
    lp = rng.uniform(-2, 2, (m, n, 3)).astype(F)
    lr = (unit_quats(rng, (m, n)) * rng.uniform(0.5, 2.0, (m, n, 1))).astype(F)
    lr[rng.random((m, n)) < 0.1] = 0.0
    rp = rng.uniform(-1e4, 1e4, (m, 3)) * (1.0 if far else 1e-4)   # (see the test above)
    rr = unit_quats(rng, (m,)).astype(np.float64) * 1.5
    wp, wr = forward_kinematics(parents, lp, lr, rp, rr, dtype=np.float64)
    want_p, want_r = _fk(parents, _levels(_depths(parents)), lp.astype(np.float64),
                         lr.astype(np.float64), rp[:, None], _normalised(rr)[:, None])
    np.testing.assert_array_equal(wp, want_p)
    np.testing.assert_array_equal(wr, want_r)

def test_forward_kinematics_batch_equals_one_pose_at_a_time_and_out_buffers():
    rng = np.random.default_rng(1)
    sk = humanoid_skeleton()
    lp = np.broadcast_to(sk.rest_positions, (5, len(sk), 3)).copy()
    lr = unit_quats(rng, (5, len(sk)))
    wp, wr = sk.forward_kinematics(lp, lr)
    for k in range(5):
        p1, r1 = sk.forward_kinematics(lp[k], lr[k])
        np.testing.assert_array_equal(p1, wp[k])
        np.testing.assert_array_equal(r1, wr[k])
    out = (np.empty_like(lp), np.empty_like(lr))
    res = forward_kinematics(sk.parents, lp, lr, out=out)
    assert res[0] is out[0] and res[1] is out[1]
    np.testing.assert_array_equal(out[0], wp)
    # a shared rest pose broadcast over many rotations
    wp2, _ = sk.forward_kinematics(None, lr)
    np.testing.assert_array_equal(wp2, wp)


def test_forward_kinematics_rest_pose_of_humanoid():
    sk = humanoid_skeleton()
    wp, wr = sk.rest_world()
    foot = sk.bone_by_type("foot-left")
    assert abs(wp[foot, 1] - 0.062) < 2e-3 and wp[foot, 0] == pytest.approx(0.1)
    np.testing.assert_array_equal(wr, np.tile([0, 0, 0, 1], (len(sk), 1)))
    with pytest.raises(ValueError):
        wp[0, 0] = 1.0          # cached and read-only


def test_forward_kinematics_input_errors():
    parents = np.array([-1, 0, 1])
    lp = np.zeros((3, 3), F)
    lr = np.tile(np.array([0, 0, 0, 1], F), (3, 1))
    with pytest.raises(TypeError, match="local_positions: expected float32.*got float64.*ascontiguousarray"):
        forward_kinematics(parents, lp.astype(np.float64), lr)
    with pytest.raises(ValueError, match=r"local_rotations: expected shape \(3, 4\)"):
        forward_kinematics(parents, lp, lr[:2])
    with pytest.raises(ValueError, match="parents: bone 1 has parent 2; each parent must come before"):
        forward_kinematics(np.array([-1, 2, 0]), lp, lr)
    with pytest.raises(ValueError, match="parents: has 2 bones but the pose has 3"):
        forward_kinematics(np.array([-1, 0]), lp, lr)
    with pytest.raises(TypeError, match="parents: expected an int array"):
        forward_kinematics(np.array([-1.0, 0, 1]), lp, lr)
    with pytest.raises(ValueError, match="local_positions: expected a C-contiguous array"):
        forward_kinematics(parents, np.zeros((3, 6), F)[:, ::2], lr)
    with pytest.raises(TypeError, match="dtype: expected np.float32 or np.float64"):
        forward_kinematics(parents, lp, lr, dtype=np.int32)
    with pytest.raises(ValueError, match="root_position: contains NaN"):
        forward_kinematics(parents, lp, lr, root_position=[np.nan, 0, 0])
    with pytest.raises(ValueError, match=r"out\[0\]: the solver writes into this array but it is read-only"):
        ro = np.zeros((3, 3), F)
        ro.setflags(write=False)
        forward_kinematics(parents, lp, lr, out=(ro, np.zeros((3, 4), F)))


@pytest.mark.skipif(not os.path.exists(CMU_BVH), reason="assimp-testmodels not installed")
def test_forward_kinematics_on_cmu_motion_capture():
    """Batched FK of real motion (every 40th frame of CMU 01_01) vs scipy matrices per frame."""
    clip = read_bvh(CMU_BVH, scale=CMU_UNIT)
    names, parents = clip.names, clip.parents
    assert len(names) == 31 and clip.n_frames == 2752
    sk = Skeleton(names, parents, clip.skeleton.rest_positions)
    lp = np.ascontiguousarray(clip.local_positions[::40])
    lr = np.ascontiguousarray(clip.local_rotations[::40])
    wp, wr = sk.forward_kinematics(lp, lr)
    for k in range(0, len(lp), 7):
        pos, mats = fk_matrices(parents, lp[k], lr[k])
        np.testing.assert_allclose(wp[k], pos, atol=2e-5)
        assert_same_rotation(wr[k], mats)
    # real motion: the feet reach the floor and the root travels metres
    foot = sk.bone_by_type("foot-left")
    assert np.ptp(wp[:, 0, [0, 2]], axis=0).max() > 3.0
    assert np.ptp(wp[:, foot, 1]) > 0.05


# ------------------------------------------------------------------ Skeleton

def test_skeleton_lookups_chain_and_axes():
    sk = humanoid_skeleton()
    foot = find_skeleton_bone_by_type(sk, "foot-left")
    assert sk.names[foot] == "LeftFoot" and find_skeleton_bone_by_type(sk, T.FOOT_LEFT) == foot
    assert sk.chain(foot, 3) == (sk.index("LeftUpLeg"), sk.index("LeftLeg"), foot)
    assert sk.chain(foot, 1) == (foot,)
    with pytest.raises(ValueError, match="'Hips' has 0 ancestors; a chain of 2 bones needs 1"):
        sk.chain(0, 2)
    with pytest.raises(ValueError, match="no bone called 'LeftFot'"):
        sk.index("LeftFot")
    # rest-pose up, in each bone's frame, points world-up again after FK
    rng = np.random.default_rng(0)
    rot = unit_quats(rng, (len(sk),))
    tilted = Skeleton(sk.names, sk.parents, sk.rest_positions, rot)
    ax = tilted.rest_local_axes()
    _, wr = tilted.rest_world()
    up = R.from_quat(wr.astype(np.float64)).apply(ax.astype(np.float64))
    np.testing.assert_allclose(up, np.tile([0, 1, 0], (len(sk), 1)), atol=1e-6)


def test_find_skeleton_bone_by_type_absent_and_errors():
    sk = Skeleton(["root", "LeftUpLeg", "LeftLeg"], [-1, 0, 1], np.zeros((3, 3)))
    assert find_skeleton_bone_by_type(sk, "foot-left") is None      # absent: None, not an error
    assert find_skeleton_bone_by_type(sk, "shin-left") == 2
    with pytest.raises(ValueError, match="unknown humanoid bone type 'foot'"):
        find_skeleton_bone_by_type(sk, "foot")
    with pytest.raises(TypeError, match="skeleton: expected a meep_ik.skeleton.Skeleton"):
        find_skeleton_bone_by_type({"LeftFoot": 0}, "foot-left")
    untagged = Skeleton(["LeftFoot"], [-1], np.zeros((1, 3)), mapping=BoneMapping())
    assert find_skeleton_bone_by_type(untagged, "foot-left") is None


def test_skeleton_input_errors():
    z = np.zeros((2, 3))
    with pytest.raises(ValueError, match="bone name 'a' is used twice"):
        Skeleton(["a", "a"], [-1, 0], z)
    with pytest.raises(ValueError, match=r"local_positions: expected shape \(2, 3\)"):
        Skeleton(["a", "b"], [-1, 0], np.zeros((3, 3)))
    with pytest.raises(ValueError, match="local_positions: contains NaN"):
        Skeleton(["a", "b"], [-1, 0], [[0, 0, 0], [np.inf, 0, 0]])
    with pytest.raises(ValueError, match="local_rotations: row 1 has length 2"):
        Skeleton(["a", "b"], [-1, 0], z, [[0, 0, 0, 1], [0, 0, 0, 2]])
    with pytest.raises(ValueError, match="parents: bone 0 has parent 0"):
        Skeleton(["a", "b"], [0, 0], z)
    with pytest.raises(ValueError, match=r"mapping: names \['c'\] are not bones"):
        Skeleton(["a", "b"], [-1, 0], z, mapping={"c": "hips"})
    with pytest.raises(TypeError, match="mapping: expected a BoneMapping"):
        Skeleton(["a", "b"], [-1, 0], z, mapping=["hips"])
    sk = Skeleton(["a", "b"], [-1, 0], z)
    with pytest.raises(ValueError):
        sk.parents[1] = -1      # read-only: derived caches stay valid


def test_skeleton_fields_are_read_only():
    """Derived lookups (by type, levels, rest world) are built once: fields cannot be swapped."""
    sk = humanoid_skeleton()
    for field, value in (("names", ("a",) * len(sk)), ("parents", np.zeros(len(sk), np.int32)),
                         ("rest_positions", np.zeros((len(sk), 3), F)),
                         ("rest_rotations", np.zeros((len(sk), 4), F)),
                         ("mapping", BoneMapping()), ("bone_types", (None,) * len(sk)),
                         ("depth", np.zeros(len(sk), np.int64))):
        with pytest.raises(AttributeError):
            setattr(sk, field, value)
    assert sk.bone_by_type("foot-left") == sk.index("LeftFoot")
    with pytest.raises(ValueError, match=r"no bone called 'LeftFot'; did you mean 'LeftFoot'"):
        sk.index("LeftFot")


def test_rest_local_axes_refuses_a_zero_world_axis():
    """Skeleton.rest_local_axes((0, 0, 0)) (public) must raise ValueError naming world_axis;
    it gave an (n, 3) array of NaN (found by a review).  InverseKinematicsSystem guards its own ``up``; direct callers don't."""
    with pytest.raises(ValueError, match="world_axis"):
        humanoid_skeleton().rest_local_axes((0.0, 0.0, 0.0))


def test_chain_parents_and_rest_axes_arguments_are_checked_by_name():
    """Found by a review: chain(-1, 2) wrapped round to the last bone, a uint64 parent of
    2**64 - 1 wrapped to -1 (a root: unsigned parents, which cannot hold -1, are now a
    TypeError), rest_local_axes("abc") failed inside float()."""
    h = humanoid_skeleton()
    with pytest.raises(ValueError, match="bone: expected an int >= 0"):
        h.chain(-1, 2)
    with pytest.raises(ValueError, match="bone: 99 is out of range; the skeleton has 21 bones"):
        h.chain(99, 2)
    with pytest.raises(ValueError, match="length: expected an int >= 1"):
        h.chain(3, 0)
    parents = np.array([2 ** 64 - 1, 0, 1], np.uint64)
    lp = np.zeros((3, 3), np.float32)
    lr = np.tile(np.array([0, 0, 0, 1], np.float32), (3, 1))
    with pytest.raises(TypeError, match="parents: unsigned ints"):
        forward_kinematics(parents, lp, lr)
    with pytest.raises(TypeError, match="world_axis: expected 3 numbers"):
        h.rest_local_axes("abc")
    h.rest_local_axes((0.0, 1.0, 0.0))             # cached: a (1, 3) axis is still refused
    with pytest.raises(ValueError, match="world_axis"):
        h.rest_local_axes([[0.0, 1.0, 0.0]])


def test_names_overrides_and_hip_height_errors_name_the_argument():
    """Found by a review: from_names(None) / Skeleton("abc", ...) took no list (a str became
    one bone per character), an overrides error said "mapping", a hip height of 1e39 failed
    inside the rest pose."""
    names = list(humanoid_skeleton().names)
    with pytest.raises(TypeError, match="names: expected a list of bone names"):
        BoneMapping.from_names(None)
    with pytest.raises(TypeError, match="names: expected a list of bone names, got the str"):
        BoneMapping.from_names("Hips")
    with pytest.raises(TypeError, match="names: expected a list of bone names, got the str"):
        Skeleton("abc", [-1, 0, 1], np.zeros((3, 3), np.float32))
    with pytest.raises(ValueError, match=r"overrides\['Hips'\]"):
        BoneMapping.from_names(names, overrides={"Hips": "hed"})
    with pytest.raises(TypeError, match="overrides: expected a dict"):
        BoneMapping.from_names(names, overrides=[("Hips", "hips")])
    with pytest.raises(ValueError, match="hip_height"):
        humanoid_skeleton(hip_height=1e39)


# ------------------------------------------------------------------ mapping by structure

def _rig(spec):
    """(names, parents) from [(name, parent name or None), ...]."""
    names = [n for n, _ in spec]
    return names, [-1 if p is None else names.index(p) for _, p in spec]


def _legs(m):
    return {t: m.name_of(t) for t in ("hips", "thigh-left", "shin-left", "foot-left", "toe-left",
                                      "thigh-right", "shin-right", "foot-right", "toe-right")}


def _humanoid_spec(pelvis, legs, spine=()):
    spec = [(pelvis, None)]
    parent = pelvis
    for s in spine:
        spec.append((s, parent))
        parent = s
    for chain in legs:
        p = pelvis
        for b in chain:
            spec.append((b, p))
            p = b
    return spec


STRUCT_SCHEMES = {
    "vroid": (_humanoid_spec("J_Bip_C_Hips", [
        ["J_Bip_L_UpperLeg", "J_Bip_L_LowerLeg", "J_Bip_L_Foot", "J_Bip_L_ToeBase"],
        ["J_Bip_R_UpperLeg", "J_Bip_R_LowerLeg", "J_Bip_R_Foot", "J_Bip_R_ToeBase"]],
        ["J_Bip_C_Spine", "J_Bip_C_Chest"]), "J_Bip_C_Hips"),
    "german biped": (_humanoid_spec("Bip01 Becken", [
        ["Bip01 L Oberschenkel", "Bip01 L Unterschenkel", "Bip01 L Fuß", "Bip01 L Zeh0"],
        ["Bip01 R Oberschenkel", "Bip01 R Unterschenkel", "Bip01 R Fu_", "Bip01 R Zeh0"]],
        ["Bip01 Wirbelsäule"]), "Bip01 Becken"),
    "rigify": (_humanoid_spec("DEF-spine", [
        ["DEF-thigh.L", "DEF-shin.L", "DEF-foot.L", "DEF-toe.L"],
        ["DEF-thigh.R", "DEF-shin.R", "DEF-foot.R", "DEF-toe.R"]],
        ["DEF-spine.001", "DEF-spine.002"]), "DEF-spine"),
    "robot": (_humanoid_spec("root", [
        ["left_thigh", "left_shin", "left_foot", "left_toe"],
        ["right_thigh", "right_shin", "right_foot", "right_toe"]]), "root"),
    "hip before thigh": (_humanoid_spec("pelvis", [
        ["Hip.L", "Thigh.L", "Shin.L", "Foot.L", "Toe.L"],
        ["Hip.R", "Thigh.R", "Shin.R", "Foot.R", "Toe.R"]]), "pelvis"),
    "one-bone LeftLeg": (_humanoid_spec("Hips", [
        ["LeftLeg", "LeftShin", "LeftFoot", "LeftToe"],
        ["RightLeg", "RightShin", "RightFoot", "RightToe"]]), "Hips"),
    "upper/lower foot": (_humanoid_spec("Pelvis", [
        ["Thigh.L", "LowerLeg.L", "UpperFoot.L", "LowerFoot.L"],
        ["Thigh.R", "LowerLeg.R", "UpperFoot.R", "LowerFoot.R"]]), "Pelvis"),
}


@pytest.mark.parametrize("scheme", sorted(STRUCT_SCHEMES))
def test_legs_by_names_and_structure(scheme):
    from meep_ik.skeleton import BoneMapping

    spec, hips = STRUCT_SCHEMES[scheme]
    names, parents = _rig(spec)
    m = BoneMapping.from_hierarchy(names, parents)
    got = _legs(m)
    assert got["hips"] == hips
    # each leg: the foot, its parent the shin, that one's the thigh, the foot's child the toe
    for side in ("left", "right"):
        foot = got[f"foot-{side}"]
        assert foot is not None, (scheme, got)
        i = names.index(foot)
        assert got[f"shin-{side}"] == names[parents[i]]
        assert got[f"thigh-{side}"] == names[parents[parents[i]]]
        toe = got[f"toe-{side}"]
        assert toe is not None and parents[names.index(toe)] == i
    rep = m.report
    assert all(0 < v[2] <= 1 for k, v in rep.items() if k != "unmapped")
    sk = Skeleton(names, parents, np.tile([0.0, -0.2, 0.0], (len(names), 1)).astype(np.float32))
    assert sk.mapping == m                               # a Skeleton maps by structure too


def test_rigify_spine_after_the_pelvis_and_report():
    from meep_ik.skeleton import BoneMapping

    names, parents = _rig(STRUCT_SCHEMES["rigify"][0])
    m = BoneMapping.from_hierarchy(names, parents)
    assert m.name_of("spine") == "DEF-spine.001" and m.name_of("chest") == "DEF-spine.002"
    n, how, conf = m.report["hips"]
    assert n == "DEF-spine" and "structure" in how
    assert m.report["foot-left"][1].startswith("name")
    assert m.report["unmapped"] == ()


def test_shoulder_above_the_forearm_is_the_upper_arm():
    from meep_ik.skeleton import BoneMapping

    names, parents = _rig([("pelvis", None), ("torso", "pelvis"),
                           ("left_shoulder", "torso"), ("left_elbow", "left_shoulder"),
                           ("left_hand", "left_elbow")])
    m = BoneMapping.from_hierarchy(names, parents)
    assert m.name_of("upper-arm-left") == "left_shoulder"
    assert m.name_of("forearm-left") == "left_elbow"
    assert m.name_of("shoulder-left") is None


@pytest.mark.parametrize("spec", [
    # a quadruped
    [("root", None), ("spine", "root"), ("LeftFrontLeg", "spine"), ("LeftFrontPaw", "LeftFrontLeg"),
     ("RightFrontLeg", "spine"), ("LeftHindLeg", "root"), ("LeftHindPaw", "LeftHindLeg"),
     ("tail", "root")],
    # a robot arm (UR5-style links)
    [("base_link", None), ("shoulder_link", "base_link"), ("upper_arm_link", "shoulder_link"),
     ("forearm_link", "upper_arm_link"), ("wrist_1_link", "forearm_link"),
     ("wrist_2_link", "wrist_1_link"), ("tool0", "wrist_2_link")],
])
def test_non_humanoid_rigs_get_no_legs(spec):
    from meep_ik.skeleton import BoneMapping

    names, parents = _rig(spec)
    m = BoneMapping.from_hierarchy(names, parents)
    assert all(m.name_of(f"{p}-{s}") is None for p in ("thigh", "shin", "foot", "toe")
               for s in ("left", "right"))


def test_overrides_win_over_structure():
    from meep_ik.skeleton import BoneMapping

    names, parents = _rig(STRUCT_SCHEMES["hip before thigh"][0])
    m = BoneMapping.from_hierarchy(names, parents, overrides={"Hip.L": "thigh-left"})
    assert m.name_of("thigh-left") == "Hip.L" and m.report["thigh-left"][1] == "override"
