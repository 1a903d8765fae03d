# One machine (or one Docker host) running the cloud side of a fleet on Zenoh's router mesh:
# a cloud router, two ingest shards splitting the fleet by key expression (each with its own
# store on the shared volume and its own fine-tuning worker) and a site router for devices.
#
# Prerequisites (on the host, from the repository root):
#   cargo build --release -p exo-cloud -p exo-edge -p exo-router && make venv
#   deploy/pki/issue.sh ca deploy/pki/out
#   deploy/pki/issue.sh router deploy/pki/out cloud-router DNS:cloud-router
#   deploy/pki/issue.sh router deploy/pki/out site-router DNS:site-router DNS:localhost
#   deploy/pki/issue.sh cloud deploy/pki/out cloud
#   target/release/exo-cloud keys gen --dir deploy/pki/out/keys
#   target/release/exo-router acl --devices deploy/fleet/devices.example.json5 \
#     --base deploy/zenoh/site-router.json5 --out deploy/pki/out/site-router.json5
# then `docker compose -f deploy/compose.yaml up`. Devices connect to tls/<host>:7447.
x-exo: &exo
  image: debian:bookworm-slim
  restart: unless-stopped
  environment:
    RUST_LOG: info
    EXO_VENV: /opt/exo/venv
  volumes:
    - ../target/release:/opt/exo/bin:ro
    - ../.venv:/opt/exo/venv:ro
    - ../edge/models:/opt/exo/models:ro
    - ./pki/out:/etc/exo/pki:ro
    - ./pki/out/keys:/etc/exo/keys:ro
    - ./zenoh:/etc/exo/zenoh:ro
    - ./cloud:/etc/exo/cloud:ro
    - store:/srv/exo

services:
  cloud-router:
    <<: *exo
    command: /opt/exo/bin/exo-router serve --config /etc/exo/zenoh/cloud-router.json5
  site-router:
    <<: *exo
    # The generated config (ACL for the inventory's devices); it connects to the cloud router.
    command: >
      /opt/exo/bin/exo-router serve --config /etc/exo/pki/site-router.json5
      --connect tls/cloud-router:7448
    ports: ["7447:7447"]
    depends_on: [cloud-router]
  shard-a:
    <<: *exo
    command: /opt/exo/bin/exo-cloud serve --config /etc/exo/cloud/shard-a.json5 --connect tls/cloud-router:7448
    depends_on: [cloud-router]
  shard-b:
    <<: *exo
    command: /opt/exo/bin/exo-cloud serve --config /etc/exo/cloud/shard-b.json5 --connect tls/cloud-router:7448
    depends_on: [cloud-router]

volumes:
  store: {}
