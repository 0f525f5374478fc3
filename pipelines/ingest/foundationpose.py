"""Reading FoundationPose-style pose folders: ``ob_in_cam/<frame>.txt`` (4x4 object-in-camera) plus times.

Accepted forms (docs/ingest.md):
- ``DIR/ob_in_cam/<frame>.txt``: a 4x4 matrix, whitespace- or comma-separated, metres;
- ``DIR/timestamps.txt`` or ``DIR/timestamps.csv``: one line per frame, either ``FRAME,TIME``
  (or ``FRAME TIME``) naming the frame file's stem, or just ``TIME`` for the frame files in sorted
  order; an unparsable first line is a header and skipped; ``#`` starts a comment;
- without a timestamps file, frame stems that are integer nanosecond timestamps (>= 1e15) are used.
TIME is seconds (a decimal number) or integer nanoseconds (>= 1e15), on the recording's clock.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from pipelines.errors import input_error
from pipelines.parsing import read_text

_NS_THRESHOLD = 1e15


def _parse_time(text: str) -> float:
    value = float(text)
    if re.fullmatch(r"\d+", text.strip()) and value >= _NS_THRESHOLD:
        return int(text) * 1e-9
    return value


def _read_matrix(path: Path) -> np.ndarray:
    try:
        values = [float(x) for x in re.split(r"[\s,]+", path.read_text().strip()) if x]
    except ValueError:
        raise input_error(path, "unparsable pose file (expected 16 numbers, a 4x4 matrix)") from None
    except UnicodeDecodeError:
        raise input_error(path, "pose file is not text") from None
    if len(values) != 16:
        raise input_error(path, f"pose file holds {len(values)} numbers, not a 4x4 matrix (16)")
    T = np.array(values).reshape(4, 4)
    if not np.isfinite(T).all():
        raise input_error(path, "pose file holds non-finite values")
    return T


def _timestamps(folder: Path, stems: list[str]) -> dict[str, float]:
    files = [folder / "timestamps.txt", folder / "timestamps.csv"]
    found = [f for f in files if f.is_file()]
    if not found:
        if all(re.fullmatch(r"\d+", s) and int(s) >= _NS_THRESHOLD for s in stems):
            return {s: int(s) * 1e-9 for s in stems}
        raise input_error(folder, "no timestamps.txt or timestamps.csv, and frame names are not nanosecond timestamps")
    path = found[0]
    rows = []
    for lineno, line in enumerate(read_text(path, "timestamps").splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = [p for p in re.split(r"[\s,]+", line) if p]
        try:
            rows.append((parts[0], _parse_time(parts[1])) if len(parts) == 2 else (None, _parse_time(parts[0])))
        except (ValueError, IndexError):
            if not rows and lineno == 1:
                continue  # header
            raise input_error(path, f"line {lineno}: cannot read '{line}' as FRAME,TIME or TIME") from None
    if all(frame is None for frame, _ in rows):
        if len(rows) != len(stems):
            raise input_error(path, f"{len(rows)} times for {len(stems)} pose files")
        return dict(zip(stems, (t for _, t in rows), strict=True))
    times = {frame: t for frame, t in rows if frame is not None}
    orphans = sorted(set(times) - set(stems))
    if orphans:
        raise input_error(
            path,
            f"names frame(s) {', '.join(orphans[:3])}{' …' if len(orphans) > 3 else ''} "
            f"but ob_in_cam/ has no such pose file",
        )
    lacking = [s for s in stems if s not in times]
    if lacking:
        raise input_error(path, f"no time for pose file(s) {', '.join(lacking[:3])}{' …' if len(lacking) > 3 else ''}")
    return times


def read_pose_folder(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) seconds and object-in-camera poses (N, 4, 4) of a pose folder, sorted by frame name."""
    poses_dir = folder / "ob_in_cam"
    if not poses_dir.is_dir():
        raise input_error(folder, "not a pose folder (no ob_in_cam/ inside)")
    files = sorted(poses_dir.glob("*.txt"))
    if not files:
        raise input_error(poses_dir, "no pose files (*.txt)")
    stems = [f.stem for f in files]
    times = _timestamps(folder, stems)
    T = np.stack([_read_matrix(f) for f in files])
    return np.array([times[s] for s in stems]), T
