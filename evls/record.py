"""The recorder: every raw input of a live run, as it arrives, into a dive folder (§4).

``camera.avi`` (the camera's own JPEG bytes, unchanged) + ``camera.csv``, ``serial.log``,
``sonar.bin``, ``config.toml`` with the settings in force (what ``evls replay`` uses by default),
``dive.toml`` (what recorded it, when), ``calib/`` (the calibration the run started with: lens
and markers, clicked or not) and ``controls.log``: the operator's map controls, one per line,
``<n> <t> <name> <value>`` — applied after the first ``n`` samples of the run in time order (the
order the replay merges them in; ``t`` is the stamp of the n-th, for people), so that ``evls
replay`` applies them at the same place. A calibration saved on the page mid-run is a control
too: ``markers <k>``, its markers in ``calib/markers-<k>.toml``. So ``evls replay REC --calib
REC/calib --out OUT`` gives what the run gave, calibration changes and all.
:meth:`Recorder.flush` is called at least once a second by the daemon, so a crash loses at most
the last second; every file stays readable up to its last flush (the AVI header is rewritten at
each flush).
"""

from __future__ import annotations

import datetime as dt
import logging
import queue
import threading
from pathlib import Path
from typing import Any, BinaryIO, TextIO

from evls import __version__
from evls.calibration import Calibration
from evls.config import Config, config_to_toml
from evls.divefiles import format_serial_record, format_sonar_record
from evls.optics.markers import MarkerSpec, save_markers
from evls.samples import Chunk, Frame, Line
from evls.video import MjpegAviWriter, encode_jpeg


def new_dive_folder(root: Path, now: dt.datetime | None = None) -> Path:
    """A fresh, dated folder under ``root`` (``2026-12-14T20-31-05``, suffixed if taken)."""
    now = now or dt.datetime.now()
    base = Path(root) / now.strftime("%Y-%m-%dT%H-%M-%S")
    path, k = base, 1
    while path.exists():
        k += 1
        path = base.with_name(f"{base.name}-{k}")
    path.mkdir(parents=True)
    return path


class Recorder:
    """Writes the raw samples of one run into ``folder``.

    Args:
        folder: the dive folder (created if needed).
        cfg: the settings in force (written to ``config.toml``; ``dive.toml`` says what
            recorded it and when).
        fps: the camera's nominal frame rate (AVI header only; true times are in camera.csv).
        calib: the calibration the run starts with (written to ``calib/``).
    """

    def __init__(self, folder: Path, cfg: Config, fps: float,
                 calib: Calibration | None = None) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.fps = fps
        started = dt.datetime.now().isoformat(" ", "seconds")
        (self.folder / "dive.toml").write_text(
            f'producer = "evls run {__version__}"\nstarted = "{started}"\n'
            "# The settings in force are in config.toml, which evls replay uses by default.\n")
        (self.folder / "config.toml").write_text(
            f"# The settings in force in the run recorded here ({started}).\n"
            + config_to_toml(cfg))
        self._calib_dir = self.folder / "calib"
        self._calib_changes = 0
        if calib is not None:
            self._calib_dir.mkdir(exist_ok=True)
            calib.lens.save(self._calib_dir / "lens.toml")
            save_markers(self._calib_dir / "markers.toml", calib.markers,
                         f"# The markers the run recorded here started with ({started}).\n")
        self._video: MjpegAviWriter | None = None
        self._csv: TextIO = open(self.folder / "camera.csv", "w")  # noqa: SIM115 — see close()
        self._csv.write("frame,t\n")
        self._serial: BinaryIO = open(self.folder / "serial.log", "wb")  # noqa: SIM115
        self._sonar: BinaryIO = open(self.folder / "sonar.bin", "wb")  # noqa: SIM115
        self._controls: TextIO = open(self.folder / "controls.log", "w")  # noqa: SIM115
        self.frames = self.lines = self.chunks = 0

    def frame(self, f: Frame) -> None:
        """Record one frame (its JPEG bytes as received, or encoded if the camera sent raw)."""
        if self._video is None:
            h, w = f.image.shape[:2]
            self._video = MjpegAviWriter(self.folder / "camera.avi", self.fps, (w, h))
        self._video.write(f.jpeg if f.jpeg is not None else encode_jpeg(f.image))
        self._csv.write(f"{self.frames},{f.t:.6f}\n")
        self.frames += 1

    def line(self, line: Line) -> None:
        """Record one serial line."""
        self._serial.write(format_serial_record(line.t, line.raw))
        self.lines += 1

    def chunk(self, c: Chunk) -> None:
        """Record one sonar socket read."""
        self._sonar.write(format_sonar_record(c.t, c.data))
        self.chunks += 1

    def control(self, n: int, t: float, name: str, value: float) -> None:
        """Record one map control, applied after the first ``n`` samples (the n-th stamped
        ``t``)."""
        self._controls.write(f"{n} {t:.6f} {name} {value!r}\n")

    def markers(self, n: int, t: float, markers: list[MarkerSpec]) -> None:
        """Record a calibration the operator saved, in use after the first ``n`` samples: its
        markers as ``calib/markers-<k>.toml`` and the control ``markers <k>``."""
        self._calib_changes += 1
        k = self._calib_changes
        self._calib_dir.mkdir(exist_ok=True)
        save_markers(self._calib_dir / f"markers-{k}.toml", markers,
                     f"# Saved on the calibration page mid-run, in use from sample {n} on.\n")
        self.control(n, t, "markers", float(k))

    def flush(self) -> None:
        """Everything received so far reaches the OS (called ≥ 1 Hz)."""
        if self._video is not None:
            self._video.flush()
        for f in (self._csv, self._serial, self._sonar, self._controls):
            f.flush()

    def close(self) -> None:
        """Finish the files."""
        if self._video is not None:
            self._video.close()
        for f in (self._csv, self._serial, self._sonar, self._controls):
            f.close()


logger = logging.getLogger(__name__)


class RecorderThread:
    """A :class:`Recorder` whose writes happen on a thread of their own, in call order.

    The daemon's loop must not block on the disk: a ``write()`` into the page cache is quick
    until the kernel throttles a process that dirties pages faster than they are written back
    (another program writing big files is enough), and then it blocks for tens of ms. Here the
    loop only queues; the samples are immutable, so nothing is copied.

    Same methods as :class:`Recorder`; :meth:`close` finishes the files and joins the thread.
    """

    def __init__(self, recorder: Recorder) -> None:
        self.recorder = recorder
        self.folder = recorder.folder
        self._q: queue.SimpleQueue[tuple[str, tuple[Any, ...]] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="evls-recorder", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while (item := self._q.get()) is not None:
            name, args = item
            try:
                getattr(self.recorder, name)(*args)
            except Exception:  # a full disk must not kill the run: log, carry on
                logger.exception("recorder: %s failed", name)
        self.recorder.close()

    def frame(self, f: Frame) -> None:
        """Queue one frame."""
        self._q.put(("frame", (f,)))

    def line(self, line: Line) -> None:
        """Queue one serial line."""
        self._q.put(("line", (line,)))

    def chunk(self, c: Chunk) -> None:
        """Queue one sonar read."""
        self._q.put(("chunk", (c,)))

    def control(self, n: int, t: float, name: str, value: float) -> None:
        """Queue one map control (see :meth:`Recorder.control`)."""
        self._q.put(("control", (n, t, name, value)))

    def markers(self, n: int, t: float, markers: list[MarkerSpec]) -> None:
        """Queue a saved calibration (see :meth:`Recorder.markers`)."""
        self._q.put(("markers", (n, t, markers)))

    def flush(self) -> None:
        """Queue a flush of everything queued before it."""
        self._q.put(("flush", ()))

    def begin_close(self) -> None:
        """Queue the end: what is queued is written, then the files are finished."""
        self._q.put(None)

    @property
    def alive(self) -> bool:
        """Whether the thread is still writing."""
        return self._thread.is_alive()

    def close(self, timeout_s: float = 30.0) -> None:
        """Write what is queued, finish the files, and join the thread."""
        self.begin_close()
        self._thread.join(timeout_s)
