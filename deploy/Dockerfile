# One image for every tier; the command picks the tier (python -m services.<tier>).
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY vpr ./vpr
COPY services ./services
COPY protos ./protos
# torch==2.13.0 is pinned; point pip at a CPU-only torch index (PIP_EXTRA_INDEX_URL) to keep the image small.
RUN pip install --no-cache-dir -e . \
 && useradd --uid 10001 vpr
USER vpr
ENV PYTHONUNBUFFERED=1
EXPOSE 50051 50052 50053 9100
