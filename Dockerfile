# syntax=docker/dockerfile:1
# The CLASP belief server and the simulated robot in one image (`clasp serve`, `clasp sim`); see docs/DEPLOYMENT.md.
#
# CPU torch by default. For a CUDA build pick the wheel index of your CUDA version, e.g.
#   docker build --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 -t clasp-belief:cuda .
# and run the server with CLASP_DEVICE=cuda (and the GPU handed to the container).
FROM python:3.11-slim

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# a compiler only while pip runs: pybullet builds from source where no wheel fits
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*

# torch first and on its own layer: it is by far the largest download and changes least often
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"

WORKDIR /opt/clasp
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY client ./client
COPY server ./server
COPY sim_driver ./sim_driver
RUN pip install ".[server,sim]" \
    && apt-get purge -y build-essential && apt-get autoremove -y

# never run as root; the state volume belongs to this user
RUN useradd --create-home --uid 10001 clasp \
    && mkdir -p /var/lib/clasp \
    && chown clasp:clasp /var/lib/clasp
USER clasp
WORKDIR /home/clasp

# every setting is a CLASP_* variable (server/settings.py); these make the HTTP port reachable from outside the
# container. Zenoh's listen endpoint is left to the run (compose's x-server-env, or -e CLASP_ZENOH_LISTEN=…): set
# here, a server that a config file makes a router's client would listen too, around the router's access control
ENV CLASP_HOST=0.0.0.0 \
    CLASP_PORT=8000 \
    CLASP_STATE_DIR=/var/lib/clasp
VOLUME ["/var/lib/clasp"]
EXPOSE 8000 7447

HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "-m", "server.probe"]

ENTRYPOINT ["clasp"]
CMD ["serve"]
