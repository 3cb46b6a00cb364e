"""``evls replay --view`` serves the viewer while replaying; without it nothing listens."""

from __future__ import annotations

import asyncio
import socket
import threading
from pathlib import Path

import numpy as np
import pytest
from conftest import simulate_dive
from test_viewer import WireClient, cloud_state

from evls.config import Config, ViewerConfig, load_config
from evls.replay import replay
from evls.replay_view import replay_view

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def dive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulate_dive(tmp_path_factory.mktemp("dive") / "d", "clean", 9, 4, "640x360")


def _cfg(dive: Path) -> Config:
    data = load_config(dive / "config.toml").model_dump()
    data["viewer"] = ViewerConfig(port=0).model_dump()
    data["web"]["port"] = 0
    data["calibration"].update({"refine_frames": 6, "refine_every": 2})
    return Config.model_validate(data)


def test_headless_replay_listens_on_no_port(dive: Path, tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    listened: list[object] = []
    real_listen = socket.socket.listen

    def listen(self: socket.socket, *args: int) -> None:
        listened.append(self.getsockname())
        real_listen(self, *args)

    monkeypatch.setattr(socket.socket, "listen", listen)
    threads = set(threading.enumerate())
    result = replay(dive, dive / "calib", _cfg(dive), tmp_path / "out")
    assert result.frames > 0
    assert listened == []
    assert set(threading.enumerate()) <= threads  # no server thread either


async def test_view_serves_the_replay(dive: Path, tmp_path: Path) -> None:
    cfg = _cfg(dive)
    stop = asyncio.Event()
    urls: list[str] = []
    clients: list[WireClient] = []

    async def watch(url: str) -> None:
        client = await WireClient.connect(url)
        clients.append(client)
        # Every voxel the replay maps reaches the tab; then the viewer may stop lingering.
        await client.wait_for(lambda ms: sum(len(p) for p in cloud_state(ms).values()) > 0
                              and any(m.get("name") == "/vehicle" for m in ms), timeout=60)
        stop.set()

    tasks: list[asyncio.Task[None]] = []
    pages: list[dict[str, object]] = []

    def ready(url: str) -> None:
        urls.append(url)
        tasks.append(asyncio.ensure_future(watch(url)))

    async def page(url: str) -> None:
        import aiohttp

        async with aiohttp.ClientSession() as http:
            async with http.get(url) as r:
                assert r.status == 200 and "marker calibration" in (await r.text())
            for _ in range(200):  # the replay's frames reach the page
                async with http.get(url + "api/state") as r:
                    state = await r.json()
                if state.get("frame") is not None:
                    pages.append(state)
                    return
                await asyncio.sleep(0.05)

    def page_ready(url: str) -> None:
        tasks.append(asyncio.ensure_future(page(url)))

    result = await replay_view(dive, dive / "calib", cfg, tmp_path / "viewed", realtime=True,
                               stop=stop, ready=ready, page_ready=page_ready)
    await asyncio.wait_for(asyncio.gather(*tasks), 10)
    assert pages, "the calibration page never saw a frame of the replay"
    assert urls and urls[0].startswith("http://127.0.0.1:")
    shown = np.concatenate(list(cloud_state(clients[0].messages).values()))
    assert 0 < len(shown) <= result.summary["sonar_map"]["map"]["voxels"]  # one per voxel
    await clients[0].close()
    # The outputs are those of a headless replay, bit for bit.
    replay(dive, dive / "calib", cfg, tmp_path / "headless")
    for name in ("poses.csv", "cloud.ply"):
        assert (tmp_path / "viewed" / name).read_bytes() == \
            (tmp_path / "headless" / name).read_bytes()
