"""basecal dotgrid: the folder reader, the diagnosis's figures on the real photographs, the files, the page.

The figures on ``datasets/real/rct-circle-grid-10x10`` are fixed by bounds a
real improvement will not break (upper bounds on the gaps, lower bounds on what
the modelled effects remove); measured values are in the comments.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from synth.app.cli import main
from synth.diagnosis import dotgrid as dg
from synth.diagnosis import dotgrid_report as rep

REAL = Path(__file__).resolve().parent.parent / "datasets" / "real" / "rct-circle-grid-10x10"

# ---------------------------------------------------------------- bounds (measured in the comments)
PNP_RMS_IMAGE_MAX_PX = 1.0  # nominal camera, any image (0.20 to 0.84)
CENTROID_GAP_MAX_PX = 0.5  # held-out, nominal camera (0.404)
CENTROID_AFTER_MAX_PX = 0.3  # held-out, after the verdict (0.239)
LAW_DEPTH_MAX_MM = 90.0  # eq 17, nominal camera, against the nominal PnP depth (73.6)
DISC_DEPTH_MAX_MM = 40.0  # the tilted disc, the same (33.3)
DISC_OVER_LAW_MAX = 0.6  # the tilt explains most of eq 17's error (0.45)
FINAL_DEPTH_MAX_MM = 30.0  # after the verdict, against the reference (24.4)
FINAL_AREA_MAX_PCT = 7.5  # (6.16)
DEPTH_UNEXPLAINED_MAX = 0.5  # (0.33)
HAND_EYE_SPREAD_MAX_MM = 12.0  # the target's position through each image and the robot, reference camera (8.3)


def _copy_folder(dst: Path, images: list[int], *, data: bool = True, poses: bool = True) -> Path:
    """A folder of the real layout holding some of the real images."""
    (dst / "images").mkdir(parents=True)
    (dst / "poses").mkdir()
    entries = []
    for i in images:
        shutil.copyfile(REAL / "images" / f"{i}.png", dst / "images" / f"{i}.png")
        shutil.copyfile(REAL / "poses" / f"{i}.yaml", dst / "poses" / f"{i}.yaml")
        entries.append(f"  - image: images/{i}.png" + (f"\n    pose: poses/{i}.yaml" if poses else ""))
    text = (REAL / "cal_data.yaml").read_text()
    body = text[text.index("# 10x10 modified circle grid"):]
    (dst / "cal_data.yaml").write_text(("data:\n" + "\n".join(entries) + "\n\n" if data else "") + body)
    return dst


# ---------------------------------------------------------------- the folder


def test_real_folder_is_read():
    f = dg.load_cal_folder(REAL)
    assert f.grid == dg.GridSpec(10, 10, 25.4)
    assert np.array_equal(f.K, [[550.0, 0, 320.0], [0, 550.0, 240.0], [0, 0, 1]]) and not f.dist.any()
    assert len(f.images) == 15 and f.images[0].name == "images/0.png"
    T = f.images[0].T_base_flange
    assert np.allclose(T[:3, 3], [716.9496300523684, 3.30346692205527, 853.313460465923])  # m -> mm
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    assert any("camera_mount_to_camera_guess" in n for n in f.notes)  # tolerated, noted
    assert dg.load_cal_folder(REAL / "cal_data.yaml").root == REAL


def test_folder_variants_are_tolerated(tmp_path):
    # the older layout: the list itself, the target finder and the intrinsics in their own files
    old = _copy_folder(tmp_path / "old", [0, 3])
    doc = (old / "cal_data.yaml").read_text()
    head, rest = doc.split("\n\n", 1)
    (old / "cal_data.yaml").write_text(head.replace("data:\n", "").replace("  - ", "- ").replace("    pose", "  pose"))
    tf = rest[rest.index("target_finder:"):rest.index("# //! [Modified Circle Grid Target Finder Config]\n\n")]
    (old / "target_finder.yaml").write_text(tf.replace("type: ModifiedCircleGridTargetFinder",
                                                       "type: industrial_calibration::ModifiedCircleGridTargetFinderPlugin"))
    (old / "camera_intr.yaml").write_text("intrinsics:\n  fx: 551.0\n  fy: 549.0\n  cx: 321.0\n  cy: 239.0\n")
    f = dg.load_cal_folder(old)
    assert f.sources == {"intrinsics": "camera_intr.yaml", "grid": "target_finder.yaml", "images": "cal_data.yaml"}
    assert f.K[0, 0] == 551.0 and len(f.images) == 2 and f.images[1].T_base_flange is not None
    # no image list: every image of images/, in natural order; no poses
    bare = _copy_folder(tmp_path / "bare", [10, 2, 1], data=False)
    f = dg.load_cal_folder(bare)
    assert [im.name for im in f.images] == ["images/1.png", "images/2.png", "images/10.png"]
    assert all(im.T_base_flange is None for im in f.images) and any("natural order" in n for n in f.notes)


@pytest.mark.parametrize("edit, match", [
    (lambda t: t.replace("  fx: 550.0 # pixels\n", ""), r"cal_data\.yaml: intrinsics\.fx is missing"),
    (lambda t: t.replace("spacing: 0.0254", "spacing: 25.4"), r"spacing 25\.4 m is not a dot spacing"),
    (lambda t: t.replace("type: ModifiedCircleGridTargetFinder", "type: CharucoGridTargetFinder"),
     "not a modified circle grid"),
    (lambda t: t.replace("rows: 10", "rows: ten"), r"target_finder\.rows must be an integer"),
    (lambda t: t.replace("image: images/0.png", "image: ../images/0.png"), "leaves the folder"),
    (lambda t: t.replace("image: images/0.png", "image: images/99.png"), r"data\[0\]\.image 'images/99\.png': no such"),
    (lambda t: t.replace("fy: 550.0", "fy: -550.0"), r"intrinsics\.fy must be positive"),
    (lambda t: t + "\n  bad: [unclosed\n", "not valid YAML"),
])
def test_folder_errors_name_the_file_and_the_field(tmp_path, edit, match):
    f = _copy_folder(tmp_path / "f", [0])
    (f / "cal_data.yaml").write_text(edit((f / "cal_data.yaml").read_text()))
    with pytest.raises(dg.FolderError, match=match):
        dg.load_cal_folder(f)


def test_folder_errors_missing_parts(tmp_path):
    with pytest.raises(dg.FolderError, match="no cal_data.yaml"):
        dg.load_cal_folder(tmp_path)
    f = _copy_folder(tmp_path / "f", [0])
    (f / "poses" / "0.yaml").write_text("x: 0.1\ny: 0.2\nz: 0.3\nqx: 0.0\nqy: 0.0\nqz: 0.0\nqw: 2.0\n")
    with pytest.raises(dg.FolderError, match=r"0\.yaml: the quaternion .* norm 2"):
        dg.load_cal_folder(f)
    (f / "poses" / "0.yaml").write_text("x: 0.1\ny: 0.2\n")
    with pytest.raises(dg.FolderError, match=r"pose field\(s\) z, qx, qy, qz, qw missing"):
        dg.load_cal_folder(f)


# ---------------------------------------------------------------- the diagnosis on the real photographs


@pytest.fixture(scope="module")
def real():
    m = dg.measure_folder(dg.load_cal_folder(REAL))
    return m, dg.diagnose(m, rng=np.random.default_rng(0))


def test_real_dots_pnp_and_depth_models(real):
    m, d = real
    assert len(m.grids) == 15 and not m.failed
    for i in d["images"]:
        assert i["dots_found"] == 100 and i["dots_measured"] >= 99, i
        assert i["pnp_rms_px"]["nominal"] < PNP_RMS_IMAGE_MAX_PX, i
        assert i["pnp_rms_px"]["reference"] <= i["pnp_rms_px"]["nominal"] + 0.02, i
    law, disc = d["depth_models"]["area_law"], d["depth_models"]["disc"]
    assert law["depth_rms_mm"] < LAW_DEPTH_MAX_MM and disc["depth_rms_mm"] < DISC_DEPTH_MAX_MM
    assert disc["depth_rms_mm"] < DISC_OVER_LAW_MAX * law["depth_rms_mm"]
    assert 4.0 < disc["radius_mm"] < 9.0  # a dot of the print's scale (25.4 mm spacing)


def test_real_diagnosis_where_which_and_how_much(real):
    _, d = real
    st = {r["stage"]: r for r in d["stages"] if "gap" in r}
    assert d["first_geometric_stage"] == "centroid" and st["centroid"]["significant"]
    assert st["centroid"]["gap"] < CENTROID_GAP_MAX_PX and st["centroid"]["gap_after"] < CENTROID_AFTER_MAX_PX
    assert st["area"]["gap_after"] < FINAL_AREA_MAX_PCT and st["depth"]["gap_after"] < FINAL_DEPTH_MAX_MM
    assert d["unexplained"]["depth"] < DEPTH_UNEXPLAINED_MAX
    assert "disc_tilt" in d["verdict"]
    assert {"radial_distortion", "tangential_distortion"} & set(d["verdict"])
    # every step of the verdict shrinks its own stage's held-out gap
    names = [s["added"] for s in d["steps"]]
    for k, s in enumerate(d["steps"][1:], 1):
        if s["added"] in dg.EFFECTS:
            stage = dg.EFFECTS[s["added"]].stage
            assert s[stage] < d["steps"][k - 1][stage], (names, stage)
    scores = [c["score"] for c in d["candidates"]]
    assert scores == sorted(scores, reverse=True) and {c["effect"] for c in d["candidates"]} == set(dg.EFFECTS)
    pc = d["pose_consistency"]
    assert pc["reference"]["target_position_spread_mm"]["rms"] < HAND_EYE_SPREAD_MAX_MM
    assert pc["reference"]["target_position_spread_mm"]["rms"] < pc["nominal"]["target_position_spread_mm"]["rms"]
    json.dumps(rep.strict_json(d), allow_nan=False)


def test_extraction_bias_is_small_for_these_dots():
    sim = dg.extraction_bias([3.0, 4.0], blur_px=0.55, contrast=200.0, noise=1.5, rng=np.random.default_rng(1))
    assert np.all(np.abs(sim["bias"]) < 0.02) and np.all(sim["area_std"] < 0.02)  # px; relative
    img, c, area = dg.render_dot(4.0, blur_px=0.5, paper=230.0, ink=40.0, noise=0.0,
                                 rng=np.random.default_rng(2), axis_ratio=0.7)
    assert img.dtype == np.uint8 and abs(area - np.pi * 16.0) < 1e-9
    assert abs((230.0 - img.astype(float)).sum() / 190.0 - area) < 0.02 * area  # the dark coverage is the area


# ---------------------------------------------------------------- the command, the files, the page


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("dotgrid")
    folder = _copy_folder(base / "three", [0, 6, 11])
    out = base / "out"
    assert main(["dotgrid", str(folder), "--out", str(out), "--quiet"]) == 0
    return folder, out


def test_cli_writes_json_page_and_basecal_formats(small_run):
    folder, out = small_run
    d = json.loads((out / "dotgrid.json").read_text(), parse_constant=lambda c: pytest.fail(f"non-strict {c}"))
    assert d["n_images"] == 3 and d["held_out"] == "leave one image out" and len(d["images"]) == 3
    for key in ("stages", "first_stage", "candidates", "verdict", "steps", "unexplained", "noise_floors"):
        assert key in d
    html = (out / "report.html").read_text()
    assert html.count("<img class=plot") == len(rep.make_plots(d))
    assert not re.search(r'(src|href)="(https?:|//|file:)', html)
    for needle in ("Findings", "Stages", "Candidate effects", "Per image", "images/6.png"):
        assert needle in html
    cam = json.loads((out / "basecal" / "camera.json").read_text())
    for block in (cam["nominal"], cam["calibrated"]):
        assert block["image_size"] == [640, 480] and np.shape(block["K"]) == (3, 3) and len(block["dist"]) == 5
    tgt = json.loads((out / "basecal" / "target.json").read_text())
    assert tgt["shape"] == "disc" and tgt["radius"] > 0 and tgt["area_law"]["A0"] > 0 and tgt["area_law"]["z0"] > 0
    obs = json.loads((out / "basecal" / "observations.json").read_text())
    assert len(obs["images"]) == 3 and all(len(o["dots"]["uv"]) == 100 for o in obs["images"])
    assert (out / "basecal" / "images" / "6.png").read_bytes() == (folder / "images" / "6.png").read_bytes()
    assert np.shape(obs["images"][0]["T_base_flange"]) == (4, 4)


def test_cli_one_image_help_and_refusals(tmp_path, capsys):
    one = _copy_folder(tmp_path / "one", [4], poses=False)
    assert main(["dotgrid", str(one), "--out", str(tmp_path / "o1"), "--no-export"]) == 0
    out = capsys.readouterr().out
    assert "report written to" in out and "Depth from area" in out
    d = json.loads((tmp_path / "o1" / "dotgrid.json").read_text())
    assert d["held_out"].startswith("two folds") and d["pose_consistency"] is None
    assert not (tmp_path / "o1" / "basecal").exists()
    with pytest.raises(SystemExit):
        main(["dotgrid", "--help"])
    h = capsys.readouterr().out
    for needle in ("cal_data.yaml", "images/", "poses/", "intrinsics", "ModifiedCircleGridTargetFinder"):
        assert needle in h
    assert main(["dotgrid", str(one), "--out", str(one / "inside")]) == 2
    assert "never written to" in capsys.readouterr().err
    assert main(["dotgrid", str(tmp_path / "nothing"), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("basecal: error:") and err.count("\n") == 1


def test_page_in_a_browser(small_run, tmp_path):
    from browser import require_chromium, shown_plots

    require_chromium()
    _, out = small_run
    plots = shown_plots(out / "report.html", tmp_path, rep.PLOT_SIZE_PX, min_colours=8)  # line plots: few colours
    assert len(plots) == 5
