"""The live 3D viewer: the one place that talks to viser.

viser runs its own websocket/HTTP server on **its own thread and event loop** (it has no way to
share ours). Everything here is called from the daemon's loop thread; viser's API is thread-safe
for that (it pushes messages into a locked buffer and wakes its loop). What must *not* happen is
the reverse: viser runs GUI callbacks on its loop (``async def``) or in a 32-thread pool
(``def``), so :meth:`Viewer.on_control` callbacks are forwarded onto **our** loop with
``loop.call_soon_threadsafe`` and run there, next to the rest of the daemon's state.

What the scene shows (``map`` frame, z up, z = 0 at the water surface):

* the tank (wire cylinder, translucent wall, water surface at z = 0, floor, a floor grid) and the
  world axes;
* the eight calibration markers (blue discs) and the fitted camera's frustum;
* the vehicle: a 0.30 × 0.152 × 0.152 m box along body x with its axes and LEDs, coloured by the
  fix status, and a bounded trail of its recent positions;
* the growing sonar cloud and the latest sweep.

**The cloud is streamed as sealed chunks.** Re-sending a growing cloud costs O(total) per tick
(150 MB/s per client at 1M points). Instead one *live* chunk node is re-sent each tick until it
holds ``chunk_points`` points; it is then frozen (never sent again) and a new live chunk starts.
Per-tick cost is therefore O(chunk), independent of the total. The total shown is capped
(``max_points``): the oldest sealed chunks are removed first, so memory stays bounded (about
31 B per shown point across viser's buffers and ours).

The vehicle's pose is sent as soon as :meth:`Viewer.update_pose` is called (two small messages:
it is what the operator steers by). Everything else that arrives faster than the display needs
(trail, status, sweep, cloud batches) is only stored by the setters and flushed together by
:meth:`Viewer.tick` inside one ``server.atomic()`` block, so a client never sees a half-updated
frame (e.g. points and colours of different lengths).

The cloud it is given is the voxel map's, each voxel once at its first hit
(:attr:`evls.mapping.mapper.SonarMapper.on_points`), so what it shows is bounded by the map.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import inspect
import ipaddress
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from typing import Any, Final, Literal, cast

import cv2
import numpy as np
import numpy.typing as npt
import rich
import viser
import viser.transforms as vtf

from evls.config import ViewerConfig
from evls.fusion import Pose
from evls.optics.camera import RefractiveCamera
from evls.optics.markers import MarkerSpec

__all__ = ["CONTROLS", "ColourBy", "Viewer", "ViewerError"]

log = logging.getLogger(__name__)

ColourBy = Literal["height", "intensity"]
ControlCallback = Callable[..., Awaitable[None] | None]

#: The controls :meth:`Viewer.on_control` accepts, and what their callbacks receive.
CONTROLS: Final[dict[str, str]] = {
    "pause_map": "checkbox: callback(paused: bool)",
    "clear_map": "button: callback()",
    "threshold": "number 0..255: callback(threshold: float)",
    "export_ply": "button: callback()",
    "colour_by": "dropdown 'height' | 'intensity': callback(mode: str)",
}

#: Controls that change the run's state (the map, what is written): from a viewer bound to a
#: non-loopback address they act only for a client that typed the ``[web] token``.
STATE_CHANGING: Final = frozenset({"pause_map", "clear_map", "threshold", "export_ply"})
TOKEN_LABEL: Final = "Operator token"

# Vehicle geometry (INTERFACES.md §2 defaults: the AVEXIS, 300 mm long, 152 mm diameter).
BODY_DIMENSIONS_M: Final = (0.30, 0.152, 0.152)
LED_RED_BASE: Final = (0.10, 0.0, 0.08)
LED_GREEN_BASE: Final = (-0.10, 0.0, 0.08)

STATUS_RGB: Final[dict[str, tuple[int, int, int]]] = {
    "ok": (40, 170, 70),
    "predicted": (235, 160, 20),
    "lost": (210, 40, 40),
}
MARKER_RGB: Final = (30, 80, 230)
MARKER_DIAMETER_M: Final = 0.3
SWEEP_RGB: Final = (255, 0, 200)
THUMBNAIL_MAX_WIDTH: Final = 320
THUMBNAIL_MIN_PERIOD_S: Final = 0.2  # a thumbnail costs ~15 kB per client; 5 Hz is plenty
RECOLOUR_BUDGET_S: Final = 1.0e-3  # per tick, for recolouring sealed chunks after a mode change


class ViewerError(RuntimeError):
    """The viewer cannot start (e.g. its port is taken) or was used wrongly."""


def _colour_lut(colormap: int) -> npt.NDArray[np.uint8]:
    """A 256-entry RGB lookup table from an OpenCV colormap."""
    ramp = np.arange(256, dtype=np.uint8).reshape(-1, 1)
    bgr = cv2.applyColorMap(ramp, colormap).reshape(256, 3)
    return np.ascontiguousarray(bgr[:, ::-1])


# Turbo spreads height over many distinguishable hues; inferno keeps weak echoes dark, which reads
# as "faint" on viser's white background.
_LUT_HEIGHT: Final = _colour_lut(cv2.COLORMAP_TURBO)
_LUT_INTENSITY: Final = _colour_lut(cv2.COLORMAP_INFERNO)


def rpy_to_wxyz(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """ZYX Euler angles (REP-103, rad) → the quaternion ``(w, x, y, z)`` viser takes.

    Same rotation as :func:`evls.geometry.rpy_to_matrix` (``Rz(yaw) · Ry(pitch) · Rx(roll)``),
    written out so a pose update costs a few multiplications rather than a matrix conversion.
    """
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def _disc_mesh(radius: float, z: float, segments: int = 64,
               ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint32]]:
    """A horizontal disc at height ``z`` as a triangle fan (vertices, faces)."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    rim = np.stack([radius * np.cos(a), radius * np.sin(a), np.full_like(a, z)], axis=1)
    vertices = np.vstack([[0.0, 0.0, z], rim]).astype(np.float32)
    i = np.arange(segments)
    faces = np.stack([np.zeros(segments, dtype=np.int64), 1 + i, 1 + (i + 1) % segments], axis=1)
    return vertices, faces.astype(np.uint32)


def _wall_mesh(radius: float, depth: float, segments: int = 64,
               ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint32]]:
    """The open cylinder wall from z = 0 down to z = −depth (vertices, faces)."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    x, y = radius * np.cos(a), radius * np.sin(a)
    top = np.stack([x, y, np.zeros_like(a)], axis=1)
    bottom = np.stack([x, y, np.full_like(a, -depth)], axis=1)
    vertices = np.vstack([top, bottom]).astype(np.float32)
    i = np.arange(segments)
    j = (i + 1) % segments
    faces = np.concatenate([np.stack([i, j, segments + i], axis=1),
                            np.stack([j, segments + j, segments + i], axis=1)])
    return vertices, faces.astype(np.uint32)


def _tank_wire(radius: float, depth: float, segments: int = 64, verticals: int = 12,
               ) -> npt.NDArray[np.float32]:
    """Line segments (N, 2, 3) outlining the tank: rim and floor circles plus verticals."""
    a = np.linspace(0.0, 2 * np.pi, segments + 1)
    segs: list[npt.NDArray[np.float64]] = []
    for z in (0.0, -depth):
        ring = np.stack([radius * np.cos(a), radius * np.sin(a), np.full_like(a, z)], axis=1)
        segs.append(np.stack([ring[:-1], ring[1:]], axis=1))
    b = np.linspace(0.0, 2 * np.pi, verticals, endpoint=False)
    top = np.stack([radius * np.cos(b), radius * np.sin(b), np.zeros_like(b)], axis=1)
    bottom = top.copy()
    bottom[:, 2] = -depth
    segs.append(np.stack([top, bottom], axis=1))
    return np.concatenate(segs).astype(np.float32)


@dataclass(eq=False)  # identity, not array comparison, for `in` / remove() on deques
class _Chunk:
    """One sealed chunk node of the cloud and what recolouring it needs."""

    handle: viser.PointCloudHandle
    n: int
    intensity_u8: npt.NDArray[np.uint8]  # viser keeps the points (z) but not the intensity
    colour_by: ColourBy


class Viewer:
    """The viser viewer of the tank, the vehicle and the growing sonar cloud.

    Construct it on the daemon's loop (or pass ``loop``); call the setters from that loop's
    thread only, and :meth:`tick` about 10 times a second.

    Args:
        cfg: ``[viewer]`` host and port. Port 0 takes any free port (see :attr:`url`); a port
            that is taken raises :class:`ViewerError` (viser itself would silently move on to
            the next free one, and the operator's bookmark would show nothing).
        tank_radius_m: Tank radius, m.
        tank_depth_m: Floor depth, m (the floor is at ``z = −tank_depth_m``).
        loop: The loop control callbacks run on; default: the running loop.
        links: Labelled URLs shown in the panel, e.g. ``{"Calibration page": "http://…/"}``.
        max_points: Cap on the cloud points shown; the oldest sealed chunks go first.
        chunk_points: Points per chunk before it is sealed.
        trail_length: Positions kept in the vehicle's trail.
        trail_step_m: A new trail position is kept once the vehicle has moved this far.
        point_size_m: Size of a cloud point, m (about the mapper's voxel size).
        threshold: Initial value of the threshold control (0–255).
        token: The operator token (``[web] token``). When ``cfg.host`` is not a loopback
            address, every client gets its own "Operator token" field, and the
            :data:`STATE_CHANGING` controls act only for a client whose field holds this token
            (an empty token disables them there); others are refused, counted in
            :attr:`refused` and put back. The field is per client, never shared with the others.

    Raises:
        ViewerError: No loop to run callbacks on, or the port is taken.
    """

    def __init__(self, cfg: ViewerConfig, *, tank_radius_m: float = 2.5,
                 tank_depth_m: float = 5.0, loop: asyncio.AbstractEventLoop | None = None,
                 links: Mapping[str, str] | None = None, max_points: int = 5_000_000,
                 chunk_points: int = 50_000, trail_length: int = 600,
                 trail_step_m: float = 0.02, point_size_m: float = 0.03,
                 threshold: float = 60.0, token: str = "") -> None:
        if loop is None:
            try:
                loop = asyncio.get_running_loop()
            except RuntimeError:
                raise ViewerError("Viewer needs an asyncio loop for its control callbacks: "
                                  "create it inside the running loop or pass loop=") from None
        if not 0 < chunk_points <= max_points:
            raise ViewerError(f"need 0 < chunk_points ({chunk_points}) <= max_points "
                              f"({max_points})")
        self._loop = loop
        self._radius = float(tank_radius_m)
        self._depth = float(tank_depth_m)
        self._max_points = int(max_points)
        self._chunk_points = int(chunk_points)
        self._point_size = float(point_size_m)
        self._trail_step = float(trail_step_m)
        self._closed = False

        # viser prints a URL panel with rich even with verbose=False; capture it (thread-local,
        # so only this thread's output) and log the URL properly below.
        with rich.get_console().capture():
            self._server = viser.ViserServer(host=cfg.host, port=cfg.port, label="EVLS",
                                             verbose=False)
        port = self._server.get_port()
        wanted = _requested_port(cfg.port)
        if wanted != 0 and port != wanted:
            # viser bound the next free port instead: undo that and say so. No client can be
            # connected yet, so a synchronous stop() is quick here.
            self._server.stop()
            raise ViewerError(f"viewer port {cfg.host}:{wanted} is already in use "
                              f"(set [viewer] port to a free one, or 0 for any)")
        self.url: str = f"http://{_url_host(cfg.host)}:{port}"
        """Where a browser finds the viewer (the real port, also when ``cfg.port`` is 0)."""
        log.info("viewer at %s (bound to %s)", self.url, cfg.host)

        self._callbacks: dict[str, list[ControlCallback]] = {name: [] for name in CONTROLS}
        self._tasks: set[asyncio.Task[Any]] = set()
        self.token_required: bool = not _is_loopback(cfg.host)
        """Whether state-changing controls need the operator token (a non-loopback bind)."""
        self.refused = 0
        """State-changing control events refused for want of the token."""
        self._token = token
        self._client_tokens: dict[int, str] = {}  # client id → what its token field holds
        if self.token_required:
            if not token:
                log.warning("viewer bound to %s, and [web] token is empty: the map controls "
                            "are disabled (set a token to enable them)", cfg.host)
            self._server.on_client_connect(self._add_token_field)
            self._server.on_client_disconnect(
                lambda client: self._client_tokens.pop(client.client_id, None))

        # Pending state, flushed by tick().
        self._pose: Pose | None = None
        self._pose_dirty = False
        self._shown_status: str | None = None
        self._trail = np.zeros((max(2, trail_length), 3), dtype=np.float32)
        self._trail_n = 0
        self._trail_dirty = False
        self._pending_xyz: deque[npt.NDArray[np.float32]] = deque()
        self._pending_u8: deque[npt.NDArray[np.uint8]] = deque()
        self._pending_n = 0
        self._sweep: npt.NDArray[np.float32] | None = None
        self._status: dict[str, str] = {}
        self._status_dirty = False
        self._shown_status_md = ""
        self._cloud_text = ""
        self._marker_nodes: list[Any] = []
        self._thumb: npt.NDArray[np.uint8] | None = None
        self._thumb_t = -math.inf

        # The cloud: sealed chunks, oldest first, and the live chunk being filled.
        self._colour_by: ColourBy = "height"
        self._sealed: deque[_Chunk] = deque()
        self._sealed_n = 0
        self._recolour: deque[_Chunk] = deque()
        self._live: viser.PointCloudHandle | None = None
        self._live_xyz = np.empty((chunk_points, 3), dtype=np.float32)
        self._live_u8 = np.empty(chunk_points, dtype=np.uint8)
        self._live_rgb = np.empty((chunk_points, 3), dtype=np.uint8)
        self._live_n = 0
        self._live_dirty = False
        self._chunk_seq = 0

        try:
            self._build_scene()
            self._build_gui(links or {}, threshold)
        except BaseException:
            self._server.stop()
            raise

    # ------------------------------------------------------------------ public API

    @property
    def points_shown(self) -> int:
        """Cloud points currently in the scene (sealed chunks plus the live one)."""
        return self._sealed_n + self._live_n

    @property
    def chunk_names(self) -> list[str]:
        """Scene node names of the cloud's chunks, oldest first; the last one is the live one."""
        names = [c.handle.name for c in self._sealed]
        if self._live is not None:
            names.append(self._live.name)
        return names

    @property
    def server(self) -> viser.ViserServer:
        """The underlying viser server (for tests and diagnostics; prefer the methods here)."""
        return self._server

    def set_markers(self, markers: list[MarkerSpec]) -> None:
        """Show the calibration markers as blue discs (0.3 m) at their ``world`` positions.

        Args:
            markers: The markers; replaces any shown before.
        """
        if self._closed:
            return
        scene = self._server.scene
        vertices, faces = _disc_mesh(MARKER_DIAMETER_M / 2, 0.0, segments=32)
        with self._server.atomic():
            for node in self._marker_nodes:
                node.remove()
            self._marker_nodes = []
            for i, m in enumerate(markers):
                name = f"/markers/m{i}"
                self._marker_nodes.append(scene.add_mesh_simple(
                    name, vertices, faces, color=MARKER_RGB, side="double",
                    position=tuple(map(float, m.world))))
                self._marker_nodes.append(scene.add_label(
                    f"{name}_label", m.name, position=(m.world[0], m.world[1], m.world[2] + 0.08)))

    def set_camera(self, camera: RefractiveCamera) -> None:
        """Show the fitted camera as a frustum at its pose.

        Args:
            camera: The camera (lens and pose in ``map``).
        """
        if self._closed:
            return
        w, h = camera.lens.image_size
        fov = _vertical_fov(camera)
        wxyz = vtf.SO3.from_matrix(np.asarray(camera.R_map_cam, dtype=np.float64)).wxyz
        # Frustums, like all viser cameras, use the OpenCV optical frame, as camera_optical does.
        self._server.scene.add_camera_frustum("/camera", fov=fov, aspect=w / h, scale=0.4,
                                              color=(60, 60, 60), wxyz=wxyz,
                                              position=tuple(map(float, camera.center)))

    def update_pose(self, pose: Pose) -> None:
        """Move the vehicle to ``pose`` now (two small messages; the trail follows at the next
        :meth:`tick`): the pose is what the operator steers by, so it does not wait for the
        10 Hz tick.

        A ``lost`` pose (or one with non-finite values) only recolours the vehicle; it stays where
        it was last seen.

        Args:
            pose: The fused pose of ``base_link`` in ``map``.
        """
        self._pose = pose
        self._pose_dirty = True
        if not self._closed:
            with self._server.atomic():
                self._flush_vehicle()

    def add_points(self, xyz: npt.ArrayLike, intensity: npt.ArrayLike) -> None:
        """Add points to the cloud (shown at the next :meth:`tick`).

        The caller passes points already deduplicated (its voxel map's new voxels); this keeps
        at most ``max_points`` of them, dropping the oldest.

        Args:
            xyz: (N, 3) points in ``map``, m.
            intensity: (N,) echo strength, 0–1.

        Raises:
            ValueError: Shapes that do not match.
        """
        if self._closed:
            return
        p = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
        a = np.asarray(intensity, dtype=np.float32).reshape(-1)
        if len(a) != len(p):
            raise ValueError(f"add_points: {len(p)} points but {len(a)} intensities")
        if len(p) == 0:
            return
        ok = np.isfinite(p).all(axis=1)
        if not ok.all():
            p, a = p[ok], a[ok]
        # Quantised to 1/255 here: that is all a colour needs, and it is 4× smaller to keep.
        u8 = np.clip(np.nan_to_num(a) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        self._pending_xyz.append(np.array(p, dtype=np.float32, copy=True))  # caller may reuse
        self._pending_u8.append(u8)
        self._pending_n += len(p)
        # Without ticks the backlog must not grow without bound either.
        while self._pending_n - len(self._pending_xyz[0]) >= self._max_points:
            self._pending_n -= len(self._pending_xyz.popleft())
            self._pending_u8.popleft()

    def clear_points(self) -> None:
        """Remove the whole cloud (and anything not yet shown)."""
        if self._closed:
            return
        self._pending_xyz.clear()
        self._pending_u8.clear()
        self._pending_n = 0
        self._recolour.clear()
        with self._server.atomic():
            for c in self._sealed:
                c.handle.remove()
            if self._live is not None:
                self._live.remove()
        self._sealed.clear()
        self._sealed_n = 0
        self._live = None
        self._live_n = 0
        self._live_dirty = False

    def set_sweep(self, xyz: npt.ArrayLike) -> None:
        """Highlight the latest sonar sweep (replaces the previous one at the next :meth:`tick`).

        Args:
            xyz: (N, 3) points in ``map``, m; empty hides the sweep.
        """
        self._sweep = np.array(xyz, dtype=np.float32, copy=True).reshape(-1, 3)

    def set_status(self, fields: Mapping[str, str]) -> None:
        """Update the status panel: fix status, frame rate, latency, counters, depth, yaw, ….

        Fields merge into those already shown (in first-seen order); the panel is re-sent at the
        next :meth:`tick` only if its text changed.

        Args:
            fields: Label → value text.
        """
        for k, v in fields.items():
            if self._status.get(k) != v:
                self._status[k] = str(v)
                self._status_dirty = True

    def set_thumbnail(self, image_bgr: npt.NDArray[np.uint8]) -> None:
        """Show a small camera image in the panel (detections already drawn by the caller).

        The image is downscaled to at most 320 px wide now (so the caller may reuse its buffer)
        and JPEG-encoded at the next :meth:`tick`; calls closer than 0.2 s apart are skipped.

        Args:
            image_bgr: (H, W, 3) uint8 BGR image, or (H, W) grey.
        """
        now = time.monotonic()
        if self._closed or now - self._thumb_t < THUMBNAIL_MIN_PERIOD_S:
            return
        self._thumb_t = now
        img = np.asarray(image_bgr)
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        h, w = img.shape[:2]
        if w > THUMBNAIL_MAX_WIDTH:
            size = (THUMBNAIL_MAX_WIDTH, max(1, round(h * THUMBNAIL_MAX_WIDTH / w)))
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        self._thumb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)  # viser takes RGB

    def on_control(self, name: str, callback: ControlCallback) -> None:
        """Run ``callback`` when the operator uses a control; it runs on **our** loop.

        Controls and what the callback receives (see :data:`CONTROLS`): ``pause_map``
        ``(paused: bool)``, ``clear_map`` ``()``, ``threshold`` ``(value: float)``,
        ``export_ply`` ``()``, ``colour_by`` ``(mode: str)``. A coroutine function is run as a
        task on the loop. ``colour_by`` also recolours the cloud by itself.

        Args:
            name: The control.
            callback: Called on the viewer's loop; may return an awaitable.

        Raises:
            KeyError: Unknown control name.
        """
        if name not in self._callbacks:
            raise KeyError(f"unknown viewer control {name!r}; one of {', '.join(CONTROLS)}")
        self._callbacks[name].append(callback)

    def set_control(self, name: str, value: bool | float | str) -> None:
        """Set a control's value from the daemon (e.g. the threshold in force); no callback runs.

        Args:
            name: ``pause_map``, ``threshold`` or ``colour_by``.
            value: The new value.

        Raises:
            KeyError: Unknown or valueless control.
        """
        handle = self._inputs.get(name)
        if handle is None:
            raise KeyError(f"viewer control {name!r} has no value to set")
        if self._closed:
            return
        # Programmatic sets reach our forwarders with client_id None, which they ignore.
        handle.value = value
        if name == "colour_by":
            self._set_colour_by(str(value))

    def set_controls_enabled(self, enabled: bool) -> None:
        """Enable or grey out the map controls (pause, clear, threshold, export); colouring
        stays, it only changes the picture. A replay greys them out: its map is the dive's.

        Args:
            enabled: Whether the operator may use them.
        """
        if self._closed:
            return
        for name in ("pause_map", "threshold"):
            self._inputs[name].disabled = not enabled
        for button in self._buttons.values():
            button.disabled = not enabled

    def tick(self) -> None:
        """Send what changed since the last tick, as one atomic update. Call ~10 Hz.

        Costs O(new points + one chunk), not O(cloud): about 1 ms of CPU at any cloud size
        (``benchmarks/viewer.py``).
        """
        if self._closed:
            return
        with self._server.atomic():
            self._flush_pose()
            self._flush_cloud()
            self._flush_recolour()
            self._flush_sweep()
            self._flush_panel()

    async def aclose(self) -> None:
        """Stop the viewer's server; safe to call twice.

        ``server.stop()`` joins viser's thread, which needs our loop free: an in-process client
        (a test, a proxy) can only finish its close handshake while our loop runs, else stop()
        waits out its 1 s + 5 s joins. So it runs off the loop, on a thread of its own that is
        joined before returning (``asyncio.to_thread`` would leave the loop's default-executor
        worker thread behind).
        """
        if self._closed:
            return
        self._closed = True
        loop = asyncio.get_running_loop()
        done = loop.create_future()

        def stop() -> None:
            try:
                self._server.stop()
            finally:
                loop.call_soon_threadsafe(_resolve, done)

        t = threading.Thread(target=stop, name="evls-viewer-stop", daemon=True)
        t.start()
        await done
        t.join(timeout=1.0)  # it has only to return from stop() now

    # ------------------------------------------------------------------ scene and panel

    def _build_scene(self) -> None:
        scene = self._server.scene
        r, d = self._radius, self._depth
        scene.set_up_direction("+z")
        scene.world_axes.visible = True
        scene.add_line_segments("/tank/wire", _tank_wire(r, d), colors=(90, 110, 140),
                                thickness=0.01)
        v, f = _wall_mesh(r, d)
        scene.add_mesh_simple("/tank/wall", v, f, color=(150, 180, 210), opacity=0.08,
                              side="double", cast_shadow=False, receive_shadow=False)
        v, f = _disc_mesh(r, 0.0)
        scene.add_mesh_simple("/tank/surface", v, f, color=(70, 150, 230), opacity=0.15,
                              side="double", cast_shadow=False, receive_shadow=False)
        # Just below the grid, so the two are not coplanar (z-fighting).
        v, f = _disc_mesh(r, -d - 0.005)
        scene.add_mesh_simple("/tank/floor", v, f, color=(200, 190, 165), opacity=0.5,
                              side="double", cast_shadow=False, receive_shadow=False)
        scene.add_grid("/tank/grid", width=2 * r, height=2 * r, cell_size=0.25,
                       section_size=1.0, position=(0.0, 0.0, -d))

        self._vehicle = scene.add_frame("/vehicle", axes_length=0.25, axes_radius=0.008,
                                        visible=False)
        self._body = scene.add_box("/vehicle/body", color=STATUS_RGB["lost"],
                                   dimensions=BODY_DIMENSIONS_M, opacity=0.9)
        scene.add_icosphere("/vehicle/led_red", radius=0.02, color=(255, 30, 30),
                            position=LED_RED_BASE)
        scene.add_icosphere("/vehicle/led_green", radius=0.02, color=(30, 220, 30),
                            position=LED_GREEN_BASE)
        self._trail_handle: viser.LineSegmentsHandle | None = None
        self._sweep_handle: viser.PointCloudHandle | None = None

        cam = self._server.initial_camera
        cam.position = (1.6 * r + 2.0, -(1.6 * r + 2.0), 0.6 * r + 1.0)
        cam.look_at = (0.0, 0.0, -0.5 * d)
        cam.up = (0.0, 0.0, 1.0)

    def _build_gui(self, links: Mapping[str, str], threshold: float) -> None:
        gui = self._server.gui
        # The share button would open a public tunnel to viser's servers: not for a lab tool.
        gui.configure_theme(show_share_button=False, control_width="medium")
        if links:
            gui.add_markdown("  \n".join(f"[{label}]({url})" for label, url in links.items()))
        with gui.add_folder("Status"):
            self._status_md = gui.add_markdown("*waiting for data*")
        with gui.add_folder("Map"):
            pause = gui.add_checkbox("Pause map", False)
            clear = gui.add_button("Clear map")
            thr = gui.add_number("Threshold", float(threshold), min=0.0, max=255.0, step=1.0)
            colour = gui.add_dropdown("Colour by", ("height", "intensity"),
                                      initial_value="height")
            export = gui.add_button("Export PLY")
            self._cloud_md = gui.add_markdown("0 points")
        # Last: the controls matter more than the picture when the panel is short.
        with gui.add_folder("Camera"):
            self._thumb_handle = gui.add_image(np.zeros((90, 160, 3), dtype=np.uint8),
                                               format="jpeg", jpeg_quality=70)
        self._inputs: dict[str, Any] = {"pause_map": pause, "threshold": thr,
                                        "colour_by": colour}
        self._buttons = {"clear_map": clear, "export_ply": export}
        for name, handle in self._inputs.items():
            handle.on_update(self._forwarder(name, with_value=True))
        for name, button in self._buttons.items():
            button.on_click(self._forwarder(name, with_value=False))

    # ------------------------------------------------------------------ callbacks

    async def _add_token_field(self, client: viser.ClientHandle) -> None:
        """Give a new client its own token field (async: runs inline on viser's loop)."""
        field = client.gui.add_text(TOKEN_LABEL, "", hint="the [web] token: needed for the "
                                    "map controls from another machine")
        client_id = client.client_id

        async def typed(event: Any) -> None:
            self._client_tokens[client_id] = str(event.target.value)

        field.on_update(typed)

    def _authorised(self, client_id: int | None) -> bool:
        """Whether a control event from this client may change state."""
        if not self.token_required:
            return True
        given = self._client_tokens.get(client_id, "") if client_id is not None else ""
        return bool(self._token) and hmac.compare_digest(given.encode(), self._token.encode())

    def _forwarder(self, name: str, *, with_value: bool) -> Callable[[Any], Awaitable[None]]:
        """A viser callback that hands the event to our loop.

        It is ``async`` on purpose: viser then runs it inline on its own loop, instead of
        submitting it to its thread pool (whose threads, once started, live until the server
        stops). It only schedules; the work runs on our loop.
        """

        shown: list[Any] = [self._inputs[name].value] if with_value else []

        async def forward(event: Any) -> None:
            if event.client_id is None:  # our own set_control() (or a put-back): nobody clicked
                if with_value:
                    shown[0] = event.target.value
                return
            if name in STATE_CHANGING and not self._authorised(event.client_id):
                self.refused += 1
                log.warning("viewer: %s refused: client %s has not given the operator token",
                            name, event.client_id)
                if with_value:
                    event.target.value = shown[0]  # put the control back, for every client
                with contextlib.suppress(Exception):  # a notice is a courtesy, not a must
                    event.client.add_notification(
                        "Refused", f"Type the operator token to use '{name}'.",
                        color="red", auto_close_seconds=5.0)
                return
            value = event.target.value if with_value else None
            if with_value:
                shown[0] = value
            # A closed loop means the daemon is gone: nobody left to tell.
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._dispatch, name, value, with_value)

        return forward

    def _dispatch(self, name: str, value: Any, with_value: bool) -> None:
        """Run the callbacks of one control event; on our loop."""
        if self._closed:
            return
        if name == "colour_by":
            self._set_colour_by(str(value))
        for cb in list(self._callbacks[name]):
            try:
                result = cb(value) if with_value else cb()
            except Exception:
                log.exception("viewer control %s: callback failed", name)
                continue
            if inspect.isawaitable(result):
                task = asyncio.ensure_future(result, loop=self._loop)
                self._tasks.add(task)
                task.add_done_callback(self._task_done)

    def _task_done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("viewer control callback failed", exc_info=task.exception())

    def _set_colour_by(self, mode: str) -> None:
        if mode not in ("height", "intensity") or mode == self._colour_by:
            return
        self._colour_by = cast(ColourBy, mode)
        # The live chunk is recoloured whole at the next tick; sealed chunks a few per tick.
        if self._live_n:
            self._live_rgb[: self._live_n] = self._colours(self._live_xyz[: self._live_n],
                                                           self._live_u8[: self._live_n])
            self._live_dirty = True
        self._recolour = deque(c for c in self._sealed if c.colour_by != mode)

    # ------------------------------------------------------------------ flushing

    def _colours(self, xyz: npt.NDArray[np.float32],
                 u8: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
        if self._colour_by == "intensity":
            return _LUT_INTENSITY[u8]
        # A fixed range (floor → surface), not the data's: a chunk's colours then never depend
        # on points that came later, so sealed chunks never need re-sending.
        k = (xyz[:, 2] + self._depth) * (255.0 / self._depth)
        return _LUT_HEIGHT[np.clip(k, 0.0, 255.0).astype(np.uint8)]

    def _flush_pose(self) -> None:
        self._flush_vehicle()
        self._flush_trail()

    def _flush_vehicle(self) -> None:
        pose = self._pose
        if not self._pose_dirty or pose is None:
            return
        self._pose_dirty = False
        values = (pose.x, pose.y, pose.z, pose.yaw, pose.roll, pose.pitch)
        if pose.status != "lost" and all(math.isfinite(v) for v in values):
            self._vehicle.position = (pose.x, pose.y, pose.z)
            self._vehicle.wxyz = rpy_to_wxyz(pose.roll, pose.pitch, pose.yaw)
            if not self._vehicle.visible:
                self._vehicle.visible = True
            self._extend_trail(pose.x, pose.y, pose.z)
        if pose.status != self._shown_status:
            self._shown_status = pose.status
            self._body.color = STATUS_RGB.get(pose.status, STATUS_RGB["lost"])

    def _flush_trail(self) -> None:
        if self._trail_dirty:
            self._trail_dirty = False
            # A fixed number of segments, the unused ones collapsed onto the oldest point: the
            # colours then never change shape and are sent once, and the points are updated in
            # place instead of re-allocated.
            p = self._trail
            if self._trail_n < len(p):
                p = p.copy()
                p[: len(p) - self._trail_n] = self._trail[0]
                p[len(p) - self._trail_n:] = self._trail[: self._trail_n]
            segs = np.stack([p[:-1], p[1:]], axis=1)
            if self._trail_handle is None:
                self._trail_handle = self._server.scene.add_line_segments(
                    "/trail", segs, colors=(20, 120, 220), thickness=0.01)
            else:
                self._trail_handle.points = segs

    def _extend_trail(self, x: float, y: float, z: float) -> None:
        """Keep ``(x, y, z)`` in the trail if it is far enough from the last kept position."""
        n = self._trail_n
        if n and math.dist(self._trail[n - 1].tolist(), (x, y, z)) < self._trail_step:
            return
        if n == len(self._trail):
            self._trail[:-1] = self._trail[1:]
            n -= 1
        self._trail[n] = (x, y, z)
        self._trail_n = n + 1
        self._trail_dirty = True

    def _flush_cloud(self) -> None:
        while self._pending_xyz:
            xyz = self._pending_xyz.popleft()
            u8 = self._pending_u8.popleft()
            self._pending_n -= len(xyz)
            i = 0
            while i < len(xyz):
                take = min(len(xyz) - i, self._chunk_points - self._live_n)
                s = slice(self._live_n, self._live_n + take)
                self._live_xyz[s] = xyz[i:i + take]
                self._live_u8[s] = u8[i:i + take]
                self._live_rgb[s] = self._colours(xyz[i:i + take], u8[i:i + take])
                self._live_n += take
                self._live_dirty = True
                i += take
                if self._live_n == self._chunk_points:
                    self._seal()
        if self._live_dirty and self._live_n:
            self._send_live()
        # Cap what is shown: the oldest sealed chunks go first.
        while self._sealed and self._sealed_n + self._live_n > self._max_points:
            old = self._sealed.popleft()
            self._sealed_n -= old.n
            old.handle.remove()
            if old in self._recolour:
                self._recolour.remove(old)
        text = f"{self.points_shown:,} points in {len(self.chunk_names)} chunks"
        if text != self._cloud_text:
            self._cloud_text = text
            self._cloud_md.content = text

    def _send_live(self) -> None:
        n = self._live_n
        if self._live is None:
            self._live = self._server.scene.add_point_cloud(
                f"/cloud/chunk_{self._chunk_seq:06d}", self._live_xyz[:n], self._live_rgb[:n],
                point_size=self._point_size, precision="float32", point_shading="flat")
            self._chunk_seq += 1
        else:
            self._live.points = self._live_xyz[:n]
            self._live.colors = self._live_rgb[:n]
        self._live_dirty = False

    def _seal(self) -> None:
        """Send the full live chunk a last time and freeze it."""
        self._send_live()
        assert self._live is not None
        self._sealed.append(_Chunk(self._live, self._live_n,
                                   self._live_u8[: self._live_n].copy(), self._colour_by))
        self._sealed_n += self._live_n
        self._live = None
        self._live_n = 0

    def _flush_recolour(self) -> None:
        t0 = time.perf_counter()
        while self._recolour and time.perf_counter() - t0 < RECOLOUR_BUDGET_S:
            c = self._recolour.popleft()
            c.handle.colors = self._colours(c.handle.points, c.intensity_u8)
            c.colour_by = self._colour_by

    def _flush_sweep(self) -> None:
        sweep, self._sweep = self._sweep, None
        if sweep is None:
            return
        if len(sweep) == 0:
            if self._sweep_handle is not None:
                self._sweep_handle.visible = False
            return
        if self._sweep_handle is None:
            self._sweep_handle = self._server.scene.add_point_cloud(
                "/sweep", sweep, SWEEP_RGB, point_size=2 * self._point_size,
                precision="float32", point_shading="flat")
            return
        self._sweep_handle.points = sweep
        self._sweep_handle.colors = np.broadcast_to(np.array(SWEEP_RGB, dtype=np.uint8),
                                                    sweep.shape)
        if not self._sweep_handle.visible:
            self._sweep_handle.visible = True

    def _flush_panel(self) -> None:
        if self._status_dirty:
            self._status_dirty = False
            md = "| | |\n|---|---|\n" + "\n".join(
                f"| {_md_escape(k)} | {_md_escape(v)} |" for k, v in self._status.items())
            if md != self._shown_status_md:
                self._shown_status_md = md
                self._status_md.content = md
        if self._thumb is not None:
            self._thumb_handle.image = self._thumb
            self._thumb = None


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


def _url_host(host: str) -> str:
    """The host part of a URL a browser on this machine can open, for a bind address."""
    if host in ("", "0.0.0.0"):
        return "127.0.0.1"  # bound to every interface; this one is certainly among them
    if host == "::":
        return "[::1]"
    return f"[{host}]" if ":" in host else host


def _md_escape(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _is_loopback(host: str) -> bool:
    """Whether a bind address is reachable from this machine only (``127.0.0.0/8``, ``::1``,
    ``localhost``); ``""``/``0.0.0.0``/``::`` (every interface) and names are not."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def _requested_port(port: int) -> int:
    """The port viser will try first: ``cfg.port``, unless viser's override variable is set."""
    override = os.environ.get("_VISER_PORT_OVERRIDE")
    if override is not None:
        try:
            return int(override)
        except ValueError:
            pass
    return port


def _vertical_fov(camera: RefractiveCamera) -> float:
    """The angle between the rays of the top and bottom image-edge centres, rad (< 170°).

    Through the lens model rather than from fy, so a fisheye's real coverage is shown.
    """
    h = camera.lens.image_size[1]
    cx = float(camera.lens.K[0, 2])
    rays = camera.lens.unproject(np.array([[cx, 0.0], [cx, h - 1.0]]))
    cos = float(np.clip(np.dot(rays[0], rays[1]) / (np.linalg.norm(rays[0])
                                                    * np.linalg.norm(rays[1])), -1.0, 1.0))
    fov = math.acos(cos)
    if not math.isfinite(fov) or fov <= 0:
        fov = 2 * math.atan(h / (2 * float(camera.lens.K[1, 1])))
    return min(fov, math.radians(170.0))
