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
errors, latency p50/p95/p99, RSS at start, after warm-up, at the middle and at the end, and the
RSS slope after the warm-up (least squares over those samples) in MB per minute and % per 10
minutes.

``--find-rate`` finds the highest rate the server sustains: against one server, started once,
STREAMS streams load it as the soak does, at each per-stream rate of ``--rates`` in turn, for
``--step-minutes`` each. Per step it prints the target and the achieved total req/s (requests
sent within the step over its length), errors, latency p50/p95, and whether the step was
sustained: achieved at least 98 % of the target, no error, and p95 below the period (a stream's
answer back before its next scan is due). At the end, the highest sustained total rate.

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
    ogm-bench serve --find-rate --streams 2 --rates 3,4,5,6 [--step-minutes 1.5]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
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
MAX_RATE = 10.0
RSS_PERIOD_S = 10.0
# --find-rate: a step is sustained when at least this share of its target rate was sent.
SUSTAINED_SHARE = 0.98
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
    ap.add_argument("--find-rate", action="store_true",
                    help="step the per-stream rate up over --rates against one server; print "
                         "the highest total rate sustained")
    ap.add_argument("--rates", type=rate_list, default=(1.0, 2.0, 3.0, 4.0, 5.0, 6.0),
                    help="--find-rate: per-stream rates in scans/s, comma-separated "
                         "(default 1,2,3,4,5,6)")
    ap.add_argument("--step-minutes", type=float, default=1.5,
                    help="--find-rate: minutes at each rate (default 1.5)")
    return ap


def rate_list(text: str) -> tuple[float, ...]:
    try:
        rates = tuple(float(r) for r in text.split(",") if r.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"rates must be numbers separated by commas, got "
                                         f"{text!r}") from None
    if not rates or not all(0 < r <= MAX_RATE for r in rates):
        raise argparse.ArgumentTypeError(f"each rate must be in (0, {MAX_RATE:g}] scans/s")
    return rates


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not (1 <= args.streams <= MAX_STREAMS and 1 <= args.scans <= MAX_SCANS):
        sys.exit(f"bounded: at most {MAX_STREAMS} streams x {MAX_SCANS} scans")
    if args.soak_minutes is not None and args.find_rate:
        sys.exit("--soak-minutes or --find-rate, not both")
    if args.soak_minutes is not None and not (0 < args.soak_minutes <= MAX_SOAK_MINUTES
                                              and 0 < args.rate <= MAX_RATE):
        sys.exit(f"bounded: a soak of at most {MAX_SOAK_MINUTES} minutes, "
                 f"0 < rate <= {MAX_RATE:g} Hz")
    if args.find_rate and not 0 < args.step_minutes * len(args.rates) <= MAX_SOAK_MINUTES:
        sys.exit(f"bounded: --find-rate steps of at most {MAX_SOAK_MINUTES} minutes in all")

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
    if args.soak_minutes is not None or args.find_rate:
        return paced_main(args, drive)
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


# --- paced load: the soak and --find-rate ------------------------------------------------------
def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


class PacedLoad:
    """``streams`` streams, each sending the drive's scans over and over at ``rate`` scans per
    second (paced, and never more than one request in flight per stream), a stream deleted and
    opened anew at the end of each lap (the drive's poses jump back). The counts grow as it
    runs (the soak's sampler reads them)."""

    def __init__(self, url: str, bodies, streams: int, rate: float, mode: str,
                 accept: str) -> None:
        self.url, self.bodies, self.streams, self.rate = url, bodies, streams, rate
        self.mode, self.accept = mode, accept
        self.lock = threading.Lock()
        self.codes: Counter = Counter()
        self.outcomes: Counter = Counter()
        self.latencies: list[float] = []

    @property
    def requests(self) -> int:
        """Requests sent so far (each before the end of the run)."""
        return sum(self.codes.values())

    @property
    def errors(self) -> int:
        return self.requests - self.codes.get(200, 0)

    def run(self, seconds: float) -> None:
        """Send for ``seconds``, and wait for the answers to the last requests."""
        start = time.monotonic()
        with ThreadPoolExecutor(self.streams) as pool:
            list(pool.map(lambda k: self._client(k, start, start + seconds), range(self.streams)))

    def _client(self, k: int, start: float, end: float) -> None:
        period = 1.0 / self.rate
        with httpx.Client(base_url=self.url, timeout=120) as c:
            # Spread the streams out over one period, on the run's clock: the time a thread takes
            # to start and open its stream is caught up, not lost from the run.
            nxt = start + k * period / self.streams
            while time.monotonic() < end:
                sid = c.post("/v1/streams", json={"mode": self.mode}).json()["stream_id"]
                for body, headers in self.bodies:
                    time.sleep(max(0.0, nxt - time.monotonic()))
                    if time.monotonic() >= end:
                        break
                    nxt += period
                    self._push(c, sid, body, headers)
                c.delete(f"/v1/streams/{sid}")

    def _push(self, c: httpx.Client, sid: str, body: bytes, headers: dict) -> None:
        t = time.perf_counter()
        try:
            r = c.post(f"/v1/streams/{sid}/scans", content=body,
                       headers={**headers, "accept": self.accept})
            code, status = r.status_code, (r.json().get("status")
                                           if self.accept != codec.BINARY else None)
        except httpx.TransportError as e:
            code, status = type(e).__name__, None
        dt = time.perf_counter() - t
        with self.lock:
            self.codes[code] += 1
            if code == 200:
                self.latencies.append(dt)
                self.outcomes[status] += 1


def paced_main(args, drive: KittiDrive) -> int:
    poses = drive.poses()
    bodies = [codec.encode_binary_scan(drive.scan(i), poses[i], float(drive.timestamps[i]))
              for i in tqdm(range(drive.num_frames), desc="reading KITTI scans")]
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "server.log"
        proc = start_server(args, port, log)
        try:
            if args.find_rate:
                return find_rate(args, url, bodies)
            return soak(args, url, proc.pid, bodies)
        finally:
            proc.terminate()
            proc.wait(10)
            tail = log.read_text().strip().splitlines()[-5:]
            if tail:
                print("server log, last lines:\n  " + "\n  ".join(tail))


@dataclass(frozen=True)
class RateStep:
    """One step of --find-rate: what was asked, what was sent and how fast it was answered."""

    streams: int
    rate: float           # per stream, scans/s
    seconds: float
    requests: int         # sent within the step
    errors: int
    p50_ms: float
    p95_ms: float

    @property
    def target(self) -> float:
        return self.streams * self.rate

    @property
    def achieved(self) -> float:
        return self.requests / self.seconds

    @property
    def period_ms(self) -> float:
        return 1e3 / self.rate

    @property
    def sustained(self) -> bool:
        """Nearly all the target sent, no error, and a stream's answer (p95) back before its
        next scan is due."""
        return (self.achieved >= SUSTAINED_SHARE * self.target and self.errors == 0
                and self.p95_ms < self.period_ms)

    def line(self) -> str:
        return (f"  {self.rate:g}/s per stream: target {self.target:6.2f} req/s, achieved "
                f"{self.achieved:6.2f} req/s, errors {self.errors}, p50 {self.p50_ms:7.1f} ms, "
                f"p95 {self.p95_ms:7.1f} ms (period {self.period_ms:.0f} ms): "
                f"{'sustained' if self.sustained else 'NOT sustained'}")


def find_rate(args, url: str, bodies) -> int:
    print(f"find-rate: {args.streams} streams, per-stream rates {list(args.rates)} scans/s, "
          f"{args.step_minutes:g} min each, mode {args.mode}, {os.cpu_count()} CPUs")
    steps = []
    for rate in args.rates:
        load = PacedLoad(url, bodies, args.streams, rate, args.mode, args.accept)
        load.run(args.step_minutes * 60)
        lat = load.latencies or [float("nan")]
        steps.append(RateStep(args.streams, rate, args.step_minutes * 60, load.requests,
                              load.errors, pct(lat, 50), pct(lat, 95)))
        print(steps[-1].line(), flush=True)
    sustained = [st for st in steps if st.sustained]
    if not sustained:
        print("highest sustained total rate: none of the rates tried")
        return 1
    best = max(sustained, key=lambda st: st.target)
    print(f"highest sustained total rate: {best.target:g} req/s ({best.rate:g} per stream x "
          f"{best.streams} streams)")
    return 0


def rss_slope(samples: list[tuple[float, float]], after_s: float) -> float | None:
    """Least-squares slope of RSS (MB per minute) over the samples taken at ``after_s`` or later;
    None with fewer than two."""
    later = [(t, r) for t, r in samples if t >= after_s]
    if len(later) < 2:
        return None
    t, r = np.asarray(later).T
    return float(np.polyfit(t / 60.0, r, 1)[0])


def soak(args, url: str, pid: int, bodies) -> int:
    load = PacedLoad(url, bodies, args.streams, args.rate, args.mode, args.accept)
    seconds = args.soak_minutes * 60
    samples: list[tuple[float, float]] = []   # (seconds since start, RSS MB)
    t_start = time.monotonic()
    end = t_start + seconds

    csv = args.rss_csv.open("w") if args.rss_csv else None
    if csv:
        csv.write("t_s,rss_mb,requests\n")

    def sample() -> None:
        while True:
            samples.append((time.monotonic() - t_start, rss_mb(pid)))
            if csv:
                csv.write(f"{samples[-1][0]:.1f},{samples[-1][1]:.1f},{load.requests}\n")
                csv.flush()
            if time.monotonic() >= end:
                return
            time.sleep(min(RSS_PERIOD_S, max(0.0, end - time.monotonic())))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    load.run(seconds)
    sampler.join(RSS_PERIOD_S + 5)
    wall = time.monotonic() - t_start
    n, errors = load.requests, load.errors
    if csv:
        csv.close()

    def at(t: float) -> tuple[float, float]:
        return min(samples, key=lambda s: abs(s[0] - t))

    print(f"\nsoak: {args.streams} streams at {args.rate} scans/s each, {wall / 60:.1f} min, "
          f"mode {args.mode}, {os.cpu_count()} CPUs")
    print(f"  requests          {n} ({n / wall:.2f} req/s), errors {errors}, "
          f"status codes {dict(sorted(load.codes.items(), key=str))}")
    print(f"  outcomes (200)    {dict(sorted(load.outcomes.items(), key=str))}")
    if load.latencies:
        print(f"  latency           p50 {pct(load.latencies, 50):7.1f} ms  p95 "
              f"{pct(load.latencies, 95):7.1f} ms  p99 {pct(load.latencies, 99):7.1f} ms")
    warm = min(args.warmup_minutes * 60, wall / 2)
    (t0, r0), (tw, rw), (tm, rm), (te, re) = at(0), at(warm), at(wall / 2), at(wall)
    peak = max(r for t, r in samples if t >= tw)
    print(f"  RSS               start {r0:.1f} MB (t={t0:.0f} s), after warm-up {rw:.1f} MB "
          f"(t={tw:.0f} s), middle {rm:.1f} MB (t={tm:.0f} s), end {re:.1f} MB (t={te:.0f} s)")
    print(f"  RSS after warm-up: end {100 * (re - rw) / rw:+.1f} %, peak {peak:.1f} MB "
          f"({100 * (peak - rw) / rw:+.1f} %), {len(samples)} samples every {RSS_PERIOD_S:g} s")
    slope = rss_slope(samples, tw)
    if slope is None:
        print("  RSS slope after warm-up: fewer than two samples")
    else:
        print(f"  RSS slope after warm-up: {slope:+.3f} MB/min ({100 * 10 * slope / rw:+.2f} % "
              f"per 10 min of the RSS after warm-up; least squares over "
              f"{sum(t >= tw for t, _ in samples)} samples)")
    return 0 if errors == 0 else 1
