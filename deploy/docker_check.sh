#!/usr/bin/env bash
# Build the ogm-serve image and check it end to end: the container starts as a non-root user
# without torch and with no package but the runtime and the service (no data, evaluation,
# training or export tooling), answers its readiness route, Docker's HEALTHCHECK turns healthy,
# and real KITTI scans pushed over HTTP return the same forecast as the runtime in this checkout.
#
# Self-contained for a fresh machine (run as root): installs docker.io and debootstrap when
# missing, starts dockerd (--iptables=false --bridge=none) when none answers, and, since base
# images cannot be pulled here, makes a local Debian bookworm base with debootstrap + docker import
# (kept as $BASE_TAG between runs; set OGM_DOCKER_BASE to use another base such as
# python:3.11-slim). Idempotent, bounded in time, and it removes its container, image and temporary
# files (and stops the dockerd it started) on exit.
#
#   deploy/docker_check.sh            # from the repository root or anywhere
#
# Model: the ones shipped in ogm_infer/shipped_models (baked into the image; default checked,
# realtime's presence too) when present, else a
# tiny untrained export made here with ogm-export and mounted read-only (needs torch on the host).
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)

BASE_TAG=${OGM_DOCKER_BASE:-ogm-base:bookworm-minbase}
IMAGE=ogm-serve:check-$$
CONTAINER=ogm-serve-check-$$
KITTI_ROOT=${OGM_KITTI_ROOT:-$REPO/../shared/data/kitti_raw}
CERT=${PIP_CERT:-/etc/ssl/certs/ca-certificates.crt}
# The Debian mirror this machine's apt already uses (first URIs of its debian.sources).
MIRROR=${OGM_DEBIAN_MIRROR:-$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)}
WORK=$(mktemp -d /tmp/ogm-docker-check.XXXXXX)
DOCKERD_PID=""
T0=$(date +%s)

say() { echo "[docker_check $(( $(date +%s) - T0 ))s] $*"; }
die() { echo "[docker_check] FAILED: $*" >&2; exit 1; }

cleanup() {
    local rc=$?
    if [ -n "${DOCKER:-}" ]; then
        if [ $rc -ne 0 ] && "$DOCKER" inspect "$CONTAINER" >/dev/null 2>&1; then
            echo "--- container log ---" >&2
            "$DOCKER" logs "$CONTAINER" 2>&1 | tail -40 >&2 || true
        fi
        "$DOCKER" rm -f "$CONTAINER" >/dev/null 2>&1 || true
        "$DOCKER" rmi -f "$IMAGE" >/dev/null 2>&1 || true
    fi
    if [ -n "$DOCKERD_PID" ]; then
        kill "$DOCKERD_PID" 2>/dev/null || true
        wait "$DOCKERD_PID" 2>/dev/null || true
    fi
    rm -rf "$WORK"
    exit $rc
}
trap cleanup EXIT

[ -d "$KITTI_ROOT" ] || die "KITTI sample not found at $KITTI_ROOT (set OGM_KITTI_ROOT)"

# --- engine -----------------------------------------------------------------------------------
if ! command -v dockerd >/dev/null || ! command -v debootstrap >/dev/null; then
    [ "$(id -u)" = 0 ] || die "docker.io and debootstrap are missing and this is not root"
    say "installing docker.io and debootstrap"
    export DEBIAN_FRONTEND=noninteractive
    timeout 300 apt-get update -q >/dev/null
    timeout 600 apt-get install -y -q docker.io debootstrap >/dev/null
fi
# The distribution's client: it drives the daemon's built-in BuildKit (build secrets) without
# the buildx plugin that a newer client elsewhere on PATH may want.
DOCKER=/usr/bin/docker
[ -x "$DOCKER" ] || DOCKER=$(command -v docker)
export DOCKER_BUILDKIT=1

if ! timeout 10 "$DOCKER" info >/dev/null 2>&1; then
    [ "$(id -u)" = 0 ] || die "no Docker daemon answers and this is not root"
    say "starting dockerd"
    dockerd --iptables=false --bridge=none >"$WORK/dockerd.log" 2>&1 &
    DOCKERD_PID=$!
    for _ in $(seq 60); do
        timeout 5 "$DOCKER" info >/dev/null 2>&1 && break
        kill -0 "$DOCKERD_PID" 2>/dev/null || { cat "$WORK/dockerd.log" >&2; die "dockerd exited"; }
        sleep 0.5
    done
    timeout 5 "$DOCKER" info >/dev/null 2>&1 || { tail -20 "$WORK/dockerd.log" >&2; die "dockerd not up after 30 s"; }
fi

# --- base image --------------------------------------------------------------------------------
if ! "$DOCKER" image inspect "$BASE_TAG" >/dev/null 2>&1; then
    [ -z "${OGM_DOCKER_BASE:-}" ] || die "base image $BASE_TAG not found"
    say "making base $BASE_TAG with debootstrap (about a minute)"
    [ -n "$MIRROR" ] || die "no Debian mirror: set OGM_DEBIAN_MIRROR"
    timeout 600 debootstrap --variant=minbase --include=python3,python3-pip,python3-venv,ca-certificates \
        bookworm "$WORK/rootfs" "$MIRROR" >"$WORK/debootstrap.log" 2>&1 \
        || { tail -20 "$WORK/debootstrap.log" >&2; die "debootstrap failed"; }
    # The downloaded .debs are not part of the system.
    timeout 300 tar -C "$WORK/rootfs" --exclude=./var/cache/apt/archives/*.deb -c . \
        | timeout 300 "$DOCKER" import - "$BASE_TAG" >/dev/null
    rm -rf "$WORK/rootfs"
fi

# --- build -------------------------------------------------------------------------------------
SECRET=()
[ -s "$CERT" ] && SECRET=(--secret "id=pipcert,src=$CERT")
say "building $IMAGE from $BASE_TAG"
timeout 900 "$DOCKER" build --network host --build-arg "BASE=$BASE_TAG" "${SECRET[@]}" \
    -t "$IMAGE" . >"$WORK/build.log" 2>&1 || { tail -40 "$WORK/build.log" >&2; die "docker build failed"; }
say "image size $("$DOCKER" image inspect -f '{{.Size}}' "$IMAGE" | awk '{printf "%.0f MB", $1 / 1e6}')"

# --- model -------------------------------------------------------------------------------------
RUN_MODEL=()
if [ -f ogm_infer/shipped_models/default/manifest.json ]; then
    MODEL_DIR=$REPO/ogm_infer/shipped_models/default
    MODEL_NAME=default
    say "model: the shipped default, baked into the image"
else
    MODEL_DIR=$WORK/model
    MODEL_NAME=tiny
    say "model: no shipped default yet; exporting a tiny untrained model to mount"
    timeout 300 python3 - "$MODEL_DIR" >"$WORK/export.log" 2>&1 <<'EOF' || { tail -20 "$WORK/export.log" >&2; die "tiny export failed"; }
import sys
from pathlib import Path
import torch
from ogm_export.export import export_checkpoint
from ogm_infer.features import FarnebackParams
from ogm_infer.geometry import GridSpec
from ogm_infer.scan_to_grid import PreprocessConfig
from ogm_models.checkpoint import save_checkpoint
from ogm_models.config import ModelConfig
from ogm_models.nets import build_model

out = Path(sys.argv[1])
torch.manual_seed(0)
cfg = ModelConfig(kind="diff2", features="diff", grid_rows=64, grid_cols=64, encoder_channels=(4, 8),
                  core_channels=8, classifier_channels=4)
meta = {"grid_spec": GridSpec.centered(64, 64, 0.8).to_dict(), "dt": 0.1,
        "preprocess": PreprocessConfig().to_dict(), "farneback": FarnebackParams().to_dict()}
ckpt = save_checkpoint(out.parent / "tiny.pt", build_model(cfg), metadata=meta)
export_checkpoint(ckpt, out)
EOF
    chmod -R a+rX "$MODEL_DIR"
    RUN_MODEL=(-v "$MODEL_DIR:/models/$MODEL_NAME:ro" -e "OGM_MODEL_DIR=$MODEL_NAME=/models/$MODEL_NAME")
fi

# --- run and check -----------------------------------------------------------------------------
PORT=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
say "running $CONTAINER on 127.0.0.1:$PORT"
"$DOCKER" run -d --name "$CONTAINER" --network host -e OGM_HOST=127.0.0.1 -e OGM_BACKEND=onnxruntime -e "OGM_PORT=$PORT" \
    "${RUN_MODEL[@]}" "$IMAGE" >/dev/null

[ "$("$DOCKER" exec "$CONTAINER" id -u)" = 10001 ] || die "the container does not run as uid 10001"
"$DOCKER" exec "$CONTAINER" python -c "import openvino" >/dev/null 2>&1 \
    || die "openvino, which the default backend auto takes on bf16 CPUs, is missing from the image"
if "$DOCKER" exec "$CONTAINER" python -c "import torch" >/dev/null 2>&1; then
    die "torch is importable in the runtime image"
fi
# The image holds the runtime and the service only: no data, evaluation, training or export
# package, importable or lying in the venv.
"$DOCKER" exec -i "$CONTAINER" python - <<'EOF' || die "the image holds more than the runtime and the service"
import importlib.util, sys
from pathlib import Path

tooling = ("ogm_datasets", "ogm_evaluation", "ogm_models", "ogm_export", "torch")
importable = [n for n in tooling if importlib.util.find_spec(n) is not None]
assert not importable, f"importable in the image: {importable}"
site = [Path(p) for p in sys.path if p.endswith("site-packages") and p.startswith(sys.prefix)]
assert site, sys.path
folders = sorted(str(d) for s in site for n in tooling for d in s.glob(n))
assert not folders, f"package folders in the venv: {folders}"
ours = sorted(d.name for s in site for d in s.glob("ogm_*") if (d / "__init__.py").exists())
assert ours == ["ogm_infer", "ogm_service"], ours
inner = sorted(d.name for s in site for d in (s / "ogm_infer").iterdir() if (d / "__init__.py").exists())
assert inner == ["stream"], f"ogm_infer's subpackages in the image: {inner}"
print("image packages:", ", ".join(ours))
EOF

timeout 120 python3 - "http://127.0.0.1:$PORT" "$MODEL_NAME" "$MODEL_DIR" "$KITTI_ROOT" <<'EOF' || die "HTTP check failed"
import sys, time
import httpx
import numpy as np
from ogm_datasets.kitti import KittiDrive
from ogm_infer import StreamingPredictor
from ogm_service import codec

url, name, model_dir, kitti = sys.argv[1:5]
deadline = time.monotonic() + 60
while True:
    try:
        if httpx.get(url + "/v2/health/ready", timeout=2).status_code == 200:
            break
    except httpx.TransportError:
        pass
    if time.monotonic() > deadline:
        sys.exit("not ready after 60 s")
    time.sleep(0.5)
c = httpx.Client(base_url=url, timeout=60)
md = c.get(f"/v2/models/{name}").json()
if name == "default":  # the baked image serves every shipped model
    r = c.get("/v2/models/realtime")
    assert r.status_code == 200, f"the image does not serve the shipped realtime model: {r.text}"
tau_i, tau_p = md["parameters"]["tau_i"], md["parameters"]["tau_p"]
drive = KittiDrive.open(kitti, "2011_09_26", "0013")
poses = drive.poses()
sid = c.post("/v1/streams", json={"model": name}).json()["stream_id"]
local = StreamingPredictor.from_export_dir(model_dir, backend="onnxruntime")
for i in range(tau_i):
    scan = (drive.scan(i), poses[i], float(drive.timestamps[i]))
    body, headers = codec.encode_binary_scan(*scan)
    r = c.post(f"/v1/streams/{sid}/scans", content=body, headers=headers)
    r.raise_for_status()
    want = local.push(*scan)
doc = r.json()
assert doc["status"] == "forecast", doc["status"]
q = codec.decode_quantised(doc["forecast"]["probs"])
spec = md["parameters"]["grid_spec"]
assert q.shape == (tau_p, spec["rows"], spec["cols"]), q.shape
# Same graphs, same inputs; onnxruntime builds may differ by a rounding step of the uint8 form.
diff = np.abs(codec.quantise(want.forecast.probs).astype(int) - q.astype(int)).max()
assert diff <= 1, f"container forecast differs from the host runtime's by {diff}/255"
assert np.array_equal(codec.decode_mask(doc["forecast"]["no_evidence"]), want.forecast.no_evidence)
print(f"forecast {q.shape} after {tau_i} KITTI scans, max |container - host| = {diff}/255, "
      f"last push {doc['timing']['inference_s'] * 1e3:.0f} ms inference")
EOF

say "waiting for Docker's HEALTHCHECK"
for _ in $(seq 60); do
    status=$("$DOCKER" inspect -f '{{.State.Health.Status}}' "$CONTAINER")
    [ "$status" = healthy ] && break
    [ "$status" = unhealthy ] && die "HEALTHCHECK reports unhealthy"
    sleep 1
done
[ "$status" = healthy ] || die "HEALTHCHECK not healthy after 60 s ($status)"
say "OK: image builds without torch or tooling packages, runs as uid 10001, ready, healthy, forecasts match the host runtime"
