"""A TCP peer on 127.0.0.1 for the socket tests: subclasses answer in ``_client``."""

from __future__ import annotations

import asyncio


class LocalServer:
    """Listens on a free port of 127.0.0.1 from :meth:`start` to :meth:`stop`."""

    def __init__(self) -> None:
        self.server: asyncio.Server | None = None
        self.port = 0

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        raise NotImplementedError

    async def start(self) -> None:
        self.server = await asyncio.start_server(self._client, "127.0.0.1", 0)
        self.port = self.server.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        assert self.server is not None
        self.server.close()
        await self.server.wait_closed()
