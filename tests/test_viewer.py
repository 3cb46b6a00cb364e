"""The viser viewer, checked on the wire: a Python websocket client stands in for a browser tab.

viser's protocol (1.x): the client offers subprotocol ``viser-v<version>``; it sends plain msgpack
messages (``{"type": ..., fields}``) and must send a ``ViewerCameraMessage`` before GUI events
count; the server sends frames of ``[u64 msgpack size][u64 zstd size][zstd msgpack][8-aligned raw
buffers]`` whose msgpack holds ``{"messages": [...], "binaryBufferLengths": [...]}``, numpy arrays
replaced by ``{"__binary_index": i, "dtype": ...}`` placeholders.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import cv2
import msgspec
import numpy as np
import pytest
import viser
import viser.transforms as vtf
import websockets
import zstandard
from viser import _messages as vm
from websockets.asyncio.client import ClientConnection
from websockets.typing import Subprotocol

from evls.config import ViewerConfig
from evls.fusion import Pose
from evls.optics.camera import RefractiveCamera, look_down_rotation
from evls.optics.lens import Lens
from evls.optics.markers import MarkerSpec
from evls.viewer import _LUT_INTENSITY, Viewer, ViewerError, rpy_to_wxyz

pytestmark = pytest.mark.timeout(60)

Msg = dict[str, Any]


# --------------------------------------------------------------------------- a wire client


def _restore(obj: Any, buffers: list[np.ndarray]) -> Any:
    """Replace binary placeholders by the numpy arrays they stand for."""
    if isinstance(obj, dict):
        if "__binary_index" in obj and "dtype" in obj:
            return buffers[obj["__binary_index"]].view(np.dtype(obj["dtype"]))
        return {k: _restore(v, buffers) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_restore(v, buffers) for v in obj]
    return obj


def decode_frame(frame: bytes) -> list[Msg]:
    """One server → client websocket frame → its messages (arrays restored)."""
    inner_len = int.from_bytes(frame[0:8], "little")
    packed_len = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16:16 + packed_len],
                                                    max_output_size=inner_len)
    payload = msgspec.msgpack.decode(inner)
    buffers: list[np.ndarray] = []
    offset = 16 + packed_len
    for n in payload["binaryBufferLengths"]:
        offset += (8 - offset % 8) % 8
        buffers.append(np.frombuffer(frame, dtype=np.uint8, count=n, offset=offset))
        offset += n
    return [_restore(m, buffers) for m in payload["messages"]]


class WireClient:
    """A headless viser client: collects every message the server sends."""

    def __init__(self, ws: ClientConnection) -> None:
        self.ws = ws
        self.messages: list[Msg] = []
        self._new = asyncio.Event()
        self._reader = asyncio.create_task(self._read())

    @classmethod
    async def connect(cls, url: str, *, camera: bool = True) -> WireClient:
        ws = await websockets.connect(
            url.replace("http://", "ws://"), max_size=None, compression=None,
            subprotocols=[Subprotocol(f"viser-v{viser.__version__}")])
        client = cls(ws)
        if camera:
            # What a browser sends first; until then viser does not count the client as connected
            # and ignores its GUI events.
            await client.send(vm.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0), position=(5.0, -5.0, 2.0), fov=1.0, near=0.01,
                far=1000.0, image_height=480, image_width=640, look_at=(0.0, 0.0, -2.5),
                up_direction=(0.0, 0.0, 1.0)))
        return client

    async def send(self, message: vm.Message) -> None:
        await self.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    async def _read(self) -> None:
        try:
            async for frame in self.ws:
                assert isinstance(frame, bytes)
                self.messages.extend(decode_frame(frame))
                self._new.set()
        except websockets.ConnectionClosed:
            pass

    async def wait_for(self, pred: Callable[[list[Msg]], bool], timeout: float = 10.0) -> None:
        """Wait until ``pred(all messages so far)`` holds."""
        deadline = time.monotonic() + timeout
        while not pred(self.messages):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                types = sorted({m["type"] for m in self.messages})
                raise AssertionError(f"condition not met; received types: {types}")
            self._new.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._new.wait(), min(remaining, 0.2))

    async def close(self) -> None:
        await self.ws.close()
        await self._reader


def cloud_state(messages: list[Msg]) -> dict[str, np.ndarray]:
    """Node name → the latest points of each cloud chunk, replaying create/update/remove."""
    state: dict[str, np.ndarray] = {}
    for m in messages:
        name = m.get("name", "")
        if not name.startswith("/cloud/"):
            continue
        # Arrays arrive as flat buffers; points are (N, 3).
        if m["type"] == "PointCloudMessage":
            state[name] = m["props"]["points"].reshape(-1, 3)
        elif m["type"] == "SceneNodeUpdateMessage" and "points" in m["updates"]:
            state[name] = m["updates"]["points"].reshape(-1, 3)
        elif m["type"] == "RemoveSceneNodeMessage":
            state.pop(name, None)
    return state


def gui_uuid(messages: list[Msg], type_: str, label: str) -> str:
    for m in messages:
        if m["type"] == type_ and m["props"].get("label") == label:
            return str(m["uuid"])
    raise AssertionError(f"no {type_} labelled {label!r}")


# --------------------------------------------------------------------------- fixtures


async def _threads_settle(before: set[threading.Thread], timeout: float = 3.0) -> set[str]:
    """The threads started since ``before`` that are still alive after a grace period."""
    deadline = time.monotonic() + timeout
    while True:
        extra = {t.name for t in threading.enumerate() if t not in before}
        if not extra or time.monotonic() > deadline:
            return extra
        await asyncio.sleep(0.05)


def _pose(i: int, status: str = "ok") -> Pose:
    return Pose(t=0.1 * i, x=0.5 + 0.05 * i, y=-0.2, z=-1.5, yaw=0.1 * i, roll=0.02, pitch=-0.03,
                status=status)  # type: ignore[arg-type]


def _points(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    xyz = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(-5, 0, n)])
    return xyz.astype(np.float32), rng.uniform(0, 1, n).astype(np.float32)


# --------------------------------------------------------------------------- tests


async def test_client_receives_chunks_and_pose() -> None:
    before = set(threading.enumerate())
    v = Viewer(ViewerConfig(port=0), chunk_points=5_000)
    assert v.url.startswith("http://127.0.0.1:") and not v.url.endswith(":0")
    rng = np.random.default_rng(1)
    for i in range(6):  # 12k points: two sealed chunks of 5k and a live one of 2k
        v.update_pose(_pose(i))
        v.add_points(*_points(rng, 2_000))
        v.tick()
    assert len(v.chunk_names) == 3

    client = await WireClient.connect(v.url)
    names = v.chunk_names
    await client.wait_for(lambda ms: set(cloud_state(ms)) == set(names))
    state = cloud_state(client.messages)
    assert [len(state[n]) for n in names] == [5_000, 5_000, 2_000]
    assert all(p.dtype == np.float32 for p in state.values())  # not viser's float16 default

    # The vehicle frame is at the last pose, rotated as the pose says.
    def vehicle_at(ms: list[Msg], x: float) -> bool:
        pos = [m["position"] for m in ms
               if m["type"] == "SetPositionMessage" and m["name"] == "/vehicle"]
        return bool(pos) and math.isclose(pos[-1][0], x, abs_tol=1e-6)

    await client.wait_for(lambda ms: vehicle_at(ms, _pose(5).x))
    wxyz = [m["wxyz"] for m in client.messages
            if m["type"] == "SetOrientationMessage" and m["name"] == "/vehicle"][-1]
    R = vtf.SO3(np.asarray(wxyz)).as_matrix()
    np.testing.assert_allclose(R, _pose(5).R_map_base(), atol=1e-9)

    # Live updates after connecting: a new pose and the live chunk growing.
    v.update_pose(_pose(20))
    v.add_points(*_points(rng, 1_000))
    v.tick()
    await client.wait_for(lambda ms: vehicle_at(ms, _pose(20).x))
    await client.wait_for(lambda ms: len(cloud_state(ms).get(names[-1], ())) == 3_000)

    # Stopping with an in-process client still connected: a synchronous stop() on this loop
    # would block ~6 s (the close handshake needs the loop); aclose() must not.
    t0 = time.monotonic()
    await v.aclose()
    assert time.monotonic() - t0 < 2.0
    await asyncio.wait_for(client.close(), 5)
    await v.aclose()  # idempotent
    v.tick()  # and harmless after closing
    assert await _threads_settle(before) == set()


async def test_controls_run_on_our_loop() -> None:
    before = set(threading.enumerate())
    loop = asyncio.get_running_loop()
    v = Viewer(ViewerConfig(port=0))
    seen: dict[str, tuple[Any, bool]] = {}
    done = {k: asyncio.Event() for k in ("pause_map", "clear_map", "threshold", "colour_by")}

    def on_pause(paused: bool) -> None:
        seen["pause_map"] = (paused, asyncio.get_running_loop() is loop)
        done["pause_map"].set()

    async def on_clear() -> None:  # a coroutine callback runs as a task on our loop
        seen["clear_map"] = (None, asyncio.get_running_loop() is loop)
        done["clear_map"].set()

    def on_threshold(value: float) -> None:
        seen["threshold"] = (value, threading.current_thread() is threading.main_thread())
        done["threshold"].set()

    def on_colour(mode: str) -> None:
        seen["colour_by"] = (mode, asyncio.get_running_loop() is loop)
        done["colour_by"].set()

    v.on_control("pause_map", on_pause)
    v.on_control("clear_map", on_clear)
    v.on_control("threshold", on_threshold)
    v.on_control("colour_by", on_colour)
    with pytest.raises(KeyError):
        v.on_control("self_destruct", on_clear)

    rng = np.random.default_rng(2)
    v.add_points(*_points(rng, 1_000))
    v.tick()
    client = await WireClient.connect(v.url)
    await client.wait_for(lambda ms: any(m["type"] == "GuiDropdownMessage" for m in ms))
    ms = client.messages
    await client.send(vm.GuiUpdateMessage(gui_uuid(ms, "GuiCheckboxMessage", "Pause map"),
                                          {"value": True}))
    await client.send(vm.GuiUpdateMessage(gui_uuid(ms, "GuiButtonMessage", "Clear map"),
                                          {"value": True}))
    await client.send(vm.GuiUpdateMessage(gui_uuid(ms, "GuiNumberMessage", "Threshold"),
                                          {"value": 87}))
    await client.send(vm.GuiUpdateMessage(gui_uuid(ms, "GuiDropdownMessage", "Colour by"),
                                          {"value": "intensity"}))
    await asyncio.wait_for(asyncio.gather(*(e.wait() for e in done.values())), 10)
    assert seen == {"pause_map": (True, True), "clear_map": (None, True),
                    "threshold": (87.0, True), "colour_by": ("intensity", True)}

    # colour_by also recoloured the cloud: the live chunk's colours are now the intensity map's.
    n_color_updates = sum(1 for m in client.messages if m["type"] == "SceneNodeUpdateMessage"
                          and "colors" in m["updates"])
    v.tick()
    await client.wait_for(lambda ms: sum(
        1 for m in ms if m["type"] == "SceneNodeUpdateMessage" and "colors" in m["updates"])
        > n_color_updates)

    # The daemon setting a control does not call back.
    v.set_control("threshold", 42)
    await asyncio.sleep(0.2)
    assert seen["threshold"] == (87.0, True)

    await client.close()
    await v.aclose()
    assert await _threads_settle(before) == set()


async def test_port_taken_is_an_error() -> None:
    before = set(threading.enumerate())
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(ViewerError, match=rf"127\.0\.0\.1:{port} is already in use"):
            Viewer(ViewerConfig(port=port))
    assert await _threads_settle(before) == set()


async def test_chunks_seal_and_cap() -> None:
    rng = np.random.default_rng(3)
    v = Viewer(ViewerConfig(port=0))  # default chunk: 50k points
    try:
        for _ in range(60):  # 120k points, 2000 per tick
            v.add_points(*_points(rng, 2_000))
            v.tick()
        assert v.points_shown == 120_000
        names = v.chunk_names
        assert len(names) == 3  # two sealed chunks of 50k and the live one of 20k
        assert v._sealed[0].n == v._sealed[1].n == 50_000
    finally:
        await v.aclose()

    v = Viewer(ViewerConfig(port=0), max_points=100_000)
    try:
        for _ in range(60):
            v.add_points(*_points(rng, 2_000))
            v.tick()
            assert v.points_shown <= 100_000
        assert v.points_shown == 70_000  # chunk 1 dropped: 50k sealed + 20k live
        # A tab opening now sees only what is shown, not the dropped chunk.
        client = await WireClient.connect(v.url, camera=False)
        await client.wait_for(lambda ms: any(m["type"] == "ReplayDoneMessage" for m in ms))
        state = cloud_state(client.messages)
        assert sorted(state) == v.chunk_names
        assert sum(len(p) for p in state.values()) == 70_000
        await client.close()

        v.clear_points()
        v.tick()
        assert v.points_shown == 0 and v.chunk_names == []
    finally:
        await v.aclose()


async def test_panel_markers_camera_sweep_thumbnail() -> None:
    v = Viewer(ViewerConfig(port=0), links={"Calibration page": "http://127.0.0.1:8081/"})
    try:
        markers = [MarkerSpec(f"P{i + 1}", (x, y, 0.0))
                   for i, (x, y) in enumerate([(-1, -1), (1, -1), (1, 1), (-1, 1)])]
        v.set_markers(markers)
        v.set_markers(markers)  # replaces, does not duplicate
        lens = Lens("pinhole", (1920, 1080), np.array([[1400.0, 0, 960], [0, 1400.0, 540],
                                                      [0, 0, 1]]), np.zeros(5))
        v.set_camera(RefractiveCamera(lens, look_down_rotation(), np.array([0.0, 0.0, 2.0])))
        v.set_status({"fix": "ok", "frame rate": "30.0 Hz"})
        v.set_status({"fix": "predicted"})
        v.set_sweep(np.array([[0.0, 0.0, -4.0], [0.1, 0.0, -4.0]]))
        img = np.zeros((1080, 1920, 3), dtype=np.uint8)
        img[:, :, 2] = 255  # red, in BGR
        v.set_thumbnail(img)
        v.update_pose(_pose(0, "predicted"))
        v.tick()

        client = await WireClient.connect(v.url, camera=False)
        await client.wait_for(lambda ms: any(m["type"] == "ReplayDoneMessage" for m in ms))
        ms = client.messages
        md = " ".join(str(m["updates"]["_markdown"]) for m in ms
                      if m["type"] == "GuiUpdateMessage" and "_markdown" in m["updates"])
        assert "Calibration page" in md and "http://127.0.0.1:8081/" in md
        assert "predicted" in md and "30.0 Hz" in md
        meshes = {m["name"] for m in ms if m["type"] == "MeshMessage"}
        assert {f"/markers/m{i}" for i in range(4)} <= meshes
        assert "/markers/m4" not in meshes
        frustum = [m for m in ms if m["type"] == "CameraFrustumMessage"]
        assert frustum and math.isclose(frustum[-1]["props"]["fov"],
                                        2 * math.atan(1079 / 2 / 1400), rel_tol=1e-6)
        assert any(m.get("name") == "/sweep" for m in ms)
        body = [m["updates"]["color"] for m in ms if m["type"] == "SceneNodeUpdateMessage"
                and m["name"] == "/vehicle/body" and "color" in m["updates"]]
        assert tuple(body[-1]) == (235, 160, 20)  # amber: predicted
        jpeg = [m["updates"]["_data"] for m in ms
                if m["type"] == "GuiUpdateMessage" and "_data" in m["updates"]]
        assert jpeg and bytes(jpeg[-1][:2]) == b"\xff\xd8"
        thumb = cv2.imdecode(np.frombuffer(bytes(jpeg[-1]), np.uint8), cv2.IMREAD_COLOR)
        assert thumb.shape == (180, 320, 3)
        assert thumb[90, 160, 2] > 200 and thumb[90, 160, 0] < 50  # still red
        await client.close()
    finally:
        await v.aclose()


def test_needs_a_loop() -> None:
    with pytest.raises(ViewerError, match="loop"):
        Viewer(ViewerConfig(port=0))


def test_rpy_to_wxyz_matches_pose_rotation() -> None:
    rng = np.random.default_rng(4)
    for roll, pitch, yaw in rng.uniform(-math.pi, math.pi, (50, 3)):
        pose = Pose(0.0, 0.0, 0.0, 0.0, yaw, roll, pitch, "ok")
        R = vtf.SO3(np.asarray(rpy_to_wxyz(roll, pitch, yaw))).as_matrix()
        np.testing.assert_allclose(R, pose.R_map_base(), atol=1e-12)


async def test_recolour_all_chunks_and_bounded_backlog() -> None:
    rng = np.random.default_rng(5)
    v = Viewer(ViewerConfig(port=0), chunk_points=1_000, max_points=10_000)
    try:
        with pytest.raises(ValueError, match="intensities"):
            v.add_points(np.zeros((3, 3)), np.zeros(2))
        xyz, intensity = _points(rng, 9_500)
        v.add_points(xyz, intensity)
        v.tick()
        assert len(v.chunk_names) == 10 and v.points_shown == 9_500
        # Switching to intensity recolours every chunk, sealed ones a few per tick.
        v.set_control("colour_by", "intensity")
        for _ in range(20):
            v.tick()
        want = _LUT_INTENSITY[np.clip(intensity * 255 + 0.5, 0, 255).astype(np.uint8)]
        assert v._live is not None
        got = np.concatenate([c.handle.colors for c in v._sealed] + [v._live.colors])
        np.testing.assert_array_equal(got, want)

        # Without ticks, the backlog is capped too.
        for _ in range(30):
            v.add_points(*_points(rng, 1_000))
        assert v._pending_n <= 10_000 + 1_000
        v.tick()
        assert v.points_shown <= 10_000
    finally:
        await v.aclose()
