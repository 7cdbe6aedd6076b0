# fieldpilot: multi-stage build. Build from the repository root:
#   docker build -f docker/Dockerfile -t fieldpilot .
# The build stage runs the same `cargo build --release --locked` that CI (.ci/run) runs.

FROM rust:1-slim-bookworm AS build
WORKDIR /src

# Dependency layer: rebuilt only when Cargo.toml, Cargo.lock or the bench list change. Stub
# sources let cargo compile every dependency before the real code is copied in.
COPY Cargo.toml Cargo.lock ./
COPY benches ./benches
RUN mkdir -p src web \
 && echo 'fn main() {}' > src/main.rs \
 && touch src/lib.rs \
 && cargo build --release --locked \
 && rm -rf src

# The project itself.
COPY src ./src
COPY web ./web
RUN touch src/main.rs src/lib.rs \
 && cargo build --release --locked \
 && strip target/release/fieldpilot

FROM debian:bookworm-slim AS runtime
RUN useradd --system --uid 10001 --home-dir /var/lib/fieldpilot --create-home fieldpilot \
 && mkdir -p /etc/fieldpilot /var/log/fieldpilot \
 && chown fieldpilot /var/log/fieldpilot
COPY --from=build /src/target/release/fieldpilot /usr/local/bin/fieldpilot
COPY config/ /etc/fieldpilot/
USER fieldpilot
# Configuration (mount your lab's file over /etc/fieldpilot/fieldpilot.toml) and flight logs.
VOLUME ["/etc/fieldpilot", "/var/log/fieldpilot"]
ENV FIELDPILOT_LOG=info
# API; NatNet data and command ports; MAVLink (PX4 offboard link, ArduPilot/QGC-style link).
EXPOSE 8080/tcp 1510/udp 1511/udp 14540/udp 14550/udp
HEALTHCHECK --interval=10s --timeout=4s --start-period=5s --retries=3 \
  CMD ["fieldpilot", "health", "--api", "127.0.0.1:8080"]
# Inside a container the API must listen beyond loopback for a published port, and fieldpilot
# refuses that without a token: set FIELDPILOT_API_TOKEN (compose.yaml does).
ENTRYPOINT ["fieldpilot"]
CMD ["run", "--config", "/etc/fieldpilot/default.toml", "--listen", "0.0.0.0:8080", "--log-dir", "/var/log/fieldpilot"]
