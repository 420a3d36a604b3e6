# Controller and plant emulator on the host's vcan0 (or a real CAN interface:
# change `channel` in docker/hil.toml and the plant's command).
#
# On the host, once:  sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0
# Then, from the repository root:  docker compose -f docker/compose.yaml up --build
#
# A Dask cluster for campaigns (`hil sweep`), no CAN needed, on its own profile:
#   docker compose -f docker/compose.yaml --profile campaign up --build --scale worker=4
#   hil sweep CAMPAIGN.toml --out DIR --scheduler tcp://localhost:8786
services:
  controller:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: controller
    network_mode: host          # SocketCAN interfaces live in the host's network namespace
    cap_add:
      - NET_RAW                 # raw CAN sockets
      - SYS_NICE                # optional SCHED_FIFO priority of the control loop
      - IPC_LOCK                # optional memory locking
    volumes:
      - /var/lib/hil:/var/lib/hil   # adaptation.json: the online estimates survive the container
    stop_signal: SIGTERM        # the controller sends a final inactive command, then exits
    stop_grace_period: 5s
    restart: on-failure
  plant:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: plant
    network_mode: host
    cap_add:
      - NET_RAW
    # --dbc: the installed package does not carry the DBC; the image has it in /app/dbc.
    command: ["--interface", "socketcan", "--channel", "vcan0", "--realtime", "--scenario", "lane_change",
              "--dbc", "/app/dbc/hil.dbc"]
    depends_on:
      - controller
  # Authenticated frames (README, "Authenticated frames"), instead of the two above:
  #   docker compose -f docker/compose.yaml --profile auth up --build controller-auth plant-auth
  # Keys and freshness files are made once on the host (`hil keys new`, `hil keys freshness`):
  # the controller's owned by root, the plant's by nobody (65534), each mode 600.
  controller-auth:
    profiles: [auth]
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: controller
    network_mode: host
    cap_add:
      - NET_RAW
      - SYS_NICE
      - IPC_LOCK
    command: ["--config", "/app/docker/hil_secoc.toml"]
    volumes:
      - /etc/hil:/etc/hil:ro           # keys.toml
      - /var/lib/hil:/var/lib/hil      # controller.fv: its reservations must survive the container
    stop_signal: SIGTERM
    stop_grace_period: 5s
    restart: on-failure
  plant-auth:
    profiles: [auth]
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: plant
    network_mode: host
    cap_add:
      - NET_RAW
    command: ["--interface", "socketcan", "--channel", "vcan0", "--realtime", "--scenario", "lane_change",
              "--dbc", "/app/dbc/hil_secoc.dbc", "--keys", "/etc/hil-plant/keys.toml",
              "--freshness", "/var/lib/hil-plant/plant.fv"]
    volumes:
      - /etc/hil-plant:/etc/hil-plant:ro
      - /var/lib/hil-plant:/var/lib/hil-plant
    depends_on:
      - controller-auth
  scheduler:
    profiles: [campaign]
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: campaign
    command: ["scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    ports:
      - "8786:8786"             # where `hil sweep --scheduler tcp://HOST:8786` submits
  worker:
    profiles: [campaign]
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: campaign
    # One single-threaded worker process per container: a run holds its core; scale with --scale worker=N.
    command: ["worker", "tcp://scheduler:8786", "--nworkers", "1", "--nthreads", "1", "--no-dashboard"]
    depends_on:
      - scheduler
