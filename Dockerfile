# ogm-serve runtime image: onnxruntime and OpenVINO, no torch. Build from the repository root:
#
#   docker build -t ogm-serve .                                  # python:3.11-slim base
#   docker build --build-arg BASE=ogm-base:bookworm -t ogm-serve .   # any Debian-like base with python3 + venv
#
# pip reads an extra CA bundle from the optional build secret "pipcert" (BuildKit:
# --secret id=pipcert,src=/path/ca.crt); it is mounted for the install step only and stays out
# of the image. deploy/docker_check.sh builds and checks the image end to end.
#
# Models: the exports shipped inside the package (ogm_infer/shipped_models/: default, realtime),
# all served unless OGM_MODEL_DIR names others; or mount an export directory and point OGM_MODEL_DIR at it:
#   docker run -v /path/export:/models/m:ro -e OGM_MODEL_DIR=/models/m -p 8000:8000 ogm-serve
ARG BASE=python:3.11-slim

FROM ${BASE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python3 -m venv /opt/venv
# The image's own distribution (deploy/docker/pyproject.toml): the runtime and the service only,
# so neither the data or evaluation tooling nor the training and export side is in the context.
COPY deploy/docker/pyproject.toml /src/
COPY ogm_infer /src/ogm_infer
COPY service /src/service
# numpy, OpenCV, onnxruntime, OpenVINO, FastAPI, uvicorn; no torch.
# Both backends ship: the default backend "auto" takes OpenVINO bf16 where the CPU has bf16 in
# hardware (AMX, AVX-512 BF16: 42 % less per scan than onnxruntime fp32 on a Zen 5) and
# onnxruntime fp32 everywhere else, where it is the faster one (docs/PERFORMANCE.md).
# OGM_BACKEND=onnxruntime pins today's fp32 path on any CPU.
RUN --mount=type=secret,id=pipcert \
    if [ -s /run/secrets/pipcert ]; then export PIP_CERT=/run/secrets/pipcert; fi; \
    /opt/venv/bin/pip install /src \
    && ! /opt/venv/bin/python -c "import torch" 2>/dev/null \
    && /opt/venv/bin/python -c "import ogm_service.app, ogm_infer"

FROM ${BASE}
COPY --from=build /opt/venv /opt/venv
RUN useradd --uid 10001 --no-log-init --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin ogm
USER 10001:10001
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    OGM_HOST=0.0.0.0 \
    OGM_PORT=8000
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/v2/health/ready' % os.environ.get('OGM_PORT', '8000'), timeout=2)"]
ENTRYPOINT ["ogm-serve"]
