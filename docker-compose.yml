# brake-hil as containers: plant (the rig), ECU and recorder, plus the local bus, one container each, in one of
# two profiles, one per kind of bus. Every service runs in the host's network namespace (network_mode: host):
# that is where vcan0 lives, and where the local bus listens, on 127.0.0.1 only.
#
#   profile vcan   vcan-recorder, vcan-plant, vcan-ecu on the host's SocketCAN vcan0 (-i socketcan -c vcan0).
#                  Needs vcan0 on the host first (`hil vcan` prints the commands, `sudo hil vcan --apply` runs
#                  them).
#   profile local  bus (`hil bus`, the project's loopback broker on 127.0.0.1, port HIL_BUS_PORT, default
#                  29536), recorder, plant and ecu on it: no SocketCAN needed.
#
# In both, the plant starts the `tracking` scenario (valves 1, 2, 3; the ECU is told --channels 3 to match)
# when the ECU is on the bus, runs it for 6 s and exits; the recorder, the ECU and the bus run until stopped
# (Ctrl-C, or `stop`). depends_on orders the container starts (bus, recorder, then plant and ecu in either
# order) but does not wait for readiness: the nodes keep trying to reach the local bus for --connect-timeout
# (10 s) themselves, and the recorder, started first, is in practice on the bus before the rig sees the ECU.
# (No healthchecks for readiness: before Docker 25 they keep running, one exec every interval, for the whole
# run, and runs with them here had longer stalls of the 1 ms loop.)
#
# Build (the image is brake-hil:latest, from the Dockerfile; BASE is any Debian-like image with python3 >= 3.11):
#
#   docker compose --profile local build                                  # BASE python:3.11-slim
#   HIL_BASE=local/python:3.11-slim docker compose --profile local build  # another base image
#   docker build --network host --build-arg BASE=local/python:3.11-slim -t brake-hil:latest .   # the same by hand
#
# Name a profile for `build` too: every service belongs to one, and without --profile (or COMPOSE_PROFILES)
# `build` sees no service and does nothing, silently. Both profiles build the same image.
# The build runs pip, on the host's network (build.network: host below; `--network host` by hand): on machines
# where the default bridge network cannot reach the package index, a build without it fails.
#
# Run (`docker-compose` takes the same arguments: compose v1 1.28 or newer; name the profile for `up`, `stop`
# and `down` alike):
#
#   docker compose --profile local up        # Ctrl-C stops everything; the log is ./runs/candump.log
#   docker compose --profile local down
#   hil check-log runs/candump.log           # what crossed the bus
#   docker compose --profile vcan up
#
# Settings from the environment: HIL_BUS_PORT (local bus port, default 29536), HIL_RUNS (host directory mounted
# on /runs, default ./runs; the files written there are owned by root), HIL_NO_FIFO=1 (no SCHED_FIFO),
# HIL_IMAGE (image name, default brake-hil:latest), HIL_BASE (base image for the build).
#
# cap_add SYS_NICE lets the 1 ms plant loop ask for SCHED_FIFO; the kernel must also grant the container
# real-time time. On cgroup v1 with RT group scheduling, Docker gives containers none (cpu.rt_runtime_us 0), the
# request fails and the loops run SCHED_OTHER (the nodes' timing JSON on exit says `"fifo": false`). Granting
# it takes dockerd --cpu-rt-runtime plus cpu_rt_runtime on the services; this file does not set the latter,
# since without the daemon's budget it makes the containers fail to start.
# stop_signal SIGINT: on stop the nodes print their timing and the recorder flushes its log, as on Ctrl-C.
# Every command below is a `hil` command line; tests/test_compose.py checks that each one parses, and runs the
# local profile where a Docker daemon answers.
x-hil: &hil
  image: ${HIL_IMAGE:-brake-hil:latest}
  build:
    context: .
    network: host
    args:
      BASE: ${HIL_BASE:-python:3.11-slim}
  network_mode: host
  cap_add: [SYS_NICE]
  stop_signal: SIGINT
  stop_grace_period: 10s
  environment:
    HIL_NO_FIFO: "${HIL_NO_FIFO:-0}"

services:
  # ---------------------------------------------------------------- profile vcan: the host's vcan0
  vcan-recorder:
    <<: *hil
    profiles: [vcan]
    command: ["hil", "record", "-i", "socketcan", "-c", "vcan0", "--out", "/runs/candump.log"]
    volumes:
      - ${HIL_RUNS:-./runs}:/runs

  vcan-plant:
    <<: *hil
    profiles: [vcan]
    command: ["hil", "plant", "-i", "socketcan", "-c", "vcan0", "--scenario", "tracking"]
    depends_on: [vcan-recorder]

  vcan-ecu:
    <<: *hil
    profiles: [vcan]
    command: ["hil", "ecu", "-i", "socketcan", "-c", "vcan0", "--controller", "smc-lpd", "--channels", "3"]
    depends_on: [vcan-recorder]

  # ---------------------------------------------------------------- profile local: the project's local bus
  bus:
    <<: *hil
    profiles: [local]
    command: ["hil", "bus", "--port", "${HIL_BUS_PORT:-29536}"]

  recorder:
    <<: *hil
    profiles: [local]
    command: ["hil", "record", "--bus", "local", "-c", "127.0.0.1:${HIL_BUS_PORT:-29536}",
              "--out", "/runs/candump.log"]
    volumes:
      - ${HIL_RUNS:-./runs}:/runs
    depends_on: [bus]

  plant:
    <<: *hil
    profiles: [local]
    command: ["hil", "plant", "--bus", "local", "-c", "127.0.0.1:${HIL_BUS_PORT:-29536}",
              "--scenario", "tracking", "--duration", "6"]
    depends_on: [recorder]

  ecu:
    <<: *hil
    profiles: [local]
    command: ["hil", "ecu", "--bus", "local", "-c", "127.0.0.1:${HIL_BUS_PORT:-29536}",
              "--controller", "smc-lpd", "--channels", "3"]
    depends_on: [recorder]
