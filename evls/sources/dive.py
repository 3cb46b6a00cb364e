"""File sources: the recorded streams of a dive folder, as the samples a live source yields.

Used by ``evls replay`` (all three merged in time order, as fast as the machine allows) and by
file-backed sources in ``evls run``. Damaged rows and truncated records are skipped and counted,
never fatal (:class:`DiveProblems`), so a dive cut short by a crash replays what it has.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2

from evls.decode_ahead import DecoderError, decoded_frames
from evls.divefiles import find_video, read_camera_csv, read_serial_log, read_sonar_bin
from evls.samples import Chunk, Frame, Line, Sample

FRAMES_AHEAD = 4
"""Frames each decoding process of a replay keeps ready (6 MB each at 1080p)."""


class DiveError(ValueError):
    """A dive folder that cannot be replayed at all."""


@dataclass
class DiveProblems:
    """What could not be read, per file (for summary.json and the console)."""

    notes: list[str] = field(default_factory=list)
    bad_rows: dict[str, int] = field(default_factory=dict)

    def add(self, name: str, bad: int, why: str | None) -> None:
        """Note ``bad`` unreadable rows in file ``name``."""
        if bad:
            self.bad_rows[name] = self.bad_rows.get(name, 0) + bad
            self.notes.append(f"{name}: {bad} unreadable ({why})")


class DiveReader:
    """The streams of one dive folder."""

    def __init__(self, dive: Path) -> None:
        self.dive = Path(dive)
        if not self.dive.is_dir():
            raise DiveError(f"{self.dive}: dive folder not found")
        self.problems = DiveProblems()
        self.video = find_video(self.dive)
        csv = self.dive / "camera.csv"
        # Frame number → time. A frame is timed by its own row, so an unreadable row loses that
        # one frame instead of shifting every later frame onto its neighbour's time.
        self.frame_times: dict[int, float] = {}
        if csv.exists():
            loaded = read_camera_csv(csv)
            self.problems.add("camera.csv", loaded.bad, loaded.problem)
            self.frame_times = dict(loaded.rows)
        elif self.video is not None:
            self.problems.add("camera.csv", 1, "missing: frames cannot be timed")
        if self.video is None and not (self.dive / "serial.log").exists() and not (
            self.dive / "sonar.bin"
        ).exists():
            raise DiveError(f"{self.dive}: no camera, serial.log or sonar.bin in the dive folder")

    def frames(self) -> Iterator[Frame]:
        """Frames in order, each timed by its ``camera.csv`` row (a frame without a readable row
        is skipped); stops at whichever of the two ends first.

        A video is decoded ahead in processes of their own (:mod:`evls.decode_ahead`):
        decoding is most of a replay's work, and there it runs beside the pipeline instead
        of before it.
        """
        times = self.frame_times
        if self.video is None or not times:
            return
        last = max(times)
        if self.video.is_dir():
            files = sorted(self.video.glob("*.png"))
            for k, path in enumerate(files[: last + 1]):
                t = times.get(k)
                if t is None:
                    continue
                img = cv2.imread(str(path), cv2.IMREAD_COLOR)
                if img is None:
                    self.problems.add(self.video.name, 1, f"unreadable frame {path.name}")
                    continue
                yield Frame(t, k, img)
            return
        decoded = decoded_frames(str(self.video), FRAMES_AHEAD)
        n = 0  # frames the video has given
        try:
            for img, jpeg in decoded:
                k, n = n, n + 1
                if k > last:
                    return
                t = times.get(k)
                if t is None:
                    continue  # its camera.csv row was unreadable (counted there)
                if img is None:
                    self.problems.add(self.video.name, 1, f"frame {k} does not decode")
                    continue
                yield Frame(t, k, img, jpeg)
        except DecoderError as exc:
            self.problems.add(self.video.name, 1, str(exc))
            return
        finally:
            decoded.close()
        if n <= last:
            missing = sum(1 for k in times if k >= n)
            self.problems.add(self.video.name, missing, f"video ends after {n} frames, "
                              f"camera.csv times {missing} more")

    def lines(self) -> Iterator[Line]:
        """Serial lines in recorded order."""
        path = self.dive / "serial.log"
        if not path.exists():
            return
        loaded = read_serial_log(path)
        self.problems.add("serial.log", loaded.bad, loaded.problem)
        for t, raw in loaded.rows:
            yield Line(t, raw)

    def chunks(self) -> Iterator[Chunk]:
        """Sonar socket reads in recorded order."""
        path = self.dive / "sonar.bin"
        if not path.exists():
            return
        loaded = read_sonar_bin(path)
        self.problems.add("sonar.bin", loaded.bad, loaded.problem)
        for t, data in loaded.rows:
            yield Chunk(t, data)

    def samples(self) -> Iterator[Sample]:
        """All three streams merged by time (stable: equal times keep camera, serial, sonar
        order), the order a live run processes them in."""
        keyed = (
            ((s.t, 0, i, s) for i, s in enumerate(self.frames())),
            ((s.t, 1, i, s) for i, s in enumerate(self.lines())),
            ((s.t, 2, i, s) for i, s in enumerate(self.chunks())),
        )
        for _, _, _, s in heapq.merge(*keyed, key=lambda x: (x[0], x[1], x[2])):
            yield s
