"""The calibration page in headless Chromium: an operator clicks the eight markers a few pixels
off on a running daemon's frame, sees the refined crosses, checks and saves; the saved pixels are
the true centres within 0.2 px and the daemon's next poses are fixes with them. A swapped pair
is flagged; on a non-local bind a save without the operator token is refused."""

from __future__ import annotations

import asyncio
import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import DiveHost, feed, offset_click, truth_markers, uncalibrated

from evls.app import Daemon, RunState
from evls.config import Config, TankConfig, WebConfig, load_config
from evls.demo import demo_config
from evls.optics.markers import load_markers
from evls.replay import replay
from evls.sim.emulate import DiveEmulator, Endpoints
from evls.webapp import CalibrationPage, WebServer, make_app

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]


async def click_image(page: Any, u: float, v: float) -> None:
    """Click the frame at raw image pixel (u, v) (OpenCV convention)."""
    box = await page.locator("#frame").bounding_box()
    w = await page.evaluate("document.getElementById('frame').width")
    s = box["width"] / w
    await page.mouse.click(box["x"] + (u + 0.5) * s, box["y"] + (v + 0.5) * s)


async def row_state(page: Any, name: str) -> str:
    return await page.get_attribute(f'#markers tr[data-name="{name}"]', "data-state")


async def wait_rows(page: Any, names: list[str], states: tuple[str, ...]) -> None:
    """Until every named row is in one of ``states`` (the page answers each click)."""
    await page.wait_for_function(
        """([names, states]) => names.every(n => states.includes(
             document.querySelector(`#markers tr[data-name="${n}"]`).dataset.state))""",
        arg=[names, list(states)], timeout=60_000)


async def click_all(page: Any, targets: list[tuple[str, tuple[float, float]]]) -> None:
    """Click the markers in the order the page asks for them."""
    for k, (name, px) in enumerate(targets):
        nxt = await page.inner_text("#next b")
        assert nxt == name  # the diagram leads: P1..P4, then P1'..P4'
        await click_image(page, *px)
        await wait_rows(page, [n for n, _ in targets[:k + 1]], ("snapped", "refined"))


def _config(dive: Path, ep: Endpoints, calib: Path, rec: Path) -> Config:
    data = demo_config(dive, ep).model_dump()
    data["calibration"] = {"dir": str(calib)}
    data["record"]["dir"] = str(rec)
    data["viewer"]["port"] = 0
    data["web"]["port"] = 0
    return Config.model_validate(data)


async def test_operator_calibrates_a_running_daemon(calib_dive: Path, tmp_path: Path,
                                                    browser: Any) -> None:
    truth = truth_markers(calib_dive)
    calib = uncalibrated(calib_dive, tmp_path / "calib")
    emulator = DiveEmulator(calib_dive, sonar_port=0)
    got: asyncio.Future[Endpoints] = asyncio.get_running_loop().create_future()
    stop_emu, start = asyncio.Event(), asyncio.Event()
    emu = asyncio.create_task(emulator.run(got.set_result, stop_emu, start))
    ep = await asyncio.wait_for(got, 10)
    daemon = Daemon(_config(calib_dive, ep, calib, tmp_path / "rec"))
    ready: asyncio.Future[RunState] = asyncio.get_running_loop().create_future()

    def on_ready(state: RunState) -> None:
        start.set()
        ready.set_result(state)

    stop = asyncio.Event()
    run = asyncio.create_task(daemon.run(duration_s=200, stop=stop, ready=on_ready))
    try:
        state = await asyncio.wait_for(ready, 30)
        assert state.page_url and state.viewer_url
        shown: list[list[Any]] = []
        assert daemon.viewer is not None
        set_markers = daemon.viewer.set_markers
        daemon.viewer.set_markers = lambda ms: (shown.append(ms), set_markers(ms))[1]

        page = await _open(browser, state.page_url)
        assert "not calibrated" in await page.inner_text("#status")
        assert await page.get_attribute("#viewer-link", "href") == state.viewer_url + "/"
        assert daemon.pipeline.fusion is None  # uncalibrated: frames are lost, not fused

        targets = [(m.name, offset_click(m.pixel, k)) for k, m in enumerate(truth)]
        await click_all(page, targets)
        # From four markers on the crosses are sub-pixel; after the eighth, all are.
        await wait_rows(page, [n for n, _ in targets], ("refined",))
        for m in truth:
            c = await page.get_attribute(f'#markers tr[data-name="{m.name}"]', "data-center")
            assert np.hypot(*np.subtract([float(v) for v in c.split(",")], m.pixel)) < 1.0

        await page.click("#check")
        await page.wait_for_selector("body[data-check='ok']", timeout=60_000)
        assert "fit OK" in await page.inner_text("#messages")
        await page.click("#save")
        await page.wait_for_selector("body[data-saved='1']", timeout=60_000)

        saved = load_markers(calib / "markers.toml")
        err = [float(np.hypot(*np.subtract(s.pixel, t.pixel))) for s, t in zip(
            saved, truth, strict=True)]
        assert max(err) < 0.2, err
        assert (calib / "markers.toml.bak").exists()

        # The daemon takes it between two frames, without a restart; then fixes follow.
        for _ in range(200):
            if daemon.pipeline.calibration_version >= 1 and daemon.pipeline.counters.status[
                    "ok"] >= 10:
                break
            await asyncio.sleep(0.1)
        p = daemon.pipeline
        assert p.calibration_version == 1
        fitted = {m.name: m.pixel for m in p.fit.markers}
        assert all(np.allclose(fitted[s.name], s.pixel, atol=1e-3) for s in saved)
        assert p.counters.status["ok"] >= 10
        camera = p.fit.camera
        for _ in range(50):  # the viewer re-draws the markers of the new calibration
            if shown:
                break
            await asyncio.sleep(0.1)
        assert [m.name for m in shown[-1]] == [m.name for m in saved]
    finally:
        stop.set()
        summary = await run
        stop_emu.set()
        await emu

    # poses.csv: lost while uncalibrated, then fixes.
    rec = Path(summary["recording"])
    with open(rec / "poses.csv") as f:
        status = [r["status"] for r in csv.DictReader(f)]
    first_ok = status.index("ok")
    assert first_ok > 0 and set(status[:first_ok]) == {"lost"}
    assert status[first_ok:].count("ok") >= 0.8 * len(status[first_ok:])
    # ... with the camera where the simulator hung it (the saved pixels are right).
    cam = json.loads((calib_dive / "truth" / "camera.json").read_text())
    assert np.linalg.norm(np.subtract(camera.center, cam["center"])) < 0.005

    # The recording holds the calibration it started with (unclicked) and the one saved
    # mid-run, applied where the run applied it: it replays to the same poses, bit for bit.
    assert load_markers(rec / "calib" / "markers-1.toml") == saved
    assert any(m.pixel is None for m in load_markers(rec / "calib" / "markers.toml"))
    assert (rec / "controls.log").read_text().split()[2:] == ["markers", "1.0"]
    replayed = replay(rec, rec / "calib", load_config(str(rec / "config.toml")),
                      tmp_path / "replayed")
    assert replayed.summary["problems"] == []
    assert (tmp_path / "replayed" / "poses.csv").read_bytes() == \
        (rec / "poses.csv").read_bytes()


async def _serve(dive: Path, calib: Path, web: WebConfig) -> tuple[DiveHost, WebServer]:
    host = DiveHost(calib)
    page = CalibrationPage(host, web, TankConfig(), 1.333)
    feed(page, dive, 12)
    return host, await WebServer.start(make_app(page), web.host, web.port)


async def _open(browser: Any, url: str) -> Any:
    page = await browser.new_page(viewport={"width": 1700, "height": 1000})
    await page.goto(url)
    await page.wait_for_selector("body[data-ready='1']")
    await page.wait_for_function("document.getElementById('frame').width == 1920")
    return page


async def test_swapped_pair_is_flagged(calib_dive: Path, tmp_path: Path, browser: Any) -> None:
    truth = truth_markers(calib_dive)
    calib = uncalibrated(calib_dive, tmp_path / "calib")
    before = (calib / "markers.toml").read_bytes()
    host, server = await _serve(calib_dive, calib, WebConfig(port=0))
    try:
        page = await _open(browser, server.url)
        px = {m.name: offset_click(m.pixel, k) for k, m in enumerate(truth)}
        px["P2"], px["P3"] = px["P3"], px["P2"]  # the classic slip
        await click_all(page, [(m.name, px[m.name]) for m in truth])
        await page.click("#check")
        await page.wait_for_selector("body[data-check='bad']", timeout=60_000)
        assert "P2 and P3 look swapped" in await page.inner_text("#messages")
        for name in ("P2", "P3"):
            assert "flagged" in (await page.get_attribute(
                f'#markers tr[data-name="{name}"]', "class") or "")
        await page.click("#save")  # refused: the check found a problem
        await page.wait_for_selector("#force", timeout=60_000)
        assert "not saved" in await page.inner_text("#messages")
        assert (calib / "markers.toml").read_bytes() == before and not host.applied

        # Re-click the two where they belong: the check passes.
        for k, name in ((1, "P2"), (2, "P3")):
            await page.click(f'#markers tr[data-name="{name}"] button.pick')
            t = next(m for m in truth if m.name == name)
            await click_image(page, *offset_click(t.pixel, k))
        await wait_rows(page, list(px), ("refined",))
        await page.click("#check")
        await page.wait_for_selector("body[data-check='ok']", timeout=60_000)
        assert "fit OK" in await page.inner_text("#messages")
    finally:
        await server.stop()


async def test_save_needs_the_token_on_a_non_local_bind(calib_dive: Path, tmp_path: Path,
                                                        browser: Any) -> None:
    truth = truth_markers(calib_dive)
    calib = uncalibrated(calib_dive, tmp_path / "calib")
    before = (calib / "markers.toml").read_bytes()
    host, server = await _serve(calib_dive, calib,
                                WebConfig(host="0.0.0.0", port=0, token="s3cret-token"))
    try:
        page = await _open(browser, server.url)  # 127.0.0.1 reaches the 0.0.0.0 bind
        await click_all(page, [(m.name, offset_click(m.pixel, k)) for k, m in enumerate(truth)])
        await page.click("#save")
        await page.wait_for_selector("#token-box:not([hidden])", timeout=60_000)
        assert await page.get_attribute("body", "data-save-refused") == "401"
        assert (calib / "markers.toml").read_bytes() == before and not host.applied

        await page.fill("#token", "wrong")
        await page.click("#token-box button")
        await page.wait_for_selector("body[data-refusals='2']", timeout=60_000)
        assert (calib / "markers.toml").read_bytes() == before and not host.applied

        await page.fill("#token", "s3cret-token")
        await page.click("#token-box button")
        await page.wait_for_selector("body[data-saved='1']", timeout=60_000)
        assert len(host.applied) == 1
        assert load_markers(calib / "markers.toml")[0].pixel is not None
    finally:
        await server.stop()
