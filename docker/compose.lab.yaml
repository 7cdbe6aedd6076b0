# fieldpilot in a real lab: host networking, so that NatNet multicast from Motive, unicast
# replies and the drones' MAVLink over Wi-Fi reach it as they would a process on the host.
#   cp config/lab-px4-optitrack.toml docker/lab.toml   # then edit it for your lab
#   docker compose -f docker/compose.lab.yaml up --build -d
# The API listens where lab.toml says (127.0.0.1:8080 by default: the host's loopback).
name: fieldpilot-lab

services:
  fieldpilot:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: fieldpilot:latest
    network_mode: host
    command: ["run", "--config", "/etc/fieldpilot/lab.toml", "--log-dir", "/var/log/fieldpilot"]
    environment:
      FIELDPILOT_LOG: info
      # FIELDPILOT_API_TOKEN: change-me   # needed if lab.toml listens beyond loopback
    volumes:
      - ./lab.toml:/etc/fieldpilot/lab.toml:ro
      - ./logs:/var/log/fieldpilot
    # `realtime_priority = N` in lab.toml (the loop thread SCHED_FIFO) needs an rtprio limit >= N:
    # ulimits:
    #   rtprio: 50
    stop_grace_period: 30s   # SIGTERM lands whatever flies before the daemon exits
    restart: unless-stopped
