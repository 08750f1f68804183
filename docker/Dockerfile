# limbscan on Debian with Python 3.11 (CPU only). Build from the repository root:
#   docker build -f docker/Dockerfile -t limbscan .
#   docker run --rm -v /data/scans:/scans limbscan run /scans/scan01 --work /scans/work/scan01
# OpenMVS is added by docker/Dockerfile.openmvs.
FROM python:3.11-slim-bookworm

RUN apt-get update \
 && apt-get install -y --no-install-recommends ffmpeg libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri \
      libgomp1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/limbscan
COPY pyproject.toml README.md ./
COPY src ./src
COPY scripts ./scripts
RUN python -m pip install --no-cache-dir ".[batch]" \
 && if [ -x scripts/fetch_models.sh ]; then LIMBSCAN_MODELS=/opt/limbscan/models scripts/fetch_models.sh; fi

ENV LIMBSCAN_MODELS=/opt/limbscan/models \
    OMP_WAIT_POLICY=PASSIVE
ENTRYPOINT ["limbscan"]
CMD ["--help"]
