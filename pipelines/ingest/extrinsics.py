"""Camera-to-robot-base extrinsics: a 4x4 rigid transform T_base_cam (metres)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from pipelines.errors import input_error
from pipelines.geometry.transforms import orthonormalise, rigidity_error
from pipelines.parsing import parse_json, read_text

RIGID_TOL = 1e-4
_JSON_KEYS = ("T_base_cam", "matrix", "transform")


def load_extrinsics(path: Path) -> np.ndarray:
    """Read T_base_cam from JSON (a 4x4 list, or under ``T_base_cam``/``matrix``/``transform``) or text
    (16 numbers); it must be rigid within 1e-4 (and is then re-orthonormalised)."""
    if not path.is_file():
        raise input_error(path, "no such extrinsics file")
    try:
        if path.suffix.lower() == ".json":
            data = parse_json(path, "extrinsics JSON")
            if isinstance(data, dict):
                key = next((k for k in _JSON_KEYS if k in data), None)
                if key is None:
                    raise input_error(path, f"extrinsics JSON needs one of {', '.join(_JSON_KEYS)}")
                data = data[key]
            T = np.asarray(data, dtype=np.float64)
        else:
            text = read_text(path, "extrinsics text")
            T = np.array([float(x) for x in re.split(r"[\s,]+", text.strip()) if x], dtype=np.float64)
    except (ValueError, TypeError) as exc:
        raise input_error(path, f"cannot read extrinsics ({exc})") from None
    if T.size != 16:
        raise input_error(path, f"extrinsics must be a 4x4 matrix, got {T.size} numbers")
    T = T.reshape(4, 4)
    if not np.isfinite(T).all():
        raise input_error(path, "extrinsics hold non-finite values")
    err = float(rigidity_error(T))
    if err > RIGID_TOL:
        raise input_error(
            path,
            f"extrinsics are not a rigid transform (deviation {err:.2g} > {RIGID_TOL:g}; "
            "expected a rotation, a translation in metres and a last row 0 0 0 1)",
        )
    return orthonormalise(T)
