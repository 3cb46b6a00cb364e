"""``cloud.ply``: a small binary PLY writer and reader (INTERFACES.md §7).

The file is ``binary_little_endian 1.0`` with one element ``vertex`` holding ``float x``,
``float y``, ``float z`` (``map``, m), ``float intensity`` (0–1) and, optionally, ``uint hits``
(the voxel's hit count) — plain PLY that Open3D, CloudCompare and MeshLab read. The header is
exactly::

    ply
    format binary_little_endian 1.0
    comment <optional comment lines>
    element vertex N
    property float x
    property float y
    property float z
    property float intensity
    property uint hits            (only with hit counts)
    end_header

followed by N packed little-endian records. The file is written to a temporary name and renamed,
so a reader never sees half a cloud.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

__all__ = ["PlyCloud", "PlyError", "read_ply", "write_ply"]

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


class PlyError(ValueError):
    """A PLY file this reader does not understand (one line naming the problem)."""


@dataclass(frozen=True)
class PlyCloud:
    """Points read from a PLY file.

    Attributes:
        xyz: (N, 3) float64 positions, m.
        intensity: (N,) float64, or None if the file has no ``intensity``.
        hits: (N,) uint32, or None if the file has no ``hits``.
        properties: Every vertex property, by name, as stored.
    """

    xyz: npt.NDArray[np.float64]
    intensity: npt.NDArray[np.float64] | None
    hits: npt.NDArray[np.uint32] | None
    properties: dict[str, npt.NDArray[np.generic]]


def write_ply(path: Path | str, xyz: npt.ArrayLike, intensity: npt.ArrayLike,
              hits: npt.ArrayLike | None = None, comments: tuple[str, ...] = ()) -> int:
    """Write a point cloud as binary little-endian PLY.

    Args:
        path: File to write (replaced atomically).
        xyz: (N, 3) positions, ``map``, m (stored as float32).
        intensity: (N,) echo strength, 0–1 (float32).
        hits: Optional (N,) hit counts (uint32 property ``hits``).
        comments: Header comment lines (no newlines).

    Returns:
        The number of points written.
    """
    p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    n = len(p)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")]
    if hits is not None:
        fields.append(("hits", "<u4"))
    rec = np.empty(n, dtype=np.dtype(fields))
    rec["x"], rec["y"], rec["z"] = p[:, 0], p[:, 1], p[:, 2]
    rec["intensity"] = np.broadcast_to(np.asarray(intensity, dtype=np.float64), (n,))
    if hits is not None:
        rec["hits"] = np.broadcast_to(np.asarray(hits), (n,))
    lines = ["ply", "format binary_little_endian 1.0"]
    for c in comments:
        if "\n" in c or "\r" in c:
            raise ValueError("a PLY comment cannot contain a newline")
        lines.append(f"comment {c}")
    lines.append(f"element vertex {n}")
    lines += ["property float x", "property float y", "property float z",
              "property float intensity"]
    if hits is not None:
        lines.append("property uint hits")
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii")
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(header)
        f.write(rec.tobytes())
    os.replace(tmp, path)
    return n


def read_ply(path: Path | str) -> PlyCloud:
    """Read a binary little-endian PLY point cloud (vertex element only; other elements after
    it, e.g. faces, are ignored).

    Args:
        path: The file.

    Returns:
        The points and their properties.

    Raises:
        PlyError: If the file is not a binary little-endian PLY with float x, y, z.
    """
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise PlyError(f"{path}: not a PLY file (no 'ply' … 'end_header')")
    header = data[:end].decode("ascii", errors="replace").splitlines()
    if len(header) < 2 or header[1].strip() != "format binary_little_endian 1.0":
        raise PlyError(f"{path}: only 'format binary_little_endian 1.0' is supported")
    n_vertex: int | None = None
    fields: list[tuple[str, str]] = []
    in_vertex = False
    for line in header[2:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "element":
            in_vertex = words[1] == "vertex"
            if in_vertex:
                n_vertex = int(words[2])
            elif n_vertex is None:
                raise PlyError(f"{path}: element {words[1]!r} before 'vertex' is not supported")
            continue
        if words[0] == "property" and in_vertex:
            if words[1] == "list":
                raise PlyError(f"{path}: list properties in 'vertex' are not supported")
            if words[1] not in _TYPES:
                raise PlyError(f"{path}: unknown property type {words[1]!r}")
            fields.append((words[2], "<" + _TYPES[words[1]]))
    if n_vertex is None:
        raise PlyError(f"{path}: no 'element vertex'")
    dt = np.dtype(fields)
    body = data[end + len(b"end_header\n"):]
    if len(body) < n_vertex * dt.itemsize:
        raise PlyError(f"{path}: truncated ({len(body)} bytes for {n_vertex} vertices)")
    rec = np.frombuffer(body, dtype=dt, count=n_vertex)
    names = dt.names or ()
    for c in ("x", "y", "z"):
        if c not in names:
            raise PlyError(f"{path}: no vertex property {c!r}")
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    props = {k: rec[k].copy() for k in names}
    inten = rec["intensity"].astype(np.float64) if "intensity" in names else None
    hits = rec["hits"].astype(np.uint32) if "hits" in names else None
    return PlyCloud(xyz, inten, hits, props)
