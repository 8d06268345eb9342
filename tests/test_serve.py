"""photoloc serve: the real server (uvicorn on a free loopback port) on a tiny synthetic map, talked to over HTTP
and WebSocket, bad requests (4xx with a reason, never 500), the token, the origin and host checks, the live page
in headless Chromium, and the life cycle (SIGTERM finishes in-flight requests, exit 0)."""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

from photoloc.data.images import read_color
from photoloc.errors import ConfigError, DataError
from photoloc.maploc.localizer import LocalizerConfig, MapLocalizer
from photoloc.serve import LocalizationService, ServeOptions, create_app
from photoloc.serve.server import bind, serve
from photoloc.testing import ThreadServer, room_map

REPO = Path(__file__).resolve().parents[1]
W, H = 160, 120
CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"


@pytest.fixture(scope="module")
def scene_map(tmp_path_factory) -> tuple[Path, Path]:
    """(scene root, map folder): 2 sequences of 8 frames at 160x120; every second training frame a keyframe."""
    tmp = tmp_path_factory.mktemp("serve")
    root, _, _ = room_map(tmp, W, H, 8)
    return root / "room", tmp / "room.map"


@pytest.fixture(scope="module")
def service(scene_map) -> LocalizationService:
    return LocalizationService(scene_map[1])


@pytest.fixture(scope="module")
def server(scene_map, service):
    options = ServeOptions(map=str(scene_map[1]))
    running = ThreadServer(create_app(options, service), options)
    yield running
    running.stop()


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=60) as c:
        yield c


def frame_path(scene_map, seq: int, index: int) -> Path:
    return scene_map[0] / f"seq-{seq:02d}" / f"frame-{index:06d}.color.png"


def encoded(path: Path, fmt: str = "JPEG") -> bytes:
    buffer = io.BytesIO()
    Image.open(path).convert("RGB").save(buffer, fmt, quality=95)
    return buffer.getvalue()


def png_claiming(width: int, height: int) -> bytes:
    """A PNG header claiming width x height pixels (8-bit RGB) with a tiny IDAT: a decompression bomb's shape."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b""))


def test_served_connections_send_without_nagle_delay():
    """bind() makes an IPPROTO_TCP socket, so asyncio sets TCP_NODELAY on each connection: without it an answer's
    body waited for the client's delayed ACK of its headers (+40 ms per request, measured)."""
    import asyncio

    async def accepted_nodelay() -> int:
        sock = bind("127.0.0.1", 0)
        seen: asyncio.Future = asyncio.get_running_loop().create_future()

        class Probe(asyncio.Protocol):
            def connection_made(self, transport):
                s = transport.get_extra_info("socket")
                seen.set_result(s.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))
                transport.close()
        server = await asyncio.get_running_loop().create_server(Probe, sock=sock)
        _, writer = await asyncio.open_connection("127.0.0.1", sock.getsockname()[1])
        try:
            return await asyncio.wait_for(seen, 10)
        finally:
            writer.close()
            server.close()
    assert asyncio.run(accepted_nodelay()) != 0


# --- the API ---------------------------------------------------------------------------------------------
def test_localize_answers_as_the_library_does(scene_map, client):
    """An unseen training frame (odd index, not a keyframe): PnP, near the ground truth, and the same answer as
    MapLocalizer.localize on the same image, through raw PNG, raw JPEG and multipart bodies."""
    path = frame_path(scene_map, 1, 3)
    library = MapLocalizer(scene_map[1], None, LocalizerConfig(prior_k=0)).localize(read_color(path)).to_dict()
    response = client.post("/localize", content=path.read_bytes(), headers={"Content-Type": "image/png"},
                           params={"timestamp": 12.5})
    assert response.status_code == 200, response.text
    answer = response.json()
    assert answer["stage"] == library["stage"] == "pnp" and answer["inliers"] == library["inliers"] >= 20
    np.testing.assert_allclose(answer["pose"], library["pose"], atol=1e-12)
    assert answer["quaternion"] == library["quaternion"] and answer["timestamp"] == 12.5
    truth = np.loadtxt(scene_map[0] / "seq-01" / "frame-000003.pose.txt")
    assert np.linalg.norm(np.array(answer["position"]) - truth[:3, 3]) < 0.02
    assert 0.5 < answer["confidence"] <= 1 and answer["width"] == W
    assert set(answer["timings_ms"]) >= {"retrieval", "features", "pnp", "total"}
    spans = answer["service_ms"]
    assert set(spans) == {"body", "queue", "decode", "localize", "back", "total"}
    assert spans["localize"] >= answer["timings_ms"]["total"] - 0.01  # the library call is inside "localize"
    assert abs(sum(spans[k] for k in ("queue", "decode", "localize", "back")) - spans["total"]) < 0.05
    server_ms = float(response.headers["server-timing"].removeprefix("app;dur="))
    assert spans["body"] + spans["total"] <= server_ms  # the app's own clock holds every span
    multipart = client.post("/localize", files={"image": ("f.jpg", encoded(path), "image/jpeg")})
    assert multipart.status_code == 200 and multipart.json()["stage"] == "pnp"
    assert multipart.json()["id"] > answer["id"]
    # intrinsics of the query camera: the map's own, given explicitly, give the same pose as none
    camera = json.loads((scene_map[0] / "camera.json").read_text())["color"]
    with_k = client.post("/localize", content=path.read_bytes(), headers={"Content-Type": "image/png"},
                         params={k: camera[k] for k in ("fx", "fy", "cx", "cy")})
    assert with_k.status_code == 200, with_k.text
    np.testing.assert_allclose(with_k.json()["pose"], answer["pose"], atol=1e-6)


@pytest.mark.parametrize("case", ["truncated_jpeg", "png16", "one_pixel", "huge_dimensions", "not_an_image",
                                  "empty", "partial_intrinsics", "wrong_content_type", "multipart_without_image"])
def test_bad_requests_get_4xx_with_a_reason(scene_map, client, case):
    good = frame_path(scene_map, 1, 3)
    png = {"Content-Type": "image/png"}
    if case == "truncated_jpeg":
        data = encoded(good)
        r = client.post("/localize", content=data[:len(data) // 2], headers={"Content-Type": "image/jpeg"})
        status, reason = 400, "truncated"
    elif case == "png16":
        buffer = io.BytesIO()
        Image.fromarray(np.full((H, W), 1000, np.uint16)).save(buffer, "PNG")
        r, status, reason = client.post("/localize", content=buffer.getvalue(), headers=png), 400, "16-bit"
    elif case == "one_pixel":
        buffer = io.BytesIO()
        Image.new("RGB", (1, 1)).save(buffer, "PNG")
        r, status, reason = client.post("/localize", content=buffer.getvalue(), headers=png), 400, "1x1 pixels"
    elif case == "huge_dimensions":
        r = client.post("/localize", content=png_claiming(20000, 20000), headers=png)
        status, reason = 400, "decompression bomb"
    elif case == "not_an_image":
        r = client.post("/localize", content=b"%PDF-1.4 not a picture", headers=png)
        status, reason = 400, "unrecognised format"
    elif case == "empty":
        r, status, reason = client.post("/localize", content=b"", headers=png), 400, "0 bytes"
    elif case == "partial_intrinsics":
        r = client.post("/localize", content=good.read_bytes(), headers=png, params={"fx": 100})
        status, reason = 400, "all of fx, fy, cx, cy"
    elif case == "wrong_content_type":
        r = client.post("/localize", content=good.read_bytes(), headers={"Content-Type": "application/json"})
        status, reason = 415, "not an image"
    else:
        r = client.post("/localize", files={"file": ("f.png", good.read_bytes(), "image/png")})
        status, reason = 400, "no file field 'image'"
    assert r.status_code == status, r.text
    assert reason in r.json()["detail"]


def test_too_large_bodies_get_413(client, service):
    limit = service.limits.max_body_bytes
    r = client.post("/localize", content=b"\0" * (limit + 1), headers={"Content-Type": "image/png"})
    assert r.status_code == 413 and "larger than the limit" in r.json()["detail"]

    def chunks():  # no Content-Length: counted while it arrives
        for _ in range(limit // (1 << 20) + 2):
            yield b"\0" * (1 << 20)
    r = client.post("/localize", content=chunks(), headers={"Content-Type": "image/png"})
    assert r.status_code == 413


def test_a_100_mb_body_is_refused_before_it_is_read(server):
    """Content-Length 100 MB: the 413 comes back at once, without the server reading the body."""
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
        s.sendall(b"POST /localize HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: image/png\r\n"
                  b"Content-Length: 104857600\r\n\r\n" + b"\0" * 65536)
        reply = b""
        while b"limit" not in reply:
            part = s.recv(4096)
            if not part:
                break
            reply += part
        reply = reply.decode("latin-1")
    assert reply.startswith("HTTP/1.1 413") and "larger than the limit" in reply


def test_health_map_metrics_docs(client, service):
    health = client.get("/health").json()
    assert health["status"] == "ok" and health["keyframes"] == len(service.localizer.map)
    the_map = client.get("/map").json()
    assert the_map["keyframes"] == len(the_map["positions"]) == len(the_map["quaternions"]) == 4
    assert 0 < len(the_map["points"]) == len(the_map["colors"]) <= the_map["points_total"]
    m = service.localizer.map  # the first point is keyframe 0's first keypoint, coloured from its decoded image
    u, v = np.clip(np.round((m.arrays["kp_uv"][0] + 0.5) * np.array(m.image_size) / m.source_size - 0.5), 0,
                   np.array(m.image_size) - 1).astype(int)
    assert the_map["colors"][0] == m.image(0)[v, u].tolist()
    lo, hi = np.array(the_map["bounds"]["min"]), np.array(the_map["bounds"]["max"])
    assert np.all(np.array(the_map["points"]) >= lo - 1e-6) and np.all(np.array(the_map["points"]) <= hi + 1e-6)
    assert the_map["camera"]["width"] == W and len(the_map["camera"]["K"]) == 3
    text = client.get("/metrics").text
    assert 'photoloc_requests_total{endpoint="/health",status="200"}' in text
    # exposed before any request of theirs (their samples appear once one is served: not this test's order)
    assert "# TYPE photoloc_localize_seconds histogram" in text and "# TYPE photoloc_track_frames_dropped" in text
    assert "/localize" in client.get("/openapi.json").json()["paths"]
    assert client.get("/docs").status_code == 200
    page = client.get("/")
    assert page.status_code == 200 and "importmap" in page.text
    assert client.get("/static/vendor/three/three.module.js").status_code == 200
    assert "access-control-allow-origin" not in {k.lower() for k in page.headers}


def test_cross_origin_and_foreign_host_are_refused(client, scene_map):
    r = client.post("/localize", content=b"x", headers={"Content-Type": "image/png", "Origin": "http://evil.example"})
    assert r.status_code == 403 and "CORS" in r.json()["detail"]
    r = client.get("/health", headers={"Host": "rebound.example:8000"})  # DNS rebinding onto loopback
    assert r.status_code == 403 and "loopback" in r.json()["detail"]


def test_track_stream_drops_frames_while_busy(server, scene_map):
    """Frames sent back to back: the first is answered, those that arrive while it is in work are dropped and
    counted; a frame sent after the answer is answered; a bad frame gets an error message, not a closed socket."""
    from websockets.sync.client import connect

    frames = [frame_path(scene_map, 1, i).read_bytes() for i in (1, 3, 5, 7)]
    with connect(f"ws://127.0.0.1:{server.port}/track", open_timeout=10) as ws:
        ws.send(json.dumps({"timestamp": 1.0}))
        for data in frames:
            ws.send(data)
        first = json.loads(ws.recv(timeout=60))
        assert first["type"] == "pose" and first["frame"] == 1 and first["timestamp"] == 1.0
        assert first["state"] == "relocalized" and first["confidence"] > 0  # the tracker's first frame
        ws.send(json.dumps({"timestamp": 2.0}))
        ws.send(frames[1])
        second = json.loads(ws.recv(timeout=60))
        assert second["type"] == "pose" and second["frame"] == 5 and second["state"] in ("tracking", "relocalized")
        assert second["received"] == 5 and second["dropped"] == 3  # frames 2-4 arrived while frame 1 was in work
        truth = np.loadtxt(scene_map[0] / "seq-01" / "frame-000003.pose.txt")
        assert np.linalg.norm(np.array(second["position"]) - truth[:3, 3]) < 0.02
        ws.send(b"not an image")
        error = json.loads(ws.recv(timeout=60))
        assert error["type"] == "error" and error["frame"] == 6 and "not a readable" in error["detail"]
        ws.send("{bad json")
        assert json.loads(ws.recv(timeout=10))["type"] == "error"
    with connect(f"ws://127.0.0.1:{server.port}/track?mode=localize", open_timeout=10) as ws:
        ws.send(frames[1])
        assert json.loads(ws.recv(timeout=60))["stage"] == "pnp"  # each frame on its own: the map localizer
    metrics = httpx.get(f"{server.url}/metrics").text
    dropped = [line for line in metrics.splitlines() if line.startswith("photoloc_track_frames_dropped_total")]
    assert dropped and float(dropped[0].split()[-1]) >= 3
    assert 'photoloc_track_states_total{state="relocalized"}' in metrics


def test_a_client_that_vanishes_mid_stream_leaves_the_server_healthy(server, scene_map):
    from websockets.sync.client import connect

    data = frame_path(scene_map, 1, 3).read_bytes()
    try:
        with connect(f"ws://127.0.0.1:{server.port}/track", open_timeout=10) as ws:
            ws.send(data)
            ws.socket.shutdown(socket.SHUT_RDWR)  # gone without a closing handshake, a frame in work
    except Exception:  # the client side's own close then fails: that is the point
        pass
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:  # an HTTP body cut short
        s.sendall(b"POST /localize HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: image/png\r\n"
                  b"Content-Length: 50000\r\n\r\n" + data[:1000])
    deadline = time.time() + 60
    while True:
        health = httpx.get(f"{server.url}/health", timeout=30).json()
        sessions = [line for line in httpx.get(f"{server.url}/metrics").text.splitlines()
                    if line.startswith("photoloc_track_sessions")]
        if health["waiting"] == 0 and float(sessions[0].split()[-1]) == 0:
            break
        assert time.time() < deadline, (health, sessions)
        time.sleep(0.2)
    r = httpx.post(f"{server.url}/localize", content=data, headers={"Content-Type": "image/png"}, timeout=60)
    assert r.status_code == 200


def test_the_token_is_checked_on_every_request_and_websocket(scene_map, service):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    options = ServeOptions(map=str(scene_map[1]), token="s3cret")
    guarded = ThreadServer(create_app(options, service), options)
    try:
        for path in ("/health", "/map", "/metrics", "/", "/docs"):
            r = httpx.get(guarded.url + path)
            assert r.status_code == 401 and "token" in r.json()["detail"], path
        assert httpx.get(guarded.url + "/health", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert httpx.get(guarded.url + "/health", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        r = httpx.post(guarded.url + "/localize", content=b"x", headers={"Content-Type": "image/png"})
        assert r.status_code == 401
        page = httpx.get(guarded.url + "/?token=s3cret")  # the page's link sets the cookie its scripts then carry
        assert page.status_code == 200 and "HttpOnly" in page.headers["set-cookie"]
        assert httpx.get(guarded.url + "/static/app.js", cookies={"photoloc_token": "s3cret"}).status_code == 200
        with pytest.raises(InvalidStatus):
            connect(f"ws://127.0.0.1:{guarded.port}/track", open_timeout=10)
        with connect(f"ws://127.0.0.1:{guarded.port}/track?token=s3cret", open_timeout=10) as ws:
            ws.send(b"x")
            assert json.loads(ws.recv(timeout=30))["type"] == "error"
    finally:
        guarded.stop()


def test_start_up_refuses_bad_settings_and_bad_maps(tmp_path, scene_map):
    with pytest.raises(ConfigError, match="--token"):
        serve(str(scene_map[1]), host="0.0.0.0")
    with pytest.raises(DataError, match="no such map folder"):
        serve(str(tmp_path / "missing.map"))
    broken = tmp_path / "broken.map"
    shutil.copytree(scene_map[1], broken)
    (broken / "poses.npy").write_bytes(b"garbage")
    with pytest.raises(DataError, match="poses.npy"):
        serve(str(broken))
    bad_checkpoint = tmp_path / "bad.pt"
    bad_checkpoint.write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="bad.pt"):
        serve(str(scene_map[1]), checkpoint=str(bad_checkpoint))
    from photoloc.cli import main

    assert main(["serve", "--map", str(broken)]) == 2


_WORKERS_METRICS = """
import os, sys
from photoloc.serve.service import Metrics
first = Metrics()
first.requests.labels("/localize", "200").inc(2)
first.latency.labels("http").observe(0.2)
child = os.fork()
if child == 0:  # a second worker: its own counters and a query in flight
    other = Metrics()
    other.requests.labels("/localize", "200").inc(3)
    other.latency.labels("http").observe(0.3)
    other.in_flight.inc()
    os._exit(0)
os.waitpid(child, 0)
sys.stdout.write(first.exposition().decode() + "=====")
from prometheus_client import multiprocess
multiprocess.mark_process_dead(child)  # what the worker's shutdown (Metrics.close) does
sys.stdout.write(first.exposition().decode())
"""


def test_metrics_of_all_workers_are_summed():
    """--workers N: each worker's counters go to files in the folder serve() makes ($PROMETHEUS_MULTIPROC_DIR),
    and /metrics from any worker sums them (a scrape reaches one worker at random); the folder goes at the end."""
    from photoloc.serve.server import metrics_folder
    from photoloc.serve.service import MULTIPROC_ENV

    with metrics_folder() as folder:
        assert os.environ[MULTIPROC_ENV] == folder and os.path.isdir(folder)
        out = subprocess.run([sys.executable, "-c", _WORKERS_METRICS], capture_output=True, text=True, timeout=120,
                             cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
        assert out.returncode == 0, out.stderr
        assert any(name.endswith(".db") for name in os.listdir(folder))
    assert not os.path.exists(folder) and MULTIPROC_ENV not in os.environ
    both, after = out.stdout.split("=====")
    assert 'photoloc_requests_total{endpoint="/localize",status="200"} 5.0' in both
    assert 'photoloc_localize_seconds_count{source="http"} 2.0' in both
    assert "photoloc_in_flight 1.0" in both and "photoloc_in_flight 0.0" in after


# --- the page in headless Chromium -------------------------------------------------------------------------
def chromium_driver():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--window-size=1280,720",
                 f"--user-data-dir={tempfile.mkdtemp(prefix='photoloc-chromium-')}"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)


def wait_for(driver, script: str, timeout: float = 60):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = driver.execute_script(script)
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for: {script}")


def canvas_pixels(driver) -> np.ndarray:
    from selenium.webdriver.common.by import By

    png = driver.find_element(By.CSS_SELECTOR, "#view3d canvas").screenshot_as_png
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


@pytest.mark.slow
@pytest.mark.skipif(not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)),
                    reason="Debian's chromium and chromium-driver are not installed (make browser installs them)")
def test_the_live_page_renders_and_localizes_a_dropped_image(server, scene_map):
    from selenium.webdriver.common.by import By

    driver = chromium_driver()
    try:
        driver.get(server.url + "/")
        wait_for(driver, "return window.photoloc && window.photoloc.ready")
        time.sleep(0.5)
        before = canvas_pixels(driver)
        background = np.array([0x0c, 0x0f, 0x12])
        drawn = np.abs(before - background).sum(-1) > 30
        assert drawn.mean() > 0.001, "the 3D view shows nothing but background"
        trajectory = (np.abs(before - np.array([0x4a, 0xa3, 0xff])).sum(-1) < 60).sum()
        assert trajectory > 20, "the keyframe trajectory is not drawn"
        # a dropped image: a real drop event carrying a File, as the browser gives one
        data = frame_path(scene_map, 1, 5).read_bytes()
        driver.execute_script("""
            const bytes = Uint8Array.from(atob(arguments[0]), (c) => c.charCodeAt(0));
            const dt = new DataTransfer();
            dt.items.add(new File([bytes], 'frame-000005.png', {type: 'image/png'}));
            document.body.dispatchEvent(new DragEvent('drop', {dataTransfer: dt, bubbles: true, cancelable: true}));
        """, __import__("base64").b64encode(data).decode())
        wait_for(driver, "return window.photoloc.frustums >= 1")
        assert driver.find_element(By.ID, "p-stage").text == "pnp"
        assert float(driver.find_element(By.ID, "p-confidence").text) > 0.5
        assert "server" in driver.find_element(By.ID, "p-latency").text
        # the file chooser, two images: two more frustums
        chooser = driver.find_element(By.ID, "files")
        chooser.send_keys("\n".join(str(frame_path(scene_map, 1, i)) for i in (1, 7)))
        wait_for(driver, "return window.photoloc.poses >= 3")
        assert driver.find_element(By.ID, "p-count").text == "3"
        time.sleep(0.5)
        after = canvas_pixels(driver)
        frustum = (np.abs(after - np.array([0x2e, 0xcc, 0x40])).sum(-1) < 90).sum()
        assert frustum > 10, "no green (confident PnP) frustum in the 3D view"
        if os.environ.get("PHOTOLOC_SCREENSHOT"):
            driver.save_screenshot(os.environ["PHOTOLOC_SCREENSHOT"])
        assert driver.execute_script("return window.photoloc.errors") == []
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == [], errors
    finally:
        driver.quit()


# --- life cycle ------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_sigterm_finishes_the_request_in_flight_and_exits_0(scene_map):
    """The CLI in its own process: SIGTERM while a request is in work -> that request is answered, the process
    exits 0, new connections are refused."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "photoloc.cli", "serve", "--map", str(scene_map[1]), "--port",
                             "0", "--log-level", "warning"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    try:
        line = proc.stdout.readline()
        assert "photoloc serve:" in line, (line, proc.stderr.read() if proc.poll() is not None else "")
        url = line.split(" on ")[1].split("/ ")[0]
        deadline = time.time() + 120
        while True:
            try:
                if httpx.get(url + "/health", timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.time() < deadline
            time.sleep(0.2)
        answers = []
        data = frame_path(scene_map, 1, 3).read_bytes()
        worker = threading.Thread(target=lambda: answers.append(httpx.post(
            url + "/localize", content=data, headers={"Content-Type": "image/png"}, timeout=60)))
        worker.start()
        deadline = time.time() + 30
        while '"waiting":1' not in httpx.get(url + "/health").text.replace(" ", ""):
            assert time.time() < deadline and worker.is_alive()
            time.sleep(0.01)
        proc.send_signal(signal.SIGTERM)
        worker.join(60)
        assert answers and answers[0].status_code == 200 and answers[0].json()["stage"] == "pnp"
        assert proc.wait(60) == 0
        assert "stopped" in proc.stderr.read()
        with pytest.raises(httpx.TransportError):
            httpx.get(url + "/health", timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
