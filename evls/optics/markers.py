"""The eight passive markers: ``calib/markers.toml`` (INTERFACES.md §3).

Four blue discs float at the surface (P1..P4, z = 0) and four hang at depth D below them
(P1'..P4'). Each has its ``world`` position in ``map`` (m) and, once the operator has clicked it,
its ``pixel``: where its centre appears in the raw camera image (px, sub-pixel).
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path

MARKER_NAMES = ("P1", "P2", "P3", "P4", "P1'", "P2'", "P3'", "P4'")

DEFAULT_SIDE_M = 2.0
"""The surface square's side, m (the Naraha deployment)."""
DEFAULT_DEPTH_M = 1.0
"""D: how far the lower square hangs below the surface one, m (the Naraha deployment)."""


class MarkerFileError(ValueError):
    """A markers file that cannot be used."""


@dataclass(frozen=True)
class MarkerSpec:
    """One marker: name, world position (``map``, m), raw image pixel (px) or ``None``."""

    name: str
    world: tuple[float, float, float]
    pixel: tuple[float, float] | None = None


def default_markers(side_m: float = DEFAULT_SIDE_M,
                    depth_m: float = DEFAULT_DEPTH_M) -> list[MarkerSpec]:
    """The eight markers of a square of side ``side_m`` centred on the ``map`` origin, at the
    surface (z = 0) and ``depth_m`` below it, without pixels.

    P1 is at (−s/2, −s/2), then counter-clockwise seen from above (P2 at +x, P3 at +x +y,
    P4 at +y); P1'..P4' directly below them.
    """
    h = 0.5 * side_m
    xy = [(-h, -h), (h, -h), (h, h), (-h, h)]
    return [MarkerSpec(name, (x, y, 0.0 if k < 4 else -depth_m))
            for k, (name, (x, y)) in enumerate(zip(MARKER_NAMES, xy + xy, strict=True))]


def markers_to_toml(markers: list[MarkerSpec], header: str = "") -> str:
    """Render ``markers.toml``."""
    out = [f"# {line}" for line in header.splitlines()] + ([""] if header else [])
    for m in markers:
        out.append("[[marker]]")
        out.append(f'name = "{m.name}"')
        out.append("world = [" + ", ".join(f"{v:.6f}" for v in m.world) + "]")
        if m.pixel is not None:
            out.append("pixel = [" + ", ".join(f"{v:.4f}" for v in m.pixel) + "]")
        out.append("")
    return "\n".join(out)


def save_markers(path: Path, markers: list[MarkerSpec], header: str = "") -> None:
    """Write ``markers.toml``."""
    Path(path).write_text(markers_to_toml(markers, header))


def save_markers_atomic(path: Path, markers: list[MarkerSpec], header: str = "") -> Path | None:
    """Replace ``markers.toml`` atomically, keeping the old file as ``markers.toml.bak``.

    The new text is written to a temporary file in the same folder, flushed to disk and renamed
    over the old one, so a reader (or a crash) sees either the old file or the new one, never a
    half-written one.

    Returns:
        The backup's path, or None if there was no old file.

    Raises:
        OSError: the folder is not writable (nothing has been changed then).
    """
    path = Path(path)
    text = markers_to_toml(markers, header)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        backup = None
        if path.exists():
            backup = path.with_name(path.name + ".bak")
            shutil.copy2(path, backup)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return backup


def load_markers(path: Path) -> list[MarkerSpec]:
    """Read ``markers.toml``; raises :class:`MarkerFileError` naming the file and problem."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise MarkerFileError(f"{path}: markers file not found") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise MarkerFileError(f"{path}: cannot read markers file ({exc})") from None
    extra = sorted(set(data) - {"marker"})
    if extra:
        raise MarkerFileError(f"{path}: unknown key {extra[0]!r}")
    rows = data.get("marker")
    if not isinstance(rows, list) or not rows:
        raise MarkerFileError(f"{path}: no [[marker]] entries")
    out: list[MarkerSpec] = []
    for i, row in enumerate(rows):
        where = f"{path}: marker {i + 1}"
        bad = sorted(set(row) - {"name", "world", "pixel"})
        if bad:
            raise MarkerFileError(f"{where}: unknown key {bad[0]!r}")
        name = row.get("name")
        if not isinstance(name, str):
            raise MarkerFileError(f"{where}: missing or non-text 'name'")
        world = _floats(row.get("world"), 3, f"{where} ({name}): 'world'")
        pixel = row.get("pixel")
        px = None if pixel is None else _floats(pixel, 2, f"{where} ({name}): 'pixel'")
        out.append(MarkerSpec(name, (world[0], world[1], world[2]),
                              None if px is None else (px[0], px[1])))
    names = [m.name for m in out]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise MarkerFileError(f"{path}: marker {sorted(dup)[0]!r} appears twice")
    return out


def _floats(v: object, n: int, what: str) -> list[float]:
    if not isinstance(v, list) or len(v) != n:
        raise MarkerFileError(f"{what} must be a list of {n} numbers")
    try:
        vals = [float(x) for x in v]
    except (TypeError, ValueError):
        raise MarkerFileError(f"{what} must be a list of {n} numbers") from None
    if not all(math.isfinite(x) for x in vals):
        raise MarkerFileError(f"{what} must be finite")
    return vals
