"""Bad input: a clear error naming the file, and nothing written."""

import json
import shutil

import cv2
import numpy as np
import pytest

from partpose.annotate.run import annotate
from partpose.annotate.sequence import load_sequence
from partpose.errors import InputError


@pytest.fixture()
def seq_copy(small_dir, tmp_path):
    d = tmp_path / "seq"
    shutil.copytree(small_dir, d)
    return d


def _fails(seq, models_dir, tmp_path, match, ids=(1, 6)):
    out = tmp_path / "out"
    with pytest.raises(InputError, match=match):
        annotate(seq, models_dir, list(ids), out, quiet=True)
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.partial")]


def test_rgb_depth_size_mismatch_names_the_depth_file(seq_copy, models_dir, tmp_path):
    p = seq_copy / "depth" / "000002.png"
    d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(p), cv2.resize(d, (160, 120), interpolation=cv2.INTER_NEAREST))
    _fails(seq_copy, models_dir, tmp_path, r"depth/000002.png: depth is 160x120 but the rgb images")


def test_image_size_differs_from_camera(seq_copy, models_dir, tmp_path):
    cam = json.loads((seq_copy / "camera.json").read_text())
    cam["width"] = 640
    (seq_copy / "camera.json").write_text(json.dumps(cam))
    _fails(seq_copy, models_dir, tmp_path, r"rgb/000000.png: image is 320x240 but .*camera.json says 640x240")


def test_depth_in_metres(seq_copy, models_dir, tmp_path):
    cam = json.loads((seq_copy / "camera.json").read_text())
    cam["depth_scale"] = 0.0001  # stored 0.1 mm units read as 0.1 um: the median depth becomes ~0.06 mm
    (seq_copy / "camera.json").write_text(json.dumps(cam))
    _fails(seq_copy, models_dir, tmp_path, r"depth looks like metres")


def test_depth_scale_off_by_ten_caught_at_the_board(seq_copy, models_dir, tmp_path):
    cam = json.loads((seq_copy / "camera.json").read_text())
    cam["depth_scale"] = 1.0  # true 0.1: depth 10x too far, still a plausible range
    (seq_copy / "camera.json").write_text(json.dumps(cam))
    _fails(seq_copy, models_dir, tmp_path, r"camera.json / .*board.json: the depth at the board corners is 10")


def test_board_in_metres(seq_copy, models_dir, tmp_path):
    b = json.loads((seq_copy / "board.json").read_text())
    b["square_mm"], b["marker_mm"] = 0.03, 0.022
    (seq_copy / "board.json").write_text(json.dumps(b))
    _fails(seq_copy, models_dir, tmp_path, r"board.json: square_mm=0.03 looks like metres")


def test_board_dictionary_does_not_match_the_images(seq_copy, models_dir, tmp_path):
    b = json.loads((seq_copy / "board.json").read_text())
    b["dictionary"] = "DICT_4X4_100"
    (seq_copy / "board.json").write_text(json.dumps(b))
    _fails(seq_copy, models_dir, tmp_path, r"board.json: the images show DICT_5X5_\d+ markers, the board file says "
           "DICT_4X4_100")


def test_board_squares_do_not_match_the_images(seq_copy, models_dir, tmp_path):
    b = json.loads((seq_copy / "board.json").read_text())
    b["squares_x"], b["squares_y"] = b["squares_y"], b["squares_x"]  # transposed: another marker layout
    (seq_copy / "board.json").write_text(json.dumps(b))
    _fails(seq_copy, models_dir, tmp_path, r"board.json: .*(does not match the images|not found)")


def test_no_board_in_any_frame(seq_copy, models_dir, tmp_path):
    for p in (seq_copy / "rgb").iterdir():
        cv2.imwrite(str(p), np.full((240, 320, 3), 90, np.uint8))
    _fails(seq_copy, models_dir, tmp_path, r"board.json: the board is not found in any frame")


def test_too_few_usable_frames(seq_copy, models_dir, tmp_path):
    for p in sorted((seq_copy / "rgb").iterdir())[2:]:
        cv2.imwrite(str(p), np.full((240, 320, 3), 90, np.uint8))
    _fails(seq_copy, models_dir, tmp_path, r"only 2 usable frame\(s\) .*needs 3.*only 0 board corners")


def test_missing_files_and_unknown_part(seq_copy, models_dir, tmp_path):
    (seq_copy / "depth" / "000003.png").unlink()
    with pytest.raises(InputError, match=r"depth: no depth image for rgb frame\(s\) 000003"):
        load_sequence(seq_copy)
    shutil.rmtree(seq_copy / "depth")
    _fails(seq_copy, models_dir, tmp_path, r"no model for obj_id 99", ids=(1, 99))
    _fails(seq_copy, models_dir, tmp_path, r"each part once", ids=(1, 1))
    (seq_copy / "board.json").unlink()
    with pytest.raises(InputError, match=r"board.json: board file not found"):
        load_sequence(seq_copy)


def test_existing_output_is_not_overwritten(small_dir, models_dir, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(InputError, match="already exists and is not empty"):
        annotate(small_dir, models_dir, [1, 6], out, quiet=True)
    assert (out / "keep.txt").read_text() == "x"


def test_models_in_metres(small_dir, models_dir, tmp_path):
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(models_dir / "obj_000001.ply"))
    m.scale(0.001, center=(0, 0, 0))
    (tmp_path / "models_m").mkdir()
    o3d.io.write_triangle_mesh(str(tmp_path / "models_m" / "obj_000001.ply"), m)
    out = tmp_path / "out"
    with pytest.raises(InputError, match=r"obj_000001.ply: diameter 0.1\d* mm is implausibly small .* must be in mm"):
        annotate(small_dir, tmp_path / "models_m", [1], out, quiet=True)
    assert not out.exists()
