"""The one interface every source implements, and the machinery the sources share.

A :class:`Source` is an async context manager that is ``async for``-iterable over its samples
(:class:`~evls.samples.Frame`, :class:`~evls.samples.Line` or :class:`~evls.samples.Chunk`)::

    async with LiveSerial("/dev/ttyUSB0") as serial:
        async for line in serial:
            ...
        print(serial.name, serial.status, serial.counters)

Besides its samples a source shows the operator three things: ``name``; ``counters``, a dict of
non-negative ints (which keys depends on the source, its docstring lists them); and ``status``, a
short string for the panel: ``"connected"``, ``"reconnecting in 0.8 s (…)"``, ``"stalled: no
data for 3.1 s"``, ``"end of file"``, ``"closed"`` … A live source never gives up on its device:
faults show in ``status`` and ``counters`` and the source retries with backoff. A file source
that cannot start at all raises :class:`SourceError` when it is created.

**How samples reach the loop.** A source has one *producer* and one queue:

* Blocking libraries (OpenCV capture, pyserial, file reading) run in **one reader thread per
  source** (:class:`ThreadedSource`), python-can ``Notifier`` style: the thread hands each sample
  to the loop with ``loop.call_soon_threadsafe`` into an ``asyncio.Queue``. Stopping sets a
  ``threading.Event`` the thread polls (every blocking call it makes has a ≤ 0.1 s timeout) and
  waits for the thread within a deadline; after ``async with`` the thread is gone.
* Asyncio-native sources (the sonar's TCP client) run a producer task on the loop itself.

What happens when the consumer is slower than the producer is the source's :class:`Overflow`
policy: a live camera keeps only the newest frame (``LATEST``), a live serial line keeps a long
queue and counts what does not fit (``DROP_NEW``: a UART cannot be paused, so waiting would only
move the loss into the kernel, uncounted), and file sources and the sonar wait (``WAIT``:
lossless, the producer is paced by the consumer).

**Time.** Every live sample is stamped with ``time.monotonic()`` where it is read: right after
the read call returns, in the reader thread or task, before any parsing or queueing. That is the
one shared clock of INTERFACES.md §1. A *file* source cannot stamp with the time it reads the
file (that would make ``t`` depend on disk and scheduling jitter); it stamps each sample with its
recorded ``t`` shifted onto this run's clock by one :class:`PlaybackClock`, and hands it over at
that time. So a file source's samples keep their recorded spacing exactly, and several file
sources sharing one clock keep their recorded alignment to each other.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from types import TracebackType
from typing import Final, Generic, Self, TypeVar

from evls.samples import Sample

__all__ = [
    "HEARTBEAT_S",
    "Backoff",
    "Overflow",
    "PlaybackClock",
    "Source",
    "SourceError",
    "ThreadedSource",
]

logger = logging.getLogger(__name__)

S = TypeVar("S", bound=Sample)

#: How long a blocking call in a reader thread may block before it looks at the stop flag, s.
POLL_S: Final = 0.1

#: How often a quiet live reader reports that nothing new has come (its horizon), s. It bounds how
#: long a frame waits in the daemon's reorder buffer for a silent serial line.
HEARTBEAT_S: Final = 0.005


class SourceError(Exception):
    """A source that cannot start at all: a missing file, an impossible setting.

    Live devices that are absent or fail never raise this: they retry (see ``status``).
    """


class Overflow(enum.Enum):
    """What a source does when its consumer is slower than its producer."""

    WAIT = "wait"
    """Lossless: the producer waits for room (file sources, the sonar's request/reply)."""
    LATEST = "latest"
    """Keep only the newest sample; each one replaced is counted in ``counters["dropped"]``."""
    DROP_NEW = "drop_new"
    """Keep a bounded queue; samples that find it full are dropped and counted."""


class _End:
    """The producer has finished: the iterator ends."""


class _Failed:
    """The producer died of an unexpected exception (a bug): the consumer re-raises it."""

    __slots__ = ("exc",)

    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


_END: Final = _End()


class PlaybackClock:
    """Maps recorded times onto this run's monotonic clock, for file sources.

    ``t_run = origin + (t_rec − t0)``, where ``t0`` is the first recorded time any source asked
    about and ``origin`` the ``time.monotonic()`` of that moment. Give every file source of one
    dive the same clock and their streams keep their recorded alignment (a stream whose first
    sample is older than ``t0`` just starts slightly in the past). Thread-safe.
    """

    def __init__(self) -> None:
        """Create a clock; it starts on the first :meth:`to_run` call."""
        self._lock = threading.Lock()
        self._origin: float | None = None
        self._t0 = 0.0

    def to_run(self, t_rec: float) -> float:
        """This run's time for a recorded time.

        Args:
            t_rec: A recorded sample time, s (the dive's clock).

        Returns:
            The same instant on this run's ``time.monotonic()`` clock, s.
        """
        with self._lock:
            if self._origin is None:
                self._origin = time.monotonic()
                self._t0 = t_rec
            return self._origin + (t_rec - self._t0)


class Source(ABC, Generic[S]):
    """One stream of timestamped samples: an async context manager and async iterator.

    Enter it once (``async with``), iterate it from one consumer task; leaving the ``async with``
    (or :meth:`aclose`) stops the producer, discards samples nobody took and ends any pending
    iteration. Subclasses implement :meth:`_start` and :meth:`_stop`, and hand samples over with
    :meth:`_deliver` (on the loop) or :meth:`_put` (from a producer task, honouring the policy).

    Attributes:
        name: Short name for logs and the panel (``"camera"``, ``"serial"``, ``"sonar"``).
        counters: Monotonic event counts for the panel and ``summary.json``; every key the
            source uses is present (0) from the start. Written only by the source's producer
            (and, for ``dropped`` under ``LATEST``, the loop), read by anyone.
        overflow: The slow-consumer policy.
        maxsize: Queue bound in samples for ``WAIT`` and ``DROP_NEW`` (1 for ``LATEST``).
        stall_s: With a connected device, no data for this long shows as ``"stalled"``, s
            (None: never).
    """

    #: Counter keys every instance starts with; subclasses extend this.
    COUNTERS: tuple[str, ...] = ()

    def __init__(
        self,
        name: str,
        *,
        overflow: Overflow = Overflow.WAIT,
        maxsize: int = 64,
        stall_s: float | None = None,
    ) -> None:
        """Create the source (no I/O yet: that starts in ``__aenter__``).

        Args:
            name: Short name for logs and the panel.
            overflow: The slow-consumer policy.
            maxsize: Queue bound, samples (≥ 1), for ``WAIT`` and ``DROP_NEW``.
            stall_s: Stall threshold, s, or None.

        Raises:
            ValueError: If ``maxsize`` < 1.
        """
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self.name = name
        self.overflow = overflow
        self.maxsize = 1 if overflow is Overflow.LATEST else maxsize
        self.stall_s = stall_s
        self.counters: dict[str, int] = dict.fromkeys(self.COUNTERS, 0)
        if stall_s is not None:
            self.counters.setdefault("stalls", 0)
        if overflow is not Overflow.WAIT:
            self.counters.setdefault("dropped", 0)
        self._status = "not started"
        self._queue: asyncio.Queue[S | _End | _Failed] | None = None
        self._room: asyncio.Event | None = None
        self._entered = False
        self._closed = False
        self._n_samples = 0  # samples in the queue (it may also hold an end marker)
        # time.monotonic() of the last data (or of the connection, before any), for stall checks.
        # A float assignment is atomic, so the reader thread writes it without a lock.
        self._last_data: float | None = None
        self._horizon = -math.inf
        #: Called on the loop (no arguments) whenever :attr:`horizon` advances; the consumer's.
        self.on_advance: Callable[[], None] | None = None

    # ------------------------------------------------------------------ ordering
    @property
    def horizon(self) -> float:
        """Every sample this source has not queued yet will be stamped at or after this time
        (monotonic, s; −inf while unknown). Read it on the loop. Together with ``pending == 0``
        it bounds every sample still to come, which is what lets a consumer merge streams in
        stamp order without waiting out a quiet one."""
        return self._horizon

    def _set_horizon(self, t: float) -> None:
        """Advance the horizon to ``t`` (on the loop; never moves back)."""
        if t > self._horizon:
            self._horizon = t
            if self.on_advance is not None:
                self.on_advance()

    # ------------------------------------------------------------------ what the panel sees
    @property
    def status(self) -> str:
        """The state for the panel: ``"connected"``, ``"reconnecting in 0.4 s (…)"``, ``"stalled:
        no data for 2.3 s"``, ``"end of file"``, ``"closed"`` … (computed, so a stall shows even
        while the reader is blocked inside a library call)."""
        status = self._status
        last = self._last_data
        if status == "connected" and self.stall_s is not None and last is not None:
            quiet = time.monotonic() - last
            if quiet > self.stall_s:
                return f"stalled: no data for {quiet:.1f} s"
        return status

    @property
    def pending(self) -> int:
        """Samples queued and not yet taken by the consumer."""
        return self._n_samples

    def _set_status(self, status: str) -> None:
        """Change the status (any thread) and log the change."""
        old = self._status
        if status != old:
            if status.startswith("reconnecting"):
                # One warning per outage; the retries of an absent device would flood the log.
                retrying = old.startswith("reconnecting")
                level = logging.DEBUG if retrying else logging.WARNING
            elif status in ("connected", "end of file", "closed"):
                level = logging.INFO
            else:
                level = logging.DEBUG
            logger.log(level, "%s: %s", self.name, status)
        self._status = status

    def _mark_connected(self) -> None:
        """The device is (again) open: start the stall clock from now (any thread)."""
        self._last_data = time.monotonic()
        self._set_status("connected")

    def _mark_data(self, t: float) -> None:
        """Data arrived at ``t`` (monotonic, s): count a stall that this ends (any thread)."""
        last = self._last_data
        if self.stall_s is not None and last is not None and t - last > self.stall_s:
            self.counters["stalls"] += 1
            logger.info("%s: data again after %.1f s", self.name, t - last)
        self._last_data = t

    # ------------------------------------------------------------------ context manager
    async def __aenter__(self) -> Self:
        """Start the producer (open the device or file)."""
        if self._entered:
            raise RuntimeError(f"{self.name}: a source can be entered only once")
        self._entered = True
        self._queue = asyncio.Queue()
        self._room = asyncio.Event()
        self._set_status("starting")
        await self._start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Stop the producer, see :meth:`aclose`."""
        await self.aclose()

    async def aclose(self) -> None:
        """Stop the producer and release the device; idempotent.

        Samples still queued are discarded, and a consumer waiting in ``async for`` ends.
        """
        if self._closed or not self._entered:
            self._closed = True
            return
        # Flag first: samples the producer hands over from now on are ignored by _deliver.
        self._closed = True
        try:
            await self._stop()
        finally:
            queue = self._queue
            assert queue is not None
            while not queue.empty():
                queue.get_nowait()
            self._n_samples = 0
            queue.put_nowait(_END)
            self._set_status("closed")

    # ------------------------------------------------------------------ iteration
    def __aiter__(self) -> Self:
        """The source is its own iterator."""
        return self

    async def __anext__(self) -> S:
        """The next sample, waiting for it; ends when the producer ends or the source closes.

        Raises:
            StopAsyncIteration: At the end of the stream.
            RuntimeError: If the source was not entered.
            Exception: Whatever unexpected exception killed the producer (a bug), once.
        """
        queue = self._queue
        if queue is None:
            raise RuntimeError(f"{self.name}: use 'async with' before iterating a source")
        item = await queue.get()
        if isinstance(item, _End):
            queue.put_nowait(item)  # stays ended for any further __anext__
            raise StopAsyncIteration
        if isinstance(item, _Failed):
            queue.put_nowait(_END)
            raise item.exc
        self._n_samples -= 1
        self._taken()
        return item

    # ------------------------------------------------------------------ producer side
    def _deliver(self, item: S | _End | _Failed) -> None:
        """Queue a sample or an end marker, applying the overflow policy; on the loop only."""
        if self._closed:
            return
        queue = self._queue
        assert queue is not None
        if self.overflow is Overflow.LATEST and not isinstance(item, _End | _Failed):
            while not queue.empty():
                queue.get_nowait()
                self._n_samples -= 1
                self.counters["dropped"] += 1
        if not isinstance(item, _End | _Failed):
            self._n_samples += 1
        queue.put_nowait(item)

    def _taken(self) -> None:
        """The consumer took a sample: there is room again."""
        assert self._room is not None
        self._room.set()

    async def _put(self, sample: S) -> None:
        """Hand over a sample from a producer task on the loop, honouring the policy."""
        queue = self._queue
        assert queue is not None and self._room is not None
        if self.overflow is Overflow.WAIT:
            while self._n_samples >= self.maxsize and not self._closed:
                self._room.clear()
                await self._room.wait()
        elif self.overflow is Overflow.DROP_NEW and self._n_samples >= self.maxsize:
            self.counters["dropped"] += 1
            return
        self._deliver(sample)

    def _end(self) -> None:
        """The producer has finished: end the iteration once the queue is consumed (loop)."""
        self._deliver(_END)

    def _fail(self, exc: BaseException) -> None:
        """The producer died of ``exc``: the consumer re-raises it after the queued samples."""
        self._deliver(_Failed(exc))

    @abstractmethod
    async def _start(self) -> None:
        """Start the producer (a thread or a task). Must not block the loop."""

    @abstractmethod
    async def _stop(self) -> None:
        """Stop the producer and wait for it (bounded); release the device."""

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r} {self.status!r} {self.counters}>"


class ThreadedSource(Source[S]):
    """A source whose producer is one reader thread (blocking libraries, files).

    Subclasses implement :meth:`_run`, the thread body: it loops until :meth:`_stopping` is
    true, making only blocking calls that return within about :data:`POLL_S`, and hands each
    sample to :meth:`_emit`. Returning from :meth:`_run` ends the stream (end of file); an
    exception escaping it is a bug, re-raised in the consumer.

    The hand-over is ``loop.call_soon_threadsafe(self._deliver, sample)``. For the bounded
    policies the thread first takes one of ``maxsize`` permits of a ``threading.Semaphore``
    (the consumer gives it back on taking the sample), so the bound counts samples in flight
    exactly, without the thread ever touching the asyncio queue.

    Attributes:
        join_timeout_s: How long :meth:`aclose` waits for the thread, s. A thread stuck in a
            library call past this (a network camera that never answers) is logged and left
            to die with the process (it is a daemon thread).
    """

    def __init__(
        self,
        name: str,
        *,
        overflow: Overflow = Overflow.WAIT,
        maxsize: int = 64,
        stall_s: float | None = None,
        join_timeout_s: float = 2.0,
    ) -> None:
        """Create the source; see :class:`Source`.

        Args:
            name: Short name; the thread is called ``evls-<name>``.
            overflow: The slow-consumer policy.
            maxsize: Queue bound, samples, for ``WAIT`` and ``DROP_NEW``.
            stall_s: Stall threshold, s, or None.
            join_timeout_s: Deadline for the thread to stop, s.
        """
        super().__init__(name, overflow=overflow, maxsize=maxsize, stall_s=stall_s)
        self.join_timeout_s = join_timeout_s
        self._stop_event = threading.Event()
        self._permits = threading.Semaphore(self.maxsize)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None

    async def _start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._thread = threading.Thread(target=self._main, name=f"evls-{self.name}", daemon=True)
        self._thread.start()

    async def _stop(self) -> None:
        self._stop_event.set()
        thread = self._thread
        if thread is None:
            return
        # Poll rather than asyncio.to_thread(thread.join): that would leave an executor thread
        # behind, and "no thread after exit" is part of the contract.
        deadline = time.monotonic() + self.join_timeout_s
        while thread.is_alive() and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        if thread.is_alive():
            logger.warning("%s: reader thread did not stop within %.1f s; leaving it",
                           self.name, self.join_timeout_s)
        else:
            thread.join()

    def _main(self) -> None:
        try:
            self._run()
        except BaseException as exc:
            logger.exception("%s: reader thread failed", self.name)
            self._post(_Failed(exc))
        else:
            self._post(_END)

    def _post(self, item: S | _End | _Failed) -> bool:
        loop = self._loop
        assert loop is not None
        try:
            loop.call_soon_threadsafe(self._deliver, item)
        except RuntimeError:  # the loop is closed: nobody is listening any more
            return False
        return True

    def _taken(self) -> None:
        if self.overflow is not Overflow.LATEST:
            self._permits.release()

    def _advance(self, t: float) -> None:
        """Thread side: every sample from now on will be stamped at or after ``t`` (s). Posted
        behind the samples already handed over, so the loop never sees it overtake one."""
        loop = self._loop
        if loop is None or self._closed:
            return
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody is listening
            loop.call_soon_threadsafe(self._set_horizon, t)

    # ------------------------------------------------------------------ for the thread body
    def _stopping(self) -> bool:
        """True once the source is closing (thread side)."""
        return self._stop_event.is_set()

    def _sleep(self, seconds: float) -> bool:
        """Sleep, waking early if the source closes (thread side).

        Returns:
            True if the source is closing.
        """
        return self._stop_event.wait(max(0.0, seconds))

    def _sleep_until(self, t: float) -> bool:
        """Sleep until ``time.monotonic()`` reaches ``t``, s (thread side); True if closing."""
        return self._sleep(t - time.monotonic())

    def _emit(self, sample: S) -> bool:
        """Hand a sample to the loop (thread side), applying the overflow policy.

        Under ``WAIT`` this blocks until there is room (checking for close every
        :data:`POLL_S`); under ``DROP_NEW`` a sample that finds the queue full is counted and
        dropped; under ``LATEST`` it always goes through (the loop replaces the older one).

        Returns:
            False if the source is closing (the thread should return).
        """
        if self.overflow is Overflow.WAIT:
            while not self._permits.acquire(timeout=POLL_S):
                if self._stopping():
                    return False
        elif self.overflow is Overflow.DROP_NEW and not self._permits.acquire(blocking=False):
            self.counters["dropped"] += 1
            return not self._stopping()
        return self._post(sample) and not self._stopping()

    @abstractmethod
    def _run(self) -> None:
        """The reader thread's body (see the class docstring)."""


class Backoff:
    """Retry delays: ``first_s``, doubling on every failure, capped at ``max_s``.

    The cap is what bounds how late a source notices that its device is back: at most ``max_s``
    after it returns (plus the time one open attempt takes).
    """

    def __init__(self, first_s: float = 0.1, max_s: float = 1.0) -> None:
        """Create the schedule.

        Args:
            first_s: First delay, s (> 0).
            max_s: Longest delay, s (≥ ``first_s``).
        """
        self.first_s = first_s
        self.max_s = max(max_s, first_s)
        self._next = first_s

    def next(self) -> float:
        """The delay to wait now, s; the following one doubles."""
        delay = self._next
        self._next = min(delay * 2.0, self.max_s)
        return delay

    def reset(self) -> None:
        """A success: the next failure waits ``first_s`` again."""
        self._next = self.first_s
