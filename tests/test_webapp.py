"""The calibration page's HTTP side with aiohttp's test client: routes, validation (400 with one
line), sizes (413), unknown routes (404), static files only from web/, the POST rules and the
operator token on a non-loopback bind; and what the JSON routes compute on a simulated frame."""

from __future__ import annotations

import json
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from aiohttp.test_utils import TestClient, TestServer
from conftest import DiveHost, feed, offset_click, truth_markers, uncalibrated

from evls import webapp
from evls.config import TankConfig, WebConfig
from evls.optics.markers import load_markers
from evls.webapp import MAX_BODY_BYTES, CalibrationPage, make_app

pytestmark = pytest.mark.timeout(120)

TOKEN = "op-token-123"


async def _client(calib_dive: Path, calib: Path, web: WebConfig, frames: int = 12,
                  ) -> tuple[TestClient[Any, Any], DiveHost]:
    host = DiveHost(calib)
    page = CalibrationPage(host, web, TankConfig(), 1.333)
    if frames:
        feed(page, calib_dive, frames)
    client = TestClient(TestServer(make_app(page), host="127.0.0.1", port=0))
    await client.start_server()
    return client, host


@pytest.fixture
async def local(calib_dive: Path, tmp_path: Path) -> AsyncIterator[tuple[Any, DiveHost, Path]]:
    calib = uncalibrated(calib_dive, tmp_path / "calib")
    client, host = await _client(calib_dive, calib, WebConfig(port=0))
    try:
        yield client, host, calib
    finally:
        await client.close()


def _markers(dive: Path, clicks: dict[str, tuple[float, float]] | None = None,
             ) -> list[dict[str, Any]]:
    truth = truth_markers(dive)
    clicks = clicks or {m.name: offset_click(m.pixel, k) for k, m in enumerate(truth)}
    return [{"name": m.name, "world": list(m.world), "click": list(clicks[m.name])}
            for m in truth]


async def _freeze(client: Any) -> int:
    r = await client.post("/api/freeze", json={})
    assert r.status == 200, await r.text()
    return int((await r.json())["snapshot"])


async def test_page_and_state(local: Any, calib_dive: Path) -> None:
    client, _, calib = local
    r = await client.get("/")
    assert r.status == 200 and "calib.js" in await r.text()
    assert "default-src 'self'" in r.headers["Content-Security-Policy"]
    assert r.headers["X-Frame-Options"] == "DENY"
    r = await client.get("/static/calib.js")
    assert r.status == 200 and r.content_type == "text/javascript"
    st = await (await client.get("/api/state")).json()
    assert st["image_size"] == [1920, 1080] and not st["calibrated"]
    assert [m["name"] for m in st["markers"]][:4] == ["P1", "P2", "P3", "P4"]
    assert st["defaults"] == {"side_m": 2.0, "depth_m": 1.0}
    assert st["token_required"] is False and st["frame"]["index"] == 11
    assert st["markers_file"] == str(calib / "markers.toml")
    r = await client.get("/api/frame.jpg")
    assert r.status == 200 and r.content_type == "image/jpeg"
    r2 = await client.get("/api/frame.jpg", headers={"If-None-Match": r.headers["ETag"]})
    assert r2.status == 304


@pytest.mark.parametrize("path", ["/nope", "/api/nope", "/static/", "/static/nope.js",
                                  "/api/snapshot/abc.jpg"])
async def test_unknown_routes_are_404(local: Any, path: str) -> None:
    client = local[0]
    r = await client.get(path)
    assert r.status == 404
    assert "error" in await r.json()


@pytest.mark.parametrize("path", [
    "/static/../pyproject.toml", "/static/%2e%2e/pyproject.toml", "/static/..%2fpyproject.toml",
    "/static/%2e%2e%2fevls%2fwebapp.py", "/static//etc/passwd", "/static/%2fetc%2fpasswd",
    "/static/README.md", "/static/../web/../evls/__init__.py"])
async def test_static_files_never_from_outside_web(local: Any, path: str) -> None:
    client = local[0]
    r = await client.get(path)
    assert r.status == 404, path
    assert b"[project]" not in await r.read()


async def test_static_symlink_out_of_web_refused(local: Any, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    root = tmp_path / "web"
    root.mkdir()
    (root / "index.html").write_text("<html></html>")
    secret = tmp_path / "secret.js"
    secret.write_text("SECRET")
    (root / "link.js").symlink_to(secret)
    monkeypatch.setattr(webapp, "web_root", lambda: root)
    r = await local[0].get("/static/link.js")
    assert r.status == 404 and "SECRET" not in await r.text()


@pytest.mark.parametrize(("body", "why"), [
    (b"{not json", "not valid JSON"),
    (b'{"snapshot": 1, "markers": [{"name": "P1", "world": [0, 0, 0]}], "extra": 1}',
     "extra: unknown key"),
    (b'{"snapshot": 1, "markers": []}', "markers"),
    (b'{"snapshot": "1", "markers": [{"name": "P1", "world": [0, 0, 0]}]}', "snapshot"),
    (b'{"snapshot": 1, "markers": [{"name": "P9", "world": [0, 0, 0]}]}', "markers.0.name"),
    (b'{"snapshot": 1, "markers": [{"name": "P1", "world": [NaN, 0, 0]}]}', "markers.0.world"),
    (b'{"snapshot": 1, "markers": [{"name": "P1", "world": [0, 0]}]}', "markers.0.world"),
    (b'{"snapshot": 1, "markers": [{"name": "P1", "world": [0, 0, 0], "click": [1, 2, 3]}]}',
     "markers.0.click"),
    (b'{"snapshot": 1, "markers": [{"name": "P1", "world": [0, 0, 0]},'
     b' {"name": "P1", "world": [0, 0, 0]}]}', "P1 appears twice"),
])
async def test_bad_bodies_are_400_with_one_line(local: Any, body: bytes, why: str) -> None:
    client = local[0]
    for route in ("/api/refine", "/api/check", "/api/save"):
        r = await client.post(route, data=body, headers={"Content-Type": "application/json"})
        assert r.status == 400, (route, await r.text())
        msg = (await r.json())["error"]
        assert why in msg and "\n" not in msg, msg


async def test_click_outside_the_image_is_400(local: Any, calib_dive: Path) -> None:
    client = local[0]
    sid = await _freeze(client)
    markers = _markers(calib_dive)
    markers[0]["click"] = [5000.0, 10.0]
    r = await client.post("/api/refine", json={"snapshot": sid, "markers": markers})
    assert r.status == 400 and "outside the 1920×1080 image" in (await r.json())["error"]


async def test_oversized_body_is_413(local: Any) -> None:
    client = local[0]
    big = json.dumps({"snapshot": 1, "markers": [], "pad": "x" * (MAX_BODY_BYTES + 10)})
    for route in ("/api/refine", "/api/save", "/api/freeze"):
        r = await client.post(route, data=big, headers={"Content-Type": "application/json"})
        assert r.status == 413, route
        assert "too large" in (await r.json())["error"]


async def test_post_rules(local: Any) -> None:
    client = local[0]
    r = await client.post("/api/freeze", data="{}", headers={"Content-Type": "text/plain"})
    assert r.status == 415  # a foreign page's no-preflight fetch
    r = await client.post("/api/freeze", json={}, headers={"Origin": "http://evil.example"})
    assert r.status == 403 and "cross-origin" in (await r.json())["error"]
    r = await client.post("/api/freeze", json={}, headers={"Host": "evil.example:80"})
    assert r.status == 403  # DNS rebinding onto the loopback bind
    r = await client.get("/api/freeze")
    assert r.status == 405


async def test_freeze_without_frames_and_forgotten_snapshots(calib_dive: Path,
                                                             tmp_path: Path) -> None:
    calib = uncalibrated(calib_dive, tmp_path / "calib")
    client, _ = await _client(calib_dive, calib, WebConfig(port=0), frames=0)
    try:
        r = await client.post("/api/freeze", json={})
        assert r.status == 409 and "no camera frame" in (await r.json())["error"]
        r = await client.post("/api/refine", json={"snapshot": 7, "markers": _markers(
            calib_dive)})
        assert r.status == 410
        assert (await client.get("/api/frame.jpg")).status == 404
    finally:
        await client.close()


async def test_refine_snaps_then_refines(local: Any, calib_dive: Path) -> None:
    client = local[0]
    sid = await _freeze(client)
    truth = {m.name: m.pixel for m in truth_markers(calib_dive)}
    markers = _markers(calib_dive)
    r = await client.post("/api/refine", json={"snapshot": sid, "markers": markers[:3]})
    got = (await r.json())["markers"]
    assert [m["refined"] for m in got] == [False] * 3  # snapped: no camera yet
    assert all(np.hypot(*np.subtract(m["center"], truth[m["name"]])) < 2.0 for m in got)
    r = await client.post("/api/refine", json={"snapshot": sid, "markers": markers})
    got = (await r.json())["markers"]
    assert all(m["refined"] for m in got)
    assert all(np.hypot(*np.subtract(m["center"], truth[m["name"]])) < 0.5 for m in got)
    # A click on bare floor finds no disc, and says why.
    markers[0]["click"] = [960.0, 540.0]
    r = await client.post("/api/refine", json={"snapshot": sid, "markers": markers[:1]})
    m = (await r.json())["markers"][0]
    assert m["center"] is None and m["reason"]


async def test_check_flags_a_swap_and_save_refuses_it(local: Any, calib_dive: Path) -> None:
    client, host, calib = local
    sid = await _freeze(client)
    truth = truth_markers(calib_dive)
    clicks = {m.name: offset_click(m.pixel, k) for k, m in enumerate(truth)}
    clicks["P1'"], clicks["P3'"] = clicks["P3'"], clicks["P1'"]
    body = {"snapshot": sid, "markers": _markers(calib_dive, clicks)}
    res = await (await client.post("/api/check", json=body)).json()
    assert not res["ok"] and sorted(res["swapped"]) == ["P1'", "P3'"]
    assert any("look swapped" in m for m in res["messages"])
    r = await client.post("/api/save", json=body)
    assert r.status == 409 and (await r.json())["can_force"] is True
    assert not host.applied and load_markers(calib / "markers.toml")[0].pixel is None


async def test_save_writes_atomically_keeps_a_backup_and_applies(local: Any,
                                                                 calib_dive: Path) -> None:
    client, host, calib = local
    old = (calib / "markers.toml").read_text()
    sid = await _freeze(client)
    body = {"snapshot": sid, "markers": _markers(calib_dive)}
    res = await (await client.post("/api/check", json=body)).json()
    assert res["ok"] and res["refined"] and res["frames_used"] == 6  # 12 frames, every 2nd
    assert res["fit"]["rms_px"] < 0.5 and len(res["overlay"]["tank"]) >= 2
    r = await client.post("/api/save", json=body)
    assert r.status == 200, await r.text()
    out = await r.json()
    assert out["saved"] == str(calib / "markers.toml")
    assert (calib / "markers.toml.bak").read_text() == old
    assert not [p for p in calib.iterdir() if p.name.endswith(".tmp")]
    saved = load_markers(calib / "markers.toml")
    truth = truth_markers(calib_dive)
    assert max(float(np.hypot(*np.subtract(s.pixel, t.pixel))) for s, t in zip(
        saved, truth, strict=True)) < 0.25
    assert len(host.applied) == 1
    assert np.allclose([m.pixel for m in host.applied[0]], [m.pixel for m in saved], atol=1e-3)
    # Every marker must be there: a partial set is refused before anything is computed.
    body["markers"] = body["markers"][:7]
    r = await client.post("/api/save", json=body)
    assert r.status == 400 and "missing: P4'" in (await r.json())["error"]


async def test_unwritable_folder_is_a_clear_error(local: Any, calib_dive: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    client, host, calib = local
    sid = await _freeze(client)

    def refuse(path: Path, *a: Any, **k: Any) -> None:
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(webapp, "save_markers_atomic", refuse)
    r = await client.post("/api/save", json={"snapshot": sid, "markers": _markers(calib_dive)})
    assert r.status == 500
    assert (await r.json())["error"] == f"cannot write {calib / 'markers.toml'}: Permission denied"
    assert not host.applied


async def test_token_on_a_non_loopback_bind(calib_dive: Path, tmp_path: Path) -> None:
    calib = uncalibrated(calib_dive, tmp_path / "calib")
    client, host = await _client(calib_dive, calib, WebConfig(host="0.0.0.0", token=TOKEN))
    try:
        assert (await (await client.get("/api/state")).json())["token_required"] is True
        sid = await _freeze(client)  # looking and checking are free
        body = {"snapshot": sid, "markers": _markers(calib_dive)}
        assert (await client.post("/api/check", json=body)).status == 200
        # Every route that changes something: without the token, or with a wrong one, refused
        # before the body is even read.
        for headers in ({}, {"X-EVLS-Token": "wrong"}, {"X-EVLS-Token": ""}):
            r = await client.post("/api/save", json=body, headers=headers)
            assert r.status == 401, headers
            assert (await r.json())["token_required"] is True
            r = await client.post("/api/save", data=b"{bad", headers={
                **headers, "Content-Type": "application/json"})
            assert r.status == 401
        assert not host.applied and load_markers(calib / "markers.toml")[0].pixel is None
        r = await client.post("/api/save", json=body, headers={"X-EVLS-Token": TOKEN})
        assert r.status == 200 and len(host.applied) == 1
    finally:
        await client.close()


async def test_non_loopback_bind_without_a_token_refuses_changes(calib_dive: Path,
                                                                 tmp_path: Path) -> None:
    calib = uncalibrated(calib_dive, tmp_path / "calib")
    client, host = await _client(calib_dive, calib, WebConfig(host="192.0.2.7", token=""))
    try:
        sid = await _freeze(client)
        r = await client.post("/api/save", json={"snapshot": sid,
                                                 "markers": _markers(calib_dive)},
                              headers={"X-EVLS-Token": ""})
        assert r.status == 403 and "set [web] token" in (await r.json())["error"]
        assert not host.applied
    finally:
        await client.close()


async def test_an_internal_error_is_500_and_the_server_carries_on(
        local: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    client = local[0]

    def boom(self: Any) -> Any:
        raise RuntimeError("boom")

    monkeypatch.setattr(CalibrationPage, "state_json", boom)
    r = await client.get("/api/state")
    assert r.status == 500 and "internal error" in (await r.json())["error"]
    monkeypatch.undo()
    assert (await client.get("/api/state")).status == 200
