"""Output files of a run (INTERFACES.md §7): ``poses.csv`` and ``summary.json``."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, TextIO

from evls.fusion import Pose

POSES_HEADER = "t,x,y,z,yaw,roll,pitch,status"


class PosesWriter:
    """Writes ``poses.csv`` row by row: ``t,x,y,z,yaw,roll,pitch,status`` (m, rad); a ``lost``
    row leaves x..pitch empty."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._f: TextIO = open(self.path, "w", newline="")  # noqa: SIM115 — closed in close()
        self._f.write(POSES_HEADER + "\n")
        self.rows = 0

    def write(self, pose: Pose) -> None:
        """Append one row."""
        if pose.status == "lost" or not math.isfinite(pose.x):
            self._f.write(f"{pose.t:.6f},,,,,,,lost\n")
        else:
            vals = (pose.x, pose.y, pose.z, pose.yaw, pose.roll, pose.pitch)
            self._f.write(f"{pose.t:.6f}," + ",".join(f"{v:.6f}" for v in vals)
                          + f",{pose.status}\n")
        self.rows += 1

    def flush(self) -> None:
        """Push written rows to the OS (a crash then loses nothing written before)."""
        self._f.flush()

    def close(self) -> None:
        """Flush and close."""
        self._f.close()


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write JSON via a temporary file and rename, so a reader never sees half a file."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)


def read_poses_csv(path: Path) -> list[Pose]:
    """Read a ``poses.csv`` back (for evaluate and tests)."""
    out: list[Pose] = []
    lines = Path(path).read_text().splitlines()
    if not lines or lines[0] != POSES_HEADER:
        raise ValueError(f"{path}: not a poses.csv (header {POSES_HEADER!r} expected)")
    for line in lines[1:]:
        f = line.split(",")
        if f[7] == "lost":
            out.append(Pose(float(f[0]), *(math.nan,) * 6, "lost"))  # type: ignore[arg-type]
        else:
            out.append(Pose(float(f[0]), *(float(v) for v in f[1:7]), f[7]))  # type: ignore[arg-type]
    return out


class UnsafePathError(ValueError):
    """An output file name that would land outside the output folder."""


def safe_output_path(folder: Path | str, name: str, suffixes: tuple[str, ...] = ()) -> Path:
    """Where an output named by a user (a viewer control, a web request) may be written.

    The name is taken relative to ``folder`` and must stay inside it once every ``..`` and
    symlink is resolved: absolute paths, ``..`` that climbs out, a symlink pointing elsewhere,
    empty names, NUL bytes and names that are the folder itself are refused.

    Args:
        folder: The run's output folder.
        name: The requested file name, e.g. ``"cloud.ply"`` or ``"exports/map-2.ply"``.
        suffixes: Allowed file suffixes (e.g. ``(".ply",)``); empty allows any.

    Returns:
        The resolved path, inside ``folder``.

    Raises:
        UnsafePathError: One line naming the refused name and why.
    """
    root = Path(folder).resolve()
    if not name or "\0" in name:
        raise UnsafePathError(f"output name {name!r}: empty or not a file name")
    rel = Path(name)
    if rel.is_absolute() or rel.drive:
        raise UnsafePathError(f"output name {name!r}: must be relative to the output folder")
    target = (root / rel).resolve()
    if target == root or not target.is_relative_to(root):
        raise UnsafePathError(f"output name {name!r}: leaves the output folder {root}")
    if suffixes and target.suffix.lower() not in suffixes:
        raise UnsafePathError(f"output name {name!r}: must end in {' or '.join(suffixes)}")
    return target
