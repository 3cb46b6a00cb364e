"""Re-make ``docs/img/calibration.png``: the calibration page mid-calibration on a simulated
Naraha frame (five markers clicked a few pixels off, their refined crosses, the loupe over the
next one), in headless Chromium.

    python docs/calibration_screenshot.py [--out docs/img/calibration.png]
"""

from __future__ import annotations

import argparse
import asyncio
import math
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from playwright.async_api import async_playwright

from evls.calibration import Calibration, load_calibration
from evls.config import TankConfig, WebConfig
from evls.optics.markers import MarkerSpec, load_markers, save_markers
from evls.sources.dive import DiveReader
from evls.webapp import CalibrationPage, WebServer, make_app

CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]


class Host:
    """The page's host over a calibration folder (stands in for the daemon)."""

    def __init__(self, calib: Path) -> None:
        self.calib = load_calibration(calib, require_pixels=False)

    def current_calibration(self) -> Calibration:
        return self.calib

    def apply_markers(self, markers: list[MarkerSpec]) -> None:
        pass

    def page_status(self) -> dict[str, Any]:
        return {"fix": "not calibrated", "calibration_version": 0,
                "viewer_url": "http://127.0.0.1:8080"}


async def main(out: Path) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="evls-shot-"))
    dive = tmp / "dive"
    subprocess.run([sys.executable, "-m", "evls", "simulate", "--out", str(dive), "--scenario",
                    "naraha", "--seed", "1", "--duration", "4", "--fps", "5"], check=True)
    truth = load_markers(dive / "truth" / "markers.toml")
    calib = tmp / "calib"
    calib.mkdir()
    shutil.copy(dive / "calib" / "lens.toml", calib / "lens.toml")
    save_markers(calib / "markers.toml", [MarkerSpec(m.name, m.world) for m in truth])
    page = CalibrationPage(Host(calib), WebConfig(port=0), TankConfig(), 1.333)
    for frame in DiveReader(dive).frames():
        page.add_frame(frame)
    server = await WebServer.start(make_app(page), "127.0.0.1", 0)
    try:
        async with async_playwright() as pw:
            b = await pw.chromium.launch(executable_path="/usr/bin/chromium", headless=True,
                                         args=CHROMIUM_ARGS)
            tab = await b.new_page(viewport={"width": 1680, "height": 900})
            await tab.goto(server.url)
            await tab.wait_for_selector("body[data-ready='1']")
            await tab.wait_for_function("document.getElementById('frame').width == 1920")
            box = await tab.locator("#frame").bounding_box()
            s = box["width"] / 1920

            def at(u: float, v: float) -> tuple[float, float]:
                return box["x"] + (u + 0.5) * s, box["y"] + (v + 0.5) * s

            for k, m in enumerate(truth[:5]):
                a = 2.4 * k + 0.3
                await tab.mouse.click(*at(m.pixel[0] + 4 * math.cos(a),
                                          m.pixel[1] + 4 * math.sin(a)))
                await tab.wait_for_function(
                    "n => document.querySelector(`#markers tr[data-name=\"${n}\"]`)"
                    ".dataset.state.match(/snapped|refined|failed/)", arg=m.name)
            await tab.wait_for_function(
                "n => document.querySelector(`#markers tr[data-name=\"${n}\"]`)"
                ".dataset.state === 'refined'", arg=truth[4].name)
            # Four markers fit a camera already: the check draws the tank and where the
            # markers not clicked yet must be.
            await tab.click("#check")
            await tab.wait_for_selector("#messages p")
            nxt = truth[5].pixel
            await tab.mouse.move(*at(nxt[0] - 14, nxt[1] + 10))
            await tab.wait_for_timeout(300)
            await tab.screenshot(path=str(out))
            await b.close()
    finally:
        await server.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"wrote {out}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "img" / "calibration.png")
    asyncio.run(main(ap.parse_args().out))
