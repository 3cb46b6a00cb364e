"""The calibration page: an aiohttp app (static page from ``evls/web/`` + a small JSON API).

The operator clicks the eight markers on a frozen camera frame; every click is snapped to its
disc and, from four markers on, refined to the sub-pixel centre (:mod:`evls.optics.marker_check`,
the refinement the pose fit uses); *Check* fits the camera, diagnoses the fit and refines over
several frames; *Save* writes ``markers.toml`` atomically (the old one kept as
``markers.toml.bak``) and hands the markers to whoever serves the page
(:class:`CalibrationHost`: the live daemon, which uses them from its next frame on).

Routes (JSON bodies and answers; an error is ``{"error": "one line"}`` with its status):

=======  ===========================  ==========================================================
GET      ``/``                        the page (``web/index.html``)
GET      ``/static/{file}``           ``web/`` files (scripts, styles); nothing outside ``web/``
GET      ``/api/state``               calibration, image size, defaults, status, viewer URL
GET      ``/api/frame.jpg``           the newest camera frame, full resolution (ETag: index)
POST     ``/api/freeze``              pin the frame shown (``{"frame_index": k}``) + recent ones
GET      ``/api/snapshot/{id}.jpg``   a pinned frame
POST     ``/api/refine``              clicks → disc centres on a pinned frame
POST     ``/api/check``               clicks → refined centres, residuals, diagnosis, overlay
POST     ``/api/save``                check, then write ``markers.toml`` and apply (**changes**)
=======  ===========================  ==========================================================

Security: the page binds 127.0.0.1 unless ``[web] host`` says otherwise. On any other address
the routes that change something (``/api/save``) need the operator token of ``[web] token`` in
the ``X-EVLS-Token`` header (none configured: refused). Every POST must be
``application/json`` from the page's own origin (a foreign web page in the operator's browser
cannot forge one), bodies are at most :data:`MAX_BODY_BYTES`, validated by pydantic models that
forbid unknown keys; unknown routes are 404. The heavy work runs on one worker thread, never on
the event loop the daemon's sources share, and at most :data:`MAX_QUEUED` jobs wait.

Frames and units: raw image pixels (OpenCV convention: the centre of the top-left pixel is
(0, 0)); ``map`` metres.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import hmac
import ipaddress
import logging
import math
from collections import OrderedDict, deque
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Protocol, TypeVar

import numpy as np
import numpy.typing as npt
from aiohttp import web
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from evls.calibration import Calibration
from evls.config import TankConfig, WebConfig
from evls.optics.camera_fit import CameraFit
from evls.optics.disc import DiscCandidate, find_disc_candidates
from evls.optics.marker_check import (
    ClickResult,
    MarkerCheck,
    check_markers,
    overlay_lines,
    refine_clicks,
)
from evls.optics.markers import (
    DEFAULT_DEPTH_M,
    DEFAULT_SIDE_M,
    MARKER_NAMES,
    MarkerSpec,
    load_markers,
    save_markers_atomic,
)
from evls.samples import Frame
from evls.video import decode_jpeg, encode_jpeg

logger = logging.getLogger(__name__)

MAX_BODY_BYTES = 16 * 1024
"""Largest request body, bytes (eight markers take ~1 kB)."""
MAX_QUEUED = 4
"""Most refine/check/save jobs waiting for the worker at once; more are refused (503)."""
HISTORY_FRAMES = 30
"""Recent frames kept (their JPEG bytes) for freezing and the multi-frame check."""
CHECK_FRAMES = 10
"""Frames a check refines over: the frozen one and up to this many − 1 older ones."""
CHECK_STEP = 2
"""Frames apart that those are taken (ripple and glare decorrelate between them)."""
SNAPSHOTS = 4
"""Frozen frames kept (the oldest is forgotten first)."""
TOKEN_HEADER = "X-EVLS-Token"


def web_root() -> Path:
    """The folder of the page's static files: ``evls/web/``, package data (so a wheel has it
    as a checkout does)."""
    return Path(__file__).resolve().parent / "web"


class CalibrationHost(Protocol):
    """What the page needs from whoever serves it (the live daemon, a replay with a view)."""

    def current_calibration(self) -> Calibration:
        """The calibration in use (lens, markers with world positions and pixels, folder)."""
        ...

    def apply_markers(self, markers: list[MarkerSpec]) -> None:
        """Use these markers (pixels refined, ``markers.toml`` already written) from the next
        frame on. Called on the event loop; must not block."""
        ...

    def page_status(self) -> dict[str, Any]:
        """``{"fix": str, "calibration_version": int, "viewer_url": str | None}``."""
        ...


# --------------------------------------------------------------------------- request bodies

Coord = Annotated[float, Field(allow_inf_nan=False, ge=-1000.0, le=1000.0)]
Pixel = Annotated[float, Field(allow_inf_nan=False, ge=-1.0, le=100_000.0)]
MarkerName = Literal["P1", "P2", "P3", "P4", "P1'", "P2'", "P3'", "P4'"]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class MarkerIn(_Body):
    """One marker as the page sends it: world position (``map``, m) and the click (raw px)."""

    name: MarkerName
    world: tuple[Coord, Coord, Coord]
    click: tuple[Pixel, Pixel] | None = None


class FreezeRequest(_Body):
    """``/api/freeze``: which frame the page shows (None: the newest)."""

    frame_index: Annotated[int, Field(ge=0)] | None = None


class MarkersRequest(_Body):
    """``/api/refine`` and ``/api/check``: the markers on a frozen frame."""

    snapshot: Annotated[int, Field(ge=0)]
    markers: Annotated[list[MarkerIn], Field(min_length=1, max_length=len(MARKER_NAMES))]

    @field_validator("markers")
    @classmethod
    def _unique(cls, v: list[MarkerIn]) -> list[MarkerIn]:
        names = [m.name for m in v]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"marker {dup[0]} appears twice")
        return v


class SaveRequest(MarkersRequest):
    """``/api/save``: as a check, plus ``force`` to save despite the check's warnings."""

    force: bool = False


B = TypeVar("B", bound=_Body)


def _describe(exc: ValidationError) -> str:
    """A pydantic error as one line: where, and what is wrong."""
    e = exc.errors()[0]
    if e["type"] == "json_invalid":
        return "the body is not valid JSON"
    where = ".".join(str(p) for p in e["loc"]) or "body"
    msg = str(e["msg"]).removeprefix("Value error, ")
    if e["type"] == "extra_forbidden":
        msg = "unknown key"
    more = len(exc.errors()) - 1
    return f"{where}: {msg}" + (f" (and {more} more problem{'s' * (more > 1)})" if more else "")


class ApiError(Exception):
    """A request the page cannot serve: answered as ``{"error": message}`` with ``status``."""

    def __init__(self, status: int, message: str, **extra: Any) -> None:
        super().__init__(message)
        self.status = status
        self.extra = extra


# --------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class _Stored:
    """A frame kept by the page: its JPEG bytes (the daemon's frames carry them) or, for a
    camera that sends raw frames, the image itself (encoded when first asked for)."""

    index: int
    t: float
    jpeg: bytes | None
    image: npt.NDArray[np.uint8] | None


@dataclass
class Snapshot:
    """A frozen frame and the frames before it that a check refines over."""

    id: int
    frames: list[_Stored]  # the frozen one first
    images: list[npt.NDArray[np.uint8]] = field(default_factory=list)  # decoded, same order
    candidates: list[DiscCandidate] = field(default_factory=list)
    jpeg: bytes = b""

    @property
    def shown(self) -> _Stored:
        return self.frames[0]


def _decode(s: _Stored) -> npt.NDArray[np.uint8]:
    if s.image is not None:
        return s.image
    assert s.jpeg is not None
    img = decode_jpeg(s.jpeg)
    if img is None:
        raise ApiError(500, f"frame {s.index} does not decode")
    return img


# --------------------------------------------------------------------------- the page


class CalibrationPage:
    """The page's state: recent frames, frozen snapshots, the worker thread.

    Args:
        host: whoever serves the page (:class:`CalibrationHost`).
        web: ``[web]`` (bind address, token).
        tank: ``[tank]`` (the outline drawn over the frame), ``map`` m.
        refractive_index: of the water.
    """

    def __init__(self, host: CalibrationHost, web: WebConfig, tank: TankConfig,
                 refractive_index: float) -> None:
        self.host = host
        self.web = web
        self.tank = tank
        self.n = refractive_index
        self.local_only = _is_loopback(web.host)
        self._history: deque[_Stored] = deque(maxlen=HISTORY_FRAMES)
        self._snapshots: OrderedDict[int, Snapshot] = OrderedDict()
        self._next_id = 1
        self._executor: ThreadPoolExecutor | None = None
        self._queued = 0
        self._save_lock = asyncio.Lock()

    # ------------------------------------------------------------ called by the host
    def add_frame(self, frame: Frame) -> None:
        """A new camera frame (call on the event loop; costs a deque append)."""
        self._history.append(_Stored(frame.index, frame.t, frame.jpeg,
                                     None if frame.jpeg is not None else frame.image))

    # ------------------------------------------------------------ worker
    async def run(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run ``fn(*args)`` on the page's worker thread (one job at a time)."""
        if self._queued >= MAX_QUEUED:
            raise ApiError(503, "busy: the page is still working on earlier requests")
        if self._executor is None:
            self._executor = ThreadPoolExecutor(1, thread_name_prefix="evls-calib-page")
        self._queued += 1
        try:
            return await asyncio.get_running_loop().run_in_executor(self._executor, fn, *args)
        finally:
            self._queued -= 1

    async def close(self) -> None:
        """Stop the worker thread (waits for a job in progress)."""
        ex, self._executor = self._executor, None
        if ex is not None:
            await asyncio.get_running_loop().run_in_executor(None, ex.shutdown)

    # ------------------------------------------------------------ snapshots
    async def freeze(self, frame_index: int | None) -> Snapshot:
        """Pin the frame with this index (the newest if None or gone) and the older ones a
        check refines over."""
        hist = list(self._history)
        if not hist:
            raise ApiError(409, "no camera frame yet: is the camera running?")
        k = len(hist) - 1
        if frame_index is not None:
            k = next((i for i, s in enumerate(hist) if s.index == frame_index), k)
        frames = [hist[i] for i in range(k, -1, -CHECK_STEP)][:CHECK_FRAMES]
        snap = Snapshot(self._next_id, frames)
        self._next_id += 1

        def prepare() -> None:
            snap.images = [_decode(s) for s in snap.frames]
            snap.candidates = find_disc_candidates(snap.images[0])
            shown = snap.shown
            snap.jpeg = shown.jpeg if shown.jpeg is not None else encode_jpeg(snap.images[0])

        await self.run(prepare)
        self._snapshots[snap.id] = snap
        while len(self._snapshots) > SNAPSHOTS:
            self._snapshots.popitem(last=False)
        return snap

    def snapshot(self, sid: int) -> Snapshot:
        snap = self._snapshots.get(sid)
        if snap is None:
            raise ApiError(410, f"frozen frame {sid} is no longer kept: freeze the frame again")
        return snap

    def latest(self) -> _Stored | None:
        return self._history[-1] if self._history else None

    # ------------------------------------------------------------ the work
    def _markers(self, req: MarkersRequest, snap: Snapshot) -> list[MarkerSpec]:
        """The request's markers (world from the request), checked against the image."""
        h, w = snap.images[0].shape[:2]
        out = []
        for m in req.markers:
            if m.click is not None and not (0 <= m.click[0] <= w - 1 and 0 <= m.click[1] <= h - 1):
                raise ApiError(400, f"markers.{m.name}.click: ({m.click[0]:.1f}, "
                               f"{m.click[1]:.1f}) is outside the {w}×{h} image")
            out.append(MarkerSpec(m.name, tuple(m.world), m.click))  # type: ignore[arg-type]
        return out

    def refine(self, req: MarkersRequest) -> dict[str, Any]:
        snap = self.snapshot(req.snapshot)
        markers = self._markers(req, snap)
        clicks = [(m.name, m.pixel) for m in markers if m.pixel is not None]
        lens = self.host.current_calibration().lens
        res = refine_clicks(snap.images[0], clicks, markers, lens, self.n, snap.candidates)
        return {"markers": [_click_json(r) for r in res]}

    def check(self, req: MarkersRequest) -> tuple[MarkerCheck, list[MarkerSpec]]:
        snap = self.snapshot(req.snapshot)
        markers = self._markers(req, snap)
        clicks = [(m.name, m.pixel) for m in markers if m.pixel is not None]
        lens = self.host.current_calibration().lens
        res = refine_clicks(snap.images[0], clicks, markers, lens, self.n, snap.candidates)
        return check_markers(snap.images, res, markers, lens, self.n), markers

    def check_json(self, chk: MarkerCheck, markers: list[MarkerSpec]) -> dict[str, Any]:
        """The check as the page draws it."""
        fit = chk.fit
        clicks = {m.name: m.pixel for m in markers}
        rows = []
        pred = _predicted(fit, markers)
        err = {} if fit is None else {m.name: (float(e), float(mm)) for m, e, mm in zip(
            fit.markers, fit.error_px, fit.error_mm, strict=True)}
        for m in chk.markers:
            e = err.get(m.name)
            rows.append({"name": m.name, "world": list(m.world), "click": _pt(clicks.get(m.name)),
                         "center": _pt(m.pixel), "predicted": _pt(pred.get(m.name)),
                         "error_px": None if e is None else round(e[0], 3),
                         "error_mm": None if e is None else round(e[1], 2)})
        d = chk.diagnosis
        out: dict[str, Any] = {
            "ok": chk.ok, "refined": chk.refined, "frames_used": chk.frames_used,
            "messages": chk.messages(), "markers": rows,
            "swapped": None if d is None or d.swapped is None else list(d.swapped),
            "outlier": None if d is None else d.outlier,
            "fit": None, "overlay": None,
        }
        if fit is not None:
            out["fit"] = {"rms_px": round(float(fit.rms_px), 3),
                          "camera_center_m": [round(float(v), 4) for v in fit.camera.center]}
            out["overlay"] = overlay_lines(fit.camera, chk.markers, self.tank.radius_m,
                                           self.tank.depth_m, self.tank.center_xy)
        return out

    def write(self, chk: MarkerCheck) -> tuple[Path, Path | None]:
        """Write the checked markers to the calibration's ``markers.toml`` (atomically)."""
        calib = self.host.current_calibration()
        fit = chk.fit
        stamp = dt.datetime.now().isoformat(" ", "seconds")
        header = (f"Saved by the EVLS calibration page on {stamp}.\n"
                  f"Pixels: disc centres refined over {chk.frames_used} frames; fit RMS "
                  f"{fit.rms_px:.3f} px." if fit is not None else "")
        try:
            backup = save_markers_atomic(calib.markers_path, list(chk.markers), header)
        except OSError as exc:
            raise ApiError(500, f"cannot write {calib.markers_path}: "
                           f"{exc.strerror or exc}") from None
        return calib.markers_path, backup

    def state_json(self) -> dict[str, Any]:
        calib = self.host.current_calibration()
        st = self.host.page_status()
        latest = self.latest()
        w, h = calib.lens.image_size
        return {
            "image_size": [int(w), int(h)],
            "markers": [{"name": m.name, "world": list(m.world), "pixel": _pt(m.pixel)}
                        for m in calib.markers],
            "marker_names": list(MARKER_NAMES),
            "defaults": {"side_m": DEFAULT_SIDE_M, "depth_m": DEFAULT_DEPTH_M},
            "markers_file": str(calib.markers_path),
            "calibrated": calib.complete,
            "token_required": not self.local_only,
            "frame": None if latest is None else {"index": latest.index, "t": latest.t},
            **st,
        }


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _pt(p: Any) -> list[float] | None:
    if p is None:
        return None
    u, v = float(p[0]), float(p[1])
    return [round(u, 4), round(v, 4)] if math.isfinite(u) and math.isfinite(v) else None


def _click_json(r: ClickResult) -> dict[str, Any]:
    return {"name": r.name, "click": _pt(r.click_px), "center": _pt(r.center_px),
            "refined": r.refined, "reason": r.reason}


def _predicted(fit: CameraFit | None, markers: list[MarkerSpec]) -> dict[str, Any]:
    """Where the fitted camera puts every marker (clicked or not), raw px."""
    if fit is None:
        return {}
    px = fit.camera.project(np.array([m.world for m in markers], dtype=np.float64))
    return {m.name: p for m, p in zip(markers, px, strict=True)}


# --------------------------------------------------------------------------- the app

PAGE: web.AppKey[CalibrationPage] = web.AppKey("page", CalibrationPage)

_STATIC_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css",
                 ".svg": "image/svg+xml", ".png": "image/png"}
_CSP = ("default-src 'self'; img-src 'self' blob: data:; style-src 'self'; script-src 'self'; "
        "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'")


def _error(status: int, message: str, **extra: Any) -> web.Response:
    return web.json_response({"error": message, **extra}, status=status)


@web.middleware
async def _guard(request: web.Request,
                 handler: Callable[[web.Request], Awaitable[web.StreamResponse]],
                 ) -> web.StreamResponse:
    """Errors as one-line JSON, the POST rules, security headers on every answer."""
    page = request.app[PAGE]
    try:
        if request.method == "POST":
            _check_post(request, page)
        resp = await handler(request)
    except ApiError as exc:
        resp = _error(exc.status, str(exc), **exc.extra)
    except web.HTTPException as exc:
        if exc.status == 413:
            resp = _error(413, f"request body too large (at most {MAX_BODY_BYTES} bytes)")
        elif exc.status == 404:
            resp = _error(404, f"not found: {request.path}")
        elif exc.status == 405:
            resp = _error(405, f"{request.method} is not allowed on {request.path}")
        elif exc.status < 400:
            raise
        else:
            resp = _error(exc.status, exc.reason)
    except Exception:
        # Bad input must never take the daemon down: log it, answer 500, carry on.
        logger.exception("calibration page: %s %s failed", request.method, request.path)
        resp = _error(500, "internal error (see the daemon's log)")
    h = resp.headers
    h.setdefault("Content-Security-Policy", _CSP)
    h["X-Content-Type-Options"] = "nosniff"
    h["X-Frame-Options"] = "DENY"
    h["Referrer-Policy"] = "no-referrer"
    if request.path.startswith("/api/"):
        h.setdefault("Cache-Control", "no-store")
    return resp


def _check_post(request: web.Request, page: CalibrationPage) -> None:
    """Same-origin JSON only: a form or a ``text/plain`` fetch from a foreign page in the
    operator's browser needs no CORS pre-flight, so the content type and the Origin are what
    stop it; with a loopback bind the Host must be a loopback name too (DNS rebinding)."""
    if request.content_type != "application/json":
        raise ApiError(415, "the body must be JSON (Content-Type: application/json)")
    origin = request.headers.get("Origin")
    if origin is not None and origin != f"{request.scheme}://{request.host}":
        raise ApiError(403, f"cross-origin request from {origin} refused")
    if page.local_only:
        hostname = request.host.rsplit(":", 1)[0] if not request.host.startswith("[") else \
            request.host.split("]")[0] + "]"
        if not _is_loopback(hostname):
            raise ApiError(403, f"host {request.host!r} refused: the page listens on loopback")


def _require_token(request: web.Request, page: CalibrationPage) -> None:
    """On a non-loopback bind, a change needs the operator token."""
    if page.local_only:
        return
    if not page.web.token:
        raise ApiError(403, f"the page listens on {page.web.host}: set [web] token in the "
                       "config to allow changing the calibration from the network",
                       token_required=True)
    given = request.headers.get(TOKEN_HEADER, "")
    if not hmac.compare_digest(given.encode(), page.web.token.encode()):
        raise ApiError(401, "the operator token is missing or wrong" if given else
                       "the operator token is required to change the calibration",
                       token_required=True)


async def _body(request: web.Request, model: type[B]) -> B:
    raw = await request.read()  # bounded by client_max_size: 413 beyond
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        raise ApiError(400, _describe(exc)) from None


async def _index(request: web.Request) -> web.StreamResponse:
    return _static_file("index.html")


async def _static(request: web.Request) -> web.StreamResponse:
    return _static_file(request.match_info["path"])


def _static_file(rel: str) -> web.StreamResponse:
    """A file of ``web/`` (resolved: ``..``, absolute paths and links out of it refused)."""
    root = web_root().resolve()
    try:
        path = (root / rel).resolve()
    except (OSError, RuntimeError, ValueError):
        raise ApiError(404, "not found") from None
    if not path.is_relative_to(root) or not path.is_file() or path.suffix not in _STATIC_TYPES:
        raise ApiError(404, f"not found: /static/{rel}")
    return web.Response(body=path.read_bytes(), content_type=_STATIC_TYPES[path.suffix],
                        headers={"Cache-Control": "no-cache"})


async def _state(request: web.Request) -> web.StreamResponse:
    return web.json_response(request.app[PAGE].state_json())


def _jpeg(data: bytes, etag: str, request: web.Request) -> web.StreamResponse:
    headers = {"ETag": etag, "Cache-Control": "no-cache"}
    if request.headers.get("If-None-Match") == etag:
        return web.Response(status=304, headers=headers)
    return web.Response(body=data, content_type="image/jpeg", headers=headers)


async def _frame(request: web.Request) -> web.StreamResponse:
    page = request.app[PAGE]
    s = page.latest()
    if s is None:
        raise ApiError(404, "no camera frame yet")
    jpeg = s.jpeg if s.jpeg is not None else await page.run(encode_jpeg, s.image)
    resp = _jpeg(jpeg, f'"{s.index}-{s.t:.6f}"', request)
    resp.headers["X-Frame-Index"] = str(s.index)
    return resp


async def _freeze(request: web.Request) -> web.StreamResponse:
    page = request.app[PAGE]
    req = await _body(request, FreezeRequest)
    snap = await page.freeze(req.frame_index)
    h, w = snap.images[0].shape[:2]
    return web.json_response({
        "snapshot": snap.id, "frame_index": snap.shown.index, "size": [w, h],
        "frames": len(snap.frames),
        "suggestions": [{"center": _pt(c.center_px), "radius": round(c.radius_px, 2)}
                        for c in snap.candidates],
    })


async def _snapshot_jpeg(request: web.Request) -> web.StreamResponse:
    page = request.app[PAGE]
    try:
        sid = int(request.match_info["sid"])
    except ValueError:
        raise ApiError(404, f"not found: {request.path}") from None
    snap = page.snapshot(sid)
    return _jpeg(snap.jpeg, f'"snap-{sid}"', request)


async def _refine(request: web.Request) -> web.StreamResponse:
    page = request.app[PAGE]
    req = await _body(request, MarkersRequest)
    page.snapshot(req.snapshot)  # 410 at once, not after the queue
    return web.json_response(await page.run(page.refine, req))


async def _check(request: web.Request) -> web.StreamResponse:
    page = request.app[PAGE]
    req = await _body(request, MarkersRequest)
    page.snapshot(req.snapshot)

    def work() -> dict[str, Any]:
        chk, markers = page.check(req)
        return page.check_json(chk, markers)

    return web.json_response(await page.run(work))


async def _save(request: web.Request) -> web.StreamResponse:
    page = request.app[PAGE]
    _require_token(request, page)
    req = await _body(request, SaveRequest)
    page.snapshot(req.snapshot)
    calib = page.host.current_calibration()
    want = {m.name for m in calib.markers}
    given = {m.name for m in req.markers}
    if given != want:
        lack = sorted(want - given) or sorted(given - want)
        raise ApiError(400, f"markers: the calibration has {', '.join(sorted(want))}; "
                       f"{'missing' if want - given else 'unknown'}: {', '.join(lack)}")
    async with page._save_lock:
        chk, markers = await page.run(page.check, req)
        result = await page.run(page.check_json, chk, markers)
        if chk.missing:
            raise ApiError(409, f"not saved: no disc centre for {', '.join(chk.missing)}: "
                           "click them", check=result)
        if not chk.ok and not req.force:
            raise ApiError(409, "not saved: the check found problems: "
                           + "; ".join(chk.messages()), check=result, can_force=True)
        path, backup = await page.run(page.write, chk)
        # What was written (pixels to 1e-4 px), not what was checked: the run then uses what
        # a restart, a replay of its recording and the next run will.
        page.host.apply_markers(await page.run(load_markers, path))
    logger.info("calibration page: saved %s (backup %s), RMS %.3f px", path, backup,
                chk.fit.rms_px if chk.fit is not None else float("nan"))
    return web.json_response({"saved": str(path), "backup": None if backup is None
                              else str(backup), "check": result})


def make_app(page: CalibrationPage) -> web.Application:
    """The aiohttp application of the calibration page (see the module's docs for routes)."""
    app = web.Application(middlewares=[_guard], client_max_size=MAX_BODY_BYTES)
    app[PAGE] = page
    r = app.router
    r.add_get("/", _index)
    r.add_get("/static/{path:.+}", _static)
    r.add_get("/api/state", _state)
    r.add_get("/api/frame.jpg", _frame)
    r.add_post("/api/freeze", _freeze)
    r.add_get("/api/snapshot/{sid}.jpg", _snapshot_jpeg)
    r.add_post("/api/refine", _refine)
    r.add_post("/api/check", _check)
    r.add_post("/api/save", _save)

    async def cleanup(app: web.Application) -> None:
        await app[PAGE].close()

    app.on_cleanup.append(cleanup)
    return app


class WebError(RuntimeError):
    """The page cannot be served (its port is taken, the address is wrong)."""


class WebServer:
    """Serves an app on the running loop: ``server = await WebServer.start(app, host, port)``,
    then ``await server.stop()``.

    Attributes:
        url: where a browser on this machine finds the page (the real port when ``port`` is 0).
    """

    def __init__(self, runner: web.AppRunner, url: str) -> None:
        self._runner = runner
        self.url = url

    @classmethod
    async def start(cls, app: web.Application, host: str, port: int) -> WebServer:
        """Bind and serve. Raises :class:`WebError` (one line) if the address cannot be used."""
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await runner.setup()
        site = web.TCPSite(runner, host, port)
        try:
            await site.start()
        except OSError as exc:
            await runner.cleanup()
            raise WebError(f"calibration page: cannot listen on {host}:{port} "
                           f"({exc.strerror or exc}; set [web] port to a free one, or 0)"
                           ) from None
        addrs = runner.addresses
        real_port = int(addrs[0][1]) if addrs else port
        shown = "127.0.0.1" if host in ("", "0.0.0.0") else (
            "[::1]" if host == "::" else (f"[{host}]" if ":" in host else host))
        return cls(runner, f"http://{shown}:{real_port}/")

    async def stop(self) -> None:
        """Close the listening socket and the page's worker."""
        await self._runner.cleanup()
