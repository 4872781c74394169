# brake-hil as a container image: the package installed (non-editable) into a venv at /opt/venv.
#
#   docker build -t brake-hil:latest .
#   docker build --network host --build-arg BASE=local/python:3.11-slim -t brake-hil:latest .
#   docker run --rm --network host brake-hil:latest hil --help
#
# BASE is any Debian-like image with Python >= 3.11 as `python3`: python:3.11-slim, or Debian's python3 with
# python3-venv (its system Python is "externally managed", PEP 668, so everything goes into a venv rather
# than the system site-packages). Without python3-venv (no ensurepip) the venv is made without pip and the
# base image's pip puts pip into it. `--network host` is only needed where the default bridge network cannot
# reach the package index (pip runs during the build). docker-compose.yml builds the same image.
#
# Layers: the dependencies are installed from the dependency list of pyproject.toml alone, so a change to the
# code (or to the rest of pyproject.toml) reinstalls only the package, offline: no build isolation, the build
# backend is already in the venv.
ARG BASE=python:3.11-slim

# The dependency list (and the build backend) from pyproject.toml, in a stage of its own: the layer that
# installs them is keyed on this list only, so editing anything else in pyproject.toml keeps it cached.
FROM ${BASE} AS requirements
COPY pyproject.toml /tmp/pyproject.toml
RUN python3 -c 'import sys; assert sys.version_info >= (3, 11), "brake-hil needs Python >= 3.11 as python3, \
BASE has " + sys.version; import tomllib; p = tomllib.load(open("/tmp/pyproject.toml", "rb")); \
print("\n".join(sorted(p["build-system"]["requires"] + p["project"]["dependencies"] + ["wheel"])))' \
    > /requirements.txt

FROM ${BASE}

ENV VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    MPLBACKEND=Agg

RUN set -eu; \
    SYS_PY=$(command -v python3); \
    if "$SYS_PY" -m venv /opt/venv >/tmp/venv.err 2>&1; then :; else \
        echo "python3 -m venv failed ($(grep -v '^ *$' /tmp/venv.err | tail -n 1)); making it without pip" >&2; \
        rm -rf /opt/venv; "$SYS_PY" -m venv --without-pip /opt/venv; \
        "$SYS_PY" -m pip --version >/dev/null \
            || { echo "the base image has neither python3-venv nor pip" >&2; exit 1; }; \
        "$SYS_PY" -m pip --python /opt/venv/bin/python3 install --no-cache-dir pip; \
    fi; \
    python3 -m pip --version; \
    rm -f /tmp/venv.err

WORKDIR /src

# Dependencies and the build backend first (cached until the list changes).
COPY --from=requirements /requirements.txt /tmp/requirements.txt
RUN python3 -m pip install --no-cache-dir -r /tmp/requirements.txt && rm /tmp/requirements.txt

# The package itself, non-editable; its dependencies are already satisfied.
COPY pyproject.toml setup.py README.md ./
COPY core ./core
COPY hil ./hil
COPY ecu ./ecu
COPY plant ./plant
COPY dbc ./dbc
RUN python3 -m pip install --no-cache-dir --no-build-isolation . \
    && cd / && rm -rf /src && hil --help >/dev/null

# Runs write here (docker-compose.yml mounts ./runs on it). The nodes run as root so that SCHED_FIFO can be
# had with --cap-add SYS_NICE; files they write into a bind mount are owned by root.
WORKDIR /runs
STOPSIGNAL SIGINT
CMD ["hil", "--help"]
