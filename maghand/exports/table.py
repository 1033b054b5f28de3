"""A recording's poses as a table: one row per frame, one column per pose value, named with its unit (pandas)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from maghand.io.outputs import write_text_atomically
from maghand.pose import FINGER_NAMES, PALM_NAMES, PALM_POSITION_SLICE, PALM_QUATERNION_SLICE

#: Column names of the pose vector in the table, each with its unit.
POSE_COLUMNS = (
    tuple(f"{name}_m" for name in PALM_NAMES[PALM_POSITION_SLICE])
    + PALM_NAMES[PALM_QUATERNION_SLICE]
    + tuple(f"{name}_deg" for name in FINGER_NAMES)
)


def pose_table(time_s: np.ndarray, poses: np.ndarray, valid: np.ndarray) -> pd.DataFrame:
    """Frames as rows: ``time_s``, ``valid`` (0/1), the 32 pose values (NaN where a frame is not valid)."""
    poses = np.where(np.asarray(valid, bool)[:, None], np.asarray(poses, dtype=float), np.nan)
    table = pd.DataFrame(poses, columns=list(POSE_COLUMNS))
    table.insert(0, "valid", np.asarray(valid, bool).astype(int))
    table.insert(0, "time_s", np.asarray(time_s, dtype=float))
    return table


def write_csv(path: str | Path, time_s: np.ndarray, poses: np.ndarray, valid: np.ndarray) -> Path:
    """Write the pose table as CSV (full float precision, empty cells for NaN) under a temporary name."""
    return write_text_atomically(path, pose_table(time_s, poses, valid).to_csv(index=False, float_format="%.9g"))
