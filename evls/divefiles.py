"""Readers and writers for the raw files of a dive folder (INTERFACES.md §4).

* ``serial.log`` — bytes, one ``b"<t> <line as received>\\n"`` per received line (the line may
  hold any bytes but CR/LF: garbage on the wire is kept as received).
* ``sonar.bin`` — records ``t: float64 LE, n: uint32 LE, n bytes``, one per socket read.
* ``camera.csv`` — header ``frame,t``, one row per frame.

Readers are tolerant: a damaged row or a truncated last record is skipped and counted (the
``bad`` field of the result), never fatal, so a dive cut short by a crash replays what it has.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Generic, TypeVar

_REC = struct.Struct("<dI")
T = TypeVar("T")
MAX_SONAR_READ = 1 << 20  # no socket read is this big: a larger n means a corrupt record


@dataclass
class Loaded(Generic[T]):
    """Rows read from a file, plus how many could not be read and why (first problem)."""

    rows: list[T] = field(default_factory=list)
    bad: int = 0
    problem: str | None = None

    def fail(self, why: str) -> None:
        """Count one unreadable row."""
        self.bad += 1
        if self.problem is None:
            self.problem = why


# ------------------------------------------------------------------------ serial.log


def format_serial_record(t: float, raw: bytes) -> bytes:
    """One ``serial.log`` line for a line received at ``t`` (s)."""
    return f"{t:.6f} ".encode() + raw + b"\n"


def write_serial_log(path: Path, lines: list[tuple[float, bytes]]) -> None:
    """Write a whole ``serial.log``."""
    with open(path, "wb") as f:
        for t, raw in lines:
            f.write(format_serial_record(t, raw))


def read_serial_log(path: Path) -> Loaded[tuple[float, bytes]]:
    """Read ``serial.log`` → ``[(t, raw line)]``; rows without a valid time are counted bad."""
    out: Loaded[tuple[float, bytes]] = Loaded()
    data = Path(path).read_bytes()
    for i, row in enumerate(data.split(b"\n")):
        if not row:
            continue
        head, sep, raw = row.partition(b" ")
        try:
            t = float(head)
        except ValueError:
            out.fail(f"line {i + 1}: no time stamp")
            continue
        if not sep:
            out.fail(f"line {i + 1}: no data after the time stamp")
            continue
        out.rows.append((t, raw.rstrip(b"\r")))
    return out


# ------------------------------------------------------------------------ sonar.bin


def format_sonar_record(t: float, data: bytes) -> bytes:
    """One ``sonar.bin`` record for a socket read at ``t`` (s)."""
    return _REC.pack(t, len(data)) + data


def write_sonar_bin(path: Path, records: list[tuple[float, bytes]]) -> None:
    """Write a whole ``sonar.bin``."""
    with open(path, "wb") as f:
        for t, data in records:
            f.write(format_sonar_record(t, data))


def read_sonar_bin(path: Path) -> Loaded[tuple[float, bytes]]:
    """Read ``sonar.bin`` → ``[(t, bytes)]``; a truncated or absurd tail is counted bad."""
    with open(path, "rb") as f:
        return read_sonar_stream(f)


def read_sonar_stream(f: BinaryIO) -> Loaded[tuple[float, bytes]]:
    """As :func:`read_sonar_bin`, from an open binary file."""
    out: Loaded[tuple[float, bytes]] = Loaded()
    while True:
        head = f.read(_REC.size)
        if not head:
            break
        if len(head) < _REC.size:
            out.fail("truncated record header at the end")
            break
        t, n = _REC.unpack(head)
        if n > MAX_SONAR_READ or t != t:
            out.fail(f"record {len(out.rows) + 1}: implausible header (t={t}, n={n})")
            break
        data = f.read(n)
        if len(data) < n:
            out.fail(f"record {len(out.rows) + 1}: truncated ({len(data)} of {n} bytes)")
            break
        out.rows.append((t, data))
    return out


# ------------------------------------------------------------------------ camera.csv


def read_camera_csv(path: Path) -> Loaded[tuple[int, float]]:
    """Read ``camera.csv`` → ``[(frame, t)]``; needs the header ``frame,t``."""
    out: Loaded[tuple[int, float]] = Loaded()
    lines = Path(path).read_text(errors="replace").splitlines()
    if not lines or lines[0].strip() != "frame,t":
        out.fail("missing header 'frame,t'")
        return out
    for i, line in enumerate(lines[1:], start=2):
        parts = line.split(",")
        try:
            out.rows.append((int(parts[0]), float(parts[1])))
        except (ValueError, IndexError):
            out.fail(f"line {i}: not 'frame,t'")
    return out


def write_camera_csv(path: Path, times: list[float]) -> None:
    """Write ``camera.csv`` for frames 0..N−1 at ``times`` (s)."""
    with open(path, "w") as f:
        f.write("frame,t\n")
        for k, t in enumerate(times):
            f.write(f"{k},{t:.6f}\n")


#: The pause between two passes of a looped dive (``evls emulate --loop``, ``[camera] loop``), s.
LOOP_GAP_S = 0.5


def loop_period_s(dive: Path) -> float:
    """How often a looped dive starts again, s: from its first to its last stamp over
    ``camera.csv``, ``serial.log`` and ``sonar.bin``, plus :data:`LOOP_GAP_S`. The emulator and
    a looping file camera both take it from here, so their passes stay aligned for ever."""
    dive = Path(dive)
    stamps: list[float] = []
    if (dive / "camera.csv").exists():
        rows = read_camera_csv(dive / "camera.csv").rows
        stamps += [rows[0][1], rows[-1][1]] if rows else []
    if (dive / "serial.log").exists():
        rows_s = read_serial_log(dive / "serial.log").rows
        stamps += [rows_s[0][0], rows_s[-1][0]] if rows_s else []
    if (dive / "sonar.bin").exists():
        rows_b = read_sonar_bin(dive / "sonar.bin").rows
        stamps += [rows_b[0][0], rows_b[-1][0]] if rows_b else []
    return (max(stamps) - min(stamps) if stamps else 0.0) + LOOP_GAP_S


def find_video(dive: Path) -> Path | None:
    """The dive's video: ``camera.avi``/``.mkv``/``.mp4`` or a ``camera/`` folder of PNGs."""
    for name in ("camera.avi", "camera.mkv", "camera.mp4", "camera"):
        p = Path(dive) / name
        if p.exists():
            return p
    return None


# ------------------------------------------------------------------------ controls.log


def read_controls_log(path: Path) -> Loaded[tuple[int, float, str, float]]:
    """Read a recorded run's ``controls.log`` → ``[(n, t, name, value)]`` in file order
    (see :mod:`evls.record`); a missing file is no controls."""
    out: Loaded[tuple[int, float, str, float]] = Loaded()
    if not Path(path).exists():
        return out
    for i, row in enumerate(Path(path).read_text().splitlines()):
        parts = row.split()
        if not parts:
            continue
        try:
            n, t, name, value = int(parts[0]), float(parts[1]), parts[2], float(parts[3])
        except (ValueError, IndexError):
            out.fail(f"line {i + 1}: not '<n> <t> <name> <value>'")
            continue
        out.rows.append((n, t, name, value))
    return out
