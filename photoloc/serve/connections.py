"""What `photoloc serve` does at the connection level, below the app: slow or silent clients are closed, each
client address holds a bounded number of connections, and no token reaches a log.

- GuardedHttpTools / GuardedH11: uvicorn's HTTP protocols (httptools when installed, else h11) with
    * a head deadline: a request's line and headers must arrive within HEADER_TIMEOUT_S of its first byte (of
      the connection's opening for the first request: a silent connection is closed too) -> 408 and closed;
      uvicorn's own timeout_keep_alive bounds the idle time between requests;
    * a head size limit: MAX_HEAD_BYTES (h11 has its own 16 kB; httptools has none) -> 431 and closed;
    * a read timeout: a request body that stalls for READ_TIMEOUT_S -> closed (the app's work on a request that
      has arrived whole is not bounded here);
    * a cap per client address: MAX_PER_CLIENT open connections per worker process (HTTP and upgraded
      WebSocket alike, counted by transport) -> 503 and closed at once; uvicorn's limit_concurrency (256) is the
      cap over all clients.
  No library does these for uvicorn (it has no header timeout and no per-client cap), hence these few lines. The
  limits are class attributes (the --workers processes import them as they are; tests lower them).
- RedactTokens: a logging filter that replaces the value of every `token=` in a log record (uvicorn logs each
  WebSocket's path with its query string, and with --log-level debug every request line) by "[redacted]";
  log_config() installs it on uvicorn's loggers and handlers.
"""

from __future__ import annotations

import copy
import logging
import re
import time
from typing import Any

from uvicorn.config import LOGGING_CONFIG

__all__ = ["GuardedHttpTools", "GuardedH11", "RedactTokens", "http_protocol", "log_config", "redact"]

_TOKEN = re.compile(r"((?:^|[?&;\s\"'])token=)[^&\s\"';]*", re.IGNORECASE)


def redact(text: str) -> str:
    """`text` with the value of every `token=VALUE` (query strings, cookies) replaced by [redacted]."""
    return _TOKEN.sub(r"\1[redacted]", text)


class RedactTokens(logging.Filter):
    """Rewrites a record's message and string arguments with redact(); never drops a record."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: redact(v) if isinstance(v, str) else v for k, v in record.args.items()}
        return True


def log_config() -> dict[str, Any]:
    """uvicorn's LOGGING_CONFIG with RedactTokens on its loggers (what they log themselves) and its handlers
    (what reaches them from below)."""
    config = copy.deepcopy(LOGGING_CONFIG)
    config["filters"] = {"redact_tokens": {"()": "photoloc.serve.connections.RedactTokens"}}
    for section in ("handlers", "loggers"):
        for entry in config[section].values():
            entry["filters"] = [*entry.get("filters", []), "redact_tokens"]
    return config


_STATUS = {408: b"408 Request Timeout", 431: b"431 Request Header Fields Too Large", 503: b"503 Service Unavailable"}


class _Guard:
    """The mixin of GuardedHttpTools / GuardedH11 (see the module docstring). Per event loop (one per worker
    process): `_open` maps a client address to the transports it holds open."""

    HEADER_TIMEOUT_S = 10.0
    READ_TIMEOUT_S = 30.0
    MAX_HEAD_BYTES = 32 * 1024
    MAX_PER_CLIENT = 64
    _open: dict[str, set] = {}

    def connection_made(self, transport: Any) -> None:
        super().connection_made(transport)
        self._head_started: float | None = time.monotonic()  # waiting for a request's head since then
        self._head_bytes = 0
        self._last_data = time.monotonic()
        self._timer = None
        peer = transport.get_extra_info("peername")
        self._peer = str(peer[0]) if isinstance(peer, (tuple, list)) and peer else str(peer)
        held = {t for t in _Guard._open.get(self._peer, ()) if not t.is_closing()}
        if len(held) >= self.MAX_PER_CLIENT:
            self._refuse(503, f"more than {self.MAX_PER_CLIENT} open connections from {self._peer}")
            return
        held.add(transport)
        _Guard._open[self._peer] = held
        if len(_Guard._open) > 1024:  # addresses whose connections all closed
            for key in [k for k, v in _Guard._open.items() if not any(not t.is_closing() for t in v)]:
                del _Guard._open[key]
        self._arm()

    def _refuse(self, status: int, why: str) -> None:
        body = why.encode("latin-1", "replace")
        self.transport.write(b"HTTP/1.1 " + _STATUS[status] + b"\r\ncontent-type: text/plain\r\nconnection: close\r\n"
                             b"content-length: " + str(len(body)).encode() + b"\r\n\r\n" + body)
        self.transport.close()
        logging.getLogger("uvicorn.error").warning("%s - connection closed: %s", self._peer, why)

    def _arm(self) -> None:
        tick = min(1.0, self.HEADER_TIMEOUT_S / 4, self.READ_TIMEOUT_S / 4)
        self._timer = self.loop.call_later(tick, self._check)

    def _waiting_head(self) -> bool:
        """Whether the bytes arriving now are (the start of) a request's head: no request cycle is running and no
        body of one answered early (from its headers alone) is still arriving. Each protocol says it its way."""
        raise NotImplementedError

    def _check(self) -> None:
        self._timer = None
        if self.transport.is_closing() or self.transport.get_protocol() is not self:  # closed, or a WebSocket now
            return
        now = time.monotonic()
        if self._waiting_head():
            if self._head_started is not None and now - self._head_started > self.HEADER_TIMEOUT_S:
                return self._refuse(408, f"request head not complete within {self.HEADER_TIMEOUT_S:g} s")
        else:
            cycle = self.cycle
            if cycle.more_body and not cycle.disconnected and now - self._last_data > self.READ_TIMEOUT_S:
                logging.getLogger("uvicorn.error").warning("%s - connection closed: request body stalled for "
                                                           "%g s", self._peer, self.READ_TIMEOUT_S)
                self.transport.close()
                return
        self._arm()

    def data_received(self, data: bytes) -> None:
        self._last_data = time.monotonic()
        if self._waiting_head():
            if self._head_started is None:  # the first byte of the next request on a kept-alive connection
                self._head_started, self._head_bytes = self._last_data, 0
            self._head_bytes += len(data)
        super().data_received(data)
        if self.transport.get_protocol() is not self:  # upgraded to a WebSocket: its protocol owns the transport
            if self._timer is not None:
                self._timer.cancel()
            return
        if not self._waiting_head():  # the head is in: its count ends (a read that also carried body bytes
            self._head_started, self._head_bytes = None, 0  # had been counted whole, and 431'd the next request)
        elif self._head_bytes > self.MAX_HEAD_BYTES and not self.transport.is_closing():
            self._refuse(431, f"request head larger than {self.MAX_HEAD_BYTES} bytes")

    def connection_lost(self, exc: Exception | None) -> None:
        if self._timer is not None:
            self._timer.cancel()
        super().connection_lost(exc)


from uvicorn.protocols.http.h11_impl import H11Protocol  # noqa: E402


class GuardedH11(_Guard, H11Protocol):
    """uvicorn's h11 protocol with the guards of _Guard."""

    def _waiting_head(self) -> bool:
        import h11

        return self.conn.their_state is h11.IDLE  # SEND_BODY until the client's body is in, answered or not


try:
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
except ImportError:  # httptools not installed: h11 serves
    GuardedHttpTools = None
else:
    class GuardedHttpTools(_Guard, HttpToolsProtocol):
        """uvicorn's httptools protocol with the guards of _Guard; the parser's callbacks say where a message is
        (uvicorn's cycle cannot: once answered, its more_body stays True while the body still arrives)."""

        _in_body = False

        def on_headers_complete(self) -> None:
            super().on_headers_complete()
            self._in_body = True

        def on_message_complete(self) -> None:
            self._in_body = False
            super().on_message_complete()

        def _waiting_head(self) -> bool:
            cycle = getattr(self, "cycle", None)
            return not self._in_body and (cycle is None or cycle.response_complete)


def http_protocol() -> type:
    """The protocol class `photoloc serve` gives uvicorn: httptools' when installed (uvicorn's "auto"), else h11's."""
    return GuardedHttpTools or GuardedH11
