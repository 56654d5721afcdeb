"""meep_ik.bvh.read_bvh: hierarchy, channel orders, End Sites, errors, and the CMU clip."""
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as R

from meep_ik.bvh import BVH, euler_to_quaternions, read_bvh
from meep_ik.skeleton import HumanoidBoneType as T, forward_kinematics

CMU_BVH = "/usr/share/assimp/models/BVH/01_01.bvh"
AX = {"X": "Xrotation", "Y": "Yrotation", "Z": "Zrotation"}


def leg_text(order="ZYX", frames=None):
    """A four-joint leg; the root translates, every joint rotates in ``order``."""
    rot = " ".join(AX[a] for a in order)
    if frames is None:
        frames = np.random.default_rng(len(order) + ord(order[0])).uniform(-170, 170, (3, 15))
        frames[:, :3] = [[1.0, 9.0, -2.0], [1.5, 9.2, -1.0], [2.0, 8.8, 0.5]]
    rows = "\n".join(" ".join(f"{v:.6f}" for v in f) for f in frames)
    return f"""HIERARCHY
ROOT Hips
{{
  OFFSET 0.5 0.0 0.25
  CHANNELS 6 Xposition Yposition Zposition {rot}
  JOINT LeftUpLeg
  {{
    OFFSET 1.0 -0.5 0.0
    CHANNELS 3 {rot}
    JOINT LeftLeg
    {{
      OFFSET 0.0 -4.0 0.5
      CHANNELS 3 {rot}
      JOINT LeftFoot
      {{
        OFFSET 0.0 -4.0 -0.25
        CHANNELS 3 {rot}
        End Site
        {{
          OFFSET 0.0 -0.5 1.5
        }}
      }}
    }}
  }}
}}
MOTION
Frames: {len(frames)}
Frame Time: 0.033333
{rows}
""", frames


def scipy_fk(offsets, frames, order, scale):
    """Independent FK of the chain above: 4x4 matrices from scipy Euler angles, per frame."""
    out = []
    for f in frames:
        m = np.eye(4)
        pos = []
        for j in range(4):
            t = np.eye(4)
            t[:3, :3] = R.from_euler(order, f[3 + 3 * j:6 + 3 * j], degrees=True).as_matrix()
            t[:3, 3] = np.asarray(offsets[j]) * scale + (np.asarray(f[:3]) * scale if j == 0 else 0)
            m = m @ t
            pos.append(m[:3, 3].copy())
        out.append(pos)
    return np.array(out)


OFFSETS = [[0.5, 0.0, 0.25], [1.0, -0.5, 0.0], [0.0, -4.0, 0.5], [0.0, -4.0, -0.25]]


@pytest.mark.parametrize("order", ["ZYX", "XYZ", "YXZ"])
def test_inline_bvh_matches_scipy_forward_kinematics(order):
    text, frames = leg_text(order)
    scale = 0.1
    clip = read_bvh(text, scale=scale)
    assert isinstance(clip, BVH) and len(clip) == 3 and clip.n_frames == 3
    assert clip.names == ("Hips", "LeftUpLeg", "LeftLeg", "LeftFoot")
    assert clip.parents.tolist() == [-1, 0, 1, 2]
    assert clip.frame_time == pytest.approx(0.033333) and clip.fps == pytest.approx(30.0, rel=1e-4)
    assert clip.channels[0] == ("Xposition", "Yposition", "Zposition") + tuple(AX[a] for a in order)
    np.testing.assert_allclose(clip.skeleton.rest_positions, np.array(OFFSETS) * scale, rtol=1e-6)
    np.testing.assert_allclose(clip.skeleton.rest_rotations, np.tile([0, 0, 0, 1], (4, 1)))
    # End Site: no bone, its scaled offset kept on its joint
    assert list(clip.end_sites) == [3]
    np.testing.assert_allclose(clip.end_sites[3], [0.0, -0.05, 0.15], rtol=1e-6)
    assert clip.local_positions.shape == (3, 4, 3) and clip.local_positions.dtype == np.float32
    assert clip.local_rotations.shape == (3, 4, 4) and clip.local_rotations.dtype == np.float32
    np.testing.assert_allclose(clip.values, np.round(frames, 6), atol=1e-9)
    # root translation channels add to its offset
    np.testing.assert_allclose(clip.local_positions[:, 0],
                               (np.array(OFFSETS[0]) + np.round(frames[:, :3], 6)) * scale, atol=1e-6)
    # every rotation: scipy's intrinsic (upper-case) Euler in the file's order
    for j in range(4):
        ref = R.from_euler(order, np.round(frames[:, 3 + 3 * j:6 + 3 * j], 6), degrees=True)
        diff = (R.from_quat(clip.local_rotations[:, j].astype(np.float64)) * ref.inv()).magnitude()
        assert diff.max() < 1e-6, (order, j)
        # extrinsic (lower-case) is a different rotation for these angles
        other = R.from_euler(order.lower(), np.round(frames[:, 3 + 3 * j:6 + 3 * j], 6), degrees=True)
        assert ((R.from_quat(clip.local_rotations[:, j].astype(np.float64)) * other.inv())
                .magnitude() > 1e-2).all()
    wp, _ = clip.skeleton.forward_kinematics(clip.local_positions, clip.local_rotations)
    np.testing.assert_allclose(wp, scipy_fk(OFFSETS, np.round(frames, 6), order, scale), atol=2e-6)
    # pose(): writable, contiguous copies
    lp, lr = clip.pose(1)
    assert lp.flags.c_contiguous and lp.flags.writeable and not np.shares_memory(lp, clip.local_positions)
    np.testing.assert_array_equal(lr, clip.local_rotations[1])


def test_rotation_order_by_hand_and_channel_subsets():
    # "Zrotation Xrotation" 90, 90: R = Rz Rx, so local +Y -> Rz(Rx y) = Rz z = +Z
    text = """HIERARCHY
ROOT a
{
  OFFSET 0 0 0
  CHANNELS 2 Zrotation Xrotation
  JOINT b
  {
    OFFSET 0 1 0
    CHANNELS 1 Yrotation
    JOINT c
    {
      OFFSET 0 1 0
      CHANNELS 0
      End Site
      {
        OFFSET 0 1 0
      }
    }
  }
}
MOTION
Frames: 1
Frame Time: 0.01
90 90 30
"""
    clip = read_bvh(text)
    wp, wr = clip.skeleton.forward_kinematics(clip.local_positions[0], clip.local_rotations[0])
    np.testing.assert_allclose(wp[1], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(wp[2], [0, 0, 2], atol=1e-6)
    ry = R.from_euler("Y", 30, degrees=True).as_quat()
    assert abs(abs(np.dot(clip.local_rotations[0, 1], ry)) - 1) < 1e-6
    np.testing.assert_allclose(clip.local_rotations[0, 2], [0, 0, 0, 1])   # no channels
    assert clip.channels == (("Zrotation", "Xrotation"), ("Yrotation",), ())
    q = euler_to_quaternions("ZX", [90.0, 90.0])
    np.testing.assert_allclose(R.from_quat(q).apply([0, 1, 0]), [0, 0, 1], atol=1e-12)


def test_reads_paths_too(tmp_path):
    text, _ = leg_text()
    p = tmp_path / "leg.bvh"
    p.write_text(text)
    a, b, c = read_bvh(p), read_bvh(str(p)), read_bvh(text)
    np.testing.assert_array_equal(a.local_rotations, c.local_rotations)
    np.testing.assert_array_equal(b.local_positions, c.local_positions)
    with pytest.raises(FileNotFoundError):
        read_bvh(str(tmp_path / "missing.bvh"))
    with pytest.raises(TypeError, match="path_or_text"):
        read_bvh(3)
    with pytest.raises(ValueError, match="scale"):
        read_bvh(text, scale=0)


def _broken(old, new, count=1):
    text, _ = leg_text()
    assert old in text
    return text.replace(old, new, count)


@pytest.mark.parametrize("old, new, message", [
    ("HIERARCHY", "HIERARCHX", r"BVH line 1: expected 'HIERARCHY', got 'HIERARCHX'"),
    ("  OFFSET 1.0 -0.5 0.0", "  OFFSET 1.0 oops 0.0", r"BVH line 8: expected an OFFSET number of 'LeftUpLeg', got 'oops'"),
    ("CHANNELS 3 Zrotation", "CHANNELS 3 Wrotation", r"BVH line 9: unknown channel 'Wrotation' of 'LeftUpLeg'"),
    ("    JOINT LeftLeg", "    JOIN LeftLeg", r"BVH line 10: unexpected 'JOIN' in joint 'LeftUpLeg'"),
    ("JOINT LeftFoot", "JOINT LeftLeg", r"BVH line 14: joint name 'LeftLeg' is used twice"),
    ("    OFFSET 1.0 -0.5 0.0\n", "", r"BVH line 6: joint 'LeftUpLeg' has no OFFSET"),
    ("Frames: 3", "Frames: 4", r"'Frames: 4' but 3 frame lines of 15 values follow"),
    ("Frames: 3", "Frames: three", r"BVH line 27: expected the frame count after 'Frames:', got 'three'"),
    ("Frame Time: 0.033333", "Frame Time: -1", r"BVH line 28: frame time must be finite and >= 0"),
    ("MOTION", "MOTON", r"BVH line 26: unexpected 'MOTON' in joint 'Hips'|expected ROOT or MOTION"),
    # numbers float32 cannot hold (found by a review: a NaN offset failed later without a line,
    # an inf End Site offset and a 1e300 position value were kept as inf)
    ("  OFFSET 1.0 -0.5 0.0", "  OFFSET nan -0.5 0.0", r"BVH line 8: the OFFSET of 'LeftUpLeg', \[nan"),
    ("  OFFSET 1.0 -0.5 0.0", "  OFFSET 1e39 -0.5 0.0", r"BVH line 8: the OFFSET of 'LeftUpLeg'.*not finite in float32"),
    ("OFFSET 0.0 -0.5 1.5", "OFFSET 0.0 inf 1.5", r"BVH line 20: the OFFSET of the End Site of 'LeftFoot'"),
    ("1.000000 9.000000", "1.000000 1e300", r"BVH line 29: position value '1e300' \(times scale 1\) is not finite in float32"),
    # an empty CHANNELS line counts as the joint's one CHANNELS line
    ("    CHANNELS 3 Zrotation Yrotation Xrotation\n    JOINT LeftLeg",
     "    CHANNELS 0\n    CHANNELS 3 Zrotation Yrotation Xrotation\n    JOINT LeftLeg",
     r"BVH line 10: joint 'LeftUpLeg' has two CHANNELS lines"),
])
def test_malformed_files_name_the_line(old, new, message):
    with pytest.raises(ValueError, match=message):
        read_bvh(_broken(old, new))


def test_bad_scale_deep_nesting_and_euler_axes_are_clear_errors():
    text, _ = leg_text()
    for bad in ("abc", None):
        with pytest.raises(TypeError, match="scale: expected a number"):
            read_bvh(text, scale=bad)
    with pytest.raises(ValueError, match=r"BVH line 8: the OFFSET of 'LeftUpLeg'.*times scale 1e\+37"):
        read_bvh(_broken("  OFFSET 1.0 -0.5 0.0", "  OFFSET 100 -0.5 0.0"), scale=1e37)
    deep = "HIERARCHY\nROOT J0\n{\nOFFSET 0 0 0\n" + "".join(
        f"JOINT J{i}\n{{\nOFFSET 0 1 0\n" for i in range(1, 1500)) + "}\n" * 1500 + \
        "MOTION\nFrames: 0\nFrame Time: 0.1\n"
    with pytest.raises(ValueError, match=r"BVH line 2: joints nested too deeply"):
        read_bvh(deep)
    with pytest.raises(ValueError, match=r"axes: 'XW' has \['W'\]"):
        euler_to_quaternions("XW", [1.0, 2.0])
    with pytest.raises(TypeError, match="axes: expected a str"):
        euler_to_quaternions(None, [1.0])


def test_malformed_structure_and_frames():
    text, _ = leg_text()
    with pytest.raises(ValueError, match=r"BVH line \d+: file ends where '}' closing joint 'Hips' was expected"):
        read_bvh(text.split("MOTION")[0].rstrip().rsplit("}", 1)[0])
    lines = text.splitlines()
    short = "\n".join(lines[:28] + [" ".join(lines[28].split()[:-1])] + lines[29:])
    with pytest.raises(ValueError, match=r"BVH line 29: frame 0 has 14 values, expected 15"):
        read_bvh(short)
    bad = "\n".join(lines[:29] + [lines[29].replace(lines[29].split()[4], "x1")] + lines[30:])
    with pytest.raises(ValueError, match=r"BVH line 30: frame value 'x1' is not a number"):
        read_bvh(bad)
    nan = "\n".join(lines[:30] + [lines[30].replace(lines[30].split()[2], "nan")] + lines[31:])
    with pytest.raises(ValueError, match=r"BVH line 31: frame value 'nan' is not finite"):
        read_bvh(nan)
    extra = read_bvh(_broken("Frames: 3", "Frames: 2"))    # a frame line more than counted
    assert extra.n_frames == 2
    np.testing.assert_array_equal(extra.local_rotations, read_bvh(text).local_rotations[:2])
    with pytest.raises(ValueError, match=r"MOTION before any ROOT joint"):
        read_bvh("HIERARCHY\nMOTION\nFrames: 0\nFrame Time: 0.1\n")
    with pytest.raises(ValueError, match=r"ROOT without a joint name"):
        read_bvh("HIERARCHY\nROOT\n{\nOFFSET 0 0 0\n}\nMOTION\nFrames: 0\nFrame Time: 0.1\n")
    with pytest.raises(ValueError, match=r"lists a channel twice"):
        read_bvh(_broken("CHANNELS 3 Zrotation Yrotation Xrotation",
                         "CHANNELS 3 Zrotation Zrotation Xrotation"))


# ------------------------------------------------------------------ CMU motion capture

@pytest.mark.skipif(not os.path.exists(CMU_BVH), reason="assimp-testmodels not installed")
def test_cmu_clip():
    scale = 0.0564
    clip = read_bvh(CMU_BVH, scale=scale)
    sk = clip.skeleton
    assert len(sk) == 31 and clip.n_frames == 2752
    assert clip.frame_time == pytest.approx(1 / 120, abs=1e-6)
    assert clip.channels[0] == ("Xposition", "Yposition", "Zposition",
                                "Zrotation", "Yrotation", "Xrotation")
    assert all(c == ("Zrotation", "Yrotation", "Xrotation") for c in clip.channels[1:])
    assert clip.values.shape == (2752, 6 + 3 * 30) and len(clip.end_sites) == 7
    for side, s in (("left", "Left"), ("right", "Right")):
        foot = sk.bone_by_type(f"foot-{side}")
        chain = [sk.names[i] for i in sk.chain(foot, 5)] + [sk.names[sk.bone_by_type(f"toe-{side}")]]
        assert chain == ["Hips", f"{s[0]}HipJoint", f"{s}UpLeg", f"{s}Leg", f"{s}Foot", f"{s}ToeBase"]
        assert [sk.bone_types[i] for i in sk.chain(foot, 3)] == \
            [T(f"thigh-{side}"), T(f"shin-{side}"), T(f"foot-{side}")]
    # FK of some frames vs scipy matrices built from the raw channel values
    for k in (0, 700, 1500, 2751):
        v = clip.values[k]
        mats = [None] * len(sk)
        for j in range(len(sk)):
            m = np.eye(4)
            cols = slice(3, 6) if j == 0 else slice(3 + 3 * j, 6 + 3 * j)
            m[:3, :3] = R.from_euler("ZYX", v[cols], degrees=True).as_matrix()
            m[:3, 3] = sk.rest_positions[j].astype(np.float64) + (v[:3] * scale if j == 0 else 0)
            p = sk.parents[j]
            mats[j] = m if p < 0 else mats[p] @ m
        wp, _ = forward_kinematics(sk.parents, clip.local_positions[k], clip.local_rotations[k])
        np.testing.assert_allclose(wp, np.array([m[:3, 3] for m in mats]), atol=2e-5)
    # real motion in metres: hips about a metre up, the root travels metres
    assert 0.8 < clip.local_positions[:, 0, 1].mean() < 1.2
    assert np.ptp(clip.local_positions[:, 0, [0, 2]], axis=0).max() > 3.0


# ------------------------------------------------------------------ review
_BVH_REVIEW = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT LeftUpLeg
  {
    OFFSET 0.1 -0.05 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -0.4 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
0 1 0 10 20 30 1 2 3
0 1.1 0 11 21 31 4 5 6
"""


def test_read_bvh_relative_path_whose_name_starts_with_hierarchy(tmp_path, monkeypatch):
    """read_bvh('hierarchy_walk.bvh') (an existing file, relative path) must read the file.
    It was taken for BVH text (found by a review)."""
    (tmp_path / "hierarchy_walk.bvh").write_text(_BVH_REVIEW)
    monkeypatch.chdir(tmp_path)
    clip = read_bvh("hierarchy_walk.bvh")
    assert clip.n_frames == 2


def test_read_bvh_refuses_frame_lines_with_wrong_counts_even_when_the_total_matches():
    """Frame 0 misses one value and frame 1 has one extra (9 channels: 8 + 10 values).  The
    reader's contract: 'frames are one line each', wrong channel counts raise ValueError naming
    the line.  They were checked only when the total was off, and the values went silently
    into the wrong channels (found by a review)."""
    bad = _BVH_REVIEW.replace("0 1 0 10 20 30 1 2 3\n0 1.1 0 11 21 31 4 5 6\n",
                           "0 1 0 10 20 30 1 2\n0 1.1 0 11 21 31 4 5 6 7\n")
    with pytest.raises(ValueError, match="line 19"):
        read_bvh(bad)


def test_read_bvh_byte_order_mark_glued_colons_and_a_second_end_site(tmp_path):
    """A UTF-8 byte-order mark (file or text) is skipped; ``Frames:2`` / ``Time:0.03`` without
    the space read as with it; a joint with two End Sites is refused, naming the line (the
    second silently replaced the first).  (Found by a review.)"""
    want = read_bvh(_BVH_REVIEW)
    f = tmp_path / "bom.bvh"
    f.write_bytes(b"\xef\xbb\xbf" + _BVH_REVIEW.encode())
    for got in (read_bvh(str(f)), read_bvh("\ufeff" + _BVH_REVIEW),
                read_bvh(_BVH_REVIEW.replace("Frames: 2", "Frames:2")
                         .replace("Frame Time: 0.0333333", "Frame Time:0.0333333"))):
        assert got.n_frames == want.n_frames
        np.testing.assert_array_equal(got.local_rotations, want.local_rotations)
    two = _BVH_REVIEW.replace("      OFFSET 0 -0.4 0\n    }\n", "      OFFSET 0 -0.4 0\n    }\n"
                              "    End Site\n    {\n      OFFSET 0 -0.5 0\n    }\n", 1)
    assert two != _BVH_REVIEW
    with pytest.raises(ValueError, match="line 14: joint .LeftUpLeg. has a second End Site"):
        read_bvh(two)



# ------------------------------------------------------------------ writing

def _angle(q, r):
    q, r = np.asarray(q, np.float64), np.asarray(r, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    r = r / np.linalg.norm(r, axis=-1, keepdims=True)
    return 2 * np.arccos(np.clip(np.abs(np.sum(q * r, axis=-1)), 0.0, 1.0))


@pytest.mark.skipif(not os.path.exists(CMU_BVH), reason="assimp-testmodels not installed")
def test_write_round_trip_keeps_the_layout_and_the_motion(tmp_path):
    clip = read_bvh(CMU_BVH, scale=0.0564)
    out = tmp_path / "rt.bvh"
    clip.write(out)
    back = read_bvh(out, scale=0.0564)
    assert back.names == clip.names and (back.parents == clip.parents).all()
    assert back.channels == clip.channels and back.frame_time == pytest.approx(clip.frame_time)
    assert set(back.end_sites) == set(clip.end_sites)
    for j, e in clip.end_sites.items():
        np.testing.assert_allclose(back.end_sites[j], e, atol=1e-6)
    np.testing.assert_allclose(back.skeleton.rest_positions, clip.skeleton.rest_positions,
                               atol=1e-6)
    np.testing.assert_allclose(back.local_positions, clip.local_positions, atol=1e-5)
    assert _angle(back.local_rotations, clip.local_rotations).max() < 1e-5
    # the angles come back as continuous from frame to frame as the capture's (unwrapped,
    # no 360-degree jumps)
    assert (np.abs(np.diff(back.values, axis=0)).max()
            <= np.abs(np.diff(clip.values, axis=0)).max() + 1e-3)


@pytest.mark.parametrize("order", ["XYZ", "ZXY", "YZX", "XZY", "YXZ", "ZYX"])
def test_quaternions_to_euler_inverts_euler_to_quaternions(order):
    from meep_ik.bvh import euler_to_quaternions, quaternions_to_euler

    rng = np.random.default_rng(1)
    d = rng.uniform(-179, 179, (500, 3))
    d[:, 1] = rng.uniform(-89.5, 89.5, 500)
    np.testing.assert_allclose(quaternions_to_euler(order, euler_to_quaternions(order, d)), d,
                               atol=1e-9)
    d[:, 1] = 90.0                                        # gimbal lock: the same rotation
    q = euler_to_quaternions(order, d)
    assert _angle(euler_to_quaternions(order, quaternions_to_euler(order, q)), q).max() < 1e-7


def test_write_ik_output_and_other_orders(tmp_path):
    from meep_ik.bvh import write_bvh

    text = """HIERARCHY
ROOT Hips
{
  OFFSET 0 10 0
  CHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation
  JOINT Leg
  {
    OFFSET 1 -5 0
    CHANNELS 3 Yrotation Xrotation Zrotation
    End Site
    {
      OFFSET 0 -4 0
    }
  }
}
ROOT Prop
{
  OFFSET 3 0 0
  CHANNELS 3 Zrotation Xrotation Yrotation
  End Site
  {
    OFFSET 0 1 0
  }
}
MOTION
Frames: 3
Frame Time: 0.04
0 0 0 10 20 30 5 -5 15 1 2 3
1 -0.5 0 11 21 31 6 -6 16 4 5 6
2 -1 0 12 22 32 7 -7 17 7 8 9
"""
    clip = read_bvh(text, scale=0.5)
    lp, lr = clip.local_positions.copy(), clip.local_rotations.copy()
    lp[:, 0, 1] -= 0.25                                   # the hips lowered (as IK does)
    lr[:, 1] = lr[:, 1, [1, 2, 3, 0]] * [1, 1, 1, 1]      # another rotation
    lr[:, 1] /= np.linalg.norm(lr[:, 1], axis=-1, keepdims=True)
    out = tmp_path / "ik.bvh"
    clip.write(out, lp, lr)
    back = read_bvh(out, scale=0.5)
    assert back.channels == clip.channels and back.names == ("Hips", "Leg", "Prop")
    np.testing.assert_allclose(back.local_positions, lp, atol=1e-6)
    assert _angle(back.local_rotations, lr).max() < 1e-6
    np.testing.assert_allclose(back.end_sites[1], clip.end_sites[1])
    # errors name the joint and what cannot be written
    with pytest.raises(ValueError, match="'Leg', frame 0: moved off its OFFSET"):
        bad = lp.copy()
        bad[:, 1, 0] += 1.0
        clip.write(tmp_path / "x.bvh", bad, lr)
    with pytest.raises(ValueError, match="all three axes"):
        write_bvh(tmp_path / "x.bvh", clip.skeleton, lp, lr, 0.04,
                  channels=[clip.channels[0], ("Xrotation", "Yrotation"), clip.channels[2]])
    with pytest.raises(ValueError, match="no rotation channels"):
        write_bvh(tmp_path / "x.bvh", clip.skeleton, lp, lr, 0.04,
                  channels=[clip.channels[0], (), clip.channels[2]])
    with pytest.raises(ValueError, match=r"\(F, 3, 3\)"):
        write_bvh(tmp_path / "x.bvh", clip.skeleton, lp[:, :2], lr, 0.04)
    # default channels for a skeleton of another source
    write_bvh(tmp_path / "d.bvh", clip.skeleton, lp, lr, 0.04)
    d = read_bvh(tmp_path / "d.bvh")
    assert d.channels[1] == ("Zrotation", "Yrotation", "Xrotation")
    assert _angle(d.local_rotations, lr).max() < 1e-6
