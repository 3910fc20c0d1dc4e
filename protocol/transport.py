"""The only place that opens Zenoh sessions, and the bridge from Zenoh's threads to asyncio.

Configs: a JSON5 file (`load_config`, see deploy/) or the loopback defaults of the embedded
deployment (DESIGN §2): the host is a peer listening on `tcp/127.0.0.1:7447`, agents are peers that
connect to it; multicast scouting and gossip are off; the link lease is 2 s so a frozen process's
liveliness token goes within ~2 s (a killed one's within milliseconds).

Bridge: Zenoh calls our callbacks on its own threads. Each callback hands the sample to the event
loop with `loop.call_soon_threadsafe` into an `Inbox`, a bounded queue fair between publishing
keys. Overflow policy: **drop the sender's oldest** item and count it per reason and per sender in
`Inbox.drops` (a consumer that falls behind sees fresh data, one flooding key cannot evict another
key's data, and the counters make every loss visible in status and benchmarks). A high-rate stream
consumed by a worker thread (the host's agent states) goes into a `ThreadInbox` instead
(`Bus.subscribe_thread`): same fairness and counting, no event-loop hop per sample.

Lifetime: `async with open_bus(config) as bus:` closes every subscriber, queryable, token and the
session on every exit path (a callback subscriber left open keeps the process from exiting).

Error handling: opening failures and unusable config files raise TransportError; a handler that
raises inside a queryable is logged and answered with an error reply, never silently dropped.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import logging
import re
import threading
import time
from collections import Counter, deque
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

from corridor.protocol.errors import RouterStartError, TransportError

log = logging.getLogger(__name__)

DEFAULT_PORT = 7447
DEFAULT_LEASE_MS = 2000
QUERY_THREADS = 64  # gets a bus has in progress at once (each blocks a thread of its pool)
T = TypeVar("T")


def _base_config(*, lease_ms: int) -> dict[str, Any]:
    return {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": lease_ms}}},
    }


def loopback_host_config(port: int = DEFAULT_PORT, *, lease_ms: int = DEFAULT_LEASE_MS) -> zenoh.Config:
    """The embedded host: a peer listening on loopback only."""
    body = _base_config(lease_ms=lease_ms)
    body["listen"] = {"endpoints": [f"tcp/127.0.0.1:{port}"]}
    return zenoh.Config.from_json5(json.dumps(body))


def loopback_agent_config(port: int = DEFAULT_PORT, *, lease_ms: int = DEFAULT_LEASE_MS) -> zenoh.Config:
    """An embedded agent: a peer that connects to the host and listens on nothing public.

    A peer with no `listen` binds all interfaces on a random port (STACK.md), so it listens on a
    random loopback port instead.
    """
    body = _base_config(lease_ms=lease_ms)
    # Retry often: the host may not listen yet, or may be restarting (state restored from disk).
    body["connect"] = {
        "endpoints": [f"tcp/127.0.0.1:{port}"],
        "retry": {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5},
    }
    body["listen"] = {"endpoints": ["tcp/127.0.0.1:0"]}
    return zenoh.Config.from_json5(json.dumps(body))


def load_config(path: str | Path) -> zenoh.Config:
    """A Zenoh JSON5 config file (deploy/*.json5).

    Error handling: raises TransportError naming the file if it is missing or not a valid config.
    """
    path = Path(path)
    if not path.is_file():
        raise TransportError(f"zenoh config {str(path)!r} does not exist")
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as error:  # zenoh raises ZError / ValueError with the parser's message
        raise TransportError(f"zenoh config {str(path)!r} is not valid: {error}") from None


@dataclass(frozen=True, slots=True)
class Received:
    """One sample handed to asyncio: its key, its bytes and when the callback saw it (wall-clock
    ns, comparable with message `stamp_ns` on one machine or NTP-synchronised ones)."""

    key: str
    payload: bytes
    received_ns: int


@dataclass(frozen=True, slots=True)
class LivelinessEvent:
    key: str
    alive: bool


OVERFLOW = "inbox_overflow"  # the sender's share of the inbox was full: its oldest item went
BACKLOG = "inbox_backlog"  # the event loop fell behind by more than the inbox holds: dropped on arrival


class Inbox(Generic[T]):
    """A bounded asyncio queue fed from Zenoh threads, fair between senders.

    Items are queued per sender (`sender_of(item)`, by default one queue for all) and handed out
    round-robin, one per sender per turn, so a flooding sender delays nobody else's data. Bounds:
    a sender's queue holds at most `per_sender` items (its oldest is dropped: it sees fresh data),
    the inbox at most `maxsize` (the longest queue loses its oldest); between a Zenoh thread and the
    event loop at most `per_sender` items of one sender and `4 · maxsize` in all may wait (beyond
    that they are dropped on arrival: a loop that fell behind does not queue a flood in memory).
    Every drop is counted in `drops[(reason, sender)]`; `offered` counts every item
    that arrived, so `offered == delivered + dropped + qsize()` once the loop caught up (no loss
    uncounted).
    """

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        *,
        maxsize: int,
        per_sender: int | None = None,
        sender_of: Callable[[T], str] | None = None,
    ) -> None:
        self._loop = loop
        self.maxsize = maxsize
        self.per_sender = per_sender if per_sender is not None else maxsize
        self._sender_of = sender_of
        self._queues: dict[str, deque[T]] = {}
        self._turns: deque[str] = deque()  # senders with queued items, in round-robin order
        self._size = 0
        self._ready = asyncio.Event()
        self._lock = threading.Lock()  # counters and the backlog are touched from Zenoh threads
        self._backlog = 0
        self._backlog_of: dict[str, int] = {}
        self.drops: Counter[tuple[str, str]] = Counter()
        self.offered = 0
        self.delivered = 0

    @property
    def dropped(self) -> int:
        with self._lock:
            return sum(self.drops.values())

    @property
    def received(self) -> int:
        """Items that reached the inbox (offered, not dropped on arrival)."""
        with self._lock:
            return self.offered - sum(n for (reason, _), n in self.drops.items() if reason == BACKLOG)

    def drops_by_sender(self) -> dict[tuple[str, str], int]:
        with self._lock:
            return dict(self.drops)

    def _drop(self, reason: str, sender: str) -> None:
        with self._lock:
            self.drops[(reason, sender)] += 1

    def _put(self, item: T) -> None:  # runs on the event loop
        sender = self._sender_of(item) if self._sender_of is not None else ""
        with self._lock:
            self._backlog -= 1
            left = self._backlog_of[sender] - 1
            if left:
                self._backlog_of[sender] = left
            else:
                del self._backlog_of[sender]
        queue = self._queues.get(sender)
        if queue is None:
            queue = self._queues[sender] = deque()
        if len(queue) >= self.per_sender:
            queue.popleft()
            self._size -= 1
            self._drop(OVERFLOW, sender)
        elif self._size >= self.maxsize:
            longest = max(self._queues, key=lambda s: len(self._queues[s]))
            self._queues[longest].popleft()
            self._size -= 1
            self._drop(OVERFLOW, longest)
        if not queue:
            self._turns.append(sender)
        queue.append(item)
        self._size += 1
        self._ready.set()

    def push_threadsafe(self, item: T) -> None:
        sender = self._sender_of(item) if self._sender_of is not None else ""
        with self._lock:
            self.offered += 1
            if self._backlog >= 4 * self.maxsize or self._backlog_of.get(sender, 0) >= self.per_sender:
                self.drops[(BACKLOG, sender)] += 1
                return
            self._backlog += 1
            self._backlog_of[sender] = self._backlog_of.get(sender, 0) + 1
        try:
            self._loop.call_soon_threadsafe(self._put, item)
        except RuntimeError:  # the loop is closed: the process is shutting down
            pass

    def qsize(self) -> int:
        return self._size

    def get_nowait(self) -> T | None:
        while self._turns:
            sender = self._turns.popleft()
            queue = self._queues.get(sender)
            if not queue:
                self._queues.pop(sender, None)
                continue
            item = queue.popleft()
            self._size -= 1
            self.delivered += 1
            if queue:
                self._turns.append(sender)
            else:
                del self._queues[sender]
            return item
        return None

    async def get(self) -> T:
        while True:
            item = self.get_nowait()
            if item is not None:
                return item
            self._ready.clear()
            await self._ready.wait()

    def __aiter__(self) -> AsyncIterator[T]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[T]:
        while True:
            yield await self.get()


def sender_key(received: Received) -> str:
    """The fairness unit of a subscription: the key a sample was published on."""
    return received.key


class ThreadInbox(Generic[T]):
    """A bounded queue fed from Zenoh threads and read by one worker thread, never by the event
    loop (high-rate streams a worker consumes: no per-sample `call_soon_threadsafe`). Fair like
    `Inbox`: items are queued per sender and handed out round-robin; a sender's queue holds at most
    `per_sender` items (its oldest is dropped), the inbox at most `maxsize` (the longest queue loses
    its oldest); every drop is counted in `drops[(reason, sender)]`, so `offered == delivered +
    dropped + qsize()` at all times. `get_batch` waits up to a timeout; `wake` ends a wait."""

    def __init__(
        self, *, maxsize: int, per_sender: int | None = None, sender_of: Callable[[T], str] | None = None
    ) -> None:
        self._queues: dict[str, deque[T]] = {}
        self._turns: deque[str] = deque()
        self._size = 0
        self._ready = threading.Condition()
        self._maxsize = maxsize
        self.per_sender = per_sender if per_sender is not None else maxsize
        self._sender_of = sender_of
        self._woken = False
        self.drops: Counter[tuple[str, str]] = Counter()
        self.offered = 0
        self.delivered = 0

    @property
    def dropped(self) -> int:
        with self._ready:
            return sum(self.drops.values())

    @property
    def received(self) -> int:
        return self.offered

    def drops_by_sender(self) -> dict[tuple[str, str], int]:
        with self._ready:
            return dict(self.drops)

    def push(self, item: T) -> None:
        sender = self._sender_of(item) if self._sender_of is not None else ""
        with self._ready:
            self.offered += 1
            queue = self._queues.get(sender)
            if queue is None:
                queue = self._queues[sender] = deque()
            if len(queue) >= self.per_sender:
                queue.popleft()
                self._size -= 1
                self.drops[(OVERFLOW, sender)] += 1
            elif self._size >= self._maxsize:
                longest = max(self._queues, key=lambda s: len(self._queues[s]))
                self._queues[longest].popleft()
                self._size -= 1
                self.drops[(OVERFLOW, longest)] += 1
            if not queue:
                self._turns.append(sender)
            queue.append(item)
            self._size += 1
            self._ready.notify()

    def wake(self) -> None:
        with self._ready:
            self._woken = True
            self._ready.notify()

    def get_batch(self, *, max_items: int, timeout_s: float) -> list[T]:
        with self._ready:
            if not self._size and not self._woken:
                self._ready.wait(max(timeout_s, 0.0))
            self._woken = False
            out: list[T] = []
            while len(out) < max_items and self._turns:
                sender = self._turns.popleft()
                queue = self._queues.get(sender)
                if not queue:
                    self._queues.pop(sender, None)
                    continue
                out.append(queue.popleft())
                self._size -= 1
                if queue:
                    self._turns.append(sender)
                else:
                    del self._queues[sender]
            self.delivered += len(out)
            return out

    def qsize(self) -> int:
        return self._size


QueryHandler = Callable[[bytes | None], Awaitable[bytes]]


class Bus:
    """An open Zenoh session with asyncio-friendly verbs. Create with `open_bus`."""

    def __init__(self, session: zenoh.Session, loop: asyncio.AbstractEventLoop) -> None:
        self.session = session
        self._loop = loop
        self._declared: list[Any] = []
        self._publishers: dict[tuple[str, bool], zenoh.Publisher] = {}
        self._tasks: set[asyncio.Task[None]] = set()
        self._getters: concurrent.futures.ThreadPoolExecutor | None = None  # for `query`, made on first use

    # -- publish -----------------------------------------------------------------------------
    def put(self, key: str, payload: bytes, *, reliable: bool = True) -> None:
        """Publish one sample. reliable=True blocks under congestion (commands, plans, scans);
        False drops (high-rate state), see STACK.md."""
        publisher = self._publishers.get((key, reliable))
        if publisher is None:
            congestion = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
            publisher = self.session.declare_publisher(key, congestion_control=congestion)
            self._publishers[(key, reliable)] = publisher
        publisher.put(payload)

    # -- subscribe ---------------------------------------------------------------------------
    def subscribe(self, key_expr: str, *, maxsize: int = 4096, per_sender: int | None = None) -> Inbox[Received]:
        """Samples on `key_expr`, fair between publishing keys (at most `per_sender` queued per key)."""
        inbox: Inbox[Received] = Inbox(self._loop, maxsize=maxsize, per_sender=per_sender, sender_of=sender_key)

        def on_sample(sample: zenoh.Sample) -> None:
            inbox.push_threadsafe(Received(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

        self._declared.append(self.session.declare_subscriber(key_expr, on_sample))
        return inbox

    # -- liveliness --------------------------------------------------------------------------
    def subscribe_thread(
        self, key_expr: str, *, maxsize: int = 65536, per_sender: int | None = None
    ) -> ThreadInbox[Received]:
        """Like `subscribe`, for a consumer on a worker thread (`ThreadInbox`), fair between keys."""
        inbox: ThreadInbox[Received] = ThreadInbox(maxsize=maxsize, per_sender=per_sender, sender_of=sender_key)

        def on_sample(sample: zenoh.Sample) -> None:
            inbox.push(Received(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

        self._declared.append(self.session.declare_subscriber(key_expr, on_sample))
        return inbox

    def declare_token(self, key: str) -> None:
        self._declared.append(self.session.liveliness().declare_token(key))

    def watch_liveliness(self, key_expr: str, *, history: bool = True) -> Inbox[LivelinessEvent]:
        inbox: Inbox[LivelinessEvent] = Inbox(self._loop, maxsize=4096)

        def on_sample(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            inbox.push_threadsafe(LivelinessEvent(str(sample.key_expr), alive))

        self._declared.append(self.session.liveliness().declare_subscriber(key_expr, on_sample, history=history))
        return inbox

    async def alive_tokens(self, key_expr: str, *, timeout_s: float = 2.0) -> list[str]:
        """The liveliness tokens matching `key_expr` right now (a liveliness query, on a worker
        thread: `get` blocks until the replies are in or `timeout_s`)."""

        def blocking_get() -> list[str]:
            replies = self.session.liveliness().get(key_expr, timeout=timeout_s)
            return [str(reply.ok.key_expr) for reply in replies if reply.ok is not None]

        return await self._blocking(blocking_get)

    async def _blocking(self, get: Callable[[], T]) -> T:
        """Run a blocking get on the bus's own pool (`query`: why not asyncio's default one)."""
        if self._getters is None:
            self._getters = concurrent.futures.ThreadPoolExecutor(QUERY_THREADS, thread_name_prefix="zenoh-get")
        return await self._loop.run_in_executor(self._getters, get)

    # -- queries -----------------------------------------------------------------------------
    async def query(self, selector: str, payload: bytes | None = None, *, timeout_s: float = 5.0) -> list[bytes]:
        """Payloads of the ok replies to a get (run on a worker thread of the bus's own: `get`
        blocks until its replies are in, and asyncio's default pool has cpu + 4 threads: on this
        2-core machine a task generator had 6 submissions in flight whatever it asked for, and
        the host's own worker-thread calls waited behind them)."""

        def blocking_get() -> list[bytes]:
            replies = self.session.get(selector, payload=payload, timeout=timeout_s)
            out: list[bytes] = []
            for reply in replies:
                if reply.ok is not None:
                    out.append(reply.ok.payload.to_bytes())
                elif reply.err is not None:
                    log.warning("query %s: error reply: %s", selector, reply.err.payload.to_bytes()[:200])
            return out

        return await self._blocking(blocking_get)

    def serve(self, key_expr: str, handler: QueryHandler) -> None:
        """Answer queries on `key_expr` with `await handler(payload)` on the event loop."""

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else None
            try:
                self._loop.call_soon_threadsafe(self._spawn_reply, query, payload, handler)
            except RuntimeError:
                query.drop()

        self._declared.append(self.session.declare_queryable(key_expr, on_query))

    def _spawn_reply(self, query: zenoh.Query, payload: bytes | None, handler: QueryHandler) -> None:
        task = self._loop.create_task(self._reply(query, payload, handler))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _reply(self, query: zenoh.Query, payload: bytes | None, handler: QueryHandler) -> None:
        try:
            answer = await handler(payload)
            query.reply(query.key_expr, answer)
        except Exception as error:
            log.warning("queryable %s: %s", query.key_expr, error)
            query.reply_err(str(error).encode())
        finally:
            query.drop()

    def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        if self._getters is not None:  # a get in progress ends with the session or its timeout
            self._getters.shutdown(wait=False, cancel_futures=True)
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception as error:  # already gone with a closing session
                log.debug("undeclare: %s", error)
        self._declared.clear()
        for publisher in self._publishers.values():
            try:
                publisher.undeclare()
            except Exception as error:
                log.debug("undeclare publisher: %s", error)
        self._publishers.clear()
        self.session.close()


@asynccontextmanager
async def open_bus(config: zenoh.Config) -> AsyncIterator[Bus]:
    """Open a session (on a worker thread: opening may block) and close it on every exit path.

    Error handling: raises TransportError if the session cannot be opened.
    """
    loop = asyncio.get_running_loop()
    try:
        session = await asyncio.to_thread(zenoh.open, config)
    except Exception as error:
        raise TransportError(f"cannot open a zenoh session: {error}") from None
    bus = Bus(session, loop)
    try:
        yield bus
    finally:
        bus.close()


# ---------------------------------------------------------------------------------------------
# The router (`corridor router`): the Python binding in router mode.

# Config entries that name files: checked before opening, so a typo is a usage error.
ROUTER_FILE_ENTRIES = (
    "transport/auth/usrpwd/dictionary_file",
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
)


def one_line_error(error: BaseException) -> str:
    """Zenoh's error text on one line, without the Rust source location."""
    text = re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(error).strip())
    serde = re.search(r'msg: "(.*)", location: Some\(Location \{ line: (\d+), column: (\d+)', text)
    if serde:
        return f"line {serde.group(2)}:{serde.group(3)}: {serde.group(1)}"
    lines = [line.strip() for line in text.splitlines()]
    kept = [line for line in lines if line and not line.startswith("|") and not re.match(r"^\d+\s*\|", line)]
    return " ".join(kept).replace("--> ", "line ").replace(" = ", ": ") or type(error).__name__


def router_config(
    config_path: Path | None, listen: list[str] | None, *, default_listen: str
) -> tuple[zenoh.Config, list[str]]:
    """The router config to open (the file, or a loopback default on `default_listen`, in router
    mode) and its listen endpoints.

    Error handling: raises TransportError for a missing/invalid file, a non-router mode, a bad
    endpoint, or a file named in the config that does not exist.
    """
    if config_path is None:
        body = {
            "mode": "router",
            "listen": {"endpoints": [default_listen]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        }
        config = zenoh.Config.from_json5(json.dumps(body))
    else:
        if not config_path.is_file():
            raise TransportError(f"config file {str(config_path)!r} does not exist")
        try:
            config = zenoh.Config.from_file(str(config_path))
        except Exception as error:  # ZError / ValueError with the parser's message
            raise TransportError(f"config file {str(config_path)!r} is not valid: {one_line_error(error)}") from None
        mode = json.loads(config.get_json("mode"))
        if mode not in (None, "router"):
            raise TransportError(f"config file {str(config_path)!r} has mode {mode!r}; corridor router needs 'router'")
        config.insert_json5("mode", '"router"')
        for entry in ROUTER_FILE_ENTRIES:
            named = json.loads(config.get_json(entry))
            if isinstance(named, str) and not Path(named).is_file():
                raise TransportError(f"config file {str(config_path)!r}: {entry} {named!r} does not exist")
    if listen:
        try:
            config.insert_json5("listen/endpoints", json.dumps(listen))
        except Exception as error:
            raise TransportError(f"bad --listen {listen}: {one_line_error(error)}") from None
    endpoints = json.loads(config.get_json("listen/endpoints"))
    if isinstance(endpoints, dict):
        endpoints = endpoints.get("router", [])
    return config, [str(e) for e in endpoints]


def serve_router(
    config: zenoh.Config,
    *,
    stop: threading.Event,
    on_ready: Callable[[str], None],
    watch_prefix: str | None = None,
    on_token: Callable[[str, bool], None] | None = None,
) -> None:
    """Run a router until `stop` is set, then close it. `on_ready(zid)` once it listens;
    `on_token(key, alive)` for every liveliness token under `watch_prefix`/alive (history included).

    Error handling: a router that cannot start (port in use, unreadable certificate) raises
    RouterStartError with Zenoh's message on one line.
    """
    init_log: Any = zenoh.try_init_log_from_env  # Any: untyped in the stub
    init_log()  # RUST_LOG=... prints Zenoh's own log on stdout
    try:
        session: Any = zenoh.open(config)  # Any: the stub's close() is untyped
    except Exception as error:
        raise RouterStartError(one_line_error(error)) from None
    try:
        watcher = None
        if watch_prefix is not None and on_token is not None:
            report = on_token

            def on_sample(sample: zenoh.Sample) -> None:
                report(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

            watcher = session.liveliness().declare_subscriber(f"{watch_prefix}/alive/**", on_sample, history=True)
        on_ready(str(session.zid()))
        while not stop.wait(timeout=0.5):
            pass
        if watcher is not None:
            watcher.undeclare()
    finally:
        session.close()
