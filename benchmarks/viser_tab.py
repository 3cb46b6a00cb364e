"""A headless viser tab for the benchmarks (``viewer.py``, ``live.py``, ``load.py``).

:func:`open_tab` connects to a viser server's websocket the way a browser does and sends the
camera message a browser sends first (until then viser does not count the client as connected),
then hands over the connection: ``async with await open_tab(url) as ws: async for frame in ws``.
"""

from __future__ import annotations

from typing import Any


async def open_tab(url: str) -> Any:
    """The websocket of a viewer tab on ``url`` (``http://host:port``), camera message sent."""
    import msgspec
    import viser
    import websockets
    from viser import _messages as vm
    from websockets.typing import Subprotocol

    ws = await websockets.connect(url.replace("http://", "ws://"), max_size=None,
                                  compression=None,
                                  subprotocols=[Subprotocol(f"viser-v{viser.__version__}")])
    camera = vm.ViewerCameraMessage((1.0, 0.0, 0.0, 0.0), (5.0, -5.0, 2.0), 1.0, 0.01, 1000.0,
                                    480, 640, (0.0, 0.0, -2.5), (0.0, 0.0, 1.0))
    await ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
    return ws
