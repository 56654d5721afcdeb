"""Terrain raycasts: Embree vs the heightfield kernel, precision, edges, pickling, bad input."""
import pickle
import subprocess
import sys

import numpy as np
import pytest

from meep_ik.terrain import RayHits, Terrain, warmup

# random rays here go up as well as down on purpose (the warning has its own test)
pytestmark = pytest.mark.filterwarnings("ignore:directions. ray .* no downward")

F = np.float32


def wavy(n=64, spacing=0.5, origin=(0.0, 0.0, 0.0), seed=0):
    rng = np.random.default_rng(seed)
    x = np.arange(n + 1) * 0.37
    h = np.sin(x)[:, None] * np.cos(0.7 * x)[None, :] * 1.5 + rng.normal(0, 0.05, (n + 1, n + 1))
    return Terrain.from_heightfield(h.astype(F), spacing, origin)


def dem(vertical="scaled"):
    """The Jacksboro fault DEM with 0.5 m cells; heights scaled like the cells ("scaled",
    slopes as in nature, rough but walkable) or left in metres ("raw", cliffs)."""
    cbook = pytest.importorskip("matplotlib.cbook")
    d = cbook.get_sample_data("jacksboro_fault_dem.npz")
    e = d["elevation"].astype(np.float64)
    scale = 0.5 / 74.5 if vertical == "scaled" else 1.0
    return Terrain.from_heightfield(((e - e.min()) * scale).astype(F), 0.5, (-10.0, 3.0, 20.0))


def random_rays(t, m, seed=1, dt=F, down_bias=0.0):
    rng = np.random.default_rng(seed)
    lo, hi = t.bounds
    ext = hi - lo
    o = lo + rng.uniform(-0.1, 1.1, (m, 3)) * ext
    o[:, 1] = lo[1] + rng.uniform(-0.2, 1.5, m) * max(ext[1], 1.0)
    d = rng.normal(size=(m, 3))
    d[:, 1] -= down_bias
    return np.ascontiguousarray(o, dt), np.ascontiguousarray(d, dt)


def off_edges(t, pts, tol=1e-3):
    """Points not within tol (cell units) of a cell edge or diagonal (where normals jump)."""
    u = (pts[:, 0] - t._origin[0]) / t._spacing[0]
    w = (pts[:, 2] - t._origin[2]) / t._spacing[1]
    fu, fw = u - np.floor(u), w - np.floor(w)
    return ((np.minimum(fu, 1 - fu) > tol) & (np.minimum(fw, 1 - fw) > tol)
            & (np.abs(fu - fw) > tol))


def check_agree(t, o, d, maxd=np.inf):
    a = t.raycast(o, d, maxd, backend="heightfield")
    b = t.raycast(o, d, maxd, backend="embree")
    np.testing.assert_array_equal(a.hit, b.hit)
    h = a.hit
    assert h.sum() > 0.1 * len(h)
    scale = max(1.0, float(np.abs(t.bounds).max()))
    np.testing.assert_allclose(a.distance[h], b.distance[h], atol=2e-5 * scale * 10)
    np.testing.assert_allclose(a.point[h], b.point[h], atol=2e-5 * scale * 10)
    for r in (a, b):
        ln = np.linalg.norm(r.normal[h].astype(np.float64), axis=1)
        np.testing.assert_allclose(ln, 1.0, atol=1e-6)
        assert (np.einsum("ij,ij->i", r.normal[h].astype(np.float64), d[h].astype(np.float64)) <= 1e-6).all()
        assert np.isfinite(r.normal).all() and np.isfinite(r.point).all()
        assert (r.normal[~h] == 0).all() and np.isinf(r.distance[~h]).all()
    k = h & off_edges(t, a.point)
    assert np.abs(a.normal[k] - b.normal[k]).max() <= 1e-4
    return a, b


# ------------------------------------------------------------------ agreement
@pytest.mark.parametrize("down_bias", [0.0, 3.0])
def test_backends_agree_random_rays_synthetic(down_bias):
    t = wavy()
    o, d = random_rays(t, 20000, down_bias=down_bias)
    check_agree(t, o, d)
    check_agree(t, o, d, 2.0)


@pytest.mark.parametrize("vertical", ["scaled", "raw"])
def test_backends_agree_on_real_dem(vertical):
    t = dem(vertical)
    o, d = random_rays(t, 30000, seed=7, down_bias=1.0)
    a, b = check_agree(t, o, d)
    # downward foot rays everywhere on the DEM: all hit, normals up
    rng = np.random.default_rng(3)
    lo, hi = t.bounds
    m = 20000
    o2 = np.empty((m, 3), F)
    o2[:, 0] = rng.uniform(lo[0], hi[0], m)
    o2[:, 2] = rng.uniform(lo[2], hi[2], m)
    o2[:, 1] = hi[1] + 1.0
    d2 = np.zeros((m, 3), F)
    d2[:, 1] = -1.0
    a, b = check_agree(t, o2, d2)
    assert a.hit.all() and (a.normal[:, 1] > 0).all()


def _brute_first_hit(t, o, d, tmax):
    """Float64 Moller-Trumbore against every triangle of ``t`` (the slow, obvious truth).
    Returns the first-hit distance (inf: none) and a mask of rays that pass within 1e-6
    (barycentric) of some triangle's edge, where either answer is right."""
    V, Fc = t.vertices, t.faces
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    v0 = V[Fc[:, 0]]
    e1, e2 = V[Fc[:, 1]] - v0, V[Fc[:, 2]] - v0
    p = np.cross(d[:, None], e2[None])
    with np.errstate(all="ignore"):
        inv = 1.0 / np.einsum("fj,nfj->nf", e1, p)
        s = o[:, None] - v0[None]
        u = np.einsum("nfj,nfj->nf", s, p) * inv
        q = np.cross(s, e1[None])
        v = np.einsum("nfj,nj->nf", q, d) * inv
        tt = np.einsum("nfj,fj->nf", q, e2) * inv
    m = np.minimum(np.minimum(u, v), 1 - u - v)
    in_range = (tt >= -1e-9) & (tt <= tmax[:, None] + 1e-9)
    first = np.where((m >= 0) & in_range, tt, np.inf).min(1)
    return first, ((np.abs(m) < 1e-6) & in_range).any(1)


def test_both_backends_match_a_float64_brute_force():
    """Random small grids and rays (axis-aligned components, rays along grid lines, short
    max distances included) against the brute force: an independent truth for both."""
    rng = np.random.default_rng(21)
    for trial in range(12):
        nx, nz = rng.integers(2, 9, 2)
        h = rng.normal(0, rng.uniform(0.01, 3), (nx, nz))
        sp = rng.uniform(0.2, 2.0, 2)
        t = Terrain.from_heightfield(h, sp, rng.uniform(-5, 5, 3))
        lo, hi = t.bounds
        m = 1500
        o = lo + rng.uniform(-0.3, 1.3, (m, 3)) * np.maximum(hi - lo, 1.0)
        d = rng.normal(size=(m, 3))
        kind = rng.integers(0, 5, m)
        d[kind == 1, 0] = 0.0
        d[kind == 2, 2] = 0.0
        d[kind == 3, 1] = 0.0
        d[kind == 4, 0] = 0.0                       # along a grid line x = const
        o[kind == 4, 0] = lo[0] + rng.integers(0, nx, np.count_nonzero(kind == 4)) * sp[0]
        tmax = np.where(rng.random(m) < 0.5, np.inf, rng.uniform(0, 10, m))
        dt = F if trial % 2 else np.float64           # both ray dtypes
        o, d, tmax = o.astype(dt), d.astype(dt), tmax.astype(dt)
        want, edge = _brute_first_hit(t, o.astype(np.float64), d.astype(np.float64),
                                      tmax.astype(np.float64))
        for be in ("heightfield", "embree"):
            r = t.raycast(o, d, tmax, backend=be)
            got = np.where(r.hit, r.distance, np.inf)
            ok = ~edge
            np.testing.assert_array_equal(np.isinf(got[ok]), np.isinf(want[ok]), err_msg=be)
            both = ok & np.isfinite(want)
            assert both.sum() > 100
            np.testing.assert_allclose(got[both], want[both], rtol=1e-4, atol=1e-4, err_msg=be)


def test_vertical_rays_match_embree_and_heights():
    t = wavy()
    lo, hi = t.bounds
    g = np.linspace(lo[0], hi[0], 101)
    X, Z = np.meshgrid(g, g, indexing="ij")
    o = np.stack([X.ravel(), np.full(X.size, 10.0), Z.ravel()], 1).astype(F)
    for sign in (-1.0, 1.0):  # down from above, up from below
        oo = o.copy()
        oo[:, 1] = -10.0 if sign > 0 else 10.0
        d = np.zeros_like(oo)
        d[:, 1] = sign
        a, b = check_agree(t, oo, d)
        far = (X.ravel() == hi[0]) | (Z.ravel() == hi[2])  # the half-open far border
        np.testing.assert_array_equal(a.hit, ~far)
        assert (np.sign(a.normal[a.hit, 1]) == -sign).all()   # facing the ray
    # at grid vertices the hit height is the sample itself
    ii = np.arange(0, 64, 4)
    I, K = np.meshgrid(ii, ii, indexing="ij")
    ov = np.stack([I.ravel() * 0.5, np.full(I.size, 10.0), K.ravel() * 0.5], 1).astype(F)
    dv = np.tile(np.array([0, -1, 0], F), (len(ov), 1))
    for be in ("embree", "heightfield"):
        r = t.raycast(ov, dv, backend=be)
        assert r.hit.all()
        np.testing.assert_allclose(r.point[:, 1], t.heights[I.ravel(), K.ravel()], atol=2e-6)


@pytest.mark.parametrize("tilt", [5e-324, 1e-300, 1e-251, 1e-249, 1e-200, 1e-30, 1e-12])
def test_nearly_vertical_rays_agree_with_vertical_ones(tilt):
    """Rays tilted by ``tilt`` take the walk, not the one-cell vertical path, and must land
    where the vertical ray does: tilts on both sides of the walk's 1e-250 cutoff (below it a
    direction component counts as parallel to its cell boundaries), denormal ones included,
    in float64 rays (float32 has no such tilts); origins on grid lines among them."""
    t = wavy()
    lo, hi = t.bounds
    rng = np.random.default_rng(5)
    m = 4000
    o = np.stack([rng.uniform(lo[0], hi[0], m), np.full(m, 10.0), rng.uniform(lo[2], hi[2], m)], 1)
    o[::2, 0] = lo[0] + 0.5 * rng.integers(1, 64, m // 2)       # on inner grid lines x = const
    o[::3, 2] = lo[2] + 0.5 * rng.integers(1, 64, len(o[::3]))  # and z = const
    down = np.tile([0.0, -1.0, 0.0], (m, 1))
    tilted = down.copy()
    tilted[:, 0] = tilt * rng.choice([-1.0, 1.0], m)
    tilted[:, 2] = tilt * rng.choice([-1.0, 0.0, 1.0], m)
    a = t.raycast(o, down, backend="heightfield")
    b = t.raycast(o, tilted, backend="heightfield")
    assert a.hit.all()
    np.testing.assert_array_equal(a.hit, b.hit)
    np.testing.assert_allclose(b.distance, a.distance, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.point, a.point, rtol=0, atol=1e-9)
    # on a grid line the ray runs along an edge: either side's triangle is the right normal
    off = np.ones(m, bool)
    off[::2] = off[::3] = False
    np.testing.assert_allclose(b.normal[off], a.normal[off], rtol=0, atol=1e-9)


def test_no_misses_on_shared_edges_and_vertices():
    """Rays exactly through grid vertices, edge midpoints and diagonals, vertical and slanted."""
    t = wavy(n=32, spacing=1.0)
    nx = 33
    s = np.arange(0.5, nx - 1, 0.5)               # interior vertices and edge midpoints
    X, Z = np.meshgrid(s, s, indexing="ij")
    pts = np.stack([X.ravel(), Z.ravel()], 1)
    dg = np.arange(0.25, nx - 1, 1.0)              # points on cell diagonals
    pts = np.concatenate([pts, np.stack([dg, dg], 1), np.stack([dg + 1, dg + 1], 1)[:-1]])
    rng = np.random.default_rng(5)
    for slope in (0.0, 0.3, 1.0):
        m = len(pts)
        dirs = np.zeros((m, 3))
        dirs[:, 1] = -1.0
        dirs[:, [0, 2]] = slope * rng.choice([-1.0, 0.0, 1.0], (m, 2))
        # aim each ray to pass exactly over the point at the surface height there
        h = t.raycast(np.stack([pts[:, 0], np.full(m, 10.0), pts[:, 1]], 1).astype(F),
                      np.tile(np.array([0, -1, 0], F), (m, 1)), backend="embree")
        assert h.hit.all()
        target = np.stack([pts[:, 0], h.point[:, 1], pts[:, 1]], 1)
        o = (target - 5.0 * dirs).astype(F)
        d = dirs.astype(F)
        for be in ("embree", "heightfield"):
            r = t.raycast(o, d, backend=be)
            assert r.hit.all(), f"{be}: {np.count_nonzero(~r.hit)} misses on shared edges"
    # the same for a general mesh (trimesh's regular grid is not needed: use our own faces)
    mesh = Terrain.from_mesh(t.vertices, t.faces)
    o = np.stack([pts[:, 0], np.full(len(pts), 10.0), pts[:, 1]], 1).astype(F)
    r = mesh.raycast(o, np.tile(np.array([0, -1, 0], F), (len(o), 1)))
    assert r.hit.all()


def test_vertex_retry_never_invents_a_hit():
    """The nudged second Embree look (for rays slipping through shared vertices) must not
    turn a ray that passes *near* the ground into a hit: the heightfield says miss, so must
    Embree.  A ray descending over a flat grid that leaves it 6 um above the far edge: the
    2e-6 x size sideways nudge (18 um here) would drop it below that edge."""
    t = Terrain.from_heightfield(np.zeros((10, 10), F), 1.0)
    o = np.array([[4.5, 8.5e-3 + 6e-6, 8.5]], F)
    d = np.array([[0.0, -1e-3, -1.0]], F)
    for be in ("heightfield", "embree"):
        r = t.raycast(o, d, backend=be)
        assert not r.hit[0], (be, r.distance[0])
    # and rays that really pass through grid vertices still hit (the retry's purpose)
    r = t.raycast(np.array([[3.0, 1.0, 3.0]], F), np.array([[1.0, -1.0, 1.0]], F), backend="embree")
    assert r.hit[0] and abs(r.distance[0] - np.sqrt(3.0)) < 1e-5


def test_backends_agree_on_real_dem_many_random_rays():
    """Rare disagreements show only in large batches (seen: 1 in ~300,000 random rays, the
    Embree retry hitting a triangle the ray misses by 2-700 float32 ulps)."""
    t = dem("scaled")
    o, d = random_rays(t, 300000, seed=0)
    a = t.raycast(o, d, backend="heightfield")
    b = t.raycast(o, d, backend="embree")
    assert np.count_nonzero(a.hit != b.hit) == 0


def test_max_distance_scalar_and_per_ray():
    t = Terrain.from_heightfield(np.zeros((3, 3), F), 1.0)
    o = np.array([[0.5, 2.0, 0.5], [1.5, 2.0, 1.5], [1.0, 0.5, 1.0]], F)
    d = np.tile(np.array([0, -2.0, 0], F), (3, 1))       # not unit: distances are metres
    for be in ("embree", "heightfield"):
        r = t.raycast(o, d, 1.9, backend=be)
        np.testing.assert_array_equal(r.hit, [False, False, True])
        r = t.raycast(o, d, np.array([2.0, 1.0, 0.4], F), backend=be)
        np.testing.assert_array_equal(r.hit, [True, False, False])
        np.testing.assert_allclose(r.distance[0], 2.0, atol=1e-6)
        r = t.raycast(o, d, backend=be)
        np.testing.assert_allclose(r.distance, [2.0, 2.0, 0.5], atol=1e-6)


def test_recentring_keeps_precision_far_from_origin():
    far = (1.0e6, 250.0, -2.0e6)
    t = wavy(origin=far)
    o, d = random_rays(t, 5000, dt=np.float64, down_bias=2.0)
    a = t.raycast(o, d, backend="heightfield")
    b = t.raycast(o, d, backend="embree")
    np.testing.assert_array_equal(a.hit, b.hit)
    assert a.hit.sum() > 1000
    assert a.point.dtype == np.float64
    # float32 at 2e6 has 0.25 m steps: without recentring the error would be that large
    assert np.abs(a.distance[a.hit] - b.distance[a.hit]).max() < 2e-3


def test_heights_far_from_zero_are_recentred_before_the_float32_cast():
    """Elevations of 1e5 m would round to 8 mm in float32; hits at grid vertices must land on
    the given (float64) heights on both backends."""
    x = np.arange(33) * 0.37
    h = np.sin(x)[:, None] * np.cos(0.7 * x)[None, :] * 1.5
    for base in (1.0e3, 1.0e5):
        t = Terrain.from_heightfield(h + base, 0.5, (1.0e5, 0.0, -1.0e5))
        I, K = np.meshgrid(np.arange(0, 32, 3), np.arange(0, 32, 3), indexing="ij")
        o = np.stack([1.0e5 + I.ravel() * 0.5, np.full(I.size, base + 10.0),
                      -1.0e5 + K.ravel() * 0.5], 1)
        d = np.tile([0.0, -1.0, 0.0], (len(o), 1))
        for be in ("heightfield", "embree"):
            r = t.raycast(o, d, backend=be)
            assert r.hit.all()
            np.testing.assert_allclose(r.point[:, 1], h[I.ravel(), K.ravel()] + base, atol=1e-5)
        np.testing.assert_allclose(t.heights, h + base, atol=1e-6)
        assert np.isclose(t.bounds[0, 1], h.min() + base)


def test_from_mesh_accepts_trimesh_and_matches_heightfield():
    trimesh = pytest.importorskip("trimesh")
    t = wavy(n=24)
    tm = trimesh.Trimesh(t.vertices, t.faces, process=False)
    m = Terrain.from_mesh(tm)
    assert m.backend == "embree" and not m.is_heightfield
    o, d = random_rays(t, 5000, down_bias=1.0)
    a = t.raycast(o, d)
    b = m.raycast(o, d)
    np.testing.assert_array_equal(a.hit, b.hit)
    k = a.hit & off_edges(t, a.point)
    assert np.abs(a.normal[k] - b.normal[k]).max() <= 1e-4
    # a closed mesh from below: box, normals face the ray
    box = trimesh.creation.box((2, 2, 2))
    bt = Terrain.from_mesh(box)
    r = bt.raycast(np.array([[0, 0, 0], [0, 5, 0]], F), np.array([[0, 1, 0], [0, -1, 0]], F))
    assert r.hit.all()
    np.testing.assert_allclose(r.normal, [[0, -1, 0], [0, 1, 0]], atol=1e-6)
    np.testing.assert_allclose(r.distance, [1, 4], atol=1e-6)


def test_max_distance_as_a_0d_array_is_one_number():
    """Documented as "one number"; a 0-d array was refused naming shape (2,) (review)."""
    t = Terrain.from_heightfield(np.zeros((4, 4), F), 1.0)
    o = np.array([[1.0, 1.0, 1.0], [2.0, 3.0, 2.0]], F)
    d = np.tile(np.array([0.0, -1.0, 0.0], F), (2, 1))
    for be in ("heightfield", "embree"):
        a = t.raycast(o, d, max_distance=np.array(2.0), backend=be)
        b = t.raycast(o, d, max_distance=2.0, backend=be)
        assert a.hit.tolist() == b.hit.tolist() == [True, False]
        assert np.array_equal(a.distance, b.distance)
    with pytest.raises(ValueError, match="max_distance: expected a number >= 0"):
        t.raycast(o, d, max_distance=np.array(-1.0))


def test_out_buffers_written_in_place():
    t = wavy(n=8)
    o, d = random_rays(t, 100, down_bias=2.0)
    out = (np.empty(100, np.bool_), np.empty((100, 3), F), np.empty((100, 3), F), np.empty(100, F))
    r = t.raycast(o, d, out=out)
    assert isinstance(r, RayHits)
    for x, y in zip(r, out):
        assert x is y
    ref = t.raycast(o, d)
    for x, y in zip(ref, out):
        np.testing.assert_array_equal(x, y)
    empty = t.raycast(np.empty((0, 3), F), np.empty((0, 3), F))
    assert empty.hit.shape == (0,)


# ------------------------------------------------------------------ pickling
_CHILD = r"""
import pickle, sys
import numpy as np
t, o, d = pickle.loads(sys.stdin.buffer.read())
assert t._scene is None
res = {be: tuple(t.raycast(o, d, backend=be)) for be in ("embree", "heightfield") if be == "embree" or t.is_heightfield}
sys.stdout.buffer.write(pickle.dumps(res))
"""


@pytest.mark.parametrize("kind", ["heightfield", "mesh"])
def test_pickle_round_trip_into_another_process(kind):
    t = wavy(n=16)
    if kind == "mesh":
        t = Terrain.from_mesh(t.vertices, t.faces)
    o, d = random_rays(t, 500, down_bias=1.0)
    t.raycast(o, d, backend="embree")          # the scene exists here ...
    assert t._scene is not None
    blob = pickle.dumps((t, o, d))             # ... and is not pickled
    p = subprocess.run([sys.executable, "-c", _CHILD], input=blob, capture_output=True, timeout=120)
    assert p.returncode == 0, p.stderr.decode()
    res = pickle.loads(p.stdout)
    for be, got in res.items():
        want = t.raycast(o, d, backend=be)
        for x, y in zip(want, got):
            np.testing.assert_array_equal(x, y)
    t2 = pickle.loads(blob)[0]
    assert t2._scene is None and t2.backend == t.backend


# ------------------------------------------------------------------ bad input
def test_bad_construction_rules():
    with pytest.raises(ValueError, match="heights: contains NaN"):
        Terrain.from_heightfield(np.array([[0, np.nan], [0, 0]], F), 1.0)
    with pytest.raises(ValueError, match="heights: needs at least 2 x 2"):
        Terrain.from_heightfield(np.zeros((1, 5), F), 1.0)
    with pytest.raises(ValueError, match="heights: expected shape"):
        Terrain.from_heightfield(np.zeros(5, F), 1.0)
    with pytest.raises(ValueError, match="spacing"):
        Terrain.from_heightfield(np.zeros((2, 2), F), 0.0)
    with pytest.raises(ValueError, match="spacing"):
        Terrain.from_heightfield(np.zeros((2, 2), F), (1.0, -1.0))
    with pytest.raises(ValueError, match="origin"):
        Terrain.from_heightfield(np.zeros((2, 2), F), 1.0, origin=(0, 0))
    # spacings and slopes whose squares float64 cannot hold (found by a review: spacing
    # 1e-300 gave hits with zero normals): an error, not bad hits
    hills = np.array([[0.0, 1.0], [0.2, 0.4]], F)
    for sp in (1e-300, (1.0, 1e-151)):
        with pytest.raises(ValueError, match="spacing: slopes up to"):
            Terrain.from_heightfield(hills, sp)
    # what the heightfield kernel holds but Embree's float32 does not (spacing 1e-20: every
    # ray missed; 1e-45: the mesh collapsed; slopes 1e16+): Embree names itself
    o = np.array([[0.5, 5.0, 0.25]])
    down = np.array([[0.0, -1.0, 0.0]])
    for sp, h in ((1e-20, hills * 1e-20), (1e-45, hills), (1.0, hills * 1e17)):
        t = Terrain.from_heightfield(h, sp)
        r = t.raycast(o * [sp, h.max() + 1.0, sp], down, backend="heightfield")
        assert r.hit[0] and abs(np.linalg.norm(r.normal[0]) - 1.0) < 1e-6, sp
        with pytest.raises(ValueError, match="backend: Embree cannot trace this grid"):
            t.raycast(o * [sp, h.max() + 1.0, sp], down, backend="embree")
        with pytest.raises(ValueError, match="backend: Embree cannot trace this grid"):
            Terrain.from_heightfield(h, sp, backend="embree")     # asked for: refused up front
    tiny = Terrain.from_heightfield(hills * 1e-17, 1e-17)     # both backends still fine
    for be in ("heightfield", "embree"):
        r = tiny.raycast(o * [1e-17, 1.0, 1e-17], down, backend=be)
        assert r.hit[0] and abs(np.linalg.norm(r.normal[0]) - 1.0) < 1e-6, be
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 1]], float)
    with pytest.raises(ValueError, match="faces: the mesh is empty"):
        Terrain.from_mesh(v, np.empty((0, 3), np.int32))
    with pytest.raises(ValueError, match="vertices"):
        Terrain.from_mesh(np.empty((0, 3)), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="every triangle is degenerate"):
        Terrain.from_mesh(v, np.array([[0, 1, 1], [2, 2, 2]]))
    with pytest.raises(ValueError, match="faces: indices"):
        Terrain.from_mesh(v, np.array([[0, 1, 3]]))
    with pytest.raises(TypeError, match="faces: expected an integer"):
        Terrain.from_mesh(v, np.array([[0.0, 1.0, 2.0]]))
    with pytest.raises(ValueError, match="vertices: contains NaN"):
        Terrain.from_mesh(np.array([[0, 0, 0], [1, np.nan, 0], [0, 0, 1]]), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="backend"):
        Terrain.from_mesh(v, np.array([[0, 1, 2]]), backend="heightfield")
    with pytest.raises(ValueError, match="backend"):
        Terrain.from_heightfield(np.zeros((2, 2), F), 1.0, backend="optix")
    # degenerate triangles are dropped, the rest still works
    v4 = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 1], [2, 0, 0]], float)
    m = Terrain.from_mesh(v4, np.array([[0, 2, 1], [0, 1, 3], [1, 1, 2]]))
    assert m.faces.shape == (1, 3)
    r = m.raycast(np.array([[0.2, 1, 0.2]], F), np.array([[0, -1, 0]], F))
    assert r.hit[0] and np.isfinite(r.normal).all()


def _buffers(n, dt=F):
    return (np.ones(n, np.bool_), np.full((n, 3), 7, dt), np.full((n, 3), 7, dt), np.full(n, 7, dt))


@pytest.mark.parametrize("backend", ["embree", "heightfield"])
def test_bad_ray_rules_leave_buffers_unchanged(backend):
    t = wavy(n=8)
    n = 4
    o = np.tile(np.array([1.0, 5.0, 1.0], F), (n, 1))
    d = np.tile(np.array([0.0, -1.0, 0.0], F), (n, 1))
    cases = [
        (dict(origins=o.astype(np.float64), directions=d), TypeError, "directions"),
        (dict(origins=o[:3], directions=d), ValueError, "directions: has 4 rows"),
        (dict(origins=o[:, :2].copy(), directions=d), ValueError, "origins: expected shape"),
        (dict(origins=np.asfortranarray(np.ones((n, 3), F))[::1, :], directions=d[::-1]), ValueError, "C-contiguous"),
        (dict(origins=np.where(np.arange(n)[:, None] == 2, np.nan, o).astype(F), directions=d), ValueError, "NaN"),
        (dict(origins=o, directions=np.where(np.arange(n)[:, None] == 1, np.inf, d).astype(F)), ValueError, "NaN or inf"),
        (dict(origins=o, directions=d, max_distance=-1.0), ValueError, "max_distance"),
        (dict(origins=o, directions=d, max_distance=np.full(n, np.nan, F)), ValueError, "NaN"),
        (dict(origins=o, directions=d, max_distance=np.ones(3, F)), ValueError, "max_distance"),
        (dict(origins=o, directions=d, max_distance="far"), TypeError, "max_distance"),
    ]
    for kw, exc, msg in cases:
        buf = _buffers(n)
        before = [b.copy() for b in buf]
        with pytest.raises(exc, match=msg):
            t.raycast(out=buf, backend=backend, **kw)
        for b, c in zip(buf, before):
            np.testing.assert_array_equal(b, c)
    # bad out buffers
    buf = _buffers(n)
    ro = buf[1].copy()
    ro.flags.writeable = False
    for bad, msg in [((buf[0], ro, buf[2], buf[3]), "read-only"),
                     ((buf[0], buf[1], buf[1], buf[3]), "shares memory"),
                     ((buf[0], o, buf[2], buf[3]), "shares memory"),
                     ((buf[0].astype(np.int8), buf[1], buf[2], buf[3]), "out.hit"),
                     ((buf[0], buf[1], buf[2]), "tuple")]:
        before = [b.copy() for b in buf]
        with pytest.raises((TypeError, ValueError), match=msg):
            t.raycast(o, d, out=bad, backend=backend)
        for b, c in zip(buf, before):
            np.testing.assert_array_equal(b, c)
    with pytest.raises(ValueError, match="backend"):
        t.raycast(o, d, backend="optix")


@pytest.mark.parametrize("backend", ["embree", "heightfield"])
def test_zero_direction_is_a_documented_miss(backend):
    t = wavy(n=8)
    o = np.array([[1.0, 5.0, 1.0], [1.0, 5.0, 1.0], [1.0, 0.0, 1.0]], F)
    d = np.array([[0.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 0.0]], F)
    r = t.raycast(o, d, backend=backend)
    np.testing.assert_array_equal(r.hit, [False, True, False])
    assert (r.normal[[0, 2]] == 0).all() and np.isinf(r.distance[[0, 2]]).all()
    assert np.isfinite(r.normal).all() and np.isfinite(r.point).all()
    # |d| <= 1e-15 counts as zero on both backends (the heightfield used to trace tiny
    # vertical directions that Embree's path drops)
    for dt in (F, np.float64):
        tiny = np.array([[0.0, -1e-20, 0.0], [0.0, -1e-38, 0.0], [0.0, -1e-14, 0.0]], dt)
        r = t.raycast(np.tile(o[1].astype(dt), (3, 1)), tiny, backend=backend)
        np.testing.assert_array_equal(r.hit, [False, False, True])


def test_heightfield_backend_needs_a_heightfield():
    t = wavy(n=4)
    m = Terrain.from_mesh(t.vertices, t.faces)
    with pytest.raises(ValueError, match="heightfield"):
        m.raycast(np.zeros((1, 3), F), np.ones((1, 3), F), backend="heightfield")


def test_missing_embreex_gives_a_clear_error(monkeypatch):
    t = wavy(n=4)
    monkeypatch.setitem(sys.modules, "embreex", None)
    monkeypatch.setitem(sys.modules, "embreex.rtcore_scene", None)
    monkeypatch.setitem(sys.modules, "embreex.mesh_construction", None)
    o = np.zeros((1, 3), F)
    d = np.array([[0, -1, 0]], F)
    t.raycast(o, d)                             # the heightfield path needs no Embree
    with pytest.raises(ImportError, match="pip install embreex"):
        t.raycast(o, d, backend="embree")


def test_warmup_runs():
    warmup()


def test_embree_ground_order_tracing_returns_call_order_bit_for_bit(monkeypatch):
    """Large Embree batches are traced in ground order; the results must not depend on it."""
    import meep_ik.terrain as T

    rng = np.random.default_rng(5)
    ground = Terrain.from_heightfield(rng.random((65, 65)).astype(np.float32), 0.5, backend="embree")
    n = 20_000
    o = np.column_stack([rng.uniform(-1, 33, n), rng.uniform(1, 3, n), rng.uniform(-1, 33, n)]).astype(np.float32)
    d = rng.normal(size=(n, 3)).astype(np.float32)
    d[:, 1] = -np.abs(d[:, 1]) - 0.2
    d[::97] = 0.0                               # some zero directions (documented misses)
    maxd = rng.uniform(0.5, 5.0, n).astype(np.float32)
    monkeypatch.setattr(T, "_SORT_MIN_RAYS", 1)
    sorted_ = ground.raycast(o, d, maxd)
    monkeypatch.setattr(T, "_SORT_MIN_RAYS", 10**12)
    plain = ground.raycast(o, d, maxd)
    for a, b in zip(sorted_, plain):
        assert np.array_equal(a, b)
    assert sorted_.hit.any() and not sorted_.hit.all()


def test_coherent_order_is_a_counting_sort_with_its_inverse():
    """perm lists the rays cell by cell (stable within a cell), slot is its inverse, and rays
    already in ground order are left alone."""
    from meep_ik._kernels import heightfield as K

    rng = np.random.default_rng(11)
    n, g = 5000, 8
    lo, hi = np.zeros(3, np.float32), np.full(3, 8.0, np.float32)
    o = rng.uniform(-1, 9, (n, 3)).astype(np.float32)      # some outside the box: border cells
    counts = np.empty(g * g + 1, np.int64)
    perm, slot = np.empty(n, np.int32), np.empty(n, np.int32)
    assert K.coherent_order(o, 0.0, 0.0, lo, hi, g, counts, perm, slot)
    cell = np.clip(o[:, 0].astype(np.int64), 0, g - 1) * g + np.clip(o[:, 2].astype(np.int64), 0, g - 1)
    assert np.array_equal(np.sort(perm), np.arange(n))
    assert np.array_equal(perm, np.argsort(cell, kind="stable"))
    assert np.array_equal(slot[perm], np.arange(n))
    ordered = np.ascontiguousarray(o[perm])
    assert not K.coherent_order(ordered, 0.0, 0.0, lo, hi, g, counts, perm, slot)


def test_shared_direction_gives_the_bits_of_per_ray_directions(monkeypatch):
    """Rays that all share one direction are traced with one direction row (embreex's (1, 3)
    form); results must equal the per-ray path bit for bit, sorted or not, misses included."""
    from meep_ik._kernels import heightfield as K
    import meep_ik.terrain as T

    rng = np.random.default_rng(8)
    ground = Terrain.from_heightfield(rng.random((65, 65)).astype(np.float32), 0.5, backend="embree")
    n = 6000
    o = np.column_stack([rng.uniform(-2, 34, n), rng.uniform(1, 3, n), rng.uniform(-2, 34, n)]).astype(np.float32)
    d = np.tile(np.array([0.3, -1.0, 0.2], np.float32), (n, 1))
    assert K.same_rows(d) and not K.same_rows(o)
    maxd = rng.uniform(0.5, 5.0, n).astype(np.float32)
    for min_rays in (1, 10**12):                    # ground-order tracing on and off
        monkeypatch.setattr(T, "_SORT_MIN_RAYS", min_rays)
        shared = ground.raycast(o, d, maxd)
        monkeypatch.setattr(K, "same_rows", lambda a: False)
        per_ray = ground.raycast(o, d, maxd)
        monkeypatch.undo()
        for a, b in zip(shared, per_ray):
            assert np.array_equal(a, b)
        assert shared.hit.any() and not shared.hit.all()
    zero = ground.raycast(o[:5], np.zeros((5, 3), np.float32))     # shared zero direction: misses
    assert not zero.hit.any() and np.isinf(zero.distance).all()


def test_no_leaks_at_vertices_and_edges_of_rough_ground():
    """Rays aimed exactly at grid vertices and edge midpoints of rough ground (heights jump up
    to 2 m between 0.5 m cells), at 45 degrees and other slants: every ray that reaches its
    target inside the grid hits, on both backends.  With a single one-sided Embree retry 2 of
    325,000 such rays leaked through; the second, other-sided retry closes that."""
    rng = np.random.default_rng(3)
    h = (rng.random((129, 129)) * 2).astype(F)
    t = Terrain.from_heightfield(h, 0.5)
    s = np.arange(0.25, 63.76, 0.25)                 # vertices and edge midpoints
    X, Z = np.meshgrid(s, s, indexing="ij")
    n = X.size
    ground = t.raycast(np.stack([X.ravel(), np.full(n, 10.0), Z.ravel()], 1).astype(F),
                       np.tile(np.array([0, -1, 0], F), (n, 1)))
    target = np.stack([X.ravel(), ground.point[:, 1], Z.ravel()], 1)
    # rays that start over the grid and reach their target inside it (near the border a
    # ray may legitimately pass over a peak and leave the grid)
    inner = (target[:, 0] > 3) & (target[:, 0] < 60) & (target[:, 2] > 3) & (target[:, 2] < 60)
    for dvec in ([1, -1, 1], [1, -1, 0], [0, -1, 1], [-1, -1, 1], [0.3, -1, 0.7]):
        dv = np.array(dvec, float) / np.linalg.norm(dvec)
        o = (target - 5 * dv).astype(F)
        d = np.tile(dv.astype(F), (n, 1))
        got = {}
        for be in ("embree", "heightfield"):
            r = got[be] = t.raycast(o, d, backend=be)
            assert r.hit[inner].all(), (be, dvec, np.count_nonzero(~r.hit & inner))
        # and at the same crossing.  The plain Embree scene let rays through the ground at a
        # vertex or edge and report ground behind: from below, or, in the vertical plane of a
        # grid line or diagonal, from above after leaking out again (found by a review: 1,000
        # of these 65,000 rays at [0, -1, 1]; a float64 brute force says the heightfield
        # kernel is right on every ray that clearly crosses the ground).  Where the two
        # differ, the ray must nowhere lie clearly under the ground between the two distances
        # (the farther one skipped a crossing: a leak); a ray that touches a peak exactly at
        # a vertex or grazes the ground (within 1e-5) may count the touch or not (a few
        # thousand rays here).
        a, b = got["embree"], got["heightfield"]
        both = a.hit & b.hit
        apart = np.flatnonzero(inner & both)          # (misses have distance inf)
        apart = apart[np.abs(a.distance[apart] - b.distance[apart]) > 1e-3]
        s = np.linspace(0.0, 1.0, 201)[1:-1]
        t0 = np.minimum(a.distance[apart], b.distance[apart])[:, None]
        t1 = np.maximum(a.distance[apart], b.distance[apart])[:, None]
        ts = t0 + 1e-4 + (t1 - t0 - 2e-4) * s
        p = o[apart, None].astype(np.float64) + ts[..., None] * d[apart, None].astype(np.float64)
        below = p[..., 1] - _surface(h, 0.5, p[..., 0], p[..., 2])
        leaked = below.min(axis=1) < -1e-5
        assert not leaked.any(), (dvec, np.count_nonzero(leaked), a.distance[apart][leaked][:5],
                                  b.distance[apart][leaked][:5])
        assert (a.hit == b.hit)[inner].all()


def _surface(h, spacing, x, z):
    """The height of the triangulated grid ``h`` (origin 0) at (x, z), float64: cell (i, k)
    split along its (00, 11) diagonal, as ``Terrain`` builds its mesh."""
    u, w = x / spacing, z / spacing
    i = np.clip(np.floor(u).astype(int), 0, h.shape[0] - 2)
    k = np.clip(np.floor(w).astype(int), 0, h.shape[1] - 2)
    u, w = u - i, w - k
    h = h.astype(np.float64)
    h00, h10, h01, h11 = h[i, k], h[i + 1, k], h[i, k + 1], h[i + 1, k + 1]
    return np.where(u >= w, h00 + u * (h10 - h00) + w * (h11 - h10),
                    h00 + w * (h01 - h00) + u * (h11 - h01))


@pytest.mark.parametrize("shape", [(20, 30), (30, 20), (9, 11), (100, 120)])
def test_vertical_rays_on_the_near_border_hit(shape):
    """The grid covers [x0, x_max) x [z0, z_max): a ray straight down on x == x0 or z == z0
    is inside.  Embree's plain scene missed them on these grid sizes and the retry box,
    shrunk on both sides, never retried them (found by a review); now on the far sides only."""
    h = np.random.default_rng(0).uniform(0, 1, shape).astype(F)
    t = Terrain.from_heightfield(h, 1.0)
    lo, hi = t.bounds
    s = np.array([0.1, 3.5, 7.0, 7.75])
    down = np.tile(np.array([0, -1, 0], F), (4, 1))
    on_x0 = np.stack([np.full(4, lo[0]), np.full(4, 10.0), s], 1).astype(F)
    on_z0 = np.stack([s, np.full(4, 10.0), np.full(4, lo[2])], 1).astype(F)
    mesh = Terrain.from_mesh(t.vertices, t.faces)
    for o in (on_x0, on_z0):
        a = t.raycast(o, down, backend="heightfield")
        b = t.raycast(o, down, backend="embree")
        assert a.hit.all() and b.hit.all() and mesh.raycast(o, down).hit.all()
        np.testing.assert_allclose(b.distance, a.distance, atol=1e-5)


def test_rays_from_below_the_ground_keep_their_hit():
    """A ray that starts under the ground and goes up hits the surface from below: the
    retry of hits from below (for rays let through the ground) finds nothing nearer and
    gives the hit back, at the surface (distance 0.5), on a grid and on a mesh."""
    rng = np.random.default_rng(4)
    t = wavy(n=32, spacing=1.0)
    m = 4000
    xz = rng.uniform(2, 30, (m, 2))
    g = t.raycast(np.stack([xz[:, 0], np.full(m, 10.0), xz[:, 1]], 1).astype(F),
                  np.tile(np.array([0, -1, 0], F), (m, 1))).point
    d = rng.normal(size=(m, 3)) * [0.3, 0, 0.3] + [0, 1, 0]
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(F)
    o = (g - 0.5 * d).astype(F)
    for terrain in (t, Terrain.from_mesh(t.vertices, t.faces)):
        r = terrain.raycast(o, d, backend="embree")
        assert r.hit.all()
        np.testing.assert_allclose(r.distance, 0.5, atol=1e-4)
        assert (np.einsum("ij,ij->i", r.normal, d) < 0).all()      # facing the ray


def _square_grid_mesh(n, y0, xz0, step):
    i, k = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    v = np.column_stack([xz0 + i.ravel() * step, np.full(n * n, y0), xz0 + k.ravel() * step])
    a = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    f = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    return v, f


def test_mesh_rays_at_the_vertices_of_an_upper_layer_hit_it():
    """A general mesh: a platform 3 m over a floor.  Slanted rays aimed at the platform's
    vertices went through it in the plain Embree scene and met the floor from above (no tell:
    681 of 4,050; found by a review).  A mesh is traced in the robust scene: every ray hits
    the platform, at distance 2."""
    vg, fg = _square_grid_mesh(11, 0.0, 0.0, 2.0)
    vd, fd = _square_grid_mesh(11, 3.0, 5.0, 1.0)
    t = Terrain.from_mesh(np.vstack([vg, vd]), np.vstack([fg, fd + len(vg)]))
    tg = np.array([p for j, p in enumerate(vd) if 0 < j // 11 < 10 and 0 < j % 11 < 10])
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = np.radians(rng.uniform(5, 60, len(tg)))
        az = rng.uniform(0, 2 * np.pi, len(tg))
        d = np.column_stack([np.sin(a) * np.cos(az), -np.cos(a), np.sin(a) * np.sin(az)])
        r = t.raycast(tg - 2.0 * d, d)
        assert r.hit.all()
        np.testing.assert_allclose(r.distance, 2.0, atol=1e-5)


def test_mesh_rays_near_its_far_side_are_retried_like_the_near_side():
    """The retry box was shrunk on the far x / z sides for meshes too (a grid's half-open
    rule): rays the plain scene let through near a mesh's max-x side were never retried
    (446 of 3,800 aimed at vertices 1 mm inside it missed; found by a review)."""
    xs = np.array([0.0, 0.001, 5.0, 10.0, 15.0, 19.999, 20.0])
    zs = np.linspace(0.0, 20.0, 21)
    X, Z = np.meshgrid(xs, zs, indexing="ij")
    v = np.column_stack([X.ravel(), np.zeros(X.size), Z.ravel()])
    nz = len(zs)
    a = (np.arange(len(xs) - 1)[:, None] * nz + np.arange(nz - 1)[None, :]).ravel()
    f = np.concatenate([np.stack([a, a + 1, a + nz + 1], 1), np.stack([a, a + nz + 1, a + nz], 1)])
    t = Terrain.from_mesh(v, f)
    # the box itself (a mesh now traced robust would hide a shrunk box from the rays below)
    lo, hi = t.bounds - t.center
    assert (t._local_hi[[0, 2]] > hi[[0, 2]]).all() and (t._local_lo[[0, 2]] < lo[[0, 2]]).all()
    g = Terrain.from_heightfield(np.zeros((21, 21), F), 1.0)           # a grid: far sides shrunk
    glo, ghi = g.bounds - g.center
    assert (g._local_hi[[0, 2]] < ghi[[0, 2]]).all() and (g._local_lo[[0, 2]] < glo[[0, 2]]).all()
    rng = np.random.default_rng(1)
    for x in (0.001, 19.999):
        tg = np.column_stack([np.full(19, x), np.zeros(19), zs[1:-1]])
        for _ in range(40):
            a_ = np.radians(rng.uniform(5, 60, 19))
            az = rng.uniform(0, 2 * np.pi, 19)
            d = np.column_stack([np.sin(a_) * np.cos(az), -np.cos(a_), np.sin(a_) * np.sin(az)])
            r = t.raycast(tg - 2.0 * d, d)
            assert r.hit.all(), (x, np.count_nonzero(~r.hit))


def test_small_real_triangles_of_a_large_mesh_are_kept():
    """Degenerate means no area for the triangle's own size: a 1 cm cube over a 10 km
    ground used to be dropped (the threshold was relative to the whole mesh; found by a
    review), and the ray met the ground."""
    trimesh = pytest.importorskip("trimesh")
    ground_v = np.array([[-5e3, 0, -5e3], [5e3, 0, -5e3], [5e3, 0, 5e3], [-5e3, 0, 5e3]], float)
    ground_f = np.array([[0, 2, 1], [0, 3, 2]])
    box = trimesh.creation.box(extents=(0.01, 0.01, 0.01))
    v = np.vstack([ground_v, np.asarray(box.vertices) + [0.0, 1.0, 0.0]])
    f = np.vstack([ground_f, np.asarray(box.faces) + 4])
    t = Terrain.from_mesh(v, f)
    assert t.faces.shape[0] == 14
    r = t.raycast(np.array([[0.0, 2.0, 0.0]]), np.array([[0.0, -1.0, 0.0]]))
    assert r.hit[0] and abs(r.distance[0] - 0.995) < 1e-5
    # a sliver whose area is rounding is still dropped
    m = Terrain.from_mesh(np.array([[0, 0, 0], [1, 0, 0], [2, 1e-17, 0], [0, 0, 1]], float),
                          np.array([[0, 1, 2], [0, 3, 1]]))
    assert m.faces.shape[0] == 1


def test_a_ray_grazing_a_near_border_edge_then_crossing_inside_hits():
    """Rays nearly parallel to a near border that pass its edge just outside, at ground
    height, enter the grid under the ground and cross the surface a little farther on.
    Embree's float32 test hit the border edge (outside the grid: a miss in embree_post)
    and the crossing behind it was lost (found by a review); the ray is now traced again
    from just past such a hit."""
    rng = np.random.default_rng(1)
    x = np.arange(40)
    h = np.sin(0.3 * x)[:, None] * np.cos(0.2 * x)[None, :] + rng.normal(0, 0.1, (40, 40))
    t = Terrain.from_heightfield(h, 0.5)
    thin = Terrain.from_heightfield(np.random.default_rng(7).normal(0, 0.2, (2, 3000)), (1.0, 0.1))
    for terrain, o, d in ((t, [[-0.05, 0.5, -27.97895381]], [[0.05012048, -0.43465902, 30.0]]),
                          (thin, [[-2.0, 1.5, -700.0]], [[2.00152787, -1.69538727, 831.18455626]])):
        a = terrain.raycast(np.array(o), np.array(d), backend="heightfield")
        b = terrain.raycast(np.array(o), np.array(d), backend="embree")
        assert a.hit[0] and b.hit[0]
        assert abs(a.distance[0] - b.distance[0]) < 1e-5 * a.distance[0]


def test_rays_grazing_the_outer_border_agree():
    """Rays that pass an outer edge of a grid 1-2e-5 above it, on their way out of the grid,
    meet no ground; Embree's float32 edge test accepted a quarter of them (hits just past
    the border; one of the bench's 200,000 slanted rays), the heightfield kernel none.  Both
    backends now count a hit only inside the grid's half-open extent.  Rays just below the
    same edges cross the ground inside the grid: hits on both."""
    rng = np.random.default_rng(12)
    n = 129
    h = (rng.random((n, n)) * 0.5).astype(F)
    t = Terrain.from_heightfield(h, 0.5, (-32.0, 0.0, -32.0))
    lo, hi = t.bounds
    m = 5000
    s = rng.uniform(0.02, 0.98, m) * (hi[0] - lo[0]) + lo[0]       # along each border edge
    g = (s - lo[0]) / 0.5
    i = np.minimum(g.astype(int), n - 2)
    f = g - i
    edges = {(2, 1): h[:, -1], (2, -1): h[:, 0], (0, 1): h[-1, :], (0, -1): h[0, :]}
    for (axis, sign), row in edges.items():
        other = 2 - axis
        y = row[i] * (1 - f) + row[i + 1] * f        # the ground on the border edge
        for above in (1e-5, 2e-5, -2e-5):
            p = np.empty((m, 3))
            p[:, other] = s
            p[:, axis] = hi[axis] if sign > 0 else lo[axis]
            p[:, 1] = y + above
            az = rng.uniform(-1.2, 1.2, m)            # outward, 30 degrees off vertical
            d = np.empty((m, 3))
            d[:, axis] = sign * 0.5 * np.cos(az)
            d[:, other] = 0.5 * np.sin(az)
            d[:, 1] = -np.sqrt(0.75)
            o = (p - 0.3 * d).astype(F)
            a = t.raycast(o, d.astype(F), 1.0, backend="heightfield")
            b = t.raycast(o, d.astype(F), 1.0, backend="embree")
            assert np.array_equal(a.hit, b.hit), (axis, sign, above, np.count_nonzero(a.hit != b.hit))
            assert a.hit.all() if above < 0 else not a.hit.any(), (axis, sign, above)


# ------------------------------------------------------------------ edge cases (review)
@pytest.mark.parametrize("origin, want", [
    ((2.0, 0.0, 0.5), 1.5 * np.sqrt(5.0)),    # starts on the far border, on the ground there
    ((3.0, -2.0, 0.5), 2.5 * np.sqrt(5.0)),   # enters over the far border at ground level
])
def test_touch_on_the_far_border_does_not_end_the_walk(origin, want):
    """A ray that touches the ground exactly on the far (excluded) border, then rises over the
    slope and hits the hill inside the grid: the border touch is outside (a miss there, as in
    Embree), and the walk goes on to the hill; it used to stop at the touch (a miss)."""
    h = np.array([[5.0, 5.0], [1.0, 1.0], [0.0, 0.0]])      # x = 0, 1, 2 (far border at x = 2)
    t = Terrain.from_heightfield(h, 1.0)
    o, d = np.array([origin]), np.array([[-1.0, 2.0, 0.0]])
    for be in ("heightfield", "embree"):
        r = t.raycast(o, d, backend=be)
        assert r.hit[0] and abs(r.distance[0] - want) < 1e-5, be


def test_rays_from_the_far_border_find_their_later_hits():
    """Rays starting exactly on the ground on a far border (exact: heights and positions in
    eighths), going into rough ground: every first hit the brute force finds past the touch,
    the heightfield finds too, at the same distance (it missed nearly all before)."""
    rng = np.random.default_rng(3)
    n = 9
    h = rng.integers(-8, 9, (n, n)) / 8.0
    t = Terrain.from_heightfield(h, 1.0)
    m = 2000
    for axis, row in ((0, h[-1, :]), (2, h[:, -1])):
        s = rng.integers(1, 4 * (n - 1), m) / 4.0
        i = np.minimum(s.astype(int), n - 2)
        f = s - i
        o = np.empty((m, 3))
        o[:, axis] = n - 1
        o[:, 2 - axis] = s
        o[:, 1] = row[i] * (1 - f) + row[i + 1] * f            # exact: on the border's ground
        d = np.empty((m, 3))
        d[:, axis] = -rng.uniform(0.2, 1, m)
        d[:, 2 - axis] = rng.normal(0, 0.5, m)
        d[:, 1] = rng.normal(0.3, 1, m)
        with np.errstate(invalid="ignore"):
            want, _ = _brute_first_hit(t, o, d, np.full(m, np.inf))
        later = np.isfinite(want) & (want > 1e-3)
        assert later.sum() > 80
        r = t.raycast(o, d, backend="heightfield")
        assert r.hit[later].all(), (axis, np.count_nonzero(~r.hit[later]))
        np.testing.assert_allclose(r.distance[later], want[later], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("dt", [np.float32, np.float64])
def test_ray_lying_in_flat_ground_is_a_documented_backend_difference(dt):
    """A ray exactly in a planar part of the surface (a limb lying on flat ground): the
    heightfield reports a hit where its walk first finds it on the surface (distance 0 from
    an origin on it, the grid's entry for one outside), Embree a miss -- as documented."""
    t = Terrain.from_heightfield(np.zeros((5, 5)), 1.0)
    o = np.array([[0.5, 0.0, 0.5], [2.5, 0.0, 2.5], [-1.0, 0.0, 0.5]], dt)
    d = np.array([[1.0, 0.0, 0.3], [0.0, 0.0, 1.0], [1.0, 0.0, 0.3]], dt)
    a = t.raycast(o, d, backend="heightfield")
    assert a.hit.all()
    np.testing.assert_allclose(a.distance, [0.0, 0.0, np.hypot(1.0, 0.3)], rtol=1e-6)
    np.testing.assert_allclose(a.normal, np.tile([0.0, 1.0, 0.0], (3, 1)))
    b = t.raycast(o, d, backend="embree")
    assert not b.hit.any()


@pytest.mark.parametrize("dt", [np.float32, np.float64])
def test_max_distance_equal_to_the_reported_distance_still_hits(dt):
    """Heightfield: a hit at reported distance D is a hit with max_distance = D (the walk used
    to end its last piece at max_distance and test the surface there: ~40% of random hits
    missed), and with any max_distance the result is the unlimited one cut at it."""
    h = np.array([[0.0, 0.3, 0.1], [0.2, -0.4, 0.5], [0.1, 0.0, -0.2]])
    t = Terrain.from_heightfield(h, 1.0)
    o = np.array([[0.3, 2.0, 0.4], [0.7, 2.0, 1.1], [1.2, 3.0, 0.2], [0.4, 1.0, 1.6],
                  [1.5, 2.5, 1.5]], dt)
    d = np.array([[0.3, -1.0, 0.2], [0.5, -1.0, 0.1], [-0.1, -1.0, 0.4], [0.2, -0.5, -0.3],
                  [-0.2, -1.0, -0.2]], dt)
    r = t.raycast(o, d, backend="heightfield")
    assert r.hit.all()
    assert t.raycast(o, d, r.distance.copy(), backend="heightfield").hit.all()
    tw = wavy(32, seed=4)
    o, d = random_rays(tw, 20000, seed=5, dt=dt, down_bias=1.0)
    d[::4, 0] = d[::4, 2] = 0.0                                  # vertical rays too
    full = tw.raycast(o, d, backend="heightfield")
    assert full.hit.sum() > 5000
    for maxd in (np.where(full.hit, full.distance, 1.0).astype(dt),
                 np.random.default_rng(6).uniform(0, 6, len(o)).astype(dt)):
        cut = tw.raycast(o, d, maxd, backend="heightfield")
        np.testing.assert_array_equal(cut.hit, full.hit & (full.distance <= maxd))
        np.testing.assert_array_equal(cut.distance[cut.hit], full.distance[cut.hit])


@pytest.mark.parametrize("backend", ["heightfield", "embree"])
def test_huge_finite_directions_are_not_a_miss(backend):
    """Float64 directions longer than ~1.3e154 overflowed |d|^2 to inf: every such ray
    missed.  They are scaled down first now (slanted and vertical rays)."""
    t = wavy(16, seed=2)
    o = np.array([[1.3, 5.0, 1.7], [2.2, 5.0, 3.1], [4.0, 5.0, 4.0]])
    d = np.array([[0.1, -1.0, 0.2], [-0.3, -1.0, 0.05], [0.0, -1.0, 0.0]])
    ref = t.raycast(o, d, backend=backend)
    assert ref.hit.all()
    unit_max = d / np.abs(d).max(1, keepdims=True)
    for big in (d * 1e160, d * 1e300, unit_max * 1.7e308):   # the last: near the float64 max
        r = t.raycast(o, big, backend=backend)
        assert r.hit.all()
        np.testing.assert_allclose(r.distance, ref.distance, rtol=1e-6 if backend == "embree" else 1e-12)
        np.testing.assert_allclose(r.normal, ref.normal, atol=1e-6)


@pytest.mark.parametrize("base", [0.0, 1e5])
def test_heights_property_is_read_only(base):
    """Terrain.heights was the stored array itself, writable: an edit in place left the
    cached bounds and height band stale (rays then missed a raised ridge), and with heights
    stored shifted the edit went to a copy and was silently lost.  Now read-only."""
    h = np.zeros((5, 5)) + base
    h[1, 3] = base + 0.5
    t = Terrain.from_heightfield(h, 1.0)
    got = t.heights
    np.testing.assert_array_equal(got, h)
    with pytest.raises(ValueError):
        got[2, :] = base + 3.0
    np.testing.assert_array_equal(t.heights, h)
    r = t.raycast(np.array([[-1.0, base + 0.25, 2.0]]), np.array([[1.0, 0.0, 0.0]]), backend="heightfield")
    assert not r.hit[0]


def test_mesh_arrays_are_read_only():
    """vertices, faces and face_normals are the arrays the Embree scene, bounds and normals
    are built from: read-only views, so an edit cannot leave the terrain inconsistent."""
    for t in (Terrain.from_heightfield(np.zeros((3, 3)), 1.0),
              Terrain.from_mesh(np.array([[0, 0, 0], [1, 0, 0], [0, 0, 1.0]]), np.array([[0, 2, 1]]))):
        for a in (t.vertices, t.faces, t.face_normals):
            with pytest.raises(ValueError):
                a[0, 0] = 7
        assert t.vertices[0, 0] != 7 and t.faces[0, 0] != 7


def test_values_beyond_float32_are_a_clear_error():
    """Heights, grids, meshes and (Embree) origins that float32 cannot hold after recentring
    became inf (overflow warnings, every ray a miss): now a ValueError naming the argument,
    raised before any output is written.  Large values float32 does hold still work."""
    with pytest.raises(ValueError, match="heights"):
        Terrain.from_heightfield(np.array([[0.0, 1e39], [0.0, 0.0]]), 1.0)
    with pytest.raises(ValueError, match="heights"):
        Terrain.from_heightfield(np.array([[0.0, 1e308], [-1e308, 0.0]]), 1.0)
    with pytest.raises(ValueError, match="spacing"):
        Terrain.from_heightfield(np.zeros((3, 3)), 4e38)
    with pytest.raises(ValueError, match="vertices"):
        Terrain.from_mesh(np.array([[0.0, 0, 0], [1e39, 0, 0], [0, 0, 1e39]]), np.array([[0, 1, 2]]))
    with np.errstate(all="raise"):                          # no overflow on the way
        t = Terrain.from_heightfield(np.array([[1e39, 1e39 + 1e33], [1e39, 1e39]]), 1.0)
        assert np.isfinite(t.bounds).all()
    t = Terrain.from_heightfield(np.zeros((5, 5)), 1.0)
    o = np.array([[1.5, 1e39, 1.5], [1.5, 1.0, 1.5]])
    d = np.array([[0.0, -1.0, 0.0], [0.0, -1.0, 0.0]])
    bufs = _buffers(2, np.float64)
    snap = [b.copy() for b in bufs]
    with pytest.raises(ValueError, match="origins"):
        t.raycast(o, d, out=bufs, backend="embree")
    for b, s in zip(bufs, snap):
        np.testing.assert_array_equal(b, s)
    r = t.raycast(o, d, backend="heightfield")              # float64 throughout: fine
    assert r.hit.all() and r.distance[0] == 1e39


# ------------------------------------------------------------------ conveniences

def test_from_image_is_row_z_column_x(tmp_path):
    from PIL import Image

    img = np.arange(20, dtype=np.uint16).reshape(4, 5) * 100     # rows: z, columns: x
    t = Terrain.from_image(img, 0.5, height_scale=0.01, origin=(1.0, 2.0, 3.0))
    assert t.heights.shape == (5, 4)
    hit = t.raycast(np.array([[1.0 + 0.5 * 3, 50.0, 3.0 + 0.5 * 2]]), np.array([[0.0, -1.0, 0.0]]))
    assert hit.point[0, 1] == pytest.approx(2.0 + 0.01 * img[2, 3], abs=1e-4)
    path = tmp_path / "dem.png"
    Image.fromarray(img.astype(np.uint16)).save(path)
    f = Terrain.from_image(path, 0.5, height_scale=0.01, origin=(1.0, 2.0, 3.0))
    np.testing.assert_allclose(f.heights, t.heights, atol=1e-5)
    with pytest.raises(ValueError, match="image"):
        Terrain.from_image(np.zeros((3, 3, 3)), 1.0)


def test_a_heightfield_ray_without_a_downward_component_warns():
    t = Terrain.from_heightfield(np.zeros((4, 4), np.float32), 1.0)
    with pytest.warns(UserWarning, match="ray 1 has no downward component"):
        t.raycast(np.array([[1.0, 1, 1], [1.0, 1, 1]]), np.array([[0.0, -1, 0], [1.0, 0, 0]]))
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t.raycast(np.array([[1.0, 1, 1]]), np.array([[0.3, -1, 0]]))      # downward: quiet


def test_a_trimesh_scene_is_a_terrain():
    import trimesh

    sc = trimesh.Scene()
    sc.add_geometry(trimesh.creation.box((10, 1, 10)),
                    transform=trimesh.transformations.translation_matrix([0, -0.5, 0]))
    sc.add_geometry(trimesh.creation.box((1, 1, 1)),
                    transform=trimesh.transformations.translation_matrix([20, 3, 0]))
    t = Terrain.from_mesh(sc)
    h = t.raycast(np.array([[0.0, 10, 0], [20.0, 10, 0]]), np.array([[0.0, -1, 0], [0, -1, 0]]))
    np.testing.assert_allclose(h.point, [[0, 0, 0], [20, 3.5, 0]], atol=1e-5)
    with pytest.raises(ValueError, match="Scene holds no triangle mesh"):
        Terrain.from_mesh(trimesh.Scene())
