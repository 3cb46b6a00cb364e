"""The three sources a config asks for, live or file, behind the one :class:`Source` interface.

``evls run`` (and ``demo``) do::

    camera, serial, sonar = open_sources(cfg)
    async with camera, serial, sonar:
        ...

File sources created here share one :class:`~evls.sources.base.PlaybackClock`, so a dive played
through them keeps its streams aligned exactly as recorded, whatever mix of live and file
sources the config asks for. Paths are used as given (relative ones against the working
directory, as ``config.example.toml`` says).
"""

from __future__ import annotations

from pathlib import Path

from evls.config import CameraConfig, Config, SerialConfig, SonarConfig
from evls.divefiles import loop_period_s
from evls.samples import Chunk, Frame, Line
from evls.sources.base import PlaybackClock, Source, SourceError
from evls.sources.camera import FileCamera, LiveCamera
from evls.sources.serial import FileSerial, LiveSerial
from evls.sources.sonar import FileSonar, LiveSonar

__all__ = ["camera_source", "open_sources", "serial_source", "sonar_source"]


def _file(section: str, path: str) -> str:
    if not path:
        raise SourceError(f"[{section}] source = \"file\" needs file = \"…\" (a dive's file)")
    return path


def camera_source(cfg: CameraConfig, clock: PlaybackClock | None = None) -> Source[Frame]:
    """The ``[camera]`` source: :class:`LiveCamera` or :class:`FileCamera`.

    Raises:
        SourceError: For a file source whose file (or ``camera.csv`` beside it) is missing.
    """
    if cfg.source == "file":
        video = Path(_file("camera", cfg.file))
        period = loop_period_s(video.parent) if cfg.loop and video.parent.is_dir() else None
        return FileCamera(video, clock=clock, loop_period_s=period)
    return LiveCamera(cfg.device, fps=cfg.fps, width=cfg.width, height=cfg.height)


def serial_source(cfg: SerialConfig, clock: PlaybackClock | None = None) -> Source[Line]:
    """The ``[serial]`` source: :class:`LiveSerial` or :class:`FileSerial`.

    Raises:
        SourceError: For a file source whose file is missing.
    """
    if cfg.source == "file":
        return FileSerial(_file("serial", cfg.file), clock=clock)
    return LiveSerial(cfg.device, cfg.baudrate)


def sonar_source(cfg: SonarConfig, clock: PlaybackClock | None = None) -> Source[Chunk]:
    """The ``[sonar]`` source: :class:`LiveSonar` or :class:`FileSonar`.

    Raises:
        SourceError: For a missing file, a device that is not ``host:port``, or settings that
            cannot be encoded into the switch command.
    """
    if cfg.source == "file":
        return FileSonar(_file("sonar", cfg.file), clock=clock)
    return LiveSonar.from_config(cfg)


def open_sources(
    cfg: Config, clock: PlaybackClock | None = None
) -> tuple[Source[Frame], Source[Line], Source[Chunk]]:
    """Create the camera, serial and sonar sources the config asks for.

    Nothing is opened yet: enter each one (``async with``) to start it.

    Args:
        cfg: The configuration; its ``[camera]``, ``[serial]`` and ``[sonar]`` sections are used.
        clock: The playback clock for file sources; default: a new one shared by the three.

    Returns:
        ``(camera, serial, sonar)``.

    Raises:
        SourceError: One line naming the section and the problem (missing file, bad sonar
            endpoint or settings).
    """
    clock = clock if clock is not None else PlaybackClock()
    return (
        camera_source(cfg.camera, clock),
        serial_source(cfg.serial, clock),
        sonar_source(cfg.sonar, clock),
    )
