"""BOP results CSV: ``scene_id,im_id,obj_id,score,R,t,time`` with R as 9 numbers and t as 3 numbers (mm),
space-separated (bop_toolkit ``inout.load_bop_results`` / ``save_bop_results``)."""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from partpose.data.io import write_text_atomic
from partpose.errors import FormatError, InputError
from partpose.geometry.pose import Pose

HEADER = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
#: Largest ``|R R^T - I|`` entry (and ``|det R - 1|``) of a rotation read from a CSV. The published LM/LM-O ground
#: truth itself reaches 0.0096 (and |det - 1| 0.014), and tools write R with 4-8 decimals; a scaled, sheared or
#: mirrored matrix is refused.
ROTATION_TOL = 0.05


@dataclass(frozen=True)
class PoseResult:
    scene_id: int
    im_id: int
    obj_id: int
    score: float
    cam_from_obj: Pose
    time: float = -1.0
    line: int = field(default=0, compare=False)  # line of the CSV it was read from (0: not read from a file)


def read_results_csv(path) -> list[PoseResult]:
    """Parse a BOP results CSV; every problem is reported as ``path:line: what`` (FormatError), with the line as
    an editor counts it. Each row keeps its ``line``. R must be a rotation (``ROTATION_TOL``)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: results file not found")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise FormatError(path, "not a text file (expected a BOP results CSV)") from None
    reader = csv.reader(io.StringIO(text))
    try:
        first = next(reader, None)
    except csv.Error as e:
        raise FormatError(path, f"not CSV ({e})", line=reader.line_num) from None
    if first is None:
        raise FormatError(path, "empty results file (expected the header " + ",".join(HEADER) + ")", line=1)
    header = [h.strip() for h in first]
    if header != HEADER:
        raise FormatError(path, f"header must be {','.join(HEADER)}, got {','.join(header)}", line=1)
    out = []
    while True:
        try:
            row = next(reader, None)
        except csv.Error as e:
            raise FormatError(path, f"not CSV ({e})", line=reader.line_num) from None
        if row is None:
            break
        lineno = reader.line_num
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 7:
            raise FormatError(path, f"expected 7 columns ({','.join(HEADER)}), got {len(row)}", line=lineno)
        try:
            scene_id, im_id, obj_id = int(row[0]), int(row[1]), int(row[2])
            score = float(row[3])
            R = np.array([float(x) for x in row[4].split()], dtype=np.float64)
            t = np.array([float(x) for x in row[5].split()], dtype=np.float64)
            time = float(row[6]) if row[6].strip() else -1.0
        except ValueError as e:
            raise FormatError(path, f"not a number ({e})", line=lineno) from None
        if R.size != 9:
            raise FormatError(path, f"R must have 9 numbers, got {R.size}", line=lineno)
        if t.size != 3:
            raise FormatError(path, f"t must have 3 numbers, got {t.size}", line=lineno)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and math.isfinite(score)):
            raise FormatError(path, "NaN or inf in score, R or t", line=lineno)
        R = R.reshape(3, 3)
        ortho = float(np.abs(R @ R.T - np.eye(3)).max())
        det = float(np.linalg.det(R))
        if ortho > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
            raise FormatError(path, f"R is not a rotation (|R R^T - I| up to {ortho:.3g}, det {det:.3g}; expected "
                              "an orthonormal matrix with det +1, row-major)", line=lineno)
        out.append(PoseResult(scene_id, im_id, obj_id, score, Pose(R, t), time, lineno))
    return out


def format_results_csv(results) -> str:
    buf = io.StringIO()
    buf.write(",".join(HEADER) + "\n")
    for r in results:
        R = " ".join(f"{x:.8f}" for x in r.cam_from_obj.R.reshape(-1))
        t = " ".join(f"{x:.6f}" for x in r.cam_from_obj.t)
        buf.write(f"{r.scene_id},{r.im_id},{r.obj_id},{r.score:.6f},{R},{t},{r.time:.6f}\n")
    return buf.getvalue()


def write_results_csv(path, results) -> None:
    """Write atomically (a reader never sees a half-written file)."""
    write_text_atomic(path, format_results_csv(results))
