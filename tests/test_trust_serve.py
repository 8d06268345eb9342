"""Issue 29, the service: `Origin: null` refused, tokens never logged, slow / silent connections closed, open
connections per client capped. Raw sockets on 127.0.0.1, bounded in count and time. docs/reliability.md lists
the cases."""

from __future__ import annotations

import logging
import socket
import time

import httpx
import pytest

from photoloc.serve.app import ServeOptions, create_app
from photoloc.serve.connections import RedactTokens, _Guard, redact
from photoloc.serve.server import KEEP_ALIVE_S, uvicorn_config
from photoloc.serve.service import LocalizationService
from photoloc.testing import ThreadServer, room_map

W, H = 160, 120


@pytest.fixture(scope="module")
def service(tmp_path_factory) -> LocalizationService:
    tmp = tmp_path_factory.mktemp("trust-serve")
    room_map(tmp, W, H, 4)
    return LocalizationService(tmp / "room.map")


@pytest.fixture(scope="module")
def server(service):
    options = ServeOptions(map="unused")
    running = ThreadServer(create_app(options, service), options, graceful_s=2)
    yield running
    running.stop()


def test_origin_null_is_refused_on_http_and_websocket(server):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    for method, path in (("POST", "/localize"), ("GET", "/map"), ("GET", "/health")):
        r = httpx.request(method, server.url + path, headers={"Origin": "null", "Content-Type": "image/png"},
                          content=b"x" if method == "POST" else None)
        assert r.status_code == 403 and "null refused" in r.json()["detail"], path
    for path in ("/events", "/track"):
        with pytest.raises(InvalidStatus) as info:
            connect(f"ws://127.0.0.1:{server.port}{path}", origin="null", open_timeout=10)
        assert info.value.response.status_code == 403
    same = httpx.get(server.url + "/health", headers={"Origin": server.url})  # the page's own origin still works
    assert same.status_code == 200
    with connect(f"ws://127.0.0.1:{server.port}/events", origin=server.url, open_timeout=10):
        pass


def test_redact_replaces_every_token_value():
    assert redact('127.0.0.1:5 - "WebSocket /events?token=s3cret" [accepted]') == \
        '127.0.0.1:5 - "WebSocket /events?token=[redacted]" [accepted]'
    assert redact("/track?mode=track&token=a%20b&x=1") == "/track?mode=track&token=[redacted]&x=1"
    assert redact("/?TOKEN=abc") == "/?TOKEN=[redacted]" and redact("/docs?tokenizer=1") == "/docs?tokenizer=1"
    record = logging.LogRecord("uvicorn.access", logging.INFO, "", 0, '%s - "%s %s HTTP/%s" %d',
                               ("127.0.0.1:5", "GET", "/health?token=s3cret", "1.1", 200), None)
    assert RedactTokens().filter(record) and "s3cret" not in record.getMessage()
    assert record.args[2] == "/health?token=[redacted]"  # still a tuple: uvicorn's AccessFormatter unpacks it


def test_tokens_never_reach_the_server_log(service):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    options = ServeOptions(map="unused", token="s3cret")
    guarded = ThreadServer(create_app(options, service), options, log_level="debug", graceful_s=2)  # access log on too
    seen: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            seen.append(record.getMessage())

    handler = Keep()
    loggers = [logging.getLogger(name) for name in ("uvicorn.error", "uvicorn.access")]
    for logger in loggers:
        logger.addHandler(handler)
    try:
        with connect(f"ws://127.0.0.1:{guarded.port}/events?token=s3cret", open_timeout=10):
            pass
        with pytest.raises(InvalidStatus):
            connect(f"ws://127.0.0.1:{guarded.port}/events?token=wrong-one", open_timeout=10)
        assert httpx.get(guarded.url + "/health?token=s3cret").status_code == 200
        time.sleep(0.3)
    finally:
        for logger in loggers:
            logger.removeHandler(handler)
        guarded.stop()
    text = "\n".join(seen)
    assert "WebSocket /events?token=[redacted]" in text and "/health?token=[redacted]" in text
    assert "s3cret" not in text and "wrong-one" not in text


def _raw(port: int) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    return sock


def _read_until_closed(sock: socket.socket, limit_s: float) -> tuple[bytes, float]:
    """Everything the server sends until it closes, and the seconds that took (fails after limit_s)."""
    started, data = time.monotonic(), b""
    sock.settimeout(limit_s)
    while True:
        chunk = sock.recv(4096)
        if not chunk:
            return data, time.monotonic() - started
        data += chunk
        assert time.monotonic() - started < limit_s, "the server held the connection open"


@pytest.fixture()
def short_limits(monkeypatch):
    monkeypatch.setattr(_Guard, "HEADER_TIMEOUT_S", 1.0)
    monkeypatch.setattr(_Guard, "READ_TIMEOUT_S", 1.0)


def test_silent_slow_head_and_stalled_body_connections_are_closed(server, short_limits):
    silent = _raw(server.port)
    data, took = _read_until_closed(silent, 5)
    assert data.startswith(b"HTTP/1.1 408") and 0.9 < took < 3
    slow = _raw(server.port)  # slowloris: a byte of header every 0.3 s keeps the connection busy, not alive
    slow.sendall(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\n")
    started = time.monotonic()
    with pytest.raises((BrokenPipeError, ConnectionResetError)):
        for _ in range(20):
            slow.sendall(b"X")
            time.sleep(0.3)
    assert time.monotonic() - started < 3
    stalled = _raw(server.port)
    stalled.sendall(b"POST /localize HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: image/png\r\n"
                    b"Content-Length: 100000\r\n\r\n" + b"\x89PNG" * 10)
    data, took = _read_until_closed(stalled, 5)
    assert took < 3  # the body stopped arriving: closed after READ_TIMEOUT_S
    big = _raw(server.port)
    big.sendall(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\n" + b"X-Pad: " + b"a" * 40_000 + b"\r\n")
    data, _ = _read_until_closed(big, 5)
    assert data.startswith(b"HTTP/1.1 431")
    assert httpx.get(server.url + "/health").status_code == 200  # the server itself is fine
    for sock in (silent, slow, stalled, big):
        sock.close()
    assert uvicorn_config(None, ServeOptions(map="unused")).timeout_keep_alive == KEEP_ALIVE_S == 5


def test_open_connections_per_client_are_capped(server, monkeypatch):
    monkeypatch.setattr(_Guard, "MAX_PER_CLIENT", 4)
    held = [_raw(server.port) for _ in range(4)]
    try:
        time.sleep(0.2)
        extra = _raw(server.port)
        data, took = _read_until_closed(extra, 5)
        assert data.startswith(b"HTTP/1.1 503") and b"more than 4 open connections" in data and took < 1
        held.pop().close()
        time.sleep(0.2)
        with httpx.Client() as client:  # a slot is free again
            assert client.get(server.url + "/health").status_code == 200
    finally:
        for sock in held:
            sock.close()


def test_an_idle_kept_alive_connection_is_closed(service, short_limits):
    options = ServeOptions(map="unused")
    quick = ThreadServer(create_app(options, service), options, graceful_s=2, keep_alive_s=1)
    try:
        sock = _raw(quick.port)
        sock.sendall(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        data, took = _read_until_closed(sock, 5)  # the answer, then nothing from the client: closed
        assert data.startswith(b"HTTP/1.1 200") and took < 3
        sock.close()
    finally:
        quick.stop()


def _read_response(sock: socket.socket, limit_s: float = 10) -> bytes:
    """One HTTP response (head + a content-length body) from `sock`."""
    sock.settimeout(limit_s)
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(4096)
        assert chunk, f"closed before a whole response head: {data!r}"
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    length = next(int(line.split(b":", 1)[1]) for line in head.split(b"\r\n")
                  if line.lower().startswith(b"content-length"))
    while len(body) < length:
        chunk = sock.recv(4096)
        assert chunk, "closed inside a response body"
        body += chunk
    return head + b"\r\n\r\n" + body


@pytest.mark.parametrize("protocol", ["httptools", "h11"])
@pytest.mark.parametrize("first", [1_000, 40_000])
def test_a_body_arriving_after_its_early_answer_is_not_counted_as_the_next_head(service, protocol, first,
                                                                                 monkeypatch):
    """The app answers 415 from the headers alone; the rest of that 60 kB body arrives afterwards. It is still the
    request's body, not the next request's head: before, the guard counted it as head bytes and answered the next
    request on the connection with 431 (seen as an intermittent failure of test_serve's bad-request cases).
    first: the body's bytes written with the head. 40 kB: one read carries the head and more than the head limit
    of its body; before, that read was counted whole as head, and the guard answered 431 when the body ended
    (test_serve's chunked 413 case failed 4 times in 20)."""
    import photoloc.serve.connections as connections
    from photoloc.serve.connections import GuardedH11, GuardedHttpTools

    monkeypatch.setattr(connections, "http_protocol", lambda: GuardedH11 if protocol == "h11" else GuardedHttpTools)
    options = ServeOptions(map="unused")
    running = ThreadServer(create_app(options, service), options, graceful_s=2)
    try:
        sock = _raw(running.port)
        body = b"{" + b"x" * 59_999
        sock.sendall(b"POST /localize HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                     b"Content-Length: 60000\r\n\r\n" + body[:first])
        assert _read_response(sock).startswith(b"HTTP/1.1 415")
        sock.sendall(body[first:])
        sock.sendall(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        answer = _read_response(sock)
        assert answer.startswith(b"HTTP/1.1 200"), answer[:200]
        sock.close()
    finally:
        running.stop()
