"""``cloud.ply`` (evls.mapping.ply), read back by an independent reader written here: the header
parsed line by line, the body with ``np.fromfile`` and a structured dtype."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evls.mapping.ply import PlyError, read_ply, write_ply

PLY_TYPES = {"float": "<f4", "uint": "<u4", "uchar": "u1", "int": "<i4", "double": "<f8"}


def independent_read(path: Path) -> tuple[list[str], np.ndarray]:
    """Header lines and the vertex records, without evls code."""
    lines: list[str] = []
    offset = 0
    with open(path, "rb") as f:
        while True:
            raw = f.readline()
            assert raw, "no end_header"
            offset += len(raw)
            line = raw.decode("ascii").rstrip("\n")
            lines.append(line)
            if line == "end_header":
                break
    n = int(next(ln.split()[2] for ln in lines if ln.startswith("element vertex")))
    fields = [(ln.split()[2], PLY_TYPES[ln.split()[1]]) for ln in lines
              if ln.startswith("property")]
    rec = np.fromfile(path, dtype=np.dtype(fields), count=n, offset=offset)
    assert path.stat().st_size == offset + n * np.dtype(fields).itemsize  # nothing left over
    return lines, rec


def test_round_trip_with_hits(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-2.5, 2.5, (1000, 3))
    inten = rng.uniform(0, 1, 1000)
    hits = rng.integers(1, 100, 1000)
    path = tmp_path / "cloud.ply"
    assert write_ply(path, xyz, inten, hits, comments=("made by a test",)) == 1000
    lines, rec = independent_read(path)
    assert lines == [
        "ply",
        "format binary_little_endian 1.0",
        "comment made by a test",
        "element vertex 1000",
        "property float x",
        "property float y",
        "property float z",
        "property float intensity",
        "property uint hits",
        "end_header",
    ]
    np.testing.assert_array_equal(rec["x"], xyz[:, 0].astype(np.float32))
    np.testing.assert_array_equal(rec["y"], xyz[:, 1].astype(np.float32))
    np.testing.assert_array_equal(rec["z"], xyz[:, 2].astype(np.float32))
    np.testing.assert_array_equal(rec["intensity"], inten.astype(np.float32))
    np.testing.assert_array_equal(rec["hits"], hits)
    back = read_ply(path)
    np.testing.assert_allclose(back.xyz, xyz, atol=1e-6)
    assert back.hits is not None and back.intensity is not None
    np.testing.assert_array_equal(back.hits, hits)


def test_minimal_file_without_hits(tmp_path: Path) -> None:
    path = tmp_path / "c.ply"
    write_ply(path, [[1.0, 2.0, -3.0], [0.5, -0.25, -4.75]], [0.25, 1.0])
    lines, rec = independent_read(path)
    assert lines == ["ply", "format binary_little_endian 1.0", "element vertex 2",
                     "property float x", "property float y", "property float z",
                     "property float intensity", "end_header"]
    assert rec.dtype.itemsize == 16
    assert rec[1].tolist() == (0.5, -0.25, -4.75, 1.0)
    assert read_ply(path).hits is None


def test_empty_cloud(tmp_path: Path) -> None:
    path = tmp_path / "e.ply"
    write_ply(path, np.zeros((0, 3)), np.zeros(0))
    lines, rec = independent_read(path)
    assert "element vertex 0" in lines and len(rec) == 0
    assert len(read_ply(path).xyz) == 0


def test_reader_rejects_what_it_does_not_understand(tmp_path: Path) -> None:
    bad = tmp_path / "a.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n")
    with pytest.raises(PlyError, match="binary_little_endian"):
        read_ply(bad)
    bad.write_bytes(b"not a ply")
    with pytest.raises(PlyError):
        read_ply(bad)
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 5\n"
                    b"property float x\nproperty float y\nproperty float z\nend_header\n")
    with pytest.raises(PlyError, match="truncated"):
        read_ply(bad)
    with pytest.raises(ValueError):
        write_ply(tmp_path / "b.ply", [[0.0, 0.0, 0.0]], [0.0], comments=("two\nlines",))
