# Images for the vehicle gateway: `--target controller` (the default) and `--target plant`.
# Build from the repository root:
#   docker build -f docker/Dockerfile --target controller -t hil-controller .
#   docker build -f docker/Dockerfile --target plant -t hil-plant .
# Both talk SocketCAN, so they run with the host's network (docker/compose.yaml).

FROM python:3.11-slim AS base
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY hil ./hil
COPY plant ./plant
COPY dbc ./dbc
COPY docker/hil.toml ./docker/hil.toml

FROM base AS plant
RUN pip install ".[plant]"
USER nobody
ENTRYPOINT ["plant", "run"]
CMD ["--interface", "socketcan", "--channel", "vcan0", "--realtime", "--scenario", "lane_change"]

# Last, so that a plain `docker build` gives the controller.
FROM base AS controller
RUN pip install .
# Root inside the container, with only the capabilities compose grants: SCHED_FIFO
# and memory locking need CAP_SYS_NICE and CAP_IPC_LOCK in the effective set.
ENTRYPOINT ["hil", "run"]
CMD ["--config", "/app/docker/hil.toml"]
