# One image for every tier; the command picks the tier (python -m services.<tier>).
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY vpr ./vpr
COPY services ./services
COPY protos ./protos
# torch is pinned to the CPU build the project is tested with.
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu -e . \
 && useradd --uid 10001 vpr
USER vpr
ENV PYTHONUNBUFFERED=1
EXPOSE 50051 50052 50053 9100
