# skelcomp services image: every container runs one `skelcomp` subcommand (router, replay, encoder,
# decoder, site, captures, ...). Build from the repository root:
#   docker build -f docker/Dockerfile -t skelcomp .
# or let docker/compose.yaml build it.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    SKELCOMP_CACHE=/opt/skelcomp/cache

# The same system packages as scripts/setup.sh: the CMU motion-capture clips (BVH) that the
# built-in captures are synthesized from.
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends assimp-testmodels \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/skelcomp/src
COPY pyproject.toml README.md ./
COPY skelcomp_core ./skelcomp_core
COPY protocol ./protocol
COPY services ./services
RUN pip install --no-cache-dir '.[pose]' \
    && pip install --no-cache-dir --no-deps 'mediapipe==0.10.14' \
    && python -m services.tools.assets \
    && skelcomp kernels

# Captures and recordings live in volumes mounted here (see compose.yaml).
WORKDIR /data
ENTRYPOINT ["skelcomp"]
CMD ["--help"]
