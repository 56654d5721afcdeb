"""The README's code blocks run as written, and the main job runs and reports what it did."""
import pathlib
import re

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def python_blocks():
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_readme_python_blocks_run():
    blocks = python_blocks()
    assert blocks, "README has no python examples"
    for code in blocks:
        exec(compile(code, "README.md", "exec"), {"__name__": "readme"})


def test_main_job_reports_reach_and_kept_lengths(tmp_path):
    from meep_ik.demo import main

    lines = []
    assert main(["--out", str(tmp_path), "--characters", "6", "--frames", "60"],
                out=lines.append) == 0
    text = "\n".join(lines)
    assert "FABRIK arm" in text and "(kept: True)" in text
    err_mm = float(re.search(r"tip error ([0-9.]+) mm", text).group(1))
    assert err_mm < 0.5
    assert "0 passes: True" in text
    feet = re.search(r"ankle-to-contact error by forward kinematics: median ([0-9.]+) mm, max ([0-9.]+) mm", text)
    assert feet and float(feet.group(2)) < 0.09  # 1e-4 of the 0.9 m leg
    ecs = re.search(r"feet placed: (\d+) of (\d+); ankle-to-contact error by forward kinematics "
                    r"of the output pose: max ([0-9.]+) mm", text)
    assert ecs and int(ecs.group(1)) > 0.9 * int(ecs.group(2)) and float(ecs.group(3)) < 0.09
    # the crowd's pictures and its .glb, and the contact figures before and after
    for name in ("frame.png", "crowd.gif", "crowd.glb"):
        assert (tmp_path / name).stat().st_size > 1000 and f"wrote {tmp_path / name}" in text
    assert (tmp_path / "frame.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "crowd.gif").read_bytes()[:6] == b"GIF89a"
    assert (tmp_path / "crowd.glb").read_bytes()[:4] == b"glTF"
    assert "clip as it is (no IK)" in text and "adapted (Adaptation())" in text


def test_main_job_help_and_bad_input_files(tmp_path, capsys):
    from meep_ik.demo import main

    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "--bvh FILE" in capsys.readouterr().out
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0\n")
    cases = [(["--bvh", str(tmp_path / "missing.bvh")], "No such file"),
             (["--bvh", str(bad)], "BVH line"),
             (["--gltf", str(tmp_path / "missing.glb")], "no such file"),
             (["--characters", "0"], "--characters")]
    simple = "/usr/share/assimp/models/glTF2/simple_skin/simple_skin.gltf"
    import os
    if os.path.exists(simple):
        cases.append((["--gltf", simple], "no legs found"))
    for argv, what in cases:
        assert main(argv + ["--no-files"], out=lambda *_: None) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("meep_ik: error:") and what in err[0], err


def test_main_job_plays_a_bvh_clip():
    import os

    from meep_ik.demo import main

    cmu = "/usr/share/assimp/models/BVH/01_01.bvh"
    if not os.path.exists(cmu):
        pytest.skip("CMU motion capture (Debian package assimp-testmodels) not installed")
    lines = []
    assert main(["--bvh", cmu, "--no-files", "--characters", "4", "--frames", "90"],
                out=lines.append) == 0
    assert any("BVH " + cmu in x for x in lines)


def test_main_job_fails_when_a_solver_is_broken(monkeypatch):
    """``python -m meep_ik`` returned 0 whatever its checks printed (found by a review: a
    no-op two-bone solve still exited 0); now 1, naming the failed part."""
    import meep_ik
    from meep_ik.demo import main

    def no_op(a, b, c, t, eps, a_gr, b_gr, a_lr, b_lr, **kw):
        return np.zeros(a.shape[0], np.uint8)          # "reached", nothing written

    monkeypatch.setattr(meep_ik, "two_bone_ik_batch", no_op)
    lines = []
    assert main(["--no-files", "--characters", "2", "--frames", "10"], out=lines.append) == 1
    assert "CHECK FAILED: feet on procedural ground" in lines


def test_warmup_loads_the_batch_kernels_for_the_given_chain_lengths():
    import meep_ik
    from meep_ik._kernels import fabrik as K

    def lengths(kernel):     # chain lengths (the token tuple's size) the kernel has loaded
        return {len(sig[-1]) for sig in kernel.signatures}

    meep_ik.warmup(chain_lengths=(7,))
    assert 7 in lengths(K.solve_batch) and 7 in lengths(K.solve_batch_parallel)
    assert 3 in lengths(K.solve_batch)          # the tiny chain every warmup solves
    from meep_ik._kernels import skeleton as SK
    assert SK.fk_sorted.signatures and SK.fk_poses.signatures    # forward kinematics
    with pytest.raises(ValueError, match="chain_lengths: expected an int >= 1"):
        meep_ik.warmup(chain_lengths=(0,))


_AFTER_WARMUP = r"""
import sys
import numpy as np
import meep_ik
from numba.core.registry import CPUDispatcher

def signatures():
    return {(m.__name__, k): set(map(str, v.signatures)) for m in list(sys.modules.values())
            if getattr(m, "__name__", "").startswith("meep_ik")
            for k, v in vars(m).items() if isinstance(v, CPUDispatcher)}

meep_ik.warmup()
before = signatures()
from meep_ik import Terrain, two_bone_ik_batch
from meep_ik.ecs import IKConstraint, InverseKinematics, InverseKinematicsSystem, Mesh, World
from meep_ik.skeleton import humanoid_skeleton
f = np.float32
world = World(terrain=Terrain.from_heightfield([[0.1 * i] * 16 for i in range(16)], spacing=0.5))
world.add_system(InverseKinematicsSystem())
ik = InverseKinematics([IKConstraint(f"foot-{s}", k, offset=0.06, distance=(0, 0.3))
                        for s in ("left", "right") for k in ("2BIK", "1BSA")])
world.create_entity(Mesh(humanoid_skeleton(), position=(4.0, 0.8, 4.0)), ik)
world.update(1 / 60)
ground = Terrain.from_heightfield(np.random.default_rng(0).uniform(0, 1, (8, 8)), 0.5)
o = np.array([[1, 3, 1], [100, 3, 100]], f)
d = np.array([[0.3, -1, 0.2], [0, -1, 0]], f)
for backend in ("heightfield", "embree"):
    ground.raycast(o, d, backend=backend)
q = np.tile(np.array([0, 0, 0, 1], f), (2, 1))
p = np.tile(np.array([0, -1, 0.1], f), (2, 1))
two_bone_ik_batch(0 * p, p, 2 * p, p, 0.01, q, q, q.copy(), q.copy(), reached=np.empty(2, bool))
after = signatures()
print(sorted(k for k in after if after[k] - before.get(k, set())))
"""


def test_warmup_covers_an_ecs_frame_slanted_raycasts_and_the_batch_variants():
    """After ``meep_ik.warmup()`` (a fresh process, the disk cache as the suite left it), an
    ECS frame, slanted rays and misses on both backends and a two-bone batch with a scalar
    weight and ``reached`` load nothing new (found by a review: the frame compiled four
    kernels, the rays two, the batch one: up to 11 s each on a cold cache)."""
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-c", _AFTER_WARMUP], capture_output=True, text=True,
                       timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.strip().splitlines()[-1] == "[]", p.stdout[-3000:]


def test_crowd_on_terrain_example_places_feet():
    import importlib.util

    spec = importlib.util.spec_from_file_location("crowd_on_terrain", ROOT / "examples" / "crowd_on_terrain.py")
    ex = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ex)
    err, tilt, contacts, feet = ex.main(200)
    assert len(err) > 300 and contacts.hit.all()
    assert err.max() < 1e-4 * 0.9          # ankles on their contacts: 1e-4 of the limb length
    assert tilt.max() < np.degrees(1e-4)   # feet on the ground normal


def test_mocap_crowd_example_adapts_feet_to_the_ground():
    import importlib.util
    import os

    import pytest

    if not os.path.exists("/usr/share/assimp/models/BVH/01_01.bvh"):
        pytest.skip("CMU motion capture (Debian package assimp-testmodels) not installed")
    spec = importlib.util.spec_from_file_location("mocap_crowd", ROOT / "examples" / "mocap_crowd_on_terrain.py")
    ex = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ex)
    lines = []
    figs = ex.main(8, 120, out=lines.append)
    before, meep, after = figs.values()
    assert after.planted > 300, lines
    assert after.sole_p95 < 0.01 and after.placed >= 0.99, lines
    assert after.slide < 0.1 * after.source_slide, lines          # locks hold planted feet
    assert before.sole_p95 > 0.02 and meep.sole_p95 > 0.01, lines   # what the IK fixes


def test_crowd_in_processes_example_gives_the_same_poses_in_workers():
    import subprocess
    import sys

    p = subprocess.run([sys.executable, str(ROOT / "examples" / "crowd_in_processes.py"), "60", "2", "4"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr[-3000:]
    assert "final poses the same bits as in one process: True" in p.stdout
