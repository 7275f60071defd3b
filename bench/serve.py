"""Bounded loopback load test of ogm-serve: STREAMS streams x SCANS real KITTI scans each.

Starts ``ogm-serve`` on 127.0.0.1 (a free port), then

1. one stream, scans pushed one after another, each alternately through the in-process runtime
   and over HTTP: the per-scan HTTP overhead (parse, queue, encode, transfer);
2. STREAMS streams pushing concurrently (each waits for its answer before the next scan, as a
   car's client would): requests per second, latency p50/p95/p99, error counts by status.

``--soak-minutes M`` runs a soak instead: STREAMS streams, each sending the drive's scans over and
over at ``--rate`` scans per second (paced, and never more than one request in flight per
stream), a stream deleted and opened anew at the end of each lap (the drive's poses jump back).
The server's RSS is sampled every 10 s (``--rss-csv`` keeps the samples). It prints requests,
errors, latency p50/p95/p99 and RSS at start, after warm-up, at the middle and at the end.

``--via nginx`` runs step 2 through the production front instead (deploy/serve_behind_nginx.sh),
twice in one run, after the same without the front as the baseline: behind it one replica, then
two, each stream opened with ``PUT
/v1/streams/{id}`` and routed by its id; it prints req/s, p50/p95, errors and how the streams
fell on the replicas. On a 2-core machine two replicas share the same two cores: this checks the
routing under load and measures what the front costs, not scaling.

``--model tiny`` or ``--model realtime`` builds a random-weight export first (needs torch): a
tiny Diff.2 Ext2 (64 x 64 cells of 0.8 m, the tests' widths) or the real-time profile (the paper's Diff.2 Ext2
widths on 128 x 128 cells of 0.4 m).

Prints its figures; it is a benchmark, not a test. Loopback only.

    ogm-bench serve --model-dir DIR [--streams 8 --scans 50 --mode exact]
    ogm-bench serve --via nginx --model tiny --streams 8 --scans 30
    ogm-bench serve --soak-minutes 30 --streams 2 --rate 0.4 --rss-csv rss.csv
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
from tqdm import tqdm

from ogm_datasets.kitti import KittiDrive
from ogm_infer import MODES, StreamingPredictor
from ogm_infer.cpu_features import CpuFeatures
from ogm_service import codec

from .runtime import SIZES, random_export

REPO = Path(__file__).resolve().parents[1]
MAX_STREAMS, MAX_SCANS = 32, 200
MAX_SOAK_MINUTES = 180
RSS_PERIOD_S = 10.0
# The tests' tiny widths (tests/tiny_export.py): a model whose steps cost next to nothing.
TINY = {"encoder_channels": (4, 8), "core_channels": 8, "classifier_channels": 4}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


def start_server(args, port: int, log: Path, new_session: bool = False) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "ogm_service.cli", "--port", str(port), "--mode", args.mode,
           "--workers", str(args.workers), "--threads", str(args.threads), "--log-level", "warning",
           "--max-streams", str(2 * args.streams + 1), "--max-streams-per-principal",
           str(2 * args.streams + 1), "--max-pending-per-stream", "4", *args.server_arg]
    if args.model_dir:
        cmd += ["--model-dir", f"load={args.model_dir}"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("OGM_")}
    proc = subprocess.Popen(cmd, stdout=log.open("wb"), stderr=subprocess.STDOUT, env=env, cwd=REPO,
                            start_new_session=new_session)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            sys.exit(f"ogm-serve exited:\n{log.read_text()}")
        try:
            if httpx.get(url + "/v2/health/ready", timeout=1).status_code == 200:
                return proc
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    proc.kill()
    sys.exit(f"ogm-serve not ready after 120 s:\n{log.read_text()}")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="ogm-bench serve", description=__doc__.splitlines()[0])
    ap.add_argument("--model-dir", help="export directory (default: the shipped model)")
    ap.add_argument("--model", choices=("tiny", "realtime"),
                    help="build a random-weight export of this size instead (needs torch)")
    ap.add_argument("--via", choices=("direct", "nginx"), default="direct",
                    help="nginx: the concurrent streams through the front, 1 then 2 replicas")
    ap.add_argument("--kitti-root", default=os.environ.get(
        "OGM_KITTI_ROOT", str(REPO.parent / "shared" / "data" / "kitti_raw")))
    ap.add_argument("--streams", type=int, default=8)
    ap.add_argument("--scans", type=int, default=50)
    ap.add_argument("--mode", choices=MODES, default="exact")
    ap.add_argument("--accept", choices=codec.RESPONSE_TYPES, default=codec.JSON)
    ap.add_argument("--workers", type=int, default=2, help="server inference threads")
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime threads per stream")
    ap.add_argument("--server-arg", action="append", default=[],
                    help="extra ogm-serve argument (repeat; e.g. --server-arg=--max-wait-s=2, "
                         "--server-arg=--malloc-arenas=0, --server-arg=--no-keep-freed-memory)")
    ap.add_argument("--soak-minutes", type=float, help="run a soak of this many minutes instead")
    ap.add_argument("--rate", type=float, default=0.5, help="soak: scans per second per stream")
    ap.add_argument("--rss-csv", type=Path, help="soak: write the RSS samples here, as taken")
    ap.add_argument("--warmup-minutes", type=float, default=5.0,
                    help="soak: growth is measured from the first sample after this")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not (1 <= args.streams <= MAX_STREAMS and 1 <= args.scans <= MAX_SCANS):
        sys.exit(f"bounded: at most {MAX_STREAMS} streams x {MAX_SCANS} scans")
    if args.soak_minutes is not None and not (0 < args.soak_minutes <= MAX_SOAK_MINUTES
                                              and 0 < args.rate <= 10):
        sys.exit(f"bounded: a soak of at most {MAX_SOAK_MINUTES} minutes, 0 < rate <= 10 Hz")

    print(f"{CpuFeatures.detect().describe()}; {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.2f}")
    drive = KittiDrive.open(args.kitti_root, "2011_09_26", "0013")
    with tempfile.TemporaryDirectory() as models:
        if args.model:
            args.model_dir = str(build_model(args.model, Path(models)))
        return run_all(args, drive)


def build_model(kind: str, where: Path) -> Path:
    if kind == "tiny":
        return random_export(where, "tiny", 64, TINY)
    return random_export(where, "realtime", SIZES["reduced"][0])


def run_all(args, drive: KittiDrive) -> int:
    if args.soak_minutes is not None:
        return soak_main(args, drive)
    if args.scans + args.streams > drive.num_frames:
        sys.exit(f"the drive has {drive.num_frames} scans")
    poses = drive.poses()
    frames = [(drive.scan(i), poses[i], float(drive.timestamps[i]))
              for i in tqdm(range(args.scans + args.streams), desc="reading KITTI scans")]
    bodies = [codec.encode_binary_scan(*f) for f in frames]
    if args.via == "nginx":
        return via_nginx(args, bodies)

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as tmp:
        proc = start_server(args, port, Path(tmp) / "server.log")
        try:
            return run(args, url, frames, bodies)
        finally:
            proc.terminate()
            proc.wait(10)


# --- through the nginx front ---------------------------------------------------------------------
def free_ports(n: int) -> int:
    for _ in range(100):
        first = free_port()
        try:
            for p in range(first, first + n):
                with socket.socket() as s:
                    s.bind(("127.0.0.1", p))
            return first
        except OSError:
            continue
    sys.exit(f"no {n} consecutive free ports")


def wait_ready(url: str, proc: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            sys.exit(f"the front exited:\n{log.read_text()}")
        try:
            if httpx.get(url + "/v2/health/ready", timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    sys.exit(f"{url} not ready after 120 s:\n{log.read_text()}")


def start_front(args, replicas: int, tmp: Path) -> tuple[subprocess.Popen, str, list[str]]:
    port, first = free_port(), free_ports(replicas)
    log = tmp / "front.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("OGM_")}
    env.update({"NGINX_LISTEN": f"127.0.0.1:{port}", "OGM_PORT": str(first),
                "OGM_REPLICAS": str(replicas), "RUN_DIR": str(tmp / "nginx"),
                "OGM_SERVE": f"{sys.executable} -m ogm_service.cli"})
    cmd = ["bash", str(REPO / "deploy" / "serve_behind_nginx.sh"), "--mode", args.mode,
           "--workers", str(args.workers), "--threads", str(args.threads), "--log-level",
           "warning", "--max-streams", str(2 * args.streams + 1), "--max-streams-per-principal",
           str(2 * args.streams + 1), "--max-pending-per-stream", "4", *args.server_arg]
    if args.model_dir:
        cmd += ["--model-dir", f"load={args.model_dir}"]
    proc = subprocess.Popen(cmd, stdout=log.open("wb"), stderr=subprocess.STDOUT, env=env,
                            cwd=REPO, start_new_session=True)
    replica_urls = [f"http://127.0.0.1:{first + i}" for i in range(replicas)]
    for url in replica_urls:
        wait_ready(url, proc, log)
    wait_ready(f"http://127.0.0.1:{port}", proc, log)
    return proc, f"http://127.0.0.1:{port}", replica_urls


def via_nginx(args, bodies) -> int:
    n = args.scans
    jobs = [bodies[k:k + n] for k in range(args.streams)]
    print(f"through nginx (deploy/serve_behind_nginx.sh): {args.streams} streams x {n} scans, "
          f"mode {args.mode}; each replica: workers={args.workers}, ORT threads/stream="
          f"{args.threads}; {os.cpu_count()} CPUs shared by all replicas and nginx")
    rc = 0
    for replicas in (0, 1, 2):   # 0: ogm-serve alone, no front (the baseline)
        with tempfile.TemporaryDirectory() as tmp:
            if replicas:
                proc, url, replica_urls = start_front(args, replicas, Path(tmp))
            else:
                port = free_port()
                proc = start_server(args, port, Path(tmp) / "server.log", new_session=True)
                url = f"http://127.0.0.1:{port}"
                replica_urls = [url]
            try:
                with httpx.Client(base_url=url) as c:
                    model = c.get("/v2").json()["models"][0]
                ids = [f"load-{k}" for k in range(args.streams)]

                def one(k: int):
                    with httpx.Client(base_url=url, timeout=120) as c:
                        r = c.put(f"/v1/streams/{ids[k]}", json={"model": model, "mode": args.mode})
                        assert r.status_code == 201, r.text
                        out = [timed_push(c, ids[k], body, h, args.accept)
                               for body, h in jobs[k]]
                        c.delete(f"/v1/streams/{ids[k]}")
                    return out

                # Where the hash puts the streams (asked of each replica, before the drive).
                with httpx.Client(base_url=url) as c:
                    for sid in ids:
                        c.put(f"/v1/streams/{sid}", json={"model": model, "mode": args.mode})
                    spread = [len(httpx.get(u + "/v1/streams").json()) for u in replica_urls]
                    for sid in ids:
                        c.delete(f"/v1/streams/{sid}")
                t = time.perf_counter()
                with ThreadPoolExecutor(args.streams) as pool:
                    results = list(pool.map(one, range(args.streams)))
                wall = time.perf_counter() - t
            finally:
                os.killpg(proc.pid, signal.SIGTERM)
                proc.wait(20)
        flat = [r for rs in results for r in rs]
        ok = [r[0] for r in flat if r[1] == 200]
        codes = Counter(r[1] for r in flat)
        where = f"{replicas} replica(s) behind nginx" if replicas else "no front, 1 ogm-serve"
        print(f"\n{where} ({len(flat)} requests, {wall:.1f} s; streams per replica {spread}):")
        print(f"  throughput        {len(flat) / wall:7.1f} req/s")
        print(f"  latency           p50 {pct(ok, 50):7.1f} ms  p95 {pct(ok, 95):7.1f} ms")
        print(f"  status codes      {dict(sorted(codes.items()))}  errors {len(flat) - len(ok)}")
        rc |= 0 if len(ok) == len(flat) else 1
    return rc


def timed_push(c: httpx.Client, sid: str, body: bytes, headers: dict, accept: str) -> tuple[float, int, dict | None]:
    """Round trip, status, and the server's own timing block (JSON answers)."""
    t = time.perf_counter()
    r = c.post(f"/v1/streams/{sid}/scans", content=body, headers={**headers, "accept": accept})
    dt = time.perf_counter() - t
    timing = r.json()["timing"] if r.status_code == 200 and accept != codec.BINARY else None
    return dt, r.status_code, timing


def push_all(url: str, model: str, mode: str, accept: str, bodies) -> list[tuple[float, int, dict | None]]:
    with httpx.Client(base_url=url, timeout=120) as c:
        sid = c.post("/v1/streams", json={"model": model, "mode": mode}).json()["stream_id"]
        out = [timed_push(c, sid, body, headers, accept) for body, headers in bodies]
        c.delete(f"/v1/streams/{sid}")
    return out


def run(args, url: str, frames, bodies) -> int:
    with httpx.Client(base_url=url) as c:
        model = c.get("/v2").json()["models"][0]
        md = c.get(f"/v2/models/{model}").json()
    p = md["parameters"]
    print(f"model {model}: {p['model_kind']}/{p['features']} {p['grid_spec']['rows']}x"
          f"{p['grid_spec']['cols']}, tau_i={p['tau_i']} tau_p={p['tau_p']}; mode {args.mode}; "
          f"server workers={args.workers}, ORT threads/stream={args.threads}; {os.cpu_count()} CPUs")

    # 1. one stream: in-process and HTTP pushes of the same scan alternate, so that the load of
    # a shared machine falls on both alike.
    n = args.scans
    local = StreamingPredictor.from_export_dir(args.model_dir, mode=args.mode, threads=args.threads)
    t_local, single = [], []
    with httpx.Client(base_url=url, timeout=120) as c:
        sid = c.post("/v1/streams", json={"model": model, "mode": args.mode}).json()["stream_id"]
        for f, (body, headers) in tqdm(list(zip(frames[:n], bodies[:n])), desc="1 stream"):
            t = time.perf_counter()
            local.push(*f)
            t_local.append(time.perf_counter() - t)
            single.append(timed_push(c, sid, body, headers, args.accept))
        c.delete(f"/v1/streams/{sid}")
    warm = p["tau_i"]
    if n <= warm:
        sys.exit(f"--scans must exceed tau_i={warm} to measure forecasts")
    loc, http = t_local[warm:], [s[0] for s in single[warm:]]
    print(f"\n1 stream x {n} scans (forecasting scans only, n={len(http)}):")
    print(f"  in-process push   p50 {pct(loc, 50):7.1f} ms  p95 {pct(loc, 95):7.1f} ms")
    print(f"  HTTP round trip   p50 {pct(http, 50):7.1f} ms  p95 {pct(http, 95):7.1f} ms")
    print(f"  HTTP overhead     p50 {pct(http, 50) - pct(loc, 50):7.1f} ms per scan "
          f"({len(bodies[0][0]) / 1e6:.1f} MB push body, {args.accept} answer)")
    own = [dt - t["queue_s"] - t["inference_s"] for dt, _, t in single[warm:] if t is not None]
    if own:
        # The same requests' own server-side runtime time taken out: parsing, queueing, encoding
        # and transfer only, immune to the machine's load changing between the two runs above.
        print(f"  of which outside the runtime, same requests: p50 {pct(own, 50):7.1f} ms  "
              f"p95 {pct(own, 95):7.1f} ms")

    # 2. concurrent streams, each closed-loop over its own window of the drive.
    jobs = [bodies[k:k + n] for k in range(args.streams)]
    t = time.perf_counter()
    with ThreadPoolExecutor(args.streams) as pool:
        results = list(pool.map(lambda b: push_all(url, model, args.mode, args.accept, b), jobs))
    wall = time.perf_counter() - t
    flat = [r for rs in results for r in rs]
    ok = [r[0] for r in flat if r[1] == 200]
    codes = Counter(r[1] for r in flat)
    inf = [r[2]["inference_s"] for r in flat if r[2] is not None]
    queue = [r[2]["queue_s"] for r in flat if r[2] is not None]
    print(f"\n{args.streams} streams x {n} scans concurrently ({len(flat)} requests, {wall:.1f} s):")
    print(f"  throughput        {len(flat) / wall:7.1f} req/s")
    print(f"  latency           p50 {pct(ok, 50):7.1f} ms  p95 {pct(ok, 95):7.1f} ms  "
          f"p99 {pct(ok, 99):7.1f} ms")
    if inf:
        print(f"  server inference  p50 {pct(inf, 50):7.1f} ms; queue wait p50 "
              f"{pct(queue, 50):7.1f} ms, p95 {pct(queue, 95):7.1f} ms")
    print(f"  status codes      {dict(sorted(codes.items()))}  errors {len(flat) - len(ok)}")
    with httpx.Client(base_url=url) as c:
        rejected = [line for line in c.get("/metrics").text.splitlines()
                    if line.startswith("ogm_rejected_requests_total")]
    print("  rejected (server) " + (", ".join(rejected) if rejected else "none"))
    return 0 if len(ok) == len(flat) else 1


# --- soak ---------------------------------------------------------------------------------------
def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def soak_main(args, drive: KittiDrive) -> int:
    poses = drive.poses()
    bodies = [codec.encode_binary_scan(drive.scan(i), poses[i], float(drive.timestamps[i]))
              for i in tqdm(range(drive.num_frames), desc="reading KITTI scans")]
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "server.log"
        proc = start_server(args, port, log)
        try:
            return soak(args, url, proc.pid, bodies)
        finally:
            proc.terminate()
            proc.wait(10)
            tail = log.read_text().strip().splitlines()[-5:]
            if tail:
                print("server log, last lines:\n  " + "\n  ".join(tail))


def soak(args, url: str, pid: int, bodies) -> int:
    import threading

    end = time.monotonic() + args.soak_minutes * 60
    samples: list[tuple[float, float]] = []   # (seconds since start, RSS MB)
    lock = threading.Lock()
    latencies: list[float] = []
    codes: Counter = Counter()
    outcomes: Counter = Counter()
    t_start = time.monotonic()

    csv = args.rss_csv.open("w") if args.rss_csv else None
    if csv:
        csv.write("t_s,rss_mb,requests\n")

    def sample() -> None:
        while True:
            samples.append((time.monotonic() - t_start, rss_mb(pid)))
            if csv:
                csv.write(f"{samples[-1][0]:.1f},{samples[-1][1]:.1f},{sum(codes.values())}\n")
                csv.flush()
            if time.monotonic() >= end:
                return
            time.sleep(min(RSS_PERIOD_S, max(0.0, end - time.monotonic())))

    def client(k: int) -> None:
        period = 1.0 / args.rate
        with httpx.Client(base_url=url, timeout=120) as c:
            nxt = time.monotonic() + k * period / args.streams  # spread the streams out
            while time.monotonic() < end:
                sid = c.post("/v1/streams", json={"mode": args.mode}).json()["stream_id"]
                for body, headers in bodies:
                    time.sleep(max(0.0, nxt - time.monotonic()))
                    if time.monotonic() >= end:
                        break
                    nxt += period
                    t = time.perf_counter()
                    try:
                        r = c.post(f"/v1/streams/{sid}/scans", content=body,
                                   headers={**headers, "accept": args.accept})
                        code, status = r.status_code, (r.json().get("status")
                                                       if args.accept != codec.BINARY else None)
                    except httpx.TransportError as e:
                        code, status = type(e).__name__, None
                    dt = time.perf_counter() - t
                    with lock:
                        codes[code] += 1
                        if code == 200:
                            latencies.append(dt)
                            outcomes[status] += 1
                c.delete(f"/v1/streams/{sid}")

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    with ThreadPoolExecutor(args.streams) as pool:
        list(pool.map(client, range(args.streams)))
    sampler.join(RSS_PERIOD_S + 5)
    wall = time.monotonic() - t_start
    n = sum(codes.values())
    errors = n - codes.get(200, 0)
    if csv:
        csv.close()

    def at(t: float) -> tuple[float, float]:
        return min(samples, key=lambda s: abs(s[0] - t))

    print(f"\nsoak: {args.streams} streams at {args.rate} scans/s each, {wall / 60:.1f} min, "
          f"mode {args.mode}, {os.cpu_count()} CPUs")
    print(f"  requests          {n} ({n / wall:.2f} req/s), errors {errors}, "
          f"status codes {dict(sorted(codes.items(), key=str))}")
    print(f"  outcomes (200)    {dict(sorted(outcomes.items(), key=str))}")
    if latencies:
        print(f"  latency           p50 {pct(latencies, 50):7.1f} ms  p95 {pct(latencies, 95):7.1f} ms"
              f"  p99 {pct(latencies, 99):7.1f} ms")
    warm = min(args.warmup_minutes * 60, wall / 2)
    (t0, r0), (tw, rw), (tm, rm), (te, re) = at(0), at(warm), at(wall / 2), at(wall)
    peak = max(r for t, r in samples if t >= tw)
    print(f"  RSS               start {r0:.1f} MB (t={t0:.0f} s), after warm-up {rw:.1f} MB "
          f"(t={tw:.0f} s), middle {rm:.1f} MB (t={tm:.0f} s), end {re:.1f} MB (t={te:.0f} s)")
    print(f"  RSS after warm-up: end {100 * (re - rw) / rw:+.1f} %, peak {peak:.1f} MB "
          f"({100 * (peak - rw) / rw:+.1f} %), {len(samples)} samples every {RSS_PERIOD_S:g} s")
    return 0 if errors == 0 else 1

