# One image for every tier; the command picks the tier (python -m services.<tier>).
# BASE is Debian bookworm: the registry's debian:bookworm-slim by default, or, with no registry, the one
# deploy/build-images.sh makes with debootstrap. Python is Debian's 3.11, the version the wheels are for.
ARG BASE=debian:bookworm-slim

FROM ${BASE} AS python
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv \
 && rm -rf /var/lib/apt/lists/*

# The requirements are installed in a stage of their own, so that the wheels (deploy/wheels, filled by
# build-images.sh from `pip download`; empty, pip asks the index) stay out of the image, and before the
# sources, so that a change to the code reuses that layer.
FROM python AS requirements
# PIP_ARGS=--no-index keeps an offline build offline (build-images.sh passes it).
ARG PIP_ARGS=
COPY deploy/wheels /wheels
COPY deploy/requirements.py pyproject.toml /tmp/
# torch==2.13.0 is pinned; online, point pip at a CPU-only torch index (PIP_EXTRA_INDEX_URL) to keep it small.
RUN python3 /tmp/requirements.py /tmp/pyproject.toml >/tmp/requirements.txt \
 && python3 -m venv /opt/venv \
 && /opt/venv/bin/pip install --no-cache-dir ${PIP_ARGS} --find-links /wheels -r /tmp/requirements.txt

FROM python
RUN useradd --uid 10001 vpr
COPY --from=requirements /opt/venv /opt/venv
WORKDIR /app
COPY pyproject.toml README.md ./
COPY vpr ./vpr
COPY services ./services
COPY protos ./protos
RUN /opt/venv/bin/pip install --no-cache-dir --no-deps --no-build-isolation -e .
USER vpr
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1
EXPOSE 50051 50052 50053 9100
