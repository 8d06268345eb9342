"""`photoloc serve` under load, on loopback only: throughput and latency for 1, 4, 16 concurrent HTTP clients,
every answer checked against the library's answer for the same image, lost requests, the server's RSS
growth, a WebSocket /track stream at a fixed frame rate (delivered, dropped, latency), and the service's
overhead over the library call.

    python -m benchmarks.bench_serve --seconds 120    # the issue's run: 2 minutes per client count (~9 min)
    python -m benchmarks.bench_serve                  # 30 s per client count, 20 s stream (see --help)
    python -m benchmarks.bench_serve --quick          # a smoke run: results/serve_quick.*

The map is a synthetic room (photoloc synth, --size, 2 sequences of --frames frames, every second training
frame a keyframe, global descriptors at the image size) built in a temporary folder unless --map is given;
the queries are the test sequence's frames. The server is the real CLI (`photoloc serve --port 0`) in its
own process; the clients are threads of this one (httpx, websockets). Every loop is bounded in requests and
time and stops by itself. The 1-client level gives the service's overhead and where it goes (the spans the
server reports in service_ms). Then `photoloc serve --workers 2` on the same map: each worker's RSS and how
much of the map's memory-mapped pages are shared (/proc/PID/smaps), and /metrics summed over the workers.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.common import REPO, comma_ints, load_average, open_store, record, run, synth_room, write_results


def percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def build_map(tmp: Path, width: int, height: int, frames: int) -> tuple[Path, list[Path]]:
    from photoloc.maploc.map import MapConfig, build_map

    synth_room(tmp / "data", "room", width=width, height=height, sequences=2, frames=frames, test_sequences=(2,))
    store = open_store(tmp / "data", "room", "train", width, height, cache_dir=tmp / "cache")
    build_map(store, tmp / "room.map", MapConfig(every=2, descriptor_size=(width, height)), progress=False)
    return tmp / "room.map", sorted((tmp / "data" / "room" / "seq-02").glob("*.color.png"))


def start_server(map_path: Path, *extra: str) -> tuple[subprocess.Popen, str]:
    import httpx

    proc = subprocess.Popen([sys.executable, "-m", "photoloc.cli", "serve", "--map", str(map_path), "--port", "0",
                             "--log-level", "warning", *extra], stdout=subprocess.PIPE, text=True,
                            cwd=REPO)
    line = proc.stdout.readline()
    if "photoloc serve:" not in line:
        proc.kill()
        raise RuntimeError(f"the server did not start: {line!r}")
    url = line.split(" on ")[1].split("/ ")[0]
    deadline = time.time() + 300
    while time.time() < deadline:
        try:
            if httpx.get(url + "/health", timeout=5).status_code == 200:
                return proc, url
        except httpx.TransportError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the server did not answer /health")


def rss_mb(pid: int) -> float:
    import psutil

    return psutil.Process(pid).memory_info().rss / 2**20


def smaps(pid: int, under: Path) -> dict:
    """A process's memory (kB, /proc/PID/smaps_rollup) and that of its mappings of files under `under`."""
    fields = ("Rss", "Pss", "Shared_Clean", "Shared_Dirty", "Private_Clean", "Private_Dirty")
    whole = {k: 0 for k in fields}
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
        key, _, rest = line.partition(":")
        if key in whole:
            whole[key] = int(rest.split()[0])
    files = {k: 0 for k in fields}
    inside, prefix = False, str(under.resolve())
    for line in Path(f"/proc/{pid}/smaps").read_text().splitlines():
        head = line.split()
        if len(head) >= 5 and "-" in head[0] and ":" not in head[0]:  # a mapping's first line
            inside = len(head) >= 6 and head[5].startswith(prefix)
        elif inside and head and head[0].rstrip(":") in files:
            files[head[0].rstrip(":")] += int(head[1])
    return {"process_kB": whole, "map_files_kB": files}


def localize_200_of(pid: int) -> float:
    """One worker's own count of answered POST /localize: its counter file in the metrics folder that
    `photoloc serve --workers` gave it ($PROMETHEUS_MULTIPROC_DIR in /proc/PID/environ)."""
    from prometheus_client.multiprocess import MultiProcessCollector

    env = dict(kv.split("=", 1) for kv in Path(f"/proc/{pid}/environ").read_text().split("\0") if "=" in kv)
    files = [str(f) for f in Path(env["PROMETHEUS_MULTIPROC_DIR"]).glob(f"counter_{pid}.db")]
    return sum(s.value for m in MultiProcessCollector.merge(files) for s in m.samples
               if s.name == "photoloc_requests_total" and s.labels == {"endpoint": "/localize", "status": "200"})


def workers_check(map_path: Path, images: list[bytes], workers: int, requests: int) -> dict:
    """`photoloc serve --workers N`: `requests` queries, each on a new connection (any worker may take it), then
    each worker's memory and its share of the map's pages, and /metrics scraped several times (each scrape
    may reach another worker: aggregated counters read the same every time)."""
    import httpx
    import psutil

    proc, url = start_server(map_path, "--workers", str(workers))
    try:
        answered = 0
        for i in range(requests):
            with httpx.Client(timeout=120) as http:
                r = http.post(url + "/localize", content=images[i % len(images)],
                              headers={"Content-Type": "application/octet-stream"})
                answered += r.status_code == 200
        scrapes, health_pids = [], set()
        for _ in range(6):
            with httpx.Client(timeout=30) as http:
                health_pids.add(http.get(url + "/health").json()["pid"])
                lines = http.get(url + "/metrics").text.splitlines()
            scrapes.append(sum(float(ln.rsplit(" ", 1)[1]) for ln in lines
                               if ln.startswith('photoloc_requests_total{endpoint="/localize",status="200"}')))
        pids = [c.pid for c in psutil.Process(proc.pid).children()
                if any("spawn_main" in part for part in c.cmdline())]
        memory = {str(pid): smaps(pid, map_path) for pid in pids}
        per_worker = {str(pid): localize_200_of(pid) for pid in pids}
        map_size = sum(f.stat().st_size for f in map_path.rglob("*") if f.is_file())
    finally:
        proc.terminate()
        exit_code = proc.wait(120)
    return {"workers": workers, "requests": requests, "answered": answered, "worker_pids": pids,
            "health_pids_seen": sorted(health_pids), "localize_200_per_scrape": scrapes,
            "localize_200_per_worker": per_worker,
            "map_bytes": map_size, "memory": memory, "exit_code_after_sigterm": exit_code}


def workers_markdown(multi: dict) -> str:
    """The Markdown section of a workers_check."""
    w_rows = "\n".join(
        f"| {pid} | {v['process_kB']['Rss'] / 1024:.0f} | {v['process_kB']['Pss'] / 1024:.0f} | "
        f"{v['map_files_kB']['Rss'] / 1024:.1f} | "
        f"{(v['map_files_kB']['Shared_Clean'] + v['map_files_kB']['Shared_Dirty']) / 1024:.1f} | "
        f"{v['map_files_kB']['Private_Dirty'] / 1024:.1f} |"
        for pid, v in multi["memory"].items())
    return f"""
## `photoloc serve --workers {multi['workers']}`

{multi['requests']} queries, each on a new connection ({multi['answered']} answered), on {multi['map']}
({multi['map_bytes'] / 2**20:.1f} MB on disk). Per worker (/proc/PID/smaps, MB):

| worker pid | RSS | PSS | map's file pages resident | of them mapped by both workers | copied (private dirty) |
|---|---|---|---|---|---|
{w_rows}

The map's arrays are file-backed mappings (np.load mmap_mode="r"): their resident pages are the page cache,
one copy for all workers; a copy would show as private dirty pages. RSS counts each worker's torch, models
and buffers (PSS splits the pages they share).

- The {multi['answered']} answered queries per worker (each worker's own counter file):
  {multi['localize_200_per_worker']}. /metrics scraped 6 times on new connections (reaching workers
  {multi['health_pids_seen']} per /health): `photoloc_requests_total{{endpoint="/localize",status="200"}}` read
  {multi['localize_200_per_scrape']}: every scrape, from whichever worker, gives the sum over the workers.
- SIGTERM: exit code {multi['exit_code_after_sigterm']}.
"""


def same_answer(answer: dict, reference: dict) -> bool:
    return (answer.get("stage") == reference["stage"] and answer.get("inliers") == reference["inliers"]
            and np.allclose(answer["pose"], reference["pose"], atol=1e-9, rtol=0))


#: where a request's round trip goes (ms), from the spans the server puts in service_ms (photoloc.serve.service)
SPANS = {
    "round_trip": "the client's round trip (httpx, this process)",
    "library": "MapLocalizer.localize's own clock (timings_ms.total)",
    "overhead": "round trip minus library",
    "client_and_loopback": "the client (httpx: request out, answer parsed), loopback, HTTP parsing: round trip "
                           "minus the server's Server-Timing",
    "server": "the server's own time (Server-Timing: the app, from the request to its answer's headers)",
    "server_overhead": "server minus library: the service's overhead inside the server",
    "framework": "routing, query parameters, middleware, JSON answer: server minus body and service_ms.total",
    "body": "reading the upload in the endpoint",
    "queue": "waiting for the localizer's thread (the hand-off included)",
    "decode": "decode_color (PNG/JPEG -> RGB, the checks)",
    "call": "the localizer's thread around the library call (to_dict included): service_ms.localize - library",
    "back": "the hand-back from the localizer's thread to the event loop",
}


def spans_of(round_trip_ms: float, body: dict, server_timing: str) -> dict[str, float]:
    s, library = body["service_ms"], body["timings_ms"]["total"]
    server = float(server_timing.split("dur=")[1])
    return {"round_trip": round_trip_ms, "library": library, "overhead": round_trip_ms - library,
            "client_and_loopback": round_trip_ms - server, "server": server, "server_overhead": server - library,
            "framework": server - s["body"] - s["total"], "body": s["body"], "queue": s["queue"],
            "decode": s["decode"], "call": s["localize"] - library, "back": s["back"]}


def load_level(url: str, images: list[bytes], reference: list[dict], clients: int, seconds: float,
               max_requests: int) -> dict:
    """`clients` threads, each posting images in turn until the time or the request budget is spent."""
    import httpx

    lock = threading.Lock()
    issued = [0]
    latencies: list[float] = []
    service_ms: list[float] = []
    overhead_ms: list[float] = []  # round trip minus the library's own clock (timings_ms.total) of that request
    spans: dict[str, list[float]] = {k: [] for k in SPANS}
    wrong = lost = 0
    errors: dict[str, int] = {}
    stop_at = time.perf_counter() + seconds

    def client(k: int) -> None:
        nonlocal wrong, lost
        with httpx.Client(timeout=120) as http:
            while time.perf_counter() < stop_at:
                with lock:
                    if issued[0] >= max_requests:
                        return
                    i = issued[0] % len(images)
                    issued[0] += 1
                t0 = time.perf_counter()
                try:
                    r = http.post(url + "/localize", content=images[i], headers={"Content-Type": "image/png"})
                    ok = r.status_code == 200
                    body = r.json() if ok else None
                except (httpx.HTTPError, ValueError) as exc:
                    ok, body = False, None
                    r = type("R", (), {"status_code": type(exc).__name__})()
                dt = time.perf_counter() - t0
                with lock:
                    if not ok:
                        lost += 1
                        errors[str(r.status_code)] = errors.get(str(r.status_code), 0) + 1
                        continue
                    latencies.append(dt)
                    service_ms.append(body["service_ms"]["total"])
                    overhead_ms.append(1000 * dt - body["timings_ms"]["total"])
                    for key, value in spans_of(1000 * dt, body, r.headers["server-timing"]).items():
                        spans[key].append(value)
                    if not same_answer(body, reference[i]):
                        wrong += 1

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    return {"clients": clients, "seconds": round(wall, 1), "requests": issued[0], "answered": len(latencies),
            "lost": lost, "errors": errors, "wrong_answers": wrong, "throughput_per_s": round(len(latencies) / wall, 2),
            "p50_ms": round(1000 * percentile(latencies, 50), 1) if latencies else None,
            "p99_ms": round(1000 * percentile(latencies, 99), 1) if latencies else None,
            "server_p50_ms": round(percentile(service_ms, 50), 1) if service_ms else None,
            "overhead_p50_ms": round(percentile(overhead_ms, 50), 1) if overhead_ms else None,
            "overhead_p99_ms": round(percentile(overhead_ms, 99), 1) if overhead_ms else None,
            "overhead_breakdown_p50_ms": {k: round(percentile(v, 50), 2) for k, v in spans.items() if v}}


def stream(url: str, images: list[bytes], fps: float, seconds: float) -> dict:
    """One /track WebSocket: frames sent at `fps` for `seconds`; per-frame latency send -> pose message."""
    from websockets.sync.client import connect

    sent_at: dict[int, float] = {}
    latencies: list[float] = []
    last: dict = {}
    errors = [0]
    done = threading.Event()
    with connect(url.replace("http://", "ws://") + "/track", open_timeout=30, max_size=None) as ws:
        def receive() -> None:
            while not done.is_set() or len(latencies) + errors[0] < 1:
                try:
                    message = json.loads(ws.recv(timeout=1))
                except TimeoutError:
                    if done.is_set():
                        return
                    continue
                except Exception:
                    return
                if message["type"] == "pose":
                    latencies.append(time.perf_counter() - sent_at[message["frame"]])
                    last.update(message)
                else:
                    errors[0] += 1
        receiver = threading.Thread(target=receive)
        receiver.start()
        t0 = time.perf_counter()
        n = 0
        while time.perf_counter() - t0 < seconds:
            n += 1
            sent_at[n] = time.perf_counter()
            ws.send(images[(n - 1) % len(images)])
            time.sleep(max(0.0, t0 + n / fps - time.perf_counter()))
        sending = time.perf_counter() - t0
        time.sleep(3.0)  # the frame in work is answered
        done.set()
        receiver.join(30)
    return {"fps_sent": round(n / sending, 2), "frames_sent": n, "seconds": round(sending, 1),
            "poses_delivered": len(latencies), "poses_per_s": round(len(latencies) / sending, 2),
            "dropped_by_server": last.get("dropped"), "received_by_server": last.get("received"),
            "frame_errors": errors[0],
            "latency_p50_ms": round(1000 * percentile(latencies, 50), 1) if latencies else None,
            "latency_p99_ms": round(1000 * percentile(latencies, 99), 1) if latencies else None}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--map", help="an existing map (default: a synthetic room built in a temporary folder)")
    p.add_argument("--queries", nargs="*", help="query images (with --map)")
    p.add_argument("--size", type=int, nargs=2, default=[320, 240], metavar=("W", "H"))
    p.add_argument("--frames", type=int, default=30, help="frames per synthetic sequence (default 30)")
    p.add_argument("--clients", type=comma_ints, default=[1, 4, 16])
    p.add_argument("--seconds", type=float, default=30.0, help="per client count (the issue asks 120; default 30)")
    p.add_argument("--max-requests", type=int, default=5000, help="per client count")
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--stream-seconds", type=float, default=20.0)
    p.add_argument("--workers-check", type=int, default=2, metavar="N",
                   help="then `photoloc serve --workers N`: memory and /metrics (0: skip; default 2)")
    p.add_argument("--workers-map", help="the map of the --workers check (default: the load run's)")
    p.add_argument("--workers-queries", nargs="*", help="its query images (with --workers-map)")
    p.add_argument("--only-workers", action="store_true",
                   help="only the --workers check on --workers-map: results/serve_workers.*")
    p.add_argument("--quick", action="store_true", help="tiny: 160x120, 8 frames, 5 s levels, 5 s stream")
    p.add_argument("--out", default=None, help="folder of the result files (default benchmarks/results)")
    args = p.parse_args(argv)
    if args.quick:
        args.size, args.frames, args.seconds, args.stream_seconds, args.clients = [160, 120], 8, 5.0, 5.0, [1, 4]
    from photoloc.data.images import read_color
    from photoloc.maploc.localizer import LocalizerConfig, MapLocalizer

    info = record("benchmarks.bench_serve", argv)
    if args.only_workers:
        if not args.workers_map or not args.workers_queries:
            raise SystemExit("--only-workers needs --workers-map MAP --workers-queries IMAGE...")
        multi = workers_check(Path(args.workers_map), [Path(q).read_bytes() for q in args.workers_queries],
                              max(2, args.workers_check), 40)
        multi["map"] = args.workers_map
        write_results(args.out, "serve_workers", {**info, "workers_check": multi},
                      "# photoloc serve --workers\n" + workers_markdown(multi))
        return 0
    with tempfile.TemporaryDirectory(prefix="photoloc-bench-serve-") as tmp:
        if args.map:
            map_path, queries = Path(args.map), [Path(q) for q in args.queries or []]
            if not queries:
                raise SystemExit("--map needs --queries IMAGE...")
        else:
            t = time.perf_counter()
            map_path, queries = build_map(Path(tmp), args.size[0], args.size[1], args.frames)
            info["map_build_s"] = round(time.perf_counter() - t, 1)
        images = [q.read_bytes() for q in queries]
        # the library's answers and its own time per call, in this process, before the server starts
        # (in a thread other than the main one, as the server calls it: on this 2-core machine torch's OpenMP
        # ran MapLocalizer.localize 4-7x slower from the main thread)
        library = MapLocalizer(map_path, None, LocalizerConfig(prior_k=0))
        reference, library_ms = [], []

        def answers(localizer: MapLocalizer) -> None:
            localizer.localize(read_color(queries[0]))  # warm-up
            for q in queries:
                t = time.perf_counter()
                reference.append(localizer.localize(read_color(q)).to_dict())
                library_ms.append(1000 * (time.perf_counter() - t))
        worker = threading.Thread(target=answers, args=(library,))
        worker.start()
        worker.join()
        del library
        proc, url = start_server(map_path)
        try:
            import httpx

            for data in images[:3]:  # warm-up
                httpx.post(url + "/localize", content=data, headers={"Content-Type": "image/png"}, timeout=120)
            rss = [("start", rss_mb(proc.pid))]
            levels = []
            for c in args.clients:
                levels.append(load_level(url, images, reference, c, args.seconds, args.max_requests))
                levels[-1]["load_average"] = load_average()
                rss.append((f"after {c} clients", rss_mb(proc.pid)))
                print(json.dumps(levels[-1]), flush=True)
            ws = stream(url, images, args.fps, args.stream_seconds)
            rss.append(("after the stream", rss_mb(proc.pid)))
            print(json.dumps(ws), flush=True)
            metrics = httpx.get(url + "/metrics", timeout=30).text
        finally:
            proc.terminate()
            exit_code = proc.wait(120)
        multi = None
        if args.workers_check > 1:
            w_map, w_images = map_path, images
            if args.workers_map:
                w_map, w_images = Path(args.workers_map), [Path(q).read_bytes() for q in args.workers_queries or []]
                if not w_images:
                    raise SystemExit("--workers-map needs --workers-queries IMAGE...")
            multi = workers_check(w_map, w_images, args.workers_check, 20 if args.quick else 40)
            multi["map"] = str(w_map) if args.workers_map else "the load run's map"
    one = next((lv for lv in levels if lv["clients"] == 1), None)
    total = sum(lv["answered"] for lv in levels)
    mb = dict(rss)

    def growth(since: str) -> float:
        return round(100 * (rss[-1][1] - mb[since]) / mb[since], 2)
    after_first = next((k for k, _ in rss if k.startswith("after")), None)
    result = {**info, "map": str(map_path) if args.map else f"synthetic room {args.size[0]}x{args.size[1]}, "
              f"{args.frames} frames per sequence, every 2nd training frame a keyframe, global descriptors at "
              f"{args.size[0]}x{args.size[1]}",
              "queries": len(queries), "library_ms_median_bench_process": round(statistics.median(library_ms), 1),
              "levels": levels, "stream": ws, "rss_mb": [(k, round(v, 1)) for k, v in rss],
              "rss_growth_percent": growth("start"),
              "rss_growth_percent_after_first_level": growth(after_first) if after_first else None,
              "localizations_during_rss": total + ws["poses_delivered"],
              "requests_answered": total, "server_exit_code_after_sigterm": exit_code,
              "dropped_metric": [ln for ln in metrics.splitlines() if ln.startswith("photoloc_track_frames_dropped")],
              "overhead_spans": SPANS, "workers_check": multi}
    if one and one["p50_ms"] is not None:
        result["overhead_ms_median"] = one["overhead_p50_ms"]
        result["server_overhead_ms_median"] = one["overhead_breakdown_p50_ms"].get("server_overhead")
    stem = "serve_quick" if args.quick else "serve"
    rows = "\n".join(f"| {lv['clients']} | {lv['seconds']} | {lv['answered']} | {lv['throughput_per_s']} | "
                     f"{lv['p50_ms']} | {lv['p99_ms']} | {lv['overhead_p50_ms']} | {lv['wrong_answers']} | "
                     f"{lv['lost']} | {lv['load_average'][0]} |" for lv in levels)
    spans = one["overhead_breakdown_p50_ms"] if one else {}
    span_rows = "\n".join(f"| {k} | {spans.get(k)} | {what} |" for k, what in SPANS.items())
    short = "" if args.seconds >= 120 else " (the issue asks >= 2 minutes; shortened)"
    md = f"""# photoloc serve under load (loopback)

Map: {result['map']}; {len(queries)} query images (the test sequence), cycled. Server:
`photoloc serve --port 0` in its own process; clients: threads of the benchmark process (httpx). Each client
count ran {args.seconds:g} s{short} or {args.max_requests} requests.

| clients | s | answered | answers/s | p50 ms | p99 ms | overhead+queue p50 | not the library's | lost | load after |
|---|---|---|---|---|---|---|---|---|---|
{rows}

Every answer compared with MapLocalizer.localize on the same image in this process (stage, inliers, pose to
1e-9). With more clients than the one localizer, the overhead column holds the wait in the queue too.

## Service overhead (1 client): where a request's time goes, medians in ms

Overhead = the client's round trip minus the library's own clock of that request inside the server: median
**{result.get('overhead_ms_median')} ms**, p99 {one['overhead_p99_ms'] if one else None} ms; inside the server (its
Server-Timing minus the library) **{result.get('server_overhead_ms_median')} ms**. The parts are medians of
per-request spans (so they need not add up exactly):

| span | p50 ms | what |
|---|---|---|
{span_rows}

## Memory, stream, life cycle

- Server RSS (MB): {', '.join(f'{k} {v:.1f}' for k, v in result['rss_mb'])}: growth **{result['rss_growth_percent']} %**
  from start (after 3 warm-up queries) over {result['localizations_during_rss']} localizations ({total} HTTP
  requests + {ws['poses_delivered']} stream frames); {result['rss_growth_percent_after_first_level']} % after the
  first level.
- WebSocket /track at {args.fps:g} frames/s for {ws['seconds']} s (the sender reached {ws['fps_sent']}/s):
  {ws['frames_sent']} frames sent, {ws['poses_delivered']} poses delivered ({ws['poses_per_s']}/s),
  {ws['dropped_by_server']} dropped by the server while one was in work (backpressure), latency p50
  {ws['latency_p50_ms']} ms / p99 {ws['latency_p99_ms']} ms (send of a frame -> its pose).
- SIGTERM after the run: exit code {exit_code}.
"""
    if multi:
        md += workers_markdown(multi)
    write_results(args.out, stem, result, md)
    return 0


if __name__ == "__main__":
    run(main)
