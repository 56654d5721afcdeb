"""glTF 2.0 in and out (``meep_ik.gltf``, on pygltflib): round trips of skeletons and clips,
a crowd with root motion and terrain, the real ``simple_skin.gltf`` of assimp-testmodels and
the CMU motion capture taken through glTF, interpolation, errors."""
import os
import sys

import numpy as np
import pytest

pygltflib = pytest.importorskip("pygltflib")

from meep_ik import Terrain  # noqa: E402
from meep_ik.demo import procedural_heights, walk_clip  # noqa: E402
from meep_ik.gltf import _sample, load_gltf, save_gltf  # noqa: E402
from meep_ik.skeleton import HumanoidBoneType as T, humanoid_skeleton  # noqa: E402

SIMPLE_SKIN = "/usr/share/assimp/models/glTF2/simple_skin/simple_skin.gltf"
CMU_BVH = "/usr/share/assimp/models/BVH/01_01.bvh"


def _angle(q, r):
    """The angle (radians) between unit quaternions, accurate near 0 (no arccos of ~1)."""
    q, r = np.asarray(q, np.float64), np.asarray(r, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    r = r / np.linalg.norm(r, axis=-1, keepdims=True)
    r = r * np.where(np.sum(q * r, -1, keepdims=True) < 0, -1.0, 1.0)
    return 4 * np.arctan2(np.linalg.norm(q - r, axis=-1), np.linalg.norm(q + r, axis=-1))


@pytest.mark.parametrize("ext", [".glb", ".gltf"])
def test_round_trip_skeleton_and_clip(tmp_path, ext):
    sk = humanoid_skeleton()
    lp, lr, _ = walk_clip(sk, 40)
    path = tmp_path / ("walk" + ext)
    save_gltf(path, sk, lp, lr, 60.0)
    a = load_gltf(path)
    assert a.skeleton.names == sk.names and (a.skeleton.parents == sk.parents).all()
    np.testing.assert_allclose(a.skeleton.rest_positions, sk.rest_positions, atol=1e-6)
    assert a.skeleton.bone_by_type("foot-left") == sk.bone_by_type("foot-left")
    (clip,) = a.clips
    assert clip.local_positions.shape == lp.shape and clip.fps == pytest.approx(60.0, rel=1e-5)
    np.testing.assert_allclose(clip.local_positions, lp, atol=1e-6)
    assert _angle(clip.local_rotations, lr).max() < 1e-6


def test_crowd_with_root_motion_and_terrain(tmp_path):
    sk = humanoid_skeleton()
    lp, lr, _ = walk_clip(sk, 12)
    F, m = len(lp), 3
    rng = np.random.default_rng(2)
    lps = np.repeat(lp[:, None], m, 1)
    lrs = np.repeat(lr[:, None], m, 1)
    lrs[:, 1, 5] = [0.0, 0.0, 0.38268343, 0.92387953]        # one character's own pose
    rp = rng.normal(size=(F, m, 3))
    yaw = rng.uniform(-np.pi, np.pi, (F, m))
    rr = np.stack([0 * yaw, np.sin(yaw / 2), 0 * yaw, np.cos(yaw / 2)], -1)
    ter = Terrain.from_heightfield(procedural_heights(30, 20), spacing=0.5)
    path = tmp_path / "crowd.glb"
    save_gltf(path, sk, lps, lrs, 30.0, root_positions=rp, root_rotations=rr, terrain=ter)
    g = pygltflib.GLTF2().load(str(path))
    assert len(g.skins) == m and len(g.meshes) == 1
    assert g.accessors[g.meshes[0].primitives[0].attributes.POSITION].count == 30 * 20
    assert g.accessors[g.meshes[0].primitives[0].indices].count == 3 * len(ter.faces)
    roots = [g.scenes[0].nodes[c] for c in range(m)]
    chans = {(ch.target.node, ch.target.path) for ch in g.animations[0].channels}
    assert all((r, "translation") in chans and (r, "rotation") in chans for r in roots)
    from meep_ik.quat import q_mul, q_rotate

    for c in range(m):
        a = load_gltf(path, skin=c)
        got = a.clips[0]
        np.testing.assert_allclose(got.local_positions[:, 1:], lps[:, c, 1:], atol=1e-6)
        assert _angle(got.local_rotations[:, 1:], lrs[:, c, 1:]).max() < 1e-6
        # the root joint hangs from its character node (its rest transform: frame 0's)
        want_r = q_mul(rr[0, c], lrs[:, c, 0])
        want_p = rp[0, c] + q_rotate(rr[0, c], lps[:, c, 0])
        assert _angle(got.local_rotations[:, 0], want_r).max() < 1e-6
        np.testing.assert_allclose(got.local_positions[:, 0], want_p, atol=1e-5)


@pytest.mark.skipif(not os.path.exists(SIMPLE_SKIN), reason="assimp-testmodels not installed")
def test_simple_skin_from_assimp_testmodels():
    a = load_gltf(SIMPLE_SKIN)
    assert len(a.skeleton) == 2 and a.skeleton.parents.tolist() == [-1, 0]
    np.testing.assert_allclose(a.skeleton.rest_positions, [[0, 1, 0], [0, 0, 0]], atol=1e-7)
    (clip,) = a.clips
    assert len(clip.times) == 12 and clip.times[-1] == pytest.approx(5.5)
    # the file's keys: the second joint swings about z, 90 degrees at t = 1 .. 1.5
    z = clip.local_rotations[:, 1]
    assert np.allclose(z[:, :2], 0.0)
    np.testing.assert_allclose(z[2], [0, 0, 0.70710677, 0.70710677], atol=1e-6)
    assert np.allclose(clip.local_rotations[:, 0], [0, 0, 0, 1])


@pytest.mark.skipif(not os.path.exists(CMU_BVH), reason="assimp-testmodels not installed")
def test_cmu_motion_through_gltf_keeps_its_humanoid_tags(tmp_path):
    from meep_ik.bvh import read_bvh

    clip = read_bvh(CMU_BVH, scale=0.0564)
    path = tmp_path / "cmu.glb"
    save_gltf(path, clip.skeleton, clip.local_positions[:240], clip.local_rotations[:240],
              clip.fps)
    a = load_gltf(path)
    for t in T:
        assert a.skeleton.bone_by_type(t) == clip.skeleton.bone_by_type(t)
    assert a.skeleton.bone_by_type("foot-left") is not None
    np.testing.assert_allclose(a.clips[0].local_positions, clip.local_positions[:240], atol=1e-6)
    assert _angle(a.clips[0].local_rotations, clip.local_rotations[:240]).max() < 1e-5


def test_interpolation_modes():
    times = np.array([0.0, 1.0, 3.0])
    vals = np.array([[0.0], [2.0], [6.0]])
    at = np.array([-1.0, 0.5, 1.0, 2.0, 4.0])
    np.testing.assert_allclose(_sample(times, vals, "LINEAR", at, False)[:, 0],
                               [0, 1, 2, 4, 6])
    np.testing.assert_allclose(_sample(times, vals, "STEP", at, False)[:, 0], [0, 0, 2, 2, 6])
    # a cubic spline with tangents 2 everywhere: the straight line 2 t between the keys
    cubic = np.concatenate([np.full((3, 1, 1), 2.0), vals[:, None], np.full((3, 1, 1), 2.0)],
                           axis=1).reshape(9, 1)
    np.testing.assert_allclose(_sample(times, cubic, "CUBICSPLINE", at[1:4], False)[:, 0],
                               [1, 2, 4])
    q0, q1 = np.array([[0, 0, 0, 1.0]]), np.array([[0, 0, np.sin(1.0), np.cos(1.0)]])
    mid = _sample(np.array([0.0, 1.0]), np.concatenate([q0, -q1]), "LINEAR",
                  np.array([0.5]), True)                # the shorter path, whatever the sign
    assert _angle(mid, [[0, 0, np.sin(0.5), np.cos(0.5)]]).max() < 1e-9


def test_errors(tmp_path, monkeypatch):
    sk = humanoid_skeleton()
    lp, lr, _ = walk_clip(sk, 4)
    with pytest.raises(FileNotFoundError):
        load_gltf(tmp_path / "missing.glb")
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"not a gltf file at all")
    with pytest.raises(ValueError, match="glTF"):
        load_gltf(bad)
    save_gltf(tmp_path / "ok.glb", sk, lp, lr, 60.0)
    with pytest.raises(ValueError, match="skin: 3"):
        load_gltf(tmp_path / "ok.glb", skin=3)
    with pytest.raises(ValueError, match=r"\(F, \[m,\] 21, 3\)"):
        save_gltf(tmp_path / "x.glb", sk, lp[:, :5], lr, 60.0)
    with pytest.raises(ValueError, match=".glb or .gltf"):
        save_gltf(tmp_path / "x.fbx", sk, lp, lr, 60.0)
    with pytest.raises(ValueError, match="fps"):
        save_gltf(tmp_path / "x.glb", sk, lp, lr, 0.0)
    with pytest.raises(ValueError, match="root_positions"):
        save_gltf(tmp_path / "x.glb", sk, lp, lr, 60.0, root_positions=np.zeros((2, 3)))
    with pytest.raises(TypeError, match="Skeleton"):
        save_gltf(tmp_path / "x.glb", "rig", lp, lr, 60.0)
    monkeypatch.setitem(sys.modules, "pygltflib", None)
    with pytest.raises(ImportError, match=r"meep_ik\[gltf\]"):
        load_gltf(tmp_path / "ok.glb")


ASSIMP_MODELS = "/usr/share/assimp/models"
CONVERTED = [("BVH/01_01.bvh", True), ("BVH/Boxing_Toes.bvh", True),
             ("X/BCN_Epileptic.X", True), ("FBX/animation_with_skeleton.fbx", False),
             ("FBX/huesitos.fbx", False), ("X/Testwuson.X", False)]


@pytest.mark.parametrize("model, humanoid", CONVERTED)
def test_rigs_converted_by_assimp_load(tmp_path, model, humanoid):
    """The rigged models of assimp-testmodels, converted to .glb by the ``assimp`` tool
    (Debian package assimp-utils), load with their skeleton and animation; the humanoids
    among them have both legs tagged (their feet get IK)."""
    import shutil
    import subprocess
    import warnings

    src = os.path.join(ASSIMP_MODELS, model)
    if shutil.which("assimp") is None or not os.path.exists(src):
        pytest.skip("the assimp tool (assimp-utils) or assimp-testmodels is not installed")
    out = tmp_path / "model.glb"
    subprocess.run(["assimp", "export", src, str(out)], check=True, capture_output=True,
                   timeout=120)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")                  # dropped joint scales
        a = load_gltf(out)
    assert len(a.skeleton) >= 2 and a.clips and len(a.clips[0].times) > 1
    assert np.isfinite(a.clips[0].local_rotations).all()
    if humanoid:
        for side in ("left", "right"):
            foot = a.skeleton.bone_by_type(f"foot-{side}")
            assert foot is not None and len(a.skeleton.chain(foot, 3)) == 3
        from meep_ik import Crowd
        Crowd(a.skeleton, 2)                              # a crowd of it can be made


@pytest.mark.skipif(not os.path.exists(SIMPLE_SKIN), reason="assimp-testmodels not installed")
def test_skinned_meshes_are_carried_through(tmp_path):
    a = load_gltf(SIMPLE_SKIN)
    (mesh,) = a.meshes
    assert mesh.positions.shape == (10, 3) and mesh.indices.shape == (8, 3)
    assert mesh.joints.max() == 1 and np.allclose(mesh.weights.sum(axis=1), 1.0)
    clip = a.clips[0]
    out = tmp_path / "skin.glb"
    save_gltf(out, a.skeleton, clip.local_positions, clip.local_rotations, 2.0,
              meshes=a.meshes)
    b = load_gltf(out)
    (back,) = b.meshes
    np.testing.assert_array_equal(back.positions, mesh.positions)
    np.testing.assert_array_equal(back.indices, mesh.indices)
    np.testing.assert_array_equal(back.joints, mesh.joints)
    np.testing.assert_allclose(back.weights, mesh.weights, atol=1e-7)
    np.testing.assert_allclose(back.inverse_bind, mesh.inverse_bind, atol=1e-6)
    g = pygltflib.GLTF2().load(str(out))
    skinned = [n for n in g.nodes if n.mesh is not None]
    assert len(skinned) == 1 and skinned[0].skin == 0
    assert g.scenes[0].nodes.count(g.nodes.index(skinned[0])) == 1     # a root node
    other = humanoid_skeleton()
    lp, lr, _ = walk_clip(other, 3)
    with pytest.raises(ValueError, match="meshes"):
        save_gltf(tmp_path / "x.glb", other, lp, lr, 30.0, meshes=a.meshes)


def test_stick_figure_follows_its_bones(tmp_path):
    from meep_ik.gltf import stick_figure
    from meep_ik.quat import q_conj, q_mul, q_rotate

    sk = humanoid_skeleton()
    mesh = stick_figure(sk)
    bones = int((sk.parents >= 0).sum())
    assert mesh.positions.shape == (8 * bones, 3) and mesh.indices.shape == (12 * bones, 3)
    assert (mesh.weights[:, 0] == 1).all() and (mesh.weights[:, 1:] == 0).all()
    # skinned by a pose: each vertex moves rigidly with the bone it is bound to
    lp, lr, _ = walk_clip(sk, 5)
    wp, wr = sk.forward_kinematics(lp[4], lr[4], dtype=np.float64)
    rp, rr = sk.forward_kinematics(dtype=np.float64)
    j = mesh.joints[:, 0]
    local = mesh.positions - rp[j]                         # in the rest pose, about the joint
    moved = wp[j] + q_rotate(q_mul(wr[j], q_conj(rr[j])), local)
    M = np.einsum("vab,vb->va", np.stack([_mat(wp[b], wr[b]) for b in j]) @ mesh.inverse_bind[j],
                  np.c_[mesh.positions, np.ones(len(j))])[:, :3]
    np.testing.assert_allclose(M, moved, atol=1e-5)
    save_gltf(tmp_path / "s.glb", sk, lp, lr, 60.0, meshes=[mesh])
    assert len(load_gltf(tmp_path / "s.glb").meshes) == 1


def _mat(t, q):
    from meep_ik.gltf import _matrix
    return _matrix(t, q)
