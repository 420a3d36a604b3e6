# syntax=docker/dockerfile:1
# Images for the vehicle gateway: `--target controller` (the default) and `--target plant`,
# for linux/amd64 and linux/arm64 alike. Build from the repository root:
#   docker build -f docker/Dockerfile --target controller -t hil-controller .
#   docker build -f docker/Dockerfile --target plant -t hil-plant .
#   docker build -f docker/Dockerfile --target campaign -t hil-campaign .   (Dask scheduler and workers for `hil sweep`)
#   docker buildx build --platform linux/arm64 -f docker/Dockerfile --target controller -t hil-controller .
# Both talk SocketCAN, so they run with the host's network (docker/compose.yaml).
# BuildKit (the default builder since Docker 23) is needed for the wheel mounts below.

# Wheels of the package and of every dependency, for the platform being built.
# autosar-e2e publishes x86_64 wheels only: on aarch64 pip compiles its sdist
# (C, with CMake through scikit-build-core, which fetches cmake and ninja
# wheels), and the slim image has no compiler. So the compiler lives here only;
# Python's headers come with the python image. Everything else (numpy, scipy,
# piqp, bitstruct, wrapt, pyyaml, ...) ships aarch64 wheels and is downloaded.
FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*
RUN python -c "import pathlib, sysconfig; assert (pathlib.Path(sysconfig.get_paths()['include']) / 'Python.h').is_file()"
WORKDIR /src
COPY pyproject.toml README.md ./
COPY hil ./hil
COPY plant ./plant
RUN pip wheel --wheel-dir /wheels ".[plant,sweep]"

# The runtime: no compiler, and pip takes only the wheels built above
# (--no-index), so what runs is what the build stage resolved.
FROM python:3.11-slim AS base
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
# The installed package looks for the DBC beside its sources, which pip does not
# install: the commands name /app/dbc/hil.dbc (docker/hil.toml, the plant's --dbc).
COPY dbc ./dbc
COPY docker/hil.toml docker/hil_secoc.toml ./docker/

FROM base AS plant
RUN --mount=type=bind,from=build,source=/wheels,target=/wheels \
    pip install --no-index --find-links=/wheels "hil[plant]"
USER nobody
ENTRYPOINT ["plant", "run"]
CMD ["--interface", "socketcan", "--channel", "vcan0", "--realtime", "--scenario", "lane_change", "--dbc", "/app/dbc/hil.dbc"]

# A Dask scheduler or worker for campaigns (`hil sweep --scheduler`): the same
# package, so that every worker runs what the client resolved. No CAN: a run
# is the closed loop in one process.
FROM base AS campaign
RUN --mount=type=bind,from=build,source=/wheels,target=/wheels \
    pip install --no-index --find-links=/wheels "hil[plant,sweep]"
USER nobody
ENTRYPOINT ["dask"]
CMD ["worker", "tcp://scheduler:8786", "--nthreads", "1"]

# Last, so that a plain `docker build` gives the controller.
FROM base AS controller
RUN --mount=type=bind,from=build,source=/wheels,target=/wheels \
    pip install --no-index --find-links=/wheels hil
# Where the online estimates are kept (docker/hil.toml, [adaptation] state_file);
# compose mounts the host's /var/lib/hil there so that they survive the container.
RUN mkdir -p /var/lib/hil
# Root inside the container, with only the capabilities compose grants: SCHED_FIFO
# and memory locking need CAP_SYS_NICE and CAP_IPC_LOCK in the effective set.
ENTRYPOINT ["hil", "run"]
CMD ["--config", "/app/docker/hil.toml"]
