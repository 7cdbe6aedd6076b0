# fieldpilot and a mock lab on one Docker network: the daemon flies the mock's PX4-flavour vehicle
# on the mock's NatNet rig, exactly as it would a real lab.
#   FIELDPILOT_API_TOKEN=change-me docker compose -f docker/compose.yaml up --build
#   open http://127.0.0.1:8080/   (the page asks for the token)
# The API listens on the container's network (it must, for the published port), so a token is
# required; the port is published on the host's loopback only.
name: fieldpilot

services:
  mocklab:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: fieldpilot:latest
    command: ["mock", "--natnet", "0.0.0.0:1510", "--mavlink", "udpin:0.0.0.0:14540",
              "--flavour", "px4", "--position-source", "external"]
    healthcheck:
      disable: true          # the image's check asks the daemon's API; the mock has none
    networks:
      lab:
        ipv4_address: 172.28.0.11
    restart: unless-stopped

  fieldpilot:
    image: fieldpilot:latest
    depends_on:
      - mocklab
    command: ["run", "--config", "/etc/fieldpilot/docker-mock-lab.toml",
              "--listen", "0.0.0.0:8080", "--log-dir", "/var/log/fieldpilot"]
    environment:
      FIELDPILOT_API_TOKEN: ${FIELDPILOT_API_TOKEN:?set FIELDPILOT_API_TOKEN to a secret}
      FIELDPILOT_LOG: info
    ports:
      - "127.0.0.1:8080:8080"
    volumes:
      - logs:/var/log/fieldpilot
    networks:
      lab:
        ipv4_address: 172.28.0.10
    stop_grace_period: 30s   # SIGTERM lands whatever flies before the daemon exits
    restart: unless-stopped

networks:
  lab:
    ipam:
      config:
        - subnet: 172.28.0.0/24

volumes:
  logs: {}
