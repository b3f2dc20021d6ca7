"""A websocket policy server that speaks openpi's protocol, so `openpi-client` works unchanged.

Protocol (openpi's `websocket_policy_server.py`): on connect the server sends one binary frame,
msgpack(metadata). Then per request the client sends msgpack(observation) and gets back
msgpack({"actions", "policy_timing", "server_timing": {"infer_ms", "prev_total_ms"}}); the
encoding is `ravel_jax.serving.msgpack_numpy`. `prev_total_ms` (from the second request on) is
the previous request's time from receipt to its reply having been sent. `GET /healthz` answers
200 "OK\\n". The server binds 127.0.0.1 unless given another host.

Faults:
  a malformed request (not msgpack, not a map, missing keys, wrong dtype or shape): the reply
    is a text frame "bad request: <error>"; openpi's client raises on a text frame. The
    connection stays open, so the client may send its next request on it.
  an internal error while answering: a text frame "internal error: <traceback>", then the
    connection closes with 1011 (openpi's behaviour); the server keeps serving others.
  a message over `max_request_bytes`: the websocket layer closes the connection with 1009
    (message too big) and its reason; the server keeps serving.
  a client that disconnects: its session is closed (a rolling session stops and joins its
    context worker thread) before the handler returns; nothing of it stays behind.

Requests run on a bounded thread pool of the server's own, never on the event loop, so a slow
inference does not stall other connections' handshakes or /healthz.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import http
import logging
import threading
import time
import traceback
from typing import Any, Callable, Protocol

import websockets
from websockets.asyncio.server import ServerConnection, serve

from ravel_jax.errors import RavelError
from ravel_jax.serving.msgpack_numpy import packb, unpackb

log = logging.getLogger(__name__)

DEFAULT_MAX_REQUEST_BYTES = 32 * 1024 * 1024


class Session(Protocol):
    def infer(self, request: Any, received_at: float) -> dict:
        """A decoded request, received at `received_at` (host clock, s) -> the reply dict."""

    def close(self) -> None:
        """Releases what the session holds (threads, device state)."""


class PolicyServer:
    """Serves `make_session()` per connection over openpi's websocket protocol.

    make_session: builds the Session of one connection. metadata: the first frame sent.
    port 0 lets the OS pick one (`port` tells which, once started). clock: the host clock
    requests are stamped with on arrival (seconds; the runtime's clock in rolling mode).
    """

    def __init__(
        self,
        make_session: Callable[[], Session],
        metadata: dict,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES,
        workers: int = 4,
        clock: Callable[[], float] = time.perf_counter,
    ):
        self._make_session = make_session
        self._metadata = packb(metadata)
        self._host = host
        self._requested_port = port
        self._max_request_bytes = max_request_bytes
        self._clock = clock
        self._executor = concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="ravel-serve")
        self._sessions = 0
        self._sessions_lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self.port: int | None = None

    @property
    def active_sessions(self) -> int:
        with self._sessions_lock:
            return self._sessions

    # -- lifetime -------------------------------------------------------------------------------

    def serve_forever(self) -> None:
        """Serves in this thread until `close()` (from another thread) or KeyboardInterrupt."""
        asyncio.run(self._serve(threading.Event()))

    def start(self, timeout: float = 30.0) -> PolicyServer:
        """Serves on a background thread; returns once the socket is bound."""
        ready = threading.Event()
        self._thread = threading.Thread(
            target=lambda: asyncio.run(self._serve(ready)), name="ravel-serve-loop", daemon=True
        )
        self._thread.start()
        if not ready.wait(timeout) or self.port is None:
            raise RuntimeError(f"the policy server did not start within {timeout} s")
        return self

    def close(self, timeout: float = 30.0) -> None:
        """Stops accepting, closes every connection and its session, joins the threads."""
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.error("policy server loop did not stop within %.1f s", timeout)
        self._executor.shutdown(wait=True)

    async def _serve(self, ready: threading.Event) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with serve(
            self._handle,
            self._host,
            self._requested_port,
            compression=None,
            max_size=self._max_request_bytes,
            process_request=self._health,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            log.info("policy server listening on ws://%s:%d", self._host, self.port)
            ready.set()
            await self._stop.wait()

    # -- per connection -------------------------------------------------------------------------

    @staticmethod
    def _health(connection: ServerConnection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    async def _run(self, fn, *args):
        return await self._loop.run_in_executor(self._executor, fn, *args)

    async def _handle(self, connection: ServerConnection) -> None:
        peer = connection.remote_address
        session = await self._run(self._make_session)
        with self._sessions_lock:
            self._sessions += 1
        try:
            await connection.send(self._metadata)
            await self._serve_requests(connection, session)
        except websockets.ConnectionClosed as e:
            log.info("client %s went away: %s", peer, e)
        finally:
            await self._run(session.close)
            with self._sessions_lock:
                self._sessions -= 1

    async def _serve_requests(self, connection: ServerConnection, session: Session) -> None:
        prev_total_ms = None
        async for message in connection:
            received_at = self._clock()
            if isinstance(message, str):
                await connection.send("bad request: expected a binary msgpack frame, got text")
                continue
            try:
                reply = await self._run(self._infer, session, message, received_at)
            except RavelError as e:
                log.warning("bad request from %s: %s: %s", connection.remote_address, type(e).__name__, e)
                await connection.send(f"bad request: {type(e).__name__}: {e}")
                continue
            except Exception:
                log.exception("internal error answering %s", connection.remote_address)
                await connection.send(f"internal error: {traceback.format_exc()}")
                await connection.close(1011, "internal error")
                return
            infer_ms = (self._clock() - received_at) * 1e3
            reply["server_timing"] = {"infer_ms": infer_ms}
            if prev_total_ms is not None:
                reply["server_timing"]["prev_total_ms"] = prev_total_ms
            await connection.send(packb(reply))
            prev_total_ms = (self._clock() - received_at) * 1e3

    @staticmethod
    def _infer(session: Session, message: bytes, received_at: float) -> dict:
        return session.infer(unpackb(message), received_at)
