"""Security (issue 7, item 8): both servers bind 127.0.0.1 by default; from a viewer bound to
another address the state-changing controls need the operator token, typed per client; output
names cannot escape the output folder."""

from __future__ import annotations

import asyncio
import os
import threading
import tomllib
from pathlib import Path
from typing import Any

import pytest
from test_viewer import WireClient, _threads_settle, gui_uuid
from viser import _messages as vm

from evls.config import Config, ViewerConfig
from evls.outputs import UnsafePathError, safe_output_path
from evls.viewer import STATE_CHANGING, TOKEN_LABEL, Viewer, _is_loopback

pytestmark = pytest.mark.timeout(60)

ROOT = Path(__file__).resolve().parents[1]


def _listening(port: int) -> set[str]:
    """The local addresses (hex, as /proc/net/tcp{,6} writes them) listening on ``port``."""
    out = set()
    for name in ("tcp", "tcp6"):
        path = Path("/proc/net") / name
        if not path.exists():
            continue
        for row in path.read_text().splitlines()[1:]:
            local, state = row.split()[1], row.split()[3]
            addr, hex_port = local.rsplit(":", 1)
            if state == "0A" and int(hex_port, 16) == port:  # 0A = LISTEN
                out.add(addr)
    return out


def test_both_servers_bind_loopback_by_default() -> None:
    cfg = Config()
    assert cfg.viewer.host == cfg.web.host == "127.0.0.1"
    example = tomllib.loads((ROOT / "config.example.toml").read_text())
    assert example["viewer"]["host"] == example["web"]["host"] == "127.0.0.1"


async def test_the_default_viewer_listens_on_loopback_only() -> None:
    v = Viewer(ViewerConfig(port=0))
    try:
        port = int(v.url.rsplit(":", 1)[1])
        assert _listening(port) == {"0100007F"}  # 127.0.0.1, and nothing else
        assert not v.token_required
    finally:
        await v.aclose()


@pytest.mark.parametrize(("host", "loopback"), [
    ("127.0.0.1", True), ("127.0.0.2", True), ("::1", True), ("localhost", True),
    ("0.0.0.0", False), ("", False), ("::", False), ("192.168.1.20", False),
    ("viewer.lab", False)])
def test_what_counts_as_loopback(host: str, loopback: bool) -> None:
    assert _is_loopback(host) is loopback


async def _press_all(client: WireClient, ms: list[dict[str, Any]], pause: bool = True,
                     threshold: float = 99) -> None:
    """Every state-changing control (a changed value: viser drops an unchanged one)."""
    await client.send(vm.GuiUpdateMessage(gui_uuid(ms, "GuiCheckboxMessage", "Pause map"),
                                          {"value": pause}))
    await client.send(vm.GuiUpdateMessage(gui_uuid(ms, "GuiButtonMessage", "Clear map"),
                                          {"value": True}))
    await client.send(vm.GuiUpdateMessage(gui_uuid(ms, "GuiNumberMessage", "Threshold"),
                                          {"value": threshold}))
    await client.send(vm.GuiUpdateMessage(gui_uuid(ms, "GuiButtonMessage", "Export PLY"),
                                          {"value": True}))


async def test_off_loopback_the_controls_need_the_token_typed_by_that_client() -> None:
    before = set(threading.enumerate())
    v = Viewer(ViewerConfig(host="0.0.0.0", port=0), token="s3cret-token")
    assert v.token_required
    calls: list[str] = []
    marker = asyncio.Event()
    for name in STATE_CHANGING:
        v.on_control(name, lambda *a, n=name: calls.append(n))
    v.on_control("colour_by", lambda mode: marker.set())

    async def round_of(client: WireClient, ms: list[dict[str, Any]], mode: str,
                       pause: bool = True, threshold: float = 99) -> None:
        marker.clear()
        await _press_all(client, ms, pause, threshold)
        await client.send(vm.GuiUpdateMessage(gui_uuid(ms, "GuiDropdownMessage", "Colour by"),
                                              {"value": mode}))
        await asyncio.wait_for(marker.wait(), 10)  # events run in order: the rest are done

    port = int(v.url.rsplit(":", 1)[1])
    url = f"http://127.0.0.1:{port}"
    alice = await WireClient.connect(url)
    bob = await WireClient.connect(url)
    try:
        for c in (alice, bob):
            await c.wait_for(lambda ms: any(m["type"] == "GuiTextMessage" and m["props"].get(
                "label") == TOKEN_LABEL for m in ms))
        ms = alice.messages
        # No token: nothing acts, the checkbox is put back.
        await round_of(alice, ms, "intensity")
        assert calls == [] and v.refused == 4
        assert v._inputs["pause_map"].value is False
        # A wrong token: the same.
        field = gui_uuid(ms, "GuiTextMessage", TOKEN_LABEL)
        await alice.send(vm.GuiUpdateMessage(field, {"value": "guess"}))
        await round_of(alice, ms, "height")
        assert calls == [] and v.refused == 8
        # The right one: every control acts, for this client only.
        await alice.send(vm.GuiUpdateMessage(field, {"value": "s3cret-token"}))
        await round_of(alice, ms, "intensity")
        assert sorted(calls) == sorted(STATE_CHANGING)
        calls.clear()
        await round_of(bob, bob.messages, "height", pause=False, threshold=12)
        assert calls == [] and v.refused == 12
        assert v._inputs["pause_map"].value is True  # still as Alice left it
        # Bob's panel never carried Alice's token.
        assert all("s3cret" not in repr(m) for m in bob.messages)
    finally:
        await alice.close()
        await bob.close()
        await v.aclose()
    assert await _threads_settle(before) == set()


async def test_off_loopback_with_no_token_configured_the_controls_are_off() -> None:
    v = Viewer(ViewerConfig(host="0.0.0.0", port=0), token="")
    calls: list[str] = []
    marker = asyncio.Event()
    v.on_control("clear_map", lambda: calls.append("clear"))
    v.on_control("colour_by", lambda mode: marker.set())
    client = await WireClient.connect(f"http://127.0.0.1:{int(v.url.rsplit(':', 1)[1])}")
    try:
        await client.wait_for(lambda ms: any(m["type"] == "GuiTextMessage" for m in ms))
        ms = client.messages
        await client.send(vm.GuiUpdateMessage(gui_uuid(ms, "GuiTextMessage", TOKEN_LABEL),
                                              {"value": ""}))
        await client.send(vm.GuiUpdateMessage(gui_uuid(ms, "GuiButtonMessage", "Clear map"),
                                              {"value": True}))
        await client.send(vm.GuiUpdateMessage(gui_uuid(ms, "GuiDropdownMessage", "Colour by"),
                                              {"value": "intensity"}))
        await asyncio.wait_for(marker.wait(), 10)
        assert calls == [] and v.refused == 1
    finally:
        await client.close()
        await v.aclose()


@pytest.mark.parametrize("name", ["cloud.ply", "exports/map-2.ply", "a/../cloud.ply",
                                  "./x.PLY"])
def test_output_names_inside_the_folder_are_allowed(tmp_path: Path, name: str) -> None:
    path = safe_output_path(tmp_path, name, (".ply",))
    assert path.is_relative_to(tmp_path.resolve()) and path != tmp_path.resolve()


@pytest.mark.parametrize(("name", "why"), [
    ("../cloud.ply", "leaves"), ("a/../../cloud.ply", "leaves"), ("/etc/evil.ply", "relative"),
    ("", "empty"), (".", "leaves"), ("a\0b.ply", "empty"), ("link/cloud.ply", "leaves"),
    ("cloud.txt", "must end in"), ("sub/..", "leaves")])
def test_output_names_that_escape_are_refused(tmp_path: Path, name: str, why: str) -> None:
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    folder = tmp_path / "rec"
    folder.mkdir()
    os.symlink(outside, folder / "link")  # a symlink inside that points out
    with pytest.raises(UnsafePathError, match=why):
        safe_output_path(folder, name, (".ply",))
