"""`photoloc serve`: start uvicorn on the app, with the security rules and the life cycle.

- Binds 127.0.0.1 by default; any other address needs a token (--token or $PHOTOLOC_TOKEN).
- The map and checkpoint are loaded before the socket is served: a bad one stops start-up with the
  library's one-line error (the CLI exits 2). A port in use is the same kind of error.
- SIGTERM / SIGINT: uvicorn stops accepting, lets in-flight requests finish (up to `graceful_s`), and the
  command exits 0.
- --workers N: N processes on one socket (uvicorn's supervisor); each opens the map memory-mapped, so the
  keyframe arrays are shared through the page cache, not copied N times. /metrics sums all workers:
  prometheus_client's multiprocess mode, in a temporary folder that serve() creates and removes.
"""

from __future__ import annotations

import contextlib
import ipaddress
import os
import shutil
import socket
import sys
import tempfile
from typing import Any, Iterator

import uvicorn

from photoloc.errors import ConfigError, DataError
from photoloc.serve.app import ENV_OPTIONS, ServeOptions, create_app, options_to_env
from photoloc.serve.service import MULTIPROC_ENV

__all__ = ["ENV_TOKEN", "Server", "bind", "is_loopback", "metrics_folder", "serve", "uvicorn_config"]

ENV_TOKEN = "PHOTOLOC_TOKEN"
KEEP_ALIVE_S = 5  #: an idle kept-alive connection is closed after this (uvicorn's timeout_keep_alive)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def uvicorn_config(app: Any, options: ServeOptions, log_level: str = "info", graceful_s: float = 30.0,
                   **extra: Any) -> uvicorn.Config:
    """The uvicorn settings of the service (also what the tests and the benchmark serve with): graceful
    shutdown bound, connection limit, WebSocket frame limit = the body limit, no proxy headers; idle
    connections closed after KEEP_ALIVE_S, the connection guards of photoloc.serve.connections (head deadline and
    size, body read timeout, connections per client) and its token-redacting log filter."""
    from photoloc.serve.connections import http_protocol, log_config

    return uvicorn.Config(app, log_level=log_level, timeout_graceful_shutdown=graceful_s, limit_concurrency=256,
                          ws_max_size=options.max_body_bytes, server_header=False, proxy_headers=False,
                          access_log=log_level == "debug", http=http_protocol(), log_config=log_config(),
                          timeout_keep_alive=KEEP_ALIVE_S, h11_max_incomplete_event_size=16 * 1024, **extra)


def bind(host: str, port: int) -> socket.socket:
    """A listening-ready socket on host:port (0: a free port); ConfigError when the address cannot be had."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # proto IPPROTO_TCP, not 0: asyncio sets TCP_NODELAY only on sockets that say so; without it, Nagle holds an
    # answer's body until the client's delayed ACK of its headers: +40 ms per request (measured)
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise ConfigError(f"--host {host} --port {port}: cannot listen there ({exc.strerror or exc})") from None
    sock.set_inheritable(True)
    return sock


def _check_loads(options: ServeOptions) -> None:
    """For --workers: open the map and read the checkpoint here, so a bad one stops start-up with one line
    (each worker loads its own copy afterwards)."""
    from photoloc.maploc.map import Map

    Map.open(options.map)
    if options.checkpoint is not None:
        from photoloc.checkpoint import Checkpoint

        Checkpoint.read(options.checkpoint)


def serve(map_path: str, checkpoint: str | None = None, host: str = "127.0.0.1", port: int = 8000, workers: int = 1,
          token: str | None = None, max_body_mb: float = 16.0, max_queue: int = 32, graceful_s: float = 30.0,
          log_level: str = "info", trust_intrinsics: bool = False) -> int:
    """Run the service until SIGTERM/SIGINT; returns 0 after a graceful stop. ConfigError / DataError for a bad
    map, checkpoint, address or setting (before anything is served)."""
    token = token or os.environ.get(ENV_TOKEN) or None
    loopback = is_loopback(host)
    if not loopback and not token:
        raise ConfigError(f"--host {host} exposes the service beyond this machine: give --token TOKEN (or set "
                          f"${ENV_TOKEN}); every request and WebSocket must then carry it")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"--workers: must be a positive integer, got {workers!r}")
    if not (max_body_mb > 0):
        raise ConfigError(f"--max-body-mb: must be positive, got {max_body_mb}")
    if not os.path.isdir(map_path):
        raise DataError("no such map folder (build one with `photoloc map build`)", map_path)
    options = ServeOptions(map=str(map_path), checkpoint=str(checkpoint) if checkpoint else None, token=token,
                           loopback=loopback, max_body_bytes=int(max_body_mb * 1024 * 1024), max_queue=max_queue,
                           trust_intrinsics=bool(trust_intrinsics))
    options.limits()  # checks the limits
    if workers == 1:
        config = uvicorn_config(create_app(options), options, log_level, graceful_s)  # loads map + checkpoint
    else:
        _check_loads(options)
        os.environ[ENV_OPTIONS] = options_to_env(options)
        config = uvicorn_config("photoloc.serve.app:app_from_env", options, log_level, graceful_s, factory=True,
                                workers=workers)
    sock = bind(host, port)
    shown = f"[{host}]" if ":" in host else host
    print(f"photoloc serve: {map_path} on http://{shown}:{sock.getsockname()[1]}/ (API docs /docs; "
          f"{workers} worker{'s' if workers > 1 else ''}{'; token required' if token else ''})", flush=True)
    if workers == 1:
        Server(config).run(sockets=[sock])
    else:
        from uvicorn.supervisors import Multiprocess

        with metrics_folder():  # set before the workers start: they inherit it
            Multiprocess(config, sockets=[sock]).run()  # each worker runs uvicorn's own Server on the socket
    print("photoloc serve: stopped", file=sys.stderr, flush=True)
    return 0


@contextlib.contextmanager
def metrics_folder() -> Iterator[str]:
    """A new temporary folder as $PROMETHEUS_MULTIPROC_DIR (the workers' metric files) while the block runs;
    removed after it, with the variable restored."""
    before = os.environ.get(MULTIPROC_ENV)
    folder = tempfile.mkdtemp(prefix="photoloc-metrics-")
    os.environ[MULTIPROC_ENV] = folder
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)
        if before is None:
            os.environ.pop(MULTIPROC_ENV, None)
        else:
            os.environ[MULTIPROC_ENV] = before


class Server(uvicorn.Server):
    """uvicorn's Server, except that a SIGTERM/SIGINT that stopped it gracefully is not raised again after the
    shutdown (uvicorn re-raises it so that the process dies by the signal): the command exits 0."""

    def handle_exit(self, sig: int, frame: Any) -> None:
        super().handle_exit(sig, frame)
        getattr(self, "_captured_signals", []).clear()
