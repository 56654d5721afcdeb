"""glTF 2.0 in and out (``pip install 'meep_ik[gltf]'``: built on pygltflib).

glTF is what Blender, Unity, Unreal and three.js export (FBX converts to it); it is already
meep_ik's convention: Y up, metres, quaternions x, y, z, w.

* :func:`load_gltf` reads a skin's joints as a :class:`~meep_ik.skeleton.Skeleton` (tagged by
  :meth:`~meep_ik.skeleton.BoneMapping.from_hierarchy`) and each animation as a
  :class:`GltfClip` of local poses at its key times.
* :func:`save_gltf` writes a baked result as ``.glb`` (or ``.gltf`` with the buffer
  embedded): one node hierarchy and skin per character, their animation (local poses and
  root transforms per frame, linear keys), the skinned meshes given and, optionally, the
  terrain as a mesh.

What is read: a joint's ``translation`` / ``rotation`` (or ``matrix``), the nodes between
the skin's joints and their lowest common ancestor (bones too: exporters may leave an
unweighted pelvis out of a skin), the transforms of the nodes above that (composed into the
skeleton's roots), ``translation`` /
``rotation`` animation channels with ``STEP``, ``LINEAR`` (rotations: shortest-path slerp)
or ``CUBICSPLINE`` interpolation.  Joint scales are not part of a meep_ik skeleton: a
non-unit scale is dropped with a warning; scale and morph-weight channels are ignored, as
are the animations of nodes above the skeleton (their rest transform is read).  The
triangle meshes bound to the skin come along as :class:`SkinnedMesh` es (their joints as
the skeleton's bone indices), and :func:`save_gltf` writes them back bound to each
character.
Malformed or unsupported input raises ValueError naming what is wrong.
"""
from __future__ import annotations

import base64
import os
import warnings
from typing import NamedTuple

import numpy as np

from .quat import q_mul, q_rotate
from .skeleton import BoneMapping, Skeleton

__all__ = ["GltfClip", "GltfAsset", "SkinnedMesh", "load_gltf", "save_gltf",
           "stick_figure"]

_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16,
               5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_FLOAT, _UINT, _USHORT, _ARRAY_BUFFER, _ELEMENTS = 5126, 5125, 5123, 34962, 34963


def _pygltflib():
    try:
        import pygltflib
    except ImportError:
        raise ImportError("meep_ik.gltf needs pygltflib: pip install 'meep_ik[gltf]' "
                          "(or pip install pygltflib)") from None
    return pygltflib


class GltfClip(NamedTuple):
    """One animation: ``times`` (K,) float64 seconds of its keys; ``local_positions`` /
    ``local_rotations`` (K, n, 3) / (K, n, 4) float32 local poses there (joints without a
    channel keep their rest values)."""
    name: str
    times: np.ndarray
    local_positions: np.ndarray
    local_rotations: np.ndarray

    @property
    def fps(self):
        """Key rate (1 / the median key spacing), or 0 for a single key."""
        d = np.diff(self.times)
        return float(1.0 / np.median(d)) if d.size and np.median(d) > 0 else 0.0


class SkinnedMesh(NamedTuple):
    """A triangle mesh skinned to a skeleton, as the file binds it: ``positions`` /
    ``normals`` (V, 3) float32 (normals may be None), ``indices`` (T, 3) uint32,
    ``joints`` (V, 4) int the skeleton's bone indices, ``weights`` (V, 4) float32, and
    ``inverse_bind`` (n, 4, 4) float64 per bone (row-major: world -> bone at bind time)."""
    name: str
    positions: np.ndarray
    normals: object
    indices: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    inverse_bind: np.ndarray


class GltfAsset(NamedTuple):
    """What :func:`load_gltf` found: the ``skeleton``, its ``clips``, ``joint_nodes`` (the
    glTF node index of each bone) and ``meshes``: the :class:`SkinnedMesh` es bound to the
    skin (pass them to :func:`save_gltf` to carry them through)."""
    skeleton: Skeleton
    clips: list
    joint_nodes: tuple
    meshes: list = []


# ------------------------------------------------------------------ quaternion / TRS maths

def _from_matrix(m):
    """(translation, rotation x y z w, scale) of a column-major glTF 4x4 matrix (16,)."""
    M = np.asarray(m, np.float64).reshape(4, 4).T
    t = M[:3, 3]
    R = M[:3, :3]
    s = np.linalg.norm(R, axis=0)
    if np.linalg.det(R) < 0:
        s[0] = -s[0]
    R = R / np.where(s == 0, 1.0, s)
    tr = np.trace(R)
    if tr > 0:
        k = 2.0 * np.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / k, (R[0, 2] - R[2, 0]) / k, (R[1, 0] - R[0, 1]) / k, 0.25 * k]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k_ = (i + 1) % 3, (i + 2) % 3
        r = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k_, k_])
        q = [0.0] * 4
        q[i] = 0.25 * r
        q[j] = (R[j, i] + R[i, j]) / r
        q[k_] = (R[k_, i] + R[i, k_]) / r
        q[3] = (R[k_, j] - R[j, k_]) / r
    q = np.array(q)
    return t, q / np.linalg.norm(q), s


def _trs(node):
    if node.matrix is not None:
        return _from_matrix(node.matrix)
    t = np.array(node.translation if node.translation is not None else (0.0, 0.0, 0.0), float)
    r = np.array(node.rotation if node.rotation is not None else (0.0, 0.0, 0.0, 1.0), float)
    s = np.array(node.scale if node.scale is not None else (1.0, 1.0, 1.0), float)
    n = np.linalg.norm(r)
    return t, (r / n if n > 0 else np.array([0.0, 0.0, 0.0, 1.0])), s


# ------------------------------------------------------------------ reading

def _buffer_bytes(g, path, index):
    buf = g.buffers[index]
    if buf.uri is None:
        blob = g.binary_blob()
        if blob is None:
            raise ValueError(f"buffer {index}: no uri and no GLB binary chunk")
        return blob
    if buf.uri.startswith("data:"):
        return base64.b64decode(buf.uri.split(",", 1)[1])
    with open(os.path.join(os.path.dirname(os.fspath(path)), buf.uri), "rb") as f:
        return f.read()


def _accessor(g, path, index, cache):
    acc = g.accessors[index]
    if acc.sparse is not None:
        raise ValueError(f"accessor {index}: sparse accessors are not supported")
    dtype = np.dtype(_COMPONENTS[acc.componentType])
    width = _WIDTH[acc.type]
    if acc.bufferView is None:
        return np.zeros((acc.count, width), np.float64)
    view = g.bufferViews[acc.bufferView]
    if view.buffer not in cache:
        cache[view.buffer] = _buffer_bytes(g, path, view.buffer)
    data = cache[view.buffer]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    stride = view.byteStride or dtype.itemsize * width
    rows = np.ndarray((acc.count, width), dtype, buffer=data, offset=start,
                      strides=(stride, dtype.itemsize))
    out = rows.astype(np.float64)
    if acc.normalized and dtype.kind in "iu":
        out /= np.iinfo(dtype).max
        if dtype.kind == "i":
            out = np.maximum(out, -1.0)
    return out


def _sample(times, values, interp, at, rotation):
    """A sampler's values at the times ``at`` (clamped to its range)."""
    if interp == "CUBICSPLINE":
        k = len(times)
        values = values.reshape(k, 3, -1)
        tang_in, vals, tang_out = values[:, 0], values[:, 1], values[:, 2]
    else:
        vals = values
    if len(times) == 1:
        out = np.repeat(vals[:1], len(at), axis=0)
    else:
        i = np.clip(np.searchsorted(times, at, side="right") - 1, 0, len(times) - 2)
        t0, t1 = times[i], times[i + 1]
        dt = np.where(t1 > t0, t1 - t0, 1.0)
        u = np.clip((at - t0) / dt, 0.0, 1.0)[:, None]
        a, b = vals[i], vals[i + 1]
        if interp == "STEP":
            out = np.where(u >= 1.0, b, a)
        elif interp == "CUBICSPLINE":
            u2, u3 = u * u, u * u * u
            out = ((2 * u3 - 3 * u2 + 1) * a + (u3 - 2 * u2 + u) * dt[:, None] * tang_out[i]
                   + (-2 * u3 + 3 * u2) * b + (u3 - u2) * dt[:, None] * tang_in[i + 1])
        elif rotation:
            d = np.sum(a * b, -1, keepdims=True)
            b = np.where(d < 0, -b, b)
            d = np.abs(d)
            th = np.arccos(np.clip(d, -1.0, 1.0))
            sn = np.sin(th)
            small = sn < 1e-9
            wa = np.where(small, 1.0 - u, np.sin((1.0 - u) * th) / np.where(small, 1.0, sn))
            wb = np.where(small, u, np.sin(u * th) / np.where(small, 1.0, sn))
            out = wa * a + wb * b
        else:
            out = a + u * (b - a)
    if rotation:
        out = out / np.linalg.norm(out, axis=-1, keepdims=True)
    return out


def load_gltf(path: str | os.PathLike, skin: int = 0) -> GltfAsset:
    """Read a glTF 2.0 file (``.gltf`` or ``.glb``): the joints of skin ``skin`` as a
    skeleton and every animation as a :class:`GltfClip`.  Returns :class:`GltfAsset`.

    A file without skins is read as one skeleton of every node.  FileNotFoundError for a
    missing file; ValueError for a file that is not glTF 2.0, a skin that does not exist,
    or data that cannot be read.
    """
    pg = _pygltflib()
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such file")
    try:
        g = pg.GLTF2().load(os.fspath(path))
    except Exception as e:           # pygltflib raises a variety of errors on bad files
        raise ValueError(f"{path}: not a readable glTF 2.0 file ({type(e).__name__}: {e})") from None
    if g is None or not g.nodes:
        raise ValueError(f"{path}: no nodes (not a glTF 2.0 file with a scene?)")
    parent_of = {}
    for i, node in enumerate(g.nodes):
        for c in node.children or ():
            parent_of[c] = i
    if g.skins:
        if not 0 <= skin < len(g.skins):
            raise ValueError(f"skin: {skin} is not one of the file's {len(g.skins)} skins")
        joints = list(g.skins[skin].joints)
    else:
        joints = list(range(len(g.nodes)))
    joint_set = set(joints)

    def up_chain(j):
        """``j`` and its ancestors, nearest first."""
        out, p = [j], parent_of.get(j)
        while p is not None:
            out.append(p)
            p = parent_of.get(p)
        return out
    # the nodes between the joints and their lowest common ancestor are bones too (an
    # exporter may leave an unweighted pelvis, or a node between two joints, out of a skin)
    chains = [up_chain(j) for j in joints]
    common = set(chains[0]).intersection(*map(set, chains[1:])) if chains else set()
    if common:
        lca = next(p for p in chains[0] if p in common)
        extra = []
        for ch in chains:
            for p in ch[1:] if ch[0] != lca else ():
                if p not in joint_set and p not in extra:
                    extra.append(p)
                if p == lca:
                    break
        joints = extra[::-1] + joints
        joint_set = set(joints)

    def depth(j):
        d, p = 0, parent_of.get(j)
        while p is not None:
            d, p = d + 1, parent_of.get(p)
        return d
    def joint_parent(j):
        p = parent_of.get(j)
        while p is not None and p not in joint_set:
            p = parent_of.get(p)
        return p
    order = {j: k for k, j in enumerate(joints)}
    if any(joint_parent(j) is not None and order[joint_parent(j)] > order[j] for j in joints):
        joints.sort(key=depth)                   # parents before children (stable)
    place = {j: k for k, j in enumerate(joints)}
    n = len(joints)
    parents = np.full(n, -1, np.int32)
    above = []                                   # per root: the non-joint nodes above it
    for k, j in enumerate(joints):
        p = parent_of.get(j)
        chain = []
        while p is not None and p not in joint_set:
            chain.append(p)
            p = parent_of.get(p)
        parents[k] = place[p] if p is not None else -1
        above.append(chain if p is None else [])

    def ancestors_world(chain):
        t, r, s = np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), 1.0
        for node in reversed(chain):             # outermost first
            nt, nr, ns = _trs(g.nodes[node])
            if not np.allclose(ns, ns[0], rtol=1e-5):
                warnings.warn(f"node {node}: non-uniform scale {ns.tolist()} above the skeleton "
                              "is dropped", stacklevel=3)
            t = t + q_rotate(r, nt * s)
            r = q_mul(r, nr)
            s = s * float(ns[0])
        return t, r, s
    worlds = [ancestors_world(c) if c else None for c in above]

    def to_model(k, t, r):
        """A joint's local (t, r) arrays (..., 3/4), roots composed with the nodes above."""
        if worlds[k] is None:
            return t, r
        wt, wr, ws = worlds[k]
        return wt + q_rotate(np.broadcast_to(wr, r.shape), t * ws), q_mul(np.broadcast_to(wr, r.shape), r)

    names, seen = [], set()
    rest_t = np.zeros((n, 3))
    rest_r = np.zeros((n, 4))
    for k, j in enumerate(joints):
        node = g.nodes[j]
        nm = node.name or f"joint{j}"
        while nm in seen:
            nm = nm + "_"
        seen.add(nm)
        names.append(nm)
        t, r, s = _trs(node)
        if not np.allclose(s, 1.0, atol=1e-4):
            warnings.warn(f"joint {nm!r}: scale {s.tolist()} is not part of a meep_ik skeleton "
                          "and is dropped", stacklevel=2)
        rest_t[k], rest_r[k] = to_model(k, t, r)
    skeleton = Skeleton(names, parents, rest_t.astype(np.float32), rest_r.astype(np.float32),
                        mapping=BoneMapping.from_hierarchy(names, parents))
    cache = {}
    clips = []
    for a_i, anim in enumerate(g.animations or ()):
        chans = []
        for ch in anim.channels:
            node, p = ch.target.node, ch.target.path
            if node not in place or p not in ("translation", "rotation"):
                continue
            smp = anim.samplers[ch.sampler]
            times = _accessor(g, path, smp.input, cache)[:, 0]
            vals = _accessor(g, path, smp.output, cache)
            interp = smp.interpolation or "LINEAR"
            if interp not in ("LINEAR", "STEP", "CUBICSPLINE"):
                raise ValueError(f"animation {a_i}: unknown interpolation {interp!r}")
            chans.append((place[node], p, times, vals, interp))
        if not chans:
            continue
        keys = np.unique(np.concatenate([c[2] for c in chans]))
        K = len(keys)
        t = np.broadcast_to(rest_t, (K, n, 3)).copy()
        r = np.broadcast_to(rest_r, (K, n, 4)).copy()
        local_t = {}
        local_r = {}
        for k, p, times, vals, interp in chans:
            v = _sample(times, vals, interp, keys, p == "rotation")
            (local_r if p == "rotation" else local_t)[k] = v
        for k in set(local_t) | set(local_r):
            nt, nr, _ = _trs(g.nodes[joints[k]])
            lt = local_t.get(k, np.broadcast_to(nt, (K, 3)))
            lr = local_r.get(k, np.broadcast_to(nr, (K, 4)))
            t[:, k], r[:, k] = to_model(k, lt, lr)
        clips.append(GltfClip(anim.name or f"animation{a_i}", keys, t.astype(np.float32),
                              r.astype(np.float32)))
    meshes = _skinned_meshes(g, path, skin, joints, place, skeleton, cache) if g.skins else []
    return GltfAsset(skeleton, clips, tuple(joints), meshes)


def _skinned_meshes(g, path, skin, joints, place, skeleton, cache):
    """The triangle primitives of the nodes bound to skin ``skin``, their joints as the
    skeleton's bone indices; inverse bind matrices per bone (the file's, or the inverse of
    the rest pose for a bone the skin does not list)."""
    sk = g.skins[skin]
    rest_p, rest_r = skeleton.forward_kinematics(dtype=np.float64)
    ibm = np.stack([np.linalg.inv(_matrix(rest_p[b], rest_r[b])) for b in range(len(joints))])
    if sk.inverseBindMatrices is not None:
        given = _accessor(g, path, sk.inverseBindMatrices, cache).reshape(-1, 4, 4)
        for k, j in enumerate(sk.joints):
            ibm[place[j]] = given[k].T                     # column-major in the file
    to_bone = np.array([place[j] for j in sk.joints], np.int64)
    out = []
    for node in g.nodes:
        if node.skin != skin or node.mesh is None:
            continue
        mesh = g.meshes[node.mesh]
        for k, prim in enumerate(mesh.primitives):
            a = prim.attributes
            if (prim.mode or 4) != 4 or a.POSITION is None or a.JOINTS_0 is None \
                    or a.WEIGHTS_0 is None:
                continue
            pos = _accessor(g, path, a.POSITION, cache).astype(np.float32)
            nor = (_accessor(g, path, a.NORMAL, cache).astype(np.float32)
                   if a.NORMAL is not None else None)
            if prim.indices is not None:
                idx = _accessor(g, path, prim.indices, cache).astype(np.uint32).reshape(-1, 3)
            else:
                idx = np.arange(len(pos), dtype=np.uint32).reshape(-1, 3)
            jnt = to_bone[_accessor(g, path, a.JOINTS_0, cache).astype(np.int64)]
            wts = _accessor(g, path, a.WEIGHTS_0, cache).astype(np.float32)
            out.append(SkinnedMesh(f"{mesh.name or 'mesh'}{'' if k == 0 else k}", pos, nor,
                                   idx, jnt, wts, ibm))
    return out


# ------------------------------------------------------------------ writing

class _Blob:
    """The binary buffer being written, and its bufferViews / accessors."""

    def __init__(self, pg, g):
        self.pg, self.g, self.data = pg, g, bytearray()

    def add(self, array, kind, target=None, minmax=False):
        a = np.ascontiguousarray(array)
        while len(self.data) % 4:
            self.data.append(0)
        view = self.pg.BufferView(buffer=0, byteOffset=len(self.data), byteLength=a.nbytes,
                                  target=target)
        self.data += a.tobytes()
        self.g.bufferViews.append(view)
        comp = {np.dtype(np.uint32): _UINT, np.dtype(np.uint16): _USHORT}.get(a.dtype, _FLOAT)
        acc = self.pg.Accessor(bufferView=len(self.g.bufferViews) - 1, componentType=comp,
                               count=int(a.shape[0]), type=kind)
        if minmax:
            flat = a.reshape(a.shape[0], -1)
            acc.min = [float(x) for x in flat.min(axis=0)]
            acc.max = [float(x) for x in flat.max(axis=0)]
        self.g.accessors.append(acc)
        return len(self.g.accessors) - 1


def stick_figure(skeleton: Skeleton, radius: float = 0.025) -> SkinnedMesh:
    """A :class:`SkinnedMesh` that shows ``skeleton`` in any viewer: a square tube of half
    width ``radius`` (metres) along each bone, from its parent's joint to its own, bound
    rigidly to the parent (the bone that moves it), in the rest pose."""
    p, r = skeleton.forward_kinematics(dtype=np.float64)
    pos, idx, jnt = [], [], []
    for b, par in enumerate(skeleton.parents):
        if par < 0:
            continue
        a, e = p[par], p[b]
        d = e - a
        ln = np.linalg.norm(d)
        if ln < 1e-6:
            continue
        d = d / ln
        u = np.cross(d, [0.0, 1.0, 0.0] if abs(d[1]) < 0.9 else [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(d, u)
        ring = [radius * (su * u + sv * v) for su, sv in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
        base = len(pos)
        pos += [a + q for q in ring] + [e + q for q in ring]
        for k in range(4):
            k2 = (k + 1) % 4
            idx += [(base + k, base + k2, base + 4 + k2), (base + k, base + 4 + k2, base + 4 + k)]
        idx += [(base, base + 2, base + 1), (base, base + 3, base + 2),
                (base + 4, base + 5, base + 6), (base + 4, base + 6, base + 7)]
        jnt += [par] * 8
    n = len(skeleton)
    ibm = np.stack([np.linalg.inv(_matrix(p[b], r[b])) for b in range(n)])
    jn = np.zeros((len(pos), 4), np.int64)
    jn[:, 0] = jnt
    w = np.zeros((len(pos), 4), np.float32)
    w[:, 0] = 1.0
    return SkinnedMesh("bones", np.asarray(pos, np.float32).reshape(-1, 3), None,
                       np.asarray(idx, np.uint32).reshape(-1, 3), jn, w, ibm)


def _unit_weights(w):
    """Skin weights (V, 4) float32 scaled to sum to 1 per vertex (glTF requires it; a
    vertex with none keeps zeros)."""
    w = np.asarray(w, np.float64)
    s = w.sum(axis=1, keepdims=True)
    return np.where(s > 0, w / np.where(s > 0, s, 1.0), 0.0).astype(np.float32)


def _matrix(t, r):
    x, y, z, w = r
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    return M


def save_gltf(path: str | os.PathLike, skeleton: Skeleton, local_positions, local_rotations,
              fps: float, *, root_positions=None, root_rotations=None, terrain=None,
              meshes=(), name: str = "meep_ik") -> None:
    """Write characters of one rig and their animation (and a terrain) as glTF 2.0.

    ``local_positions`` / ``local_rotations``: (F, n, 3) / (F, n, 4) for one character or
    (F, m, n, ·) for m; ``fps``: frames per second.  ``root_positions`` / ``root_rotations``:
    each character's model-to-world transform, (F, [m,] 3) / (F, [m,] 4) (default: the
    origin, identity), animated on its character node.  ``terrain``: a
    :class:`~meep_ik.Terrain` written as a mesh (its triangles, flat normals per vertex
    averaged).  ``meshes``: :class:`SkinnedMesh` es of this skeleton (``load_gltf``'s) drawn
    on every character, bound with their own inverse bind matrices.  ``path`` ending in
    ``.glb``: binary; ``.gltf``: JSON with the buffer embedded.  Every character is a node
    hierarchy with a skin (inverse bind matrices: the meshes', else the rest pose's) and
    channels of every joint's translation and rotation per frame.
    """
    pg = _pygltflib()
    if not isinstance(skeleton, Skeleton):
        raise TypeError(f"skeleton: expected a meep_ik.skeleton.Skeleton, got "
                        f"{type(skeleton).__name__}")
    n = len(skeleton)
    lp = np.asarray(local_positions, np.float64)
    lr = np.asarray(local_rotations, np.float64)
    if lp.ndim == 3 and lr.ndim == 3:          # one character
        lp, lr = lp[:, None], lr[:, None]
    if lp.ndim != 4 or lp.shape[2:] != (n, 3) or lr.shape != lp.shape[:3] + (4,):
        raise ValueError(f"local_positions / local_rotations: expected (F, [m,] {n}, 3) and "
                         f"(F, [m,] {n}, 4), got {np.shape(local_positions)} and "
                         f"{np.shape(local_rotations)}")
    F, m = lp.shape[:2]
    if not (np.isfinite(lp).all() and np.isfinite(lr).all()):
        raise ValueError("local_positions / local_rotations: contain NaN or inf")
    fps = float(fps)
    if not (fps > 0 and np.isfinite(fps)):
        raise ValueError(f"fps: expected frames per second > 0, got {fps}")
    lr = lr / np.linalg.norm(lr, axis=-1, keepdims=True)

    def roots(a, k, default, what):
        if a is None:
            return np.broadcast_to(np.asarray(default, np.float64), (F, m, k))
        a = np.asarray(a, np.float64)
        if a.ndim == 2:
            a = a[:, None]
        if a.shape != (F, m, k) or not np.isfinite(a).all():
            raise ValueError(f"{what}: expected finite (F, [m,] {k}) = ({F}, {m}, {k}), got "
                             f"{a.shape}")
        return a
    rp = roots(root_positions, 3, (0.0, 0.0, 0.0), "root_positions")
    rr = roots(root_rotations, 4, (0.0, 0.0, 0.0, 1.0), "root_rotations")
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in (".glb", ".gltf"):
        raise ValueError(f"path: expected a .glb or .gltf file name, got {path!r}")

    g = pg.GLTF2(asset=pg.Asset(version="2.0", generator="meep_ik"))
    blob = _Blob(pg, g)
    scene_nodes = []
    parents = [int(p) for p in skeleton.parents]
    rest_w_p, rest_w_r = skeleton.forward_kinematics(dtype=np.float64)
    times = blob.add((np.arange(F) / fps).astype(np.float32)[:, None], "SCALAR", minmax=True)
    channels, samplers = [], []

    def animate(node, path_, values, kind):
        out = blob.add(values.astype(np.float32), kind)
        samplers.append(pg.AnimationSampler(input=times, output=out, interpolation="LINEAR"))
        channels.append(pg.AnimationChannel(sampler=len(samplers) - 1,
                                            target=pg.AnimationChannelTarget(node=node,
                                                                             path=path_)))

    if meshes:
        ibm = np.asarray(meshes[0].inverse_bind, np.float64)
        if ibm.shape != (n, 4, 4) or any(np.asarray(mm.inverse_bind).shape != (n, 4, 4)
                                         for mm in meshes):
            raise ValueError(f"meshes: expected SkinnedMesh es of this {n}-bone skeleton")
        ibm = np.stack([m_.T.reshape(16) for m_ in ibm]).astype(np.float32)
    else:
        ibm = np.stack([np.linalg.inv(_matrix(rest_w_p[b], rest_w_r[b])).T.reshape(16)
                        for b in range(n)]).astype(np.float32)
    ibm_acc = blob.add(ibm, "MAT4")
    mesh_ids = []
    for mm in meshes:
        if int(np.max(mm.joints, initial=0)) >= n:
            raise ValueError(f"meshes: {mm.name!r} binds bone {int(np.max(mm.joints))}, the "
                             f"skeleton has {n}")
        attrs = pg.Attributes(POSITION=blob.add(np.asarray(mm.positions, np.float32), "VEC3",
                                                _ARRAY_BUFFER, minmax=True),
                              JOINTS_0=blob.add(np.asarray(mm.joints, np.uint16), "VEC4",
                                                _ARRAY_BUFFER),
                              WEIGHTS_0=blob.add(_unit_weights(mm.weights), "VEC4",
                                                 _ARRAY_BUFFER))
        if mm.normals is not None:
            attrs.NORMAL = blob.add(np.asarray(mm.normals, np.float32), "VEC3", _ARRAY_BUFFER)
        idx = blob.add(np.asarray(mm.indices, np.uint32).reshape(-1, 1), "SCALAR", _ELEMENTS)
        g.meshes.append(pg.Mesh(name=mm.name, primitives=[pg.Primitive(attributes=attrs,
                                                                       indices=idx)]))
        mesh_ids.append(len(g.meshes) - 1)
    for c in range(m):
        first = len(g.nodes)
        g.nodes.append(pg.Node(name=f"{name} {c}" if m > 1 else name,
                               translation=[float(x) for x in rp[0, c]],
                               rotation=[float(x) for x in rr[0, c]]))
        joint_nodes = []
        for b in range(n):
            g.nodes.append(pg.Node(name=skeleton.names[b],
                                   translation=[float(x) for x in skeleton.rest_positions[b]],
                                   rotation=[float(x) for x in skeleton.rest_rotations[b]]))
            joint_nodes.append(len(g.nodes) - 1)
        for b in range(n):
            owner = first if parents[b] < 0 else joint_nodes[parents[b]]
            g.nodes[owner].children = (g.nodes[owner].children or []) + [joint_nodes[b]]
        g.skins.append(pg.Skin(name=skeleton.names[0] if m == 1 else f"{name} {c}",
                               joints=joint_nodes, inverseBindMatrices=ibm_acc,
                               skeleton=joint_nodes[0]))
        for b in range(n):
            animate(joint_nodes[b], "translation", lp[:, c, b], "VEC3")
            animate(joint_nodes[b], "rotation", lr[:, c, b], "VEC4")
        if root_positions is not None:
            animate(first, "translation", rp[:, c], "VEC3")
        if root_rotations is not None:
            animate(first, "rotation", rr[:, c], "VEC4")
        scene_nodes.append(first)
        for mid in mesh_ids:                 # the skinned meshes, bound to this character
            g.nodes.append(pg.Node(name=f"{g.meshes[mid].name} {c}", mesh=mid,
                                   skin=len(g.skins) - 1))
            scene_nodes.append(len(g.nodes) - 1)   # (a skinned mesh's node is a root)
    g.animations.append(pg.Animation(name=name, channels=channels, samplers=samplers))
    if terrain is not None:
        v = np.asarray(terrain.vertices, np.float64)
        f = np.asarray(terrain.faces, np.int64)
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        vn = np.zeros_like(v)
        for k in range(3):
            np.add.at(vn, f[:, k], fn)
        vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-30)
        pos = blob.add(v.astype(np.float32), "VEC3", _ARRAY_BUFFER, minmax=True)
        nor = blob.add(vn.astype(np.float32), "VEC3", _ARRAY_BUFFER)
        idx = blob.add(f.astype(np.uint32).reshape(-1, 1), "SCALAR", _ELEMENTS)
        g.materials.append(pg.Material(name="terrain", pbrMetallicRoughness=pg.PbrMetallicRoughness(
            baseColorFactor=[0.55, 0.6, 0.45, 1.0], metallicFactor=0.0, roughnessFactor=1.0)))
        g.meshes.append(pg.Mesh(name="terrain", primitives=[pg.Primitive(
            attributes=pg.Attributes(POSITION=pos, NORMAL=nor), indices=idx,
            material=len(g.materials) - 1)]))
        g.nodes.append(pg.Node(name="terrain", mesh=len(g.meshes) - 1))
        scene_nodes.append(len(g.nodes) - 1)
    g.scenes.append(pg.Scene(nodes=scene_nodes))
    g.scene = 0
    data = bytes(blob.data)
    while len(data) % 4:
        data += b"\0"
    if ext == ".glb":
        g.buffers.append(pg.Buffer(byteLength=len(data)))
        g.set_binary_blob(data)
        g.save_binary(os.fspath(path))
    else:
        g.buffers.append(pg.Buffer(byteLength=len(data), uri="data:application/octet-stream;base64,"
                                   + base64.b64encode(data).decode("ascii")))
        g.save_json(os.fspath(path))

