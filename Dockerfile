# The service in a container: `docker build -t detr-pose .` then
#   docker run -p 8080:8080 -v $PWD/token:/run/secrets/detr-pose-token:ro detr-pose
# The image holds one static-enough binary (the shipped model is inside it) on a slim Debian.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin detr-pose

FROM debian:bookworm-slim
COPY --from=build /src/target/release/detr-pose /usr/local/bin/detr-pose
USER nobody
EXPOSE 8080
# Reachable from outside the container, so the token is required; mount it as a secret.
ENTRYPOINT ["detr-pose", "serve", "--bind", "0.0.0.0:8080", "--token-file", "/run/secrets/detr-pose-token"]
