"""Shared fixtures: one short simulated dive per session for the fault tests; for the
calibration page's tests a simulated dive with truth, an uncalibrated copy of its calibration,
a page host over its frames, and headless Chromium."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from evls.calibration import Calibration, load_calibration
from evls.optics.markers import MarkerSpec, load_markers, save_markers
from evls.sources.dive import DiveReader
from evls.webapp import CalibrationPage

CHROMIUM = "/usr/bin/chromium"
# Never a downloaded browser: Debian's chromium, offline, quiet.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]


def simulate_dive(out: Path, scenario: str, seed: int, duration: float, size: str,
                  *more: str) -> Path:
    """``evls simulate`` into ``out`` in a real process (it must succeed); the dive folder."""
    r = subprocess.run([sys.executable, "-m", "evls", "simulate", "--out", str(out),
                        "--scenario", scenario, "--seed", str(seed), "--duration",
                        str(duration), "--size", size, *more], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "frames" in r.stdout
    return out


@pytest.fixture(scope="session")
def calib_dive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A clean 1920×1080 dive at 5 fps, 30 s long: the vehicle never crosses a marker.
    Full resolution because the disc refinement reaches ~0.1 px there (0.2–0.4 px at 960×540,
    where the discs are 25 px across)."""
    return simulate_dive(tmp_path_factory.mktemp("calib-dive") / "d", "clean", 4, 30,
                         "1920x1080", "--fps", "5")


def truth_markers(dive: Path) -> list[MarkerSpec]:
    """The exact projections of the disc centres (the simulator's truth)."""
    return load_markers(dive / "truth" / "markers.toml")


def uncalibrated(dive: Path, folder: Path) -> Path:
    """A calibration folder for ``dive`` as a new tank has it: the lens, markers not clicked."""
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(dive / "calib" / "lens.toml", folder / "lens.toml")
    save_markers(folder / "markers.toml", [MarkerSpec(m.name, m.world) for m in
                                            truth_markers(dive)], "Not clicked yet.")
    return folder


def offset_click(px: tuple[float, float], k: int, r: float = 4.0) -> tuple[float, float]:
    """A click ``r`` px off the centre, in a direction that differs per marker (3–5 px)."""
    a = 2.4 * k + 0.3
    rr = r + (k % 3 - 1)
    return px[0] + rr * math.cos(a), px[1] + rr * math.sin(a)


class DiveHost:
    """A :class:`~evls.webapp.CalibrationHost` over a calibration folder (what the page needs
    of the daemon); records what it is asked to apply."""

    def __init__(self, calib_dir: Path) -> None:
        self.calib = load_calibration(calib_dir, require_pixels=False)
        self.applied: list[list[MarkerSpec]] = []

    def current_calibration(self) -> Calibration:
        return self.calib

    def apply_markers(self, markers: list[MarkerSpec]) -> None:
        self.applied.append(markers)
        self.calib = Calibration(self.calib.lens, markers, self.calib.source)

    def page_status(self) -> dict[str, Any]:
        return {"fix": "–", "calibration_version": len(self.applied), "viewer_url": None}


def feed(page: CalibrationPage, dive: Path, n: int) -> None:
    """Hand the page the first ``n`` frames of the dive, as the daemon does."""
    for k, frame in enumerate(DiveReader(dive).frames()):
        if k >= n:
            break
        page.add_frame(frame)


@pytest.fixture
async def browser() -> AsyncIterator[Any]:
    from playwright.async_api import async_playwright

    async with async_playwright() as pw:
        b = await pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            await b.close()


@pytest.fixture(scope="session")
def small_dive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An 8 s clean dive at 960×540 with truth (simulated once per session; treat as read-only:
    copy it before damaging it)."""
    return simulate_dive(tmp_path_factory.mktemp("small-dive") / "d", "clean", 8, 8, "960x540")
