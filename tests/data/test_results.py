"""BOP results CSV reading: the line an editor shows is the one named (blank lines and quoted multi-line fields
counted), every row keeps its line, a matrix that is not a rotation is refused, a binary file is a FormatError."""

import numpy as np
import pytest

from partpose.data.results import HEADER, read_results_csv
from partpose.errors import FormatError

HEAD = ",".join(HEADER)
GOOD = "2,3,1,1.0,1 0 0 0 1 0 0 0 1,0 0 700,0.1"


def test_rows_keep_their_line_after_blank_lines(tmp_path):
    p = tmp_path / "r.csv"
    p.write_text(f"{HEAD}\n{GOOD}\n\n\n{GOOD.replace('2,3,1', '2,4,5')}\n")
    rows = read_results_csv(p)
    assert [(r.im_id, r.obj_id, r.line) for r in rows] == [(3, 1, 2), (4, 5, 5)]


def test_error_after_a_quoted_multiline_field_names_the_editor_line(tmp_path):
    p = tmp_path / "r.csv"
    R = '"1 0 0\n0 1 0\n0 0 1"'  # a quoted R over three lines is still 9 numbers
    p.write_text(f"{HEAD}\n2,3,1,1.0,{R},0 0 700,0.1\n2,3,1,x,1 0 0 0 1 0 0 0 1,0 0 700,0.1\n")
    with pytest.raises(FormatError) as e:
        read_results_csv(p)
    assert e.value.line == 5 and str(e.value).startswith(f"{p}:5: not a number")


@pytest.mark.parametrize("R,what", [
    ("2 0 0 0 1 0 0 0 1", "|R R^T - I| up to 3"),  # scaled
    ("1 0 0 0 1 0 0 0 -1", "det -1"),  # mirrored
    ("1 0.5 0 0 1 0 0 0 1", "R is not a rotation"),  # sheared
])
def test_a_matrix_that_is_not_a_rotation_is_refused(tmp_path, R, what):
    p = tmp_path / "r.csv"
    p.write_text(f"{HEAD}\n{GOOD}\n2,3,1,1.0,{R},0 0 700,0.1\n")
    with pytest.raises(FormatError) as e:
        read_results_csv(p)
    assert e.value.line == 3 and "R is not a rotation" in str(e.value) and what in str(e.value)


def test_rotations_rounded_to_four_decimals_are_accepted(tmp_path):
    import cv2

    R = cv2.Rodrigues(np.array([0.3, -1.1, 0.7]))[0]
    p = tmp_path / "r.csv"
    p.write_text(f"{HEAD}\n2,3,1,1.0,{' '.join(f'{v:.4f}' for v in R.reshape(-1))},0 0 700,0.1\n")
    np.testing.assert_allclose(read_results_csv(p)[0].cam_from_obj.R, R, atol=6e-5)


def test_a_binary_file_is_a_format_error(tmp_path):
    p = tmp_path / "r.csv"
    p.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    with pytest.raises(FormatError, match="not a text file"):
        read_results_csv(p)


def test_the_imprecision_of_published_ground_truth_is_accepted(tmp_path):
    """LM/LM-O scene_gt rotations reach |R R^T - I| 0.0096 and |det R - 1| 0.014: still rotations."""
    R = np.eye(3) * 1.0045  # |R R^T - I| = 0.009, det = 1.0136
    p = tmp_path / "r.csv"
    p.write_text(f"{HEAD}\n2,3,1,1.0,{' '.join(f'{v:.6f}' for v in R.reshape(-1))},0 0 700,0.1\n")
    assert read_results_csv(p)[0].cam_from_obj.R[0, 0] == pytest.approx(1.0045)
