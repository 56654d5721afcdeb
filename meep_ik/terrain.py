"""Terrain: ground geometry with batched raycasts.

Two backends answer the same question, where does each ray first meet the ground:

* ``"embree"`` -- any triangle mesh, through Intel Embree (the ``embreex`` package).  One
  Embree call per batch, never one per ray.
* ``"heightfield"`` -- a regular height grid, walked cell by cell in an njit kernel, no Embree.
  It sees exactly the triangles of the mesh that :meth:`Terrain.from_heightfield` gives Embree
  (two per cell, split along the diagonal from ``(i, k)`` to ``(i + 1, k + 1)``), so both agree:
  same hits; normals equal to float32 rounding (away from triangle edges, where either side's
  normal is a valid answer).  Two known exceptions, both at exact ties: a ray lying exactly in
  a planar part of the surface (flat ground and a horizontal ray at its height, a limb lying
  on the floor) is a hit on the heightfield backend (where its walk first finds it on the
  surface: distance 0 from an origin on it) and a miss on Embree (its ray-triangle test has
  no crossing for a ray in the plane); and see ``max_distance`` below.

Results (:class:`RayHits`), per ray: ``hit`` (bool), ``point`` (world), ``normal`` (unit,
the geometric normal of the hit triangle turned to face the ray, ``dot(normal, dir) <= 0``),
``distance`` (metres along the normalised direction).  A miss -- nothing within
``max_distance``, or a zero-length direction (``|d| <= 1e-15``) -- gives ``hit = False``, point and normal
``(0, 0, 0)`` and ``distance = inf``.  Directions need not be unit length (any finite length
above 1e-15, float64 ones beyond 1e154 included).

``max_distance`` on the heightfield backend: a ray hits exactly when its first crossing with
no limit, as reported (in the rays' dtype), is ``<= max_distance``, so a hit's own distance
passed back as ``max_distance`` still hits.  Embree decides ``max_distance`` on its own
float32 distance, which differs from the reported (float64) one by up to a few float32 ulps
of ``|origin - terrain centre| + distance``, more for grazing rays: a hit at distance D can be
a miss with ``max_distance = D`` (measured: ~10% of random hits) -- leave a margin there.

Cost (one core of this project's shared 2-core Xeon, ``bench/bench_terrain.py``): the Embree
path about 13 us per call (checks, recentring, the Embree call, normals) plus ~125 ns per ray
for coherent rays (grid order) to ~170 ns for incoherent ones (random order, traced in ground
order and returned in call order), measured on 1M downward rays; the heightfield
path about 8 us per call plus ~20 ns per vertical ray -- a slanted ray costs its setup plus
one step per grid cell it crosses inside the terrain's height band (~55-65 ns for the foot
contact step's short rays, ~115 ns for 1.5 m rays at 30 degrees on 0.5 m cells).  Misses
over the terrain get more Embree calls (see below), usually empty.

On a grid the main pass traces a plain Embree scene (a robust one costs ~25% more per
ray); a general mesh is traced in a robust scene from the start (see below).  A plain
scene can let rays through where they meet shared triangle edges or vertices exactly, so a
valid ray that misses although it crosses the terrain's box is traced again in a robust
scene (built the first time a batch needs it; on a mesh, whose main scene is robust, it
goes straight to the nudges below).  On a grid, so is a ray whose hit may lie past such a
leak, up to that hit: one that meets its triangle from below (a ray let through the ground
hits the ground behind from below) and a slanted ray in the vertical plane of a grid line
or cell diagonal (where every crossing is on an edge, a ray can leak
out again and hit from above); the retry keeps a hit only if it is nearer, so a ray that
really starts under the ground keeps its hit (the check costs ~6-10 ns per ray, one
robust trace per ray in such a plane, up to 3 per ray that starts under the ground; none
for rays straight up or down).  A grid hit whose crossing lies just outside the grid (a
miss, see below) is traced again from just past it (~10 ns per ray for the check): a ray
grazing a near border edge at ground height can enter under the ground and cross the
surface a little farther on.  A general mesh has no such tell (a ray let through at a vertex
meets the next layer from above, or a closed mesh's far wall), hence its robust main pass;
about 1 in 700 rays aimed exactly at a vertex of a closed mesh still reach the far side.
Even a robust scene leaks at shared vertices now and then (seen here: 1 in ~4,000 rays
aimed at grid vertices at 45 degrees), so what is still missed is traced once more with the
origin nudged sideways by 2e-6 x the terrain size, then once more nudged to the other side;
a nudged hit counts only where the original ray itself meets that triangle (checked in
float64 to one float32 ulp, its distance taken from the original ray), so the nudge never
invents a hit near an edge.  Tests prove both (rays
through every vertex and edge midpoint of rough ground, at several slants: no misses,
and where the backends differ the ray only touches or grazes the ground in between).
Both backends treat the far border of a grid as outside (Embree's edge tie-breaking there),
and an Embree hit on a grid counts only inside the grid's half-open extent: Embree's float32
edge test also accepts rays that pass an outer edge by about an ulp (a quarter of rays
grazing a border edge 1e-5 above it, on their way out, "hit" just past the border).

Precision: vertices and ray origins are recentred on the terrain's bounding-box centre in
float64 before the float32 cast Embree needs, so terrain far from the world origin keeps
its precision (origins may be float64 for that reason); grid heights are stored in float32
relative to their rounded mid-height (elevations of 1e5 m keep sub-micrometre steps).  What
float32 cannot hold after recentring is a ``ValueError``, not a silent inf: heights, a grid
or a mesh spanning more than ~6.8e38, and (Embree backend) origins farther than ~3.4e38 from
the terrain's centre along an axis.
"""
from __future__ import annotations

import math
import numbers
import os
import threading
import warnings
import weakref
from typing import NamedTuple

import numpy as np

from . import _validate as V
from ._kernels import heightfield as _K

__all__ = ["Terrain", "RayHits", "warmup"]

BACKENDS = ("auto", "embree", "heightfield")

# Every Terrain's scene lock, made anew in a child process after fork: a fork while another
# thread built a scene left the child's copy of the lock held for good, and its first
# raycast waited forever (found by a review).
_TERRAINS = weakref.WeakSet()


def _new_locks_after_fork():
    for t in list(_TERRAINS):
        t._lock = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_new_locks_after_fork)
# Embree batches of at least this many rays are traced in ground order unless they already
# come that way (a counting sort on a _SORT_CELLS^2 grid; results return in call order).
# 64 x 64 cells: measured as fast for Embree as 128 or 512, and the cheapest sort.
_SORT_MIN_RAYS = 4096
_SORT_CELLS = 64
_NO_IDX = np.empty(0, np.int64)
_NO_SLOT = np.empty(0, np.int32)
_NO_ROWS = np.empty((0, 3), np.float32)
_NO_KEEP = np.empty((0, 4), np.float64)
_NO_REST = np.empty(0, np.float32)
_F32_MAX = float(np.finfo(np.float32).max)


class RayHits(NamedTuple):
    """Batched raycast results; arrays of one row per ray."""
    hit: np.ndarray       # (n,) bool
    point: np.ndarray     # (n, 3) world hit point
    normal: np.ndarray    # (n, 3) unit normal facing the ray
    distance: np.ndarray  # (n,) distance along the ray, inf on a miss


def _import_embree():
    try:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
    except ImportError as e:  # pragma: no cover - embreex is a normal dependency
        raise ImportError(
            "Terrain's Embree backend needs the 'embreex' package: pip install embreex "
            "(or use backend='heightfield' for height-grid terrain)"
        ) from e
    return rtcore_scene.EmbreeScene, TriangleMesh


def _float_array(name, a, shape_desc, ndim):
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name}: expected a numeric array {shape_desc}, got {type(a).__name__}") from e
    if arr.ndim != ndim:
        raise ValueError(f"{name}: expected shape {shape_desc}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or inf; pass finite values (fill holes first)")
    return arr


_EXP_MASK = {np.dtype(np.float32): (np.uint32, np.uint32(0x7F800000)),
             np.dtype(np.float64): (np.uint64, np.uint64(0x7FF0000000000000))}


def _read_only(a):
    """A read-only view of one of the terrain's arrays (the terrain keeps the writable one)."""
    v = a.view()
    v.flags.writeable = False
    return v


def _nonfinite(a, b):
    """Any NaN/inf in two float arrays of one dtype (a vectorised pass over their bits, no copy)."""
    ut, mask = _EXP_MASK[a.dtype]
    return bool(_K.any_nonfinite_bits2(a.view(ut), b.view(ut), mask))


def _vec3(name, v):
    arr = _float_array(name, v, "(3,)", 1)
    if arr.shape != (3,):
        raise ValueError(f"{name}: expected 3 values (x, y, z), got shape {arr.shape}")
    return arr


class Terrain:
    """Ground for raycasts: a height grid or a triangle mesh.

    Build one with :meth:`from_heightfield` or :meth:`from_mesh`.  A Terrain can be pickled
    and sent to another process: it keeps its arrays and rebuilds the Embree scene lazily on
    first use there (Embree scenes themselves cannot be pickled).
    """

    def __init__(self, *, vertices=None, faces=None, heights=None, spacing=None,
                 origin=None, backend="auto"):
        if backend not in BACKENDS:
            raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
        self._heights = heights          # float32 (nx, nz) relative to origin[1], or None
        self._height_shift = 0.0         # taken out of the heights into origin[1]
        self._spacing = spacing          # (dx, dz) float64
        self._origin = origin            # float64 (3,)
        self._vertices = vertices        # float64 (v, 3)
        self._faces = faces              # int32 (f, 3)
        self._face_normals = None        # float32 (f, 3), unit
        self._scene = None
        self._robust_scene = None
        self._local_vertices = None      # float32 (v, 3) recentred, built with the scene
        self._plane_d = None             # float64 (f,) face planes n . x = d, local frame
        self._lock = threading.Lock()
        _TERRAINS.add(self)
        if heights is None and backend == "heightfield":
            raise ValueError("backend: 'heightfield' needs a terrain built with Terrain.from_heightfield; "
                             "use backend='embree' for a mesh")
        self.backend = ("heightfield" if heights is not None else "embree") if backend == "auto" else backend
        if heights is not None:
            nx, nz = heights.shape
            lo = np.array([origin[0], origin[1] + float(heights.min()), origin[2]])
            hi = np.array([origin[0] + (nx - 1) * spacing[0], origin[1] + float(heights.max()),
                           origin[2] + (nz - 1) * spacing[1]])
            # the kernel clips rays to this height band: padded, so a flat terrain (zero
            # thickness) still gives the walk a sign change to find
            pad = 1e-5 * max(1.0, float(heights.max()) - float(heights.min()),
                             (nx - 1) * spacing[0], (nz - 1) * spacing[1])
            self._hmin = float(heights.min()) - pad
            self._hmax = float(heights.max()) + pad
            # x0, y0, z0, dx, dz, hmin, hmax for the kernel (one argument: cheaper dispatch)
            self._grid = np.array([origin[0], origin[1], origin[2], spacing[0], spacing[1],
                                   self._hmin, self._hmax])
        else:
            lo = vertices.min(axis=0)
            hi = vertices.max(axis=0)
        self.bounds = np.stack([lo, hi])                 # (2, 3) float64
        self.center = 0.5 * (lo + hi)                    # recentring offset, float64
        ext = float(np.max(hi - lo)) or 1.0
        # the retry box: grown in y and on the near x / z sides, shrunk on the far x / z
        # sides, so a ray on the far border (outside the half-open [x0, x_max) of Embree and
        # of the heightfield kernel) is not nudged inside, and one on the near border (inside:
        # vertical rays there missed in the plain scene on some grid sizes) is retried
        # (a mesh has no such border: its box is grown on every side)
        pad = 1e-4 * ext
        far = np.array([-pad, pad, -pad]) if heights is not None else pad
        self._local_lo = (lo - self.center - pad).astype(np.float32)
        self._local_hi = (hi - self.center + far).astype(np.float32)
        self._nudge = 2e-6 * ext                         # retry offset (see embree_retry_prep)
        # where an Embree hit may lie (see _K.embree_post): a grid's half-open x / z extent in
        # the traced frame, at the float32 border coordinates Embree sees; anywhere for a mesh
        if heights is not None:
            f32 = (np.array([lo[0], hi[0], lo[2], hi[2]]) - self.center[[0, 0, 2, 2]]).astype(np.float32)
            self._hit_box = f32.astype(np.float64)
            # the grid lines in the traced frame (see _K.embree_suspect_hits)
            self._grid_lines = np.array([self._hit_box[0], self._hit_box[2], spacing[0], spacing[1]])
        else:
            self._hit_box = np.array([-np.inf, np.inf, -np.inf, np.inf])
            self._grid_lines = np.empty(0)

    # ----------------------------------------------------------------- constructors
    @classmethod
    def from_heightfield(cls, heights, spacing, origin=(0.0, 0.0, 0.0), backend="auto"):
        """Terrain from a regular height grid.

        ``heights[i, k]`` is the ground height (y, metres, added to ``origin[1]``) at
        ``x = origin[0] + i * spacing_x``, ``z = origin[2] + k * spacing_z``; at least 2 x 2
        samples, all finite.  ``spacing`` is one number or ``(spacing_x, spacing_z)``, > 0.
        ``backend="auto"`` uses the njit heightfield path; ``"embree"`` traces its mesh.
        Heights spanning more than float32 holds around their mid-height (~6.8e38), or a grid
        that wide, a spacing below 1e-150 or slopes (height step / spacing) beyond 1e150 are a
        ``ValueError``; the Embree backend also needs a spacing >= 1e-18 and slopes <= 1e15
        (a ``ValueError`` naming ``backend``: here with ``backend="embree"``, else at the first
        Embree raycast).
        """
        h = _float_array("heights", heights, "(nx, nz)", 2)
        if h.shape[0] < 2 or h.shape[1] < 2:
            raise ValueError(f"heights: needs at least 2 x 2 samples (one cell), got shape {h.shape}")
        if isinstance(spacing, numbers.Real) and not isinstance(spacing, bool):
            sp = np.array([float(spacing), float(spacing)])
        else:
            sp = _float_array("spacing", spacing, "(2,) (spacing_x, spacing_z)", 1)
            if sp.shape != (2,):
                raise ValueError(f"spacing: expected one number or (spacing_x, spacing_z), got shape {sp.shape}")
        if not (np.isfinite(sp).all() and (sp > 0).all()):
            raise ValueError(f"spacing: expected finite values > 0, got {sp.tolist()}")
        o = _vec3("origin", origin)
        # recentre the heights too before the float32 cast: heights given as elevations
        # (1e3 .. 1e5 m) would otherwise be rounded to 6e-5 .. 8e-3 m; the (integer, exact)
        # offset moves into the origin
        shift = float(np.round(0.5 * (h.min() + h.max())))
        with np.errstate(over="ignore", invalid="ignore"):
            h32 = np.ascontiguousarray(h - shift, dtype=np.float32)
        if not np.isfinite(h32).all():
            raise ValueError(f"heights: span {float(h.max()) - float(h.min()):.3g} (max - min), more than the "
                             f"float32 they are stored in holds around their mid-height (~6.8e38); "
                             f"rescale them (e.g. to another unit)")
        if 0.5 * max(h.shape[0] - 1, h.shape[1] - 1) * float(sp.max()) > _F32_MAX:
            raise ValueError(f"spacing: the grid spans more than float32 (which Embree traces in) holds "
                             f"around its centre (~6.8e38); use a smaller spacing, got {sp.tolist()}")
        # the heightfield kernel squares slopes (height step / spacing) in float64: beyond
        # 1e150 they overflow (spacing 1e-300 gave hits with zero normals); Embree, in float32,
        # has its own, narrower limits (checked when its scene is built, see _build_scene)
        with np.errstate(over="ignore"):      # (a step beyond float32 is inf: too steep)
            step = max(float(np.abs(np.diff(h32, axis=0)).max()) / sp[0],
                       float(np.abs(np.diff(h32, axis=1)).max()) / sp[1])
        if float(sp.min()) < 1e-150 or not step <= 1e150:
            raise ValueError(f"spacing: slopes up to {step:.3g} (height step / spacing) with a "
                             f"spacing of {float(sp.min()):.3g}: beyond the 1e150 / 1e-150 whose "
                             f"squares float64 holds; rescale the heights or the spacing")
        o = o.copy()
        o[1] += shift
        t = cls(heights=h32, spacing=sp, origin=o, backend=backend)
        t._height_shift = shift
        t._max_slope = step
        if backend == "embree":
            t._check_embree_grid()          # asked for by name: refused here, not at a raycast
        return t

    @classmethod
    def from_image(cls, image, spacing, height_scale=1.0, origin=(0.0, 0.0, 0.0),
                   backend="auto"):
        """Terrain from a heightmap in image order: ``image`` a file (a greyscale PNG, 8 or
        16 bit, read with Pillow) or a 2-D array whose **row is z and column is x** (row 0
        at ``origin[2]``, column 0 at ``origin[0]``): the transpose of
        :meth:`from_heightfield`'s ``heights[x, z]``.  Heights are the pixel values times
        ``height_scale`` (metres per unit; a 16-bit PNG of a DEM, say 0.01).  ``spacing``
        and ``origin`` as for :meth:`from_heightfield`."""
        if isinstance(image, (str, os.PathLike)):
            try:
                from PIL import Image
            except ImportError:
                raise ImportError("Terrain.from_image reads image files with Pillow: "
                                  "pip install pillow (or pass an array)") from None
            with Image.open(image) as im:
                if im.mode not in ("L", "I", "I;16", "I;16B", "I;16L", "F"):
                    im = im.convert("L")
                a = np.asarray(im, np.float64)
        else:
            a = _float_array("image", image, "(rows = z, columns = x)", 2)
        if a.ndim != 2:
            raise ValueError(f"image: expected a greyscale (2-D) heightmap, got shape {a.shape}")
        scale = V.real("height_scale", height_scale)
        return cls.from_heightfield(np.ascontiguousarray(a.T) * scale, spacing, origin, backend)

    @classmethod
    def from_mesh(cls, vertices, faces=None, backend="auto"):
        """Terrain from a triangle mesh: ``vertices`` (v, 3), ``faces`` (f, 3) vertex indices.

        A ``trimesh.Trimesh`` (or anything with ``.vertices`` and ``.faces``) or a
        ``trimesh.Scene`` (its meshes placed by the scene graph) may be passed as ``vertices``
        alone.  Degenerate (zero-area) triangles can never be hit and are dropped
        (``Terrain.faces`` holds the kept ones); a mesh with no proper triangle is an error.
        """
        if faces is None and hasattr(vertices, "geometry") and hasattr(vertices, "graph"):
            # a trimesh.Scene: every mesh placed by the scene graph, one triangle soup
            meshes = vertices.dump() if hasattr(vertices, "dump") else []
            meshes = [m for m in (meshes if isinstance(meshes, list) else [meshes])
                      if hasattr(m, "faces") and len(m.faces)]
            if not meshes:
                raise ValueError("vertices: the trimesh.Scene holds no triangle mesh")
            at = np.cumsum([0] + [len(m.vertices) for m in meshes])
            vertices = np.concatenate([np.asarray(m.vertices, np.float64) for m in meshes])
            faces = np.concatenate([np.asarray(m.faces) + o for m, o in zip(meshes, at)])
        if faces is None and hasattr(vertices, "vertices") and hasattr(vertices, "faces"):
            vertices, faces = vertices.vertices, vertices.faces
        if faces is None:
            raise TypeError("faces: expected an int array (f, 3); pass faces, or a trimesh.Trimesh as vertices")
        v = _float_array("vertices", vertices, "(v, 3)", 2)
        if v.shape[1] != 3 or v.shape[0] == 0:
            raise ValueError(f"vertices: expected shape (v, 3) with v >= 3, got {v.shape}")
        f = np.asarray(faces)
        if f.dtype.kind not in "iu":
            raise TypeError(f"faces: expected an integer array (f, 3), got dtype {f.dtype}; use faces.astype(np.int32)")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces: expected shape (f, 3), got {f.shape}")
        if f.shape[0] == 0:
            raise ValueError("faces: the mesh is empty (0 triangles); a terrain needs at least one")
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise ValueError(f"faces: indices must lie in [0, {v.shape[0] - 1}], got [{f.min()}, {f.max()}]")
        if float((0.5 * v.max(axis=0) - 0.5 * v.min(axis=0)).max()) > _F32_MAX:
            raise ValueError("vertices: the mesh spans more than float32 (which Embree traces in) holds "
                             "around its centre (~6.8e38); rescale it (e.g. to another unit)")
        f = f.astype(np.int32)
        e1, e2 = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
        cr = np.cross(e1, e2)
        area2 = np.linalg.norm(cr, axis=1)
        # degenerate: no area beyond the rounding of the cross product, relative to the
        # triangle's own edges (not to the mesh: a 1 cm triangle on a 10 km mesh is real)
        keep = area2 > 1e-10 * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
        if not keep.any():
            raise ValueError("faces: every triangle is degenerate (zero area); nothing to hit")
        if backend == "heightfield":
            raise ValueError("backend: 'heightfield' needs Terrain.from_heightfield; use 'embree' or 'auto' for a mesh")
        t = cls(vertices=v, faces=np.ascontiguousarray(f[keep]), backend=backend)
        t._face_normals = np.ascontiguousarray((cr[keep] / area2[keep, None]).astype(np.float32))
        return t

    # ----------------------------------------------------------------- mesh data
    def _build_mesh(self):
        h = self._heights.astype(np.float64)
        nx, nz = h.shape
        xs = self._origin[0] + np.arange(nx) * self._spacing[0]
        zs = self._origin[2] + np.arange(nz) * self._spacing[1]
        X, Z = np.meshgrid(xs, zs, indexing="ij")
        v = np.stack([X.ravel(), (self._origin[1] + h).ravel(), Z.ravel()], axis=1)
        c00 = (np.arange(nx - 1)[:, None] * nz + np.arange(nz - 1)[None, :]).ravel()
        c10, c01, c11 = c00 + nz, c00 + 1, c00 + nz + 1
        # cell (i,k): triangle u >= w = (00, 11, 10), triangle w > u = (00, 01, 11); both wound up (+y)
        f = np.empty((2 * c00.size, 3), np.int32)
        f[0::2] = np.stack([c00, c11, c10], axis=1)
        f[1::2] = np.stack([c00, c01, c11], axis=1)
        cr = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        self._vertices = v
        self._faces = f
        self._face_normals = np.ascontiguousarray(
            (cr / np.linalg.norm(cr, axis=1)[:, None]).astype(np.float32))

    @property
    def vertices(self):
        """(v, 3) float64 world vertices (built on demand for a heightfield), read-only: the
        Embree scene, the bounds and the normals are built from them (build a new Terrain for
        new geometry)."""
        if self._vertices is None:
            self._build_mesh()
        return _read_only(self._vertices)

    @property
    def faces(self):
        """(f, 3) int32 triangles (non-degenerate ones only), read-only."""
        if self._faces is None:
            self._build_mesh()
        return _read_only(self._faces)

    @property
    def face_normals(self):
        """(f, 3) float32 unit normals by the right-hand rule of each triangle's vertex order,
        read-only."""
        if self._face_normals is None:
            self._build_mesh()
        return _read_only(self._face_normals)

    @property
    def is_heightfield(self):
        return self._heights is not None

    @property
    def heights(self):
        """(nx, nz) heights as given (to float32 rounding), relative to the ``origin[1]``
        passed in, read-only (the
        terrain caches its bounds and height band: build a new Terrain for new heights): a
        view of the stored float32 array, or, for heights far from 0 (stored relative to
        their rounded mid-height for precision), a new float64 array."""
        if self._heights is None:
            return None
        shift = getattr(self, "_height_shift", 0.0)
        return _read_only(self._heights if shift == 0.0 else self._heights.astype(np.float64) + shift)

    def _embree(self):
        """The Embree scene for the main pass, built on first use (also after unpickling).

        On a grid not a robust scene: robust traversal costs ~25% more per ray (121 vs 97 ns
        for 1M downward rays), and what a plain scene lets through at shared edges and
        vertices of a single-valued surface is a miss or a suspect hit (see ``raycast``),
        which the retry traces in a robust scene (``_embree_robust``).  A general mesh has no
        such tell (a ray let through at a vertex meets the next layer from above, or the far
        wall of a closed mesh: 1 in 6 rays aimed at the vertices of a platform over a floor,
        1 in 12 on an icosphere), so it is traced in a robust scene from the start.
        """
        if self._scene is None:
            with self._lock:
                if self._scene is None:
                    self._scene = self._build_scene(robust=self._heights is None)
        return self._scene

    def _embree_robust(self):
        """The robust Embree scene for retried misses, built the first time a batch has one
        (a mesh's main scene)."""
        if self._heights is None:
            return self._embree()
        if self._robust_scene is None:
            self._embree()                          # local vertices and planes first
            with self._lock:
                if self._robust_scene is None:
                    self._robust_scene = self._build_scene(robust=True)
        return self._robust_scene

    def _check_embree_grid(self):
        """Embree's float32 intersection: on a grid of spacing below 1e-18 (products of two
        coordinates underflow) or slopes beyond 1e15 every ray missed."""
        if self._heights is None:
            return
        sp, slope = float(self._spacing.min()), getattr(self, "_max_slope", 0.0)
        if sp < 1e-18 or slope > 1e15:
            raise ValueError(f"backend: Embree cannot trace this grid (spacing {sp:.3g}, "
                             f"slopes up to {slope:.3g}; it needs spacing >= 1e-18 and "
                             f"slopes <= 1e15); use backend='heightfield'")

    def _build_scene(self, robust):
        self._check_embree_grid()
        EmbreeScene, TriangleMesh = _import_embree()
        scene = EmbreeScene(robust=robust)
        if self._local_vertices is None:
            local = np.ascontiguousarray((self.vertices - self.center).astype(np.float32))
            # each face's plane n . x = d in those local coordinates (float64): the hit
            # distance comes from it (see _K.embree_post)
            fn = self.face_normals.astype(np.float64)
            self._plane_d = np.einsum("ij,ij->i", fn, local[self.faces[:, 0]].astype(np.float64))
            self._local_vertices = local             # what Embree traces (retry checks)
        TriangleMesh(scene, self._local_vertices, self.faces)
        return scene

    # ----------------------------------------------------------------- pickling
    def __getstate__(self):
        state = self.__dict__.copy()
        state["_scene"] = None
        state["_robust_scene"] = None
        state["_local_vertices"] = None     # rebuilt with the scene
        state["_plane_d"] = None
        del state["_lock"]
        if self._heights is not None:       # the mesh is rebuilt from the grid on demand
            state["_vertices"] = state["_faces"] = state["_face_normals"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()
        _TERRAINS.add(self)
        if "_grid_lines" not in state:      # (pickled before the grid-line retry)
            self._grid_lines = (np.empty(0) if self._heights is None else np.array(
                [self._hit_box[0], self._hit_box[2], self._spacing[0], self._spacing[1]]))

    def __repr__(self):
        if self._heights is not None:
            kind = f"heightfield {self._heights.shape[0]}x{self._heights.shape[1]}"
        else:
            kind = f"mesh {self._faces.shape[0]} triangles"
        return f"Terrain({kind}, backend={self.backend!r})"

    # ----------------------------------------------------------------- raycasts
    def raycast(self, origins, directions, max_distance=np.inf, out=None, backend=None):
        """First hit of each ray with the ground.

        ``origins``, ``directions``: C-contiguous ``(n, 3)``, both float32 (default) or both
        float64 (far from the world origin); directions need not be unit, a zero one
        (``|d| <= 1e-15``) is a miss on both backends.
        ``max_distance``: one number >= 0 (inf allowed) or an ``(n,)`` array of the rays' dtype
        (heightfield: a hit is one whose reported distance is ``<= max_distance``; Embree: to
        a few float32 ulps, see the module docstring).
        ``out``: optional ``(hit, point, normal, distance)`` buffers -- bool ``(n,)``, ``(n, 3)``,
        ``(n, 3)``, ``(n,)`` in the rays' dtype -- written in place and returned; otherwise new
        arrays are returned.  ``backend``: override the terrain's default for this call.
        Non-finite origins or directions, NaN or negative max distances raise ``ValueError``
        before any write, as do (Embree) origins beyond float32 range of the terrain's centre.
        """
        dt, n = V.point_pair("origins", origins, "directions", directions)
        if isinstance(max_distance, np.ndarray) and max_distance.ndim == 0:
            max_distance = max_distance.item()      # a 0-d array is one number
        if isinstance(max_distance, np.ndarray):
            maxd = V.array("max_distance", max_distance, (n,), dt)
            if not bool((maxd >= 0).all()):
                raise ValueError("max_distance: contains NaN or negative values; pass values >= 0 (inf allowed)")
        else:
            if isinstance(max_distance, bool) or not isinstance(max_distance, numbers.Real):
                raise TypeError(f"max_distance: expected a number or an ({n},) array, got {type(max_distance).__name__}")
            m = float(max_distance)
            if math.isnan(m) or m < 0:
                raise ValueError(f"max_distance: expected a number >= 0 (inf allowed), got {m}")
            maxd = np.array([m], dtype=dt)
        be = self.backend if backend is None else backend
        if be == "auto":
            be = "heightfield" if self._heights is not None else "embree"
        if be not in ("embree", "heightfield"):
            raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
        if be == "heightfield" and self._heights is None:
            raise ValueError("backend: 'heightfield' needs a terrain built with Terrain.from_heightfield")
        if be == "heightfield" and n and not bool((directions[:, 1] < 0).all()):
            up = (directions[:, 1] >= 0) & (np.abs(directions).max(axis=1) > 1e-15)
            k = int(np.argmax(up)) if up.any() else -1     # (a zero direction: a miss)
        else:
            k = -1
        if k >= 0:
            warnings.warn(f"directions: ray {k} has no downward component (y >= 0): a height "
                          "grid's y is up, so it meets the ground only on its way up a slope; "
                          "for ground probes pass y < 0 (e.g. (0, -1, 0))", stacklevel=2)
        if out is None:
            out = RayHits(np.empty(n, np.bool_), np.empty((n, 3), dt), np.empty((n, 3), dt),
                          np.empty(n, dt))
        else:
            if not isinstance(out, tuple) or len(out) != 4:
                raise TypeError("out: expected a tuple (hit, point, normal, distance) of arrays")
            out = RayHits(*out)
            V.array("out.hit", out.hit, (n,), np.bool_, writable=True)
            V.array("out.point", out.point, (n, 3), dt, writable=True)
            V.array("out.normal", out.normal, (n, 3), dt, writable=True)
            V.array("out.distance", out.distance, (n,), dt, writable=True)
            if _K.outputs_overlap(*out, origins, directions, maxd):
                V.no_alias([("out.hit", out.hit), ("out.point", out.point),
                            ("out.normal", out.normal), ("out.distance", out.distance)],
                           [("origins", origins), ("directions", directions),
                            ("max_distance", maxd)])
        if n == 0:
            return out
        if be == "heightfield":
            if _nonfinite(origins, directions):
                raise ValueError("origins/directions: contain NaN or inf; pass finite rays")
            _K.hf_raycast(self._heights, self._grid, origins, directions, maxd, *out)
            return out
        scene = self._embree()
        o32 = np.empty((n, 3), np.float32)
        d32 = np.empty((1 if _K.same_rows(directions) else n, 3), np.float32)
        tfar = np.empty(n, np.float32)
        valid = np.empty(n, np.bool_)
        c = self.center
        perm = slot = _NO_SLOT
        if n >= _SORT_MIN_RAYS:
            # trace in ground order (see _K.coherent_order); embree_post restores call order
            it = np.int32 if n < 2 ** 31 else np.int64
            perm, slot = np.empty(n, it), np.empty(n, it)
            if not _K.coherent_order(origins, c[0], c[2], self._local_lo, self._local_hi, _SORT_CELLS,
                                     np.empty(_SORT_CELLS * _SORT_CELLS + 1, np.int64), perm, slot):
                perm = slot = _NO_SLOT
        if _K.ray_prep(origins, directions, maxd, c[0], c[1], c[2], o32, d32, tfar, valid, slot):
            if _nonfinite(origins, directions):
                raise ValueError("origins/directions: contain NaN or inf; pass finite rays")
            raise ValueError("origins: some lie farther from the terrain than float32 (which Embree "
                             "traces in) holds (~3.4e38 per axis); use backend='heightfield' or nearer origins")
        # primID only: Embree leaves ``tfar`` (the max distance) as it was, and embree_post
        # computes each hit's distance itself
        prim = scene.run(o32, d32, dists=tfar)
        tf = tfar
        grid = self._heights is not None
        down = d32.shape[0] == 1 and d32[0, 0] == 0 and d32[0, 2] == 0     # straight up/down
        tf0 = tf.copy() if grid and not down else None    # the max distances (see below)
        # hits the plain scene may have found past a leak (see _K.embree_suspect_hits):
        # retried below with the misses, for a nearer hit.  None for rays straight up or
        # down: they cross a grid once, so a leak there is a miss
        sus_sel = _NO_IDX
        if grid and not down:
            args = (valid, prim, o32, d32, tf, self.face_normals, self._plane_d, self._grid_lines)
            m = _K.embree_suspect_hits(*args, _NO_IDX, _NO_KEEP)
            if m:
                sus_sel, sus_keep = np.empty(m, np.int64), np.empty((m, 4), np.float64)
                _K.embree_suspect_hits(*args, sus_sel, sus_keep)
        # misses over the terrain get a second look in the robust scene (a grid's plain one
        # lets rays through at shared edges and vertices; a mesh's main scene is the robust
        # one, so it goes straight to the nudges), then, for what is still missed there,
        # nudged to one side and to the other (robust Embree, too, leaks at shared vertices:
        # 2 of 325,000 rays aimed at the vertices and edges of rough ground, one side alone)
        for nudge in ((0.0,) if grid else ()) + (self._nudge, -self._nudge):
            args = (valid, prim, o32, d32, tf, self._local_lo, self._local_hi, nudge)
            m = _K.embree_retry_prep(*args, _NO_IDX, _NO_ROWS)
            if not m:
                break
            idx = np.empty(m, np.int64)
            o_r = np.empty((m, 3), np.float32)
            _K.embree_retry_prep(*args, idx, o_r)
            r2 = self._embree_robust().run(o_r, d32 if d32.shape[0] == 1 else d32[idx],
                                           dists=tf[idx].copy(), output=1)
            if nudge == 0.0:
                _K.embree_retry_take(idx, r2["primID"], prim)    # the robust scene's own answer
            else:
                # the nudged ray may also hit a triangle the original ray only passes near:
                # keep a retried hit only where the original ray meets that triangle
                _K.embree_retry_accept(idx, r2["primID"], o32, d32, self._local_vertices,
                                       self.faces, prim, tf)
            if sus_sel.shape[0]:
                _K.embree_suspect_recheck(sus_sel, sus_keep, prim, tf, o32, d32,
                                          self.face_normals, self._plane_d, nudge == 0.0)
        if sus_sel.shape[0]:
            _K.embree_suspect_restore(sus_sel, sus_keep, prim, tf)
        # a grid hit just outside its extent (a miss in embree_post) may hide a crossing a
        # little farther on: traced again from just past it (see _K.embree_outside_prep); a
        # ray straight up or down has nothing of the grid behind such a hit
        if tf0 is not None:
            args = (valid, prim, o32, d32, tf, self.face_normals, self._plane_d, self._hit_box)
            m = _K.embree_outside_prep(*args, _NO_IDX, _NO_ROWS, _NO_REST, tf0)
            if m:
                idx, o_r, rest = np.empty(m, np.int64), np.empty((m, 3), np.float32), np.empty(m, np.float32)
                _K.embree_outside_prep(*args, idx, o_r, rest, tf0)
                r2 = self._embree_robust().run(o_r, d32 if d32.shape[0] == 1 else d32[idx],
                                               dists=rest, output=1)
                # kept only where the original ray meets that triangle, within its own max
                # distance (a retry above may have cut tf to the outside hit)
                tf[idx] = tf0[idx]
                _K.embree_retry_accept(idx, r2["primID"], o32, d32, self._local_vertices,
                                       self.faces, prim, tf)
        _K.embree_post(origins, o32, d32, valid, tf, prim, self.face_normals, self._plane_d,
                       self._hit_box, *out, perm)
        return out


def warmup():
    """Compile (or load from the disk cache) every raycast kernel on tiny inputs."""
    t = Terrain.from_heightfield(np.zeros((2, 2), np.float32), 1.0)
    for dt in (np.float32, np.float64):
        # straight down, slanted (Embree's retry checks on a grid) and a miss
        o = np.array([[0.5, 1.0, 0.5], [0.2, 1.0, 0.3], [5.0, 1.0, 5.0]], dt)
        d = np.array([[0.0, -1.0, 0.0], [0.3, -1.0, 0.2], [0.0, -1.0, 0.0]], dt)
        t.raycast(o, d, backend="heightfield")
        t.raycast(o, d, max_distance=np.ones(3, dt), backend="heightfield")
        t.raycast(o, d, backend="embree")
        t.raycast(o, d, max_distance=np.ones(3, dt), backend="embree")
