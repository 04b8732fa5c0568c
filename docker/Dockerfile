# a4a-server for CPU (docs/deploy.md). Three targets:
#   server (the default, last): compiles the server from this repository in BUILDER_IMAGE;
#   prebuilt: copies a binary built beforehand on a glibc-compatible machine (BINARY, a path in
#             the build context), so that CI packages the binary it has already tested;
#   runtime:  the common base of both.
# Base images are arguments so that a locally made Debian image can stand in for them; the
# runtime must be the Debian release (bookworm, glibc 2.36) the binary was linked against.
ARG BUILDER_IMAGE=rust:1.95-slim-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

FROM ${RUNTIME_IMAGE} AS runtime
# A fixed numeric uid, so that Kubernetes' runAsNonRoot can check it without a passwd lookup.
RUN useradd --uid 10001 --user-group --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin a4a \
    && mkdir -p /models \
    && chown 10001:10001 /models
# Inside a container the server has to listen beyond loopback to be reachable at all; TLS and
# tokens are the operator's choice (docs/operations.md, "Security"). NO_COLOR keeps logs plain.
ENV A4A_ADDR=0.0.0.0:50051 \
    A4A_METRICS_ADDR=0.0.0.0:9187 \
    A4A_DRAIN_TIMEOUT_SECS=10 \
    NO_COLOR=1
EXPOSE 50051 9187
VOLUME ["/models"]
USER 10001:10001
# The server is the process itself (exec form, no shell): SIGTERM starts its drain. Run it with
# an init (`docker run --init`) so that a signal during model loading is not lost on PID 1.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/a4a-server"]
# With no model configured it serves the embedded tiny pi0 and pi0.5 checkpoints; mount a model
# directory and a TOML list at /models and pass `serve --config /models/models.toml`.
CMD ["serve"]

FROM runtime AS prebuilt
ARG BINARY=target/release/a4a-server
COPY ${BINARY} /usr/local/bin/a4a-server

FROM ${BUILDER_IMAGE} AS build
WORKDIR /src
# Every workspace member's manifest and sources (cargo reads them all), and the tiny checkpoints
# server/build.rs embeds; the other fixtures are test data.
COPY Cargo.toml Cargo.lock ./
COPY proto proto
COPY models models
COPY server server
COPY client client
COPY loadtest loadtest
COPY fixtures/pi0 fixtures/pi0
RUN cargo build --release --locked -p a4a-server \
    && cp target/release/a4a-server /a4a-server

FROM runtime AS server
COPY --from=build /a4a-server /usr/local/bin/a4a-server
