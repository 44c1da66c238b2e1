"""Trajectory files: vbm's trajectory.csv / markers.csv, TUM, EuRoC, KITTI and named-column tables.

Every pose is camera-to-world T_wc: position = camera centre in the world, unit Hamilton
quaternion in TUM order ``qx qy qz qw``. Timestamps are seconds. Floats are written with
Python's shortest round-trip repr, so a file read back gives bit-identical numbers.
"""
from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd

from vbm.errors import InputError
from vbm.geometry.quaternion import matrix_to_quat, quat_to_matrix
from vbm.io.atomic import atomic_write, atomic_write_text

POSE_COLUMNS = ["frame", "timestamp", "x", "y", "z", "qx", "qy", "qz", "qw"]
TRAJECTORY_COLUMNS = POSE_COLUMNS + ["state", "keyframe", "inliers", "segment"]
MARKERS_COLUMNS = POSE_COLUMNS + ["markers", "reproj_rmse_px"]
TRACKING_STATES = ("tracked", "lost", "relocalized", "initializing")
FORMATS = ("csv", "tum", "euroc", "kitti", "table")


@dataclass
class Trajectory:
    """Timed camera-to-world poses: ``timestamps[N]`` (s), ``positions[N,3]``, ``quaternions[N,4]`` (xyzw).

    ``frames`` holds video frame indices when known; ``extra`` holds any other per-pose
    columns of the source file (state, inliers, markers, ...), row-aligned with the poses.
    """

    timestamps: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray
    frames: np.ndarray | None = None
    extra: pd.DataFrame | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=float).reshape(-1)
        n = len(self.timestamps)
        self.positions = np.asarray(self.positions, dtype=float).reshape(n, 3)
        self.quaternions = np.asarray(self.quaternions, dtype=float).reshape(n, 4)
        if self.frames is not None:
            self.frames = np.asarray(self.frames, dtype=np.int64).reshape(n)
        if self.extra is not None:
            if len(self.extra) != n:
                raise ValueError(f"extra has {len(self.extra)} rows for {n} poses")
            self.extra = self.extra.reset_index(drop=True)

    def __len__(self) -> int:
        return len(self.timestamps)

    def poses(self) -> np.ndarray:
        """The 4×4 camera-to-world matrices [N,4,4]."""
        T = np.zeros((len(self), 4, 4))
        T[:, :3, :3] = quat_to_matrix(self.quaternions) if len(self) else np.zeros((0, 3, 3))
        T[:, :3, 3] = self.positions
        T[:, 3, 3] = 1.0
        return T

    @classmethod
    def from_poses(cls, timestamps: np.ndarray, T: np.ndarray, frames: np.ndarray | None = None,
                   extra: pd.DataFrame | None = None) -> "Trajectory":
        """Build from 4×4 camera-to-world matrices [N,4,4] (rotation part must be orthonormal)."""
        T = np.asarray(T, dtype=float).reshape(-1, 4, 4)
        q = matrix_to_quat(T[:, :3, :3]) if len(T) else np.zeros((0, 4))
        return cls(timestamps, T[:, :3, 3].copy(), q, frames, extra)

    def subset(self, mask: np.ndarray | Sequence[int] | slice) -> "Trajectory":
        """The poses selected by a boolean mask, an index array or a slice, in that order."""
        if isinstance(mask, slice):
            idx = np.arange(len(self))[mask]
        else:
            m = np.asarray(mask)
            idx = np.flatnonzero(m) if m.dtype == bool else m.astype(np.int64)
        return Trajectory(self.timestamps[idx], self.positions[idx], self.quaternions[idx],
                          None if self.frames is None else self.frames[idx],
                          None if self.extra is None else self.extra.iloc[idx].reset_index(drop=True))


# ---------------------------------------------------------------- trajectory.csv / markers.csv

def _pose_columns(T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions [N,3] and quaternions [N,4], NaN for poses that are missing (any NaN in T)."""
    T = np.asarray(T_wc, dtype=float).reshape(-1, 4, 4)
    ok = np.all(np.isfinite(T), axis=(1, 2))
    pos = np.full((len(T), 3), np.nan)
    quat = np.full((len(T), 4), np.nan)
    pos[ok] = T[ok, :3, 3]
    if np.any(ok):
        quat[ok] = matrix_to_quat(T[ok, :3, :3])
    return pos, quat


def _pose_frame(frames: np.ndarray, timestamps: np.ndarray, T_wc: np.ndarray) -> pd.DataFrame:
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    timestamps = np.asarray(timestamps, dtype=float).reshape(-1)
    pos, quat = _pose_columns(T_wc)
    if not (len(frames) == len(timestamps) == len(pos)):
        raise ValueError(f"frames ({len(frames)}), timestamps ({len(timestamps)}) and poses ({len(pos)}) "
                         "must have the same length")
    df = pd.DataFrame({"frame": frames, "timestamp": timestamps})
    for i, c in enumerate("xyz"):
        df[c] = pos[:, i]
    for i, c in enumerate(["qx", "qy", "qz", "qw"]):
        df[c] = quat[:, i]
    return df


def _nullable_int(values: Any, n: int, name: str) -> pd.Series:
    if values is None:
        return pd.Series(pd.array([pd.NA] * n, dtype="Int64"))
    a = np.asarray(values, dtype=float).reshape(-1)
    if len(a) != n:
        raise ValueError(f"{name} has {len(a)} values for {n} frames")
    out = pd.array(np.where(np.isfinite(a), a, 0).astype(np.int64), dtype="Int64")
    out[~np.isfinite(a)] = pd.NA
    return pd.Series(out)


def trajectory_table(frames: np.ndarray, timestamps: np.ndarray, T_wc: np.ndarray,
                     state: Sequence[str], keyframe: np.ndarray | None = None,
                     inliers: np.ndarray | None = None, segment: np.ndarray | None = None) -> pd.DataFrame:
    """The trajectory.csv table, one row per input frame; frames whose T_wc has NaN get empty pose fields.

    ``state`` is one of ``tracked, lost, relocalized, initializing`` per frame; ``keyframe``
    booleans become 0/1; ``inliers`` may be NaN where there was no tracking. ``segment`` names
    the map (world frame) of each pose, 0 the main one; it is empty where there is no pose,
    and 0 for every pose when not given.
    """
    df = _pose_frame(frames, timestamps, T_wc)
    n = len(df)
    st = [str(s) for s in state]
    if len(st) != n:
        raise ValueError(f"state has {len(st)} values for {n} frames")
    bad = sorted(set(st) - set(TRACKING_STATES))
    if bad:
        raise ValueError(f"unknown tracking state(s) {bad}; expected one of {TRACKING_STATES}")
    df["state"] = st
    kf = np.zeros(n, dtype=bool) if keyframe is None else np.asarray(keyframe, dtype=bool).reshape(-1)
    if len(kf) != n:
        raise ValueError(f"keyframe has {len(kf)} values for {n} frames")
    df["keyframe"] = kf.astype(np.int64)
    df["inliers"] = _nullable_int(inliers, n, "inliers")
    posed = np.all(np.isfinite(np.asarray(T_wc, dtype=float).reshape(n, 16)), axis=1)
    seg = np.zeros(n) if segment is None else np.asarray(segment, dtype=float).reshape(-1)
    if len(seg) != n:
        raise ValueError(f"segment has {len(seg)} values for {n} frames")
    df["segment"] = _nullable_int(np.where(posed, seg, np.nan), n, "segment")
    return df


def markers_table(frames: np.ndarray, timestamps: np.ndarray, T_wc: np.ndarray,
                  markers: np.ndarray, reproj_rmse_px: np.ndarray) -> pd.DataFrame:
    """The markers.csv table: pose columns (empty where no pose), then ``markers`` seen and ``reproj_rmse_px``."""
    df = _pose_frame(frames, timestamps, T_wc)
    n = len(df)
    df["markers"] = _nullable_int(markers, n, "markers")
    r = np.asarray(reproj_rmse_px, dtype=float).reshape(-1)
    if len(r) != n:
        raise ValueError(f"reproj_rmse_px has {len(r)} values for {n} frames")
    df["reproj_rmse_px"] = r
    return df


def write_trajectory_csv(path: str | Path, table: pd.DataFrame) -> Path:
    """Write a trajectory.csv or markers.csv table atomically (pose columns first, NaN as empty)."""
    missing = [c for c in POSE_COLUMNS if c not in table.columns]
    if missing:
        raise ValueError(f"trajectory table lacks columns {missing}; it needs {POSE_COLUMNS} first")
    cols = POSE_COLUMNS + [c for c in table.columns if c not in POSE_COLUMNS]
    out = table[cols].copy()
    for c in out.columns:
        if out[c].dtype == bool:  # True/False would not read back as a count
            out[c] = out[c].astype(np.int64)
    # pandas writes floats with repr (shortest round-trip) by default; NaN as an empty field.
    with atomic_write(path, "w", newline="") as f:
        out.to_csv(f, index=False, na_rep="", lineterminator="\n")
    return Path(path)


def write_markers_csv(path: str | Path, table: pd.DataFrame) -> Path:
    """Write a markers.csv table (same as :func:`write_trajectory_csv`, checks the marker columns)."""
    missing = [c for c in MARKERS_COLUMNS if c not in table.columns]
    if missing:
        raise ValueError(f"markers table lacks columns {missing}")
    return write_trajectory_csv(path, table)


def read_trajectory_table(path: str | Path) -> pd.DataFrame:
    """The whole trajectory.csv / markers.csv as a DataFrame, including frames without a pose (NaN).

    A trajectory.csv without a ``segment`` column (older files) reads as one map: segment 0.
    """
    path = _existing(path)
    try:
        df = pd.read_csv(path, skipinitialspace=True, comment=None)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as err:
        raise InputError(f"not a readable CSV table ({str(err).strip().splitlines()[0]})", path=path) from None
    df.columns = [str(c).strip() for c in df.columns]
    for c in POSE_COLUMNS:
        if c not in df.columns:
            raise InputError(f"missing column; a vbm trajectory CSV has the header "
                             f"{','.join(POSE_COLUMNS)},...", path=path, field=c)
    for c in POSE_COLUMNS:
        try:
            df[c] = pd.to_numeric(df[c], errors="raise")
        except (ValueError, TypeError):
            bad = pd.to_numeric(df[c], errors="coerce").isna() & df[c].notna()
            row = int(np.flatnonzero(bad.to_numpy())[0]) + 2  # +1 header, +1 one-based
            raise InputError(f"line {row}: expected a number, got {df[c][bad].iloc[0]!r}",
                             path=path, field=c) from None
    if df["frame"].isna().any() or df["timestamp"].isna().any():
        row = int(np.flatnonzero((df["frame"].isna() | df["timestamp"].isna()).to_numpy())[0]) + 2
        raise InputError(f"line {row}: every row needs a frame and a timestamp", path=path,
                         field="frame" if df["frame"].isna().any() else "timestamp")
    df["frame"] = df["frame"].astype(np.int64)
    if "segment" not in df.columns and "state" in df.columns:
        # a trajectory.csv written before the atlas of maps: one world frame (DESIGN.md)
        posed = df[["x", "y", "z"]].notna().all(axis=1).tolist()
        df["segment"] = pd.array([0 if p else pd.NA for p in posed], dtype="Int64")
    for c in ("keyframe", "inliers", "markers", "segment"):
        # counts come back as float when some rows are empty; keep them integer (nullable)
        if c in df.columns and pd.api.types.is_numeric_dtype(df[c]):
            v = df[c].to_numpy(dtype=float)
            if np.all(np.isnan(v) | (v == np.round(v))):
                df[c] = df[c].astype("Int64")
    return df


def read_trajectory_csv(path: str | Path) -> Trajectory:
    """The posed rows of a trajectory.csv / markers.csv; frames without a pose are left out.

    The non-pose columns (state, keyframe, inliers, markers, ...) are in ``extra``.
    """
    df = read_trajectory_table(path)
    pose_cols = ["x", "y", "z", "qx", "qy", "qz", "qw"]
    vals = df[pose_cols].to_numpy(dtype=float)
    has = np.all(np.isfinite(vals), axis=1)
    partial = np.any(np.isfinite(vals), axis=1) & ~has
    if partial.any():
        row = int(np.flatnonzero(partial)[0]) + 2
        raise InputError(f"line {row}: a pose must have all of x y z qx qy qz qw or none", path=path)
    df = df[has].reset_index(drop=True)
    vals = vals[has]
    _check_quaternions(vals[:, 3:], path, first_line=2, line_numbers=np.flatnonzero(has) + 2)
    extra_cols = [c for c in df.columns if c not in POSE_COLUMNS]
    return Trajectory(df["timestamp"].to_numpy(float), vals[:, :3], vals[:, 3:],
                      df["frame"].to_numpy(np.int64), df[extra_cols] if extra_cols else None)


# ---------------------------------------------------------------- TUM

TUM_HEADER = "# timestamp tx ty tz qx qy qz qw"


def write_tum(path: str | Path, traj: Trajectory, header: bool = True, decimals: int | None = None) -> Path:
    """Write ``timestamp tx ty tz qx qy qz qw`` lines (space separated) atomically.

    Full precision (shortest round-trip repr) by default; ``decimals`` prints that many fixed
    decimals instead, through the numba writer (~30× faster: a million-pose evaluation's aligned
    trajectory). Poses with any non-finite value are skipped: TUM holds only frames with a pose.
    """
    data = np.column_stack([traj.timestamps, traj.positions, traj.quaternions]) if len(traj) \
        else np.zeros((0, 8))
    data = data[np.all(np.isfinite(data), axis=1)]
    if decimals is not None:
        from vbm.io.numeric_csv import save_numeric_csv

        return save_numeric_csv(path, TUM_HEADER if header else None, list(data.T), [decimals] * 8, sep=" ")
    lines = [TUM_HEADER] if header else []
    lines += [" ".join(repr(v) for v in row) for row in data.tolist()]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def _existing(path: str | Path) -> Path:
    path = Path(path)
    if not path.exists():
        raise InputError("file not found", path=path)
    if path.is_dir():
        raise InputError("expected a trajectory file, found a folder", path=path)
    return path


def _data_line_numbers(path: Path) -> np.ndarray:
    """One-based numbers of the lines that hold data (not blank, not a # or % comment)."""
    text = path.read_text(encoding="utf-8-sig")
    return np.array([no for no, line in enumerate(text.splitlines(), start=1)
                     if line.strip() and not line.strip().startswith(("#", "%"))], dtype=np.int64)


class _LazyLines:
    """Line numbers of the data rows, computed only when an error message needs one."""

    def __init__(self, path: Path):
        self.path, self._numbers = path, None

    def __getitem__(self, i: Any) -> Any:
        if self._numbers is None:
            self._numbers = _data_line_numbers(self.path)
        return self._numbers[i]


def _numeric_rows(path: Path, sep: str | None, ncols: Sequence[int] | int, what: str,
                  min_cols: bool = False) -> tuple[np.ndarray, Any]:
    """Parse the non-comment, non-blank lines of a numeric text file into a float matrix.

    Returns (matrix[N,C], one-based line numbers indexable by row); InputError names the
    first bad line. Well-formed files take numpy's C parser (exact, ~10× faster); anything
    it rejects is parsed line by line to say where the problem is.
    """
    allowed = (ncols,) if isinstance(ncols, int) else tuple(ncols)
    # pandas' C parser: ~6x faster than loadtxt on million-line files, and exact (pandas >= 3
    # parses floats round-trip by default; the TUM round-trip property test checks it).
    try:
        m = pd.read_csv(path, sep=r"\s+" if sep is None else sep, comment="#", header=None, dtype=float,
                        engine="c", skip_blank_lines=True,
                        encoding="utf-8-sig").to_numpy()
        if len(m) and np.isfinite(m).all() and ((m.shape[1] >= allowed[0]) if min_cols else (m.shape[1] in allowed)):
            return m, _LazyLines(path)
    except (ValueError, OSError, UnicodeDecodeError, pd.errors.ParserError, pd.errors.EmptyDataError):
        pass
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # loadtxt warns on files without data
            m = np.loadtxt(path, delimiter=sep, comments=("#", "%"), ndmin=2, dtype=float, encoding="utf-8-sig")
        if len(m) and ((m.shape[1] >= allowed[0]) if min_cols else (m.shape[1] in allowed)):
            return m, _LazyLines(path)
    except (ValueError, OSError, UnicodeDecodeError):
        pass
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read the file: {err}", path=path) from None
    rows, numbers = [], []
    width = None
    for no, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#") or s.startswith("%"):
            continue
        parts = [p for p in (s.split(sep) if sep else re.split(r"[\s,]+", s))]
        parts = [p.strip() for p in parts if p.strip() != ""]
        ok = (len(parts) >= allowed[0]) if min_cols else (len(parts) in allowed)
        if not ok or (width is not None and len(parts) != width):
            want = f"at least {allowed[0]}" if min_cols else " or ".join(map(str, allowed))
            raise InputError(f"line {no}: {what} rows have {want} numbers, found {len(parts)}", path=path)
        width = len(parts)
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            bad = next(p for p in parts if not _is_float(p))
            raise InputError(f"line {no}: expected a number, got {bad!r}", path=path) from None
        numbers.append(no)
    if not rows:
        raise InputError(f"no {what} rows found (empty file or only comments)", path=path)
    return np.asarray(rows, dtype=float), np.asarray(numbers)


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _check_quaternions(q: np.ndarray, path: Path, first_line: int = 1,
                       line_numbers: np.ndarray | None = None) -> None:
    n = np.linalg.norm(q, axis=1)
    bad = ~np.isfinite(n) | (np.abs(n - 1.0) > 1e-3)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        line = int(line_numbers[i]) if line_numbers is not None else first_line + i
        raise InputError(f"line {line}: quaternion has norm {n[i]:.6g}, expected a unit quaternion",
                         path=path)


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory (``timestamp tx ty tz qx qy qz qw``; ``#`` comments, blank lines allowed)."""
    path = _existing(path)
    m, lines = _numeric_rows(path, None, 8, "TUM")
    _check_quaternions(m[:, 4:8], path, line_numbers=lines)
    return Trajectory(m[:, 0], m[:, 1:4], m[:, 4:8])


# ---------------------------------------------------------------- EuRoC

_EUROC_NAMES = ["p_RS_R_x", "p_RS_R_y", "p_RS_R_z", "q_RS_w", "q_RS_x", "q_RS_y", "q_RS_z"]


def read_euroc(path: str | Path) -> Trajectory:
    """Read EuRoC ground truth (``#timestamp [ns],p_RS_R_x [m],...,q_RS_w [],q_RS_x [],...``).

    Nanosecond timestamps become seconds; EuRoC's ``w x y z`` quaternion becomes ``x y z w``.
    Columns are found by their header names when a header is present, else by position.
    """
    path = _existing(path)
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        first = f.readline().strip()
    cols = list(range(1, 8))
    if first.startswith("#"):
        names = [re.sub(r"\s*\[.*?\]\s*$", "", h.strip().lstrip("#").strip()) for h in first.split(",")]
        if all(n in names for n in _EUROC_NAMES):
            cols = [names.index(n) for n in _EUROC_NAMES]
    m, lines = _numeric_rows(path, ",", 8, "EuRoC", min_cols=True)
    if max(cols) >= m.shape[1]:
        raise InputError(f"EuRoC rows need {max(cols) + 1} columns, found {m.shape[1]}", path=path)
    # parse timestamps as integers: float64 cannot hold 19-digit nanosecond stamps exactly
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ns = np.loadtxt(path, delimiter=",", comments=("#", "%"), usecols=0, dtype=np.int64,
                            encoding="utf-8-sig", ndmin=1)
        if len(ns) != len(m):
            raise ValueError
    except (ValueError, OverflowError):  # float-formatted stamps: take them as written
        all_lines = path.read_text(encoding="utf-8-sig").splitlines()
        ns = np.array([_ns(all_lines[lines[i] - 1].split(",")[0]) for i in range(len(m))], dtype=np.int64)
    # split into whole seconds and remainder so the division keeps sub-microsecond detail
    t = (ns // 1_000_000_000).astype(float) + (ns % 1_000_000_000).astype(float) * 1e-9
    p = m[:, cols[:3]]
    q_wxyz = m[:, cols[3:]]
    q = np.column_stack([q_wxyz[:, 1:], q_wxyz[:, :1]])
    _check_quaternions(q, path, line_numbers=lines)
    return Trajectory(t, p, q)


def _ns(field: str) -> int:
    s = field.strip()
    try:
        return int(s)
    except ValueError:
        return int(round(float(s)))  # already checked numeric by _numeric_rows


# ---------------------------------------------------------------- KITTI

def read_kitti(path: str | Path, times: str | Path | None = None, fps: float | None = None) -> Trajectory:
    """Read KITTI poses: 12 numbers per row, the row-major 3×4 T_wc of frame i.

    Timestamps come from ``times`` (KITTI's times.txt, one number per line) when given,
    else ``i / fps``, else the frame index itself. ``frames`` is the row index.
    """
    path = _existing(path)
    m, lines = _numeric_rows(path, None, 12, "KITTI")
    n = len(m)
    T = np.zeros((n, 4, 4))
    T[:, :3, :] = m.reshape(n, 3, 4)
    T[:, 3, 3] = 1.0
    R = T[:, :3, :3]
    err = np.linalg.norm(R @ np.swapaxes(R, 1, 2) - np.eye(3), axis=(1, 2))
    bad = (err > 1e-3) | (np.linalg.det(R) < 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"line {lines[i]}: the 3×3 part is not a rotation (|R Rᵀ - I| = {err[i]:.3g})",
                         path=path)
    frames = np.arange(n)
    if times is not None:
        tpath = _existing(times)
        tm, _ = _numeric_rows(tpath, None, 1, "KITTI times")
        if len(tm) != n:
            raise InputError(f"has {len(tm)} timestamps but {path} has {n} poses", path=tpath)
        ts = tm[:, 0]
    elif fps is not None:
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        ts = frames / float(fps)
    else:
        ts = frames.astype(float)
    return Trajectory.from_poses(ts, T, frames)


# ---------------------------------------------------------------- tables with named columns

# A time column's accepted names (lower case, a trailing unit in brackets dropped: "timestamp [s]")
TIME_NAMES = ("timestamp", "time", "ts", "t", "stamp", "secs", "seconds")
# Frame names that mean the fixed frame of a navigation log (a tf tree's root, ROS REP 105)
WORLD_NAMES = {"world", "map", "odom", "earth", "ned", "enu", "local", "global", "origin", "utm", "fixed"}
_TABLE_POSE = ("x", "y", "z", "qx", "qy", "qz", "qw")


def _table_names(header: list[str]) -> list[str]:
    return [re.sub(r"\s*\[.*?\]\s*$", "", h.strip().lstrip("#%").strip()).lower() for h in header]


def _is_table_header(header: list[str]) -> bool:
    names = _table_names(header)
    return set(_TABLE_POSE) <= set(names) and any(n in names for n in TIME_NAMES)


def _camera_is_target(source: str, target: str) -> bool | None:
    """True when the frame named ``target`` is the camera (``source`` the world), False for the
    reverse, None when the names do not tell."""
    s, t = source.strip().lower(), target.strip().lower()
    world_s, world_t = s in WORLD_NAMES, t in WORLD_NAMES
    cam_s, cam_t = "cam" in s or "sensor" in s, "cam" in t or "sensor" in t
    if (world_s or cam_t) and not (world_t or cam_s):
        return True
    if (world_t or cam_s) and not (world_s or cam_t):
        return False
    return None


def read_pose_table(path: str | Path) -> Trajectory:
    """Read a CSV whose header names its columns: a time column, x y z and qx qy qz qw (any order).

    Navigation logs and tf exports come this way (e.g. the Sparus AUV log
    ``ts,source,target,x,y,z,qx,qy,qz,qw``). The time column is the first of ``TIME_NAMES``
    present, in seconds (nanoseconds when every stamp is above 1e15, as ROS writes them). What a
    row's pose means depends on its frame columns:

    - ``source`` / ``target``: the transform that takes points from ``source`` into ``target``
      (tf2's lookupTransform(target, source)); world→camera rows are inverted to camera→world;
    - ``frame_id`` / ``child_frame_id`` (a ROS TransformStamped): the child's pose in
      ``frame_id``; a camera→world row (child = world) is inverted;
    - neither: the camera's pose in the world (camera→world, as TUM).

    Which frame is the world is told by its name (``WORLD_NAMES``, or a name with "cam" / "sensor"
    for the camera); when the names do not tell, the file is refused rather than guessed.
    """
    path = _existing(path)
    try:
        df = pd.read_csv(path, skipinitialspace=True, encoding="utf-8-sig")
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as err:
        raise InputError(f"not a readable CSV table ({str(err).strip().splitlines()[0]})", path=path) from None
    raw = [str(c) for c in df.columns]
    names = _table_names(raw)
    if len(set(names)) != len(names):
        raise InputError("two columns have the same name", path=path)
    df.columns = names
    missing = [c for c in _TABLE_POSE if c not in names]
    tcol = next((n for n in TIME_NAMES if n in names), None)
    if missing or tcol is None:
        raise InputError(f"a pose table needs a time column ({', '.join(TIME_NAMES)}) and "
                         f"{', '.join(_TABLE_POSE)}; missing {', '.join(missing or ['a time column'])}", path=path)
    if not len(df):
        raise InputError("no pose rows (a header only)", path=path)
    vals = {}
    for c in (tcol, *_TABLE_POSE):
        v = pd.to_numeric(df[c], errors="coerce")
        if v.isna().any():
            row = int(np.flatnonzero(v.isna().to_numpy())[0]) + 2      # +1 header, +1 one-based
            raise InputError(f"line {row}: expected a number, got {df[c].iloc[row - 2]!r}", path=path, field=c)
        vals[c] = v.to_numpy(float)
    t = vals[tcol]
    if np.all(np.abs(t) > 1e15):       # ROS nanoseconds; split so the seconds keep sub-microsecond detail
        ns = pd.to_numeric(df[tcol], errors="coerce").astype(np.int64).to_numpy()
        t = (ns // 1_000_000_000).astype(float) + (ns % 1_000_000_000).astype(float) * 1e-9
    p = np.column_stack([vals[c] for c in ("x", "y", "z")])
    q = np.column_stack([vals[c] for c in ("qx", "qy", "qz", "qw")])
    _check_quaternions(q, path, first_line=2)
    pairs = [("source", "target", True), ("frame_id", "child_frame_id", False)]
    invert = np.zeros(len(df), bool)
    for a, b, transform_into_b in pairs:
        if a in names and b in names:
            for src, dst in df[[a, b]].astype(str).drop_duplicates().itertuples(index=False):
                # source/target: T maps source points into target, so camera = target means T_cw;
                # frame_id/child: T is the child's pose in frame_id, so camera = frame_id means T_cw
                cam_target = _camera_is_target(src, dst) if transform_into_b else _camera_is_target(dst, src)
                if cam_target is None:
                    raise InputError(f"cannot tell which of the frames '{src}' and '{dst}' ({a} / {b}) is the world: "
                                     f"name it one of {', '.join(sorted(WORLD_NAMES))}, or drop the two columns if "
                                     "the rows are camera-to-world poses", path=path)
                rows = ((df[a].astype(str) == src) & (df[b].astype(str) == dst)).to_numpy()
                invert[rows] = cam_target
            break
    if invert.any():
        R = quat_to_matrix(q[invert])
        p[invert] = -np.einsum("nji,nj->ni", R, p[invert])     # C = -R^T t
        q[invert] = matrix_to_quat(np.swapaxes(R, 1, 2))
    extra = [c for c in names if c not in (tcol, *_TABLE_POSE)]
    return Trajectory(t, p, q, None, df[extra].reset_index(drop=True) if extra else None)


# ---------------------------------------------------------------- sniffing

def sniff_trajectory_format(path: str | Path) -> str:
    """One of ``csv``, ``tum``, ``euroc``, ``kitti``, from the file's first lines (not its name)."""
    path = _existing(path)
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as f:
            head = [f.readline() for _ in range(50)]
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read the file: {err}", path=path) from None
    head = [h.strip() for h in head if h.strip()]
    if not head:
        raise InputError("empty trajectory file", path=path)
    first = head[0].lstrip("\ufeff")
    header = [h.strip() for h in first.split(",")]
    if set(POSE_COLUMNS) <= set(header):  # trajectory.csv, markers.csv, keyframes.csv
        return "csv"
    if _is_table_header(header):          # a navigation log / tf export with named columns
        return "table"
    if first.startswith("#") and ("p_RS_R_x" in first or "timestamp [ns]" in first):
        return "euroc"
    data = [h for h in head if not h.startswith("#") and not h.startswith("%")]
    if not data:
        raise InputError("no data rows found (only comments)", path=path)
    row = data[0]
    if "," in row:
        parts = [p for p in row.split(",") if p.strip()]
        if len(parts) >= 8 and re.fullmatch(r"\d{12,}", parts[0].strip()):
            return "euroc"
    parts = [p for p in re.split(r"[\s,]+", row) if p]
    if len(parts) == 12:
        return "kitti"
    if len(parts) == 8:
        return "tum"
    raise InputError(f"cannot tell the trajectory format: first data row has {len(parts)} fields "
                     "(TUM has 8, KITTI 12, EuRoC ≥ 8 comma-separated with ns timestamps, "
                     "vbm CSV a 'frame,timestamp,...' header, a table a header naming a time column and "
                     "x,y,z,qx,qy,qz,qw); name it with --format", path=path)


def read_trajectory(path: str | Path, fmt: str = "auto", **kwargs: Any) -> Trajectory:
    """Read a trajectory in any supported format (``auto`` sniffs it). KITTI takes ``times=``/``fps=``."""
    fmt = fmt.lower()
    if fmt == "auto":
        fmt = sniff_trajectory_format(path)
    readers = {"csv": read_trajectory_csv, "tum": read_tum, "euroc": read_euroc, "kitti": read_kitti,
               "table": read_pose_table}
    if fmt not in readers:
        raise InputError(f"unknown trajectory format '{fmt}'; expected auto, {', '.join(FORMATS)}",
                         path=path, field="format")
    if fmt != "kitti" and kwargs:
        raise TypeError(f"{fmt} reader takes no options, got {sorted(kwargs)}")
    traj = readers[fmt](path, **kwargs)
    if len(traj) and np.any(np.diff(traj.timestamps) < 0):
        i = int(np.flatnonzero(np.diff(traj.timestamps) < 0)[0])
        raise InputError(f"timestamps go backwards at pose {i + 1} "
                        f"({float(traj.timestamps[i])!r} then {float(traj.timestamps[i + 1])!r})", path=str(path))
    _refuse_conflicting_poses(traj, path)
    return traj


def _refuse_conflicting_poses(traj: Trajectory, path: str | Path) -> None:
    """Refuse two poses at one timestamp that lie far apart (e.g. two trajectories in one file).

    Real ground truth has equal timestamps with slightly different poses (TUM fr2_desk: 1.2 mm
    apart, 1.6 median steps, from timestamp rounding), so only a jump far beyond the trajectory's
    own motion counts: more than 20 median steps between distinct timestamps. Nearest-timestamp
    association would otherwise pick one of two different places arbitrarily.
    """
    if len(traj) < 3:
        return
    dt = np.diff(traj.timestamps)
    same = np.flatnonzero(dt == 0)
    if not len(same):
        return
    P = np.asarray(traj.positions, float)
    steps = np.linalg.norm(np.diff(P, axis=0), axis=1)
    moving = steps[(dt > 0) & np.isfinite(steps)]
    typical = float(np.median(moving)) if len(moving) else 0.0
    gap = steps[same]
    bad = same[gap > max(20.0 * typical, 1e-9)]
    if len(bad):
        i = int(bad[0])
        raise InputError(f"two different poses at timestamp {float(traj.timestamps[i])!r} (poses {i + 1} and "
                         f"{i + 2}, {gap[same == i][0]:.4g} apart where consecutive poses move "
                         f"{typical:.3g}); each time may have one pose", path=str(path))
