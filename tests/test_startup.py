"""What basecal's start-up imports: no heavy library until a command needs it (issue 9: `basecal run`
under a second), and the written-out defaults that keep scipy's rotations out of it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cameras.transforms import euler_zyx_to_R, make_T
from pipeline import defaults

#: Imported by no command at start-up (each costs 0.1 s or more; they are imported where used).
HEAVY = ("scipy.spatial", "scipy.stats", "scipy.optimize", "scipy.sparse", "torch", "kornia", "pyrender", "trimesh",
         "matplotlib", "dask", "yourdfpy", "numba")


def test_default_displacement_written_out_to_the_bit():
    T = make_T(euler_zyx_to_R([np.pi / 9, 0.0, 0.0]), [-10.0, -60.0, 0.0])
    assert np.array_equal(defaults.DEFAULT_T_PLANNED_ACTUAL, T)
    assert defaults.DEFAULT_T_PLANNED_ACTUAL.dtype == np.float64


def test_cli_start_up_imports_no_heavy_library():
    code = "import json, sys, synth.app.cli; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    mods = set(json.loads(out.stdout))
    loaded = sorted(h for h in HEAVY if h in mods)
    assert loaded == [], f"imported at start-up: {loaded}"


def test_a_command_loads_its_own_module_only():
    """``basecal run`` builds its own parser alone: the other commands' modules (the replanner, the
    diagnosis, the exporters) are not imported; ``basecal --help`` still lists every command."""
    code = ("import json, sys\n"
            "from synth.app.cli import COMMANDS, _command_of, build_parser\n"
            "p = build_parser(_command_of(['run', 'x']))\n"
            "mods = sorted(m for m in sys.modules if m.startswith(('synth.app.', 'pipeline.replanning')))\n"
            "names = [a.dest for a in p._subparsers._group_actions[0]._choices_actions]\n"
            "full = sorted(build_parser()._subparsers._group_actions[0].choices)\n"
            "print(json.dumps({'mods': mods, 'names': names, 'full': full, 'all': sorted(n for n, _, _ in COMMANDS)}))")
    out = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    others = [m for m in out["mods"] if m.endswith(("_cmd", ".demo")) and m != "synth.app.run_cmd"]
    assert others == [] and not any(m.startswith("pipeline.replanning") for m in out["mods"]), out["mods"]
    assert "synth.app.run_cmd" in out["mods"] and out["names"] == ["run"]
    assert out["full"] == out["all"]


def test_a_single_estimate_of_many_points_never_loads_the_compiler():
    """One problem, of any size (``basecal run``'s estimates): the pass built ahead of time (or where it is
    not built the matrix form, by blocks of points beyond ML_POINT_BLOCK), so numba (~0.6 s and ~60 MiB)
    stays out of the process; many problems take it."""
    code = ("import sys, numpy as np\n"
            "from pipeline.estimation.estimators import estimate_weighted\n"
            "from pipeline.estimation.ml_solver import ML_POINT_BLOCK\n"
            "rng = np.random.default_rng(3)\n"
            "n = 2 * ML_POINT_BLOCK + 10\n"
            "pa = rng.normal(size=(n, 3)) * 100\n"
            "C = np.tile(0.01 * np.eye(3), (n, 1, 1))\n"
            "res = estimate_weighted(pa + [1.0, 2.0, 3.0], pa, C, C)\n"
            "assert res.converged and np.allclose(res.T_planned_actual[:3, 3], [1, 2, 3], atol=1e-2)\n"
            "print('numba' in sys.modules)\n"
            "from pipeline.estimation.estimators import get_estimator\n"
            "m = 50\n"
            "batch = get_estimator('weighted').estimate_batch(np.stack([pa[:50] + 1.0] * m), np.stack([pa[:50]] * m),\n"
            "                                                 np.stack([C[:50]] * m), np.stack([C[:50]] * m))\n"
            "assert batch.ok.all()\n"
            "print('numba' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "True"], out.stdout + out.stderr


def test_basecal_run_imports_no_scipy_and_no_compiler(tmp_path):
    """``basecal run`` on the demo as a whole: scipy (0.5 s of imports: special, spatial) and numba stay out
    (the limb fit's kernel ahead of time and its table read, as ``make install`` leaves them; one
    rotation's conversions and the chi-square values in floats)."""
    from cli_helpers import DEMO, packages_loaded_by

    code = ("from synth.app.cli import main\n"
            f"assert main(['run', {str(DEMO)!r}, '--out', {str(tmp_path)!r}, '--quiet']) in (0, None)")
    assert packages_loaded_by(code, ["scipy", "numba"]) == []


@pytest.mark.parametrize("image_format", ["png", "tiff"])
def test_forked_workers_import_nothing_at_their_first_frame(image_format, tmp_path):
    """``extract_targets`` prepares, before it forks, all a frame's extraction imports or builds on first
    use (~25 ms of CPU a worker otherwise): after it, reading and measuring a frame imports no module,
    a PNG's (the fast path: PIL's plugins are not loaded) as another format's (they are)."""
    from cli_helpers import DEMO

    folder = DEMO
    if image_format == "tiff":  # the demo with its first frame's image as a TIFF
        import shutil

        import cv2

        folder = Path(shutil.copytree(DEMO, tmp_path / "tiff"))
        m = json.loads((folder / "dataset.json").read_text())
        first = next(f for f in m["frames"] if f.get("image"))
        img = cv2.imread(str(folder / first["image"]), cv2.IMREAD_UNCHANGED)
        first["image"] = first["image"][:-4] + ".tif"
        assert cv2.imwrite(str(folder / first["image"]), img)
        (folder / "dataset.json").write_text(json.dumps(m))
    code = ("import sys\n"
            "from pipeline.io.dataset import load_dataset\n"
            "import pipeline.vision.targets as T\n"
            f"ds = load_dataset({str(folder)!r}, check_images=False)\n"  # as basecal run loads a folder
            "frames = [f for f in ds.frames if f.image is not None]\n"
            "T._before_fork(frames)\n"
            "before = set(sys.modules)\n"
            "T._measure(ds, frames[0], T.DEFAULT_BLOB_PARAMS, None)\n"
            "print(sorted(set(sys.modules) - before))\n")
    import os

    tests = Path(__file__).resolve().parent
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tests), os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env,
                         cwd=tests.parent)
    assert out.stdout.split() == ["[]"], out.stdout + out.stderr
