# Router + policy server + two sharded rollout clients on one Docker network:
#   docker compose -f docker/compose.yml up --build
# and the same plan on a Ray cluster: docker/compose.ray.yml adds a Ray head, a Ray worker and the driver.
# Inside the compose network the router listens on the container interface (not loopback): that is the one
# place a non-loopback bind is intended. Add TLS / user-password with --zenoh-config (zenoh_config in
# configs/server_example.toml). tests/test_docker_compose.py parses this file and every service's command with
# dynamem's own argument parser; nothing here has been run with a container runtime (docker/README.md).
x-image: &image
  build: { context: .., dockerfile: docker/Dockerfile, target: runtime }
  image: dynamem:latest

services:
  router:
    <<: *image
    command: ["router", "--listen", "tcp/router:7447"]
  server:
    <<: *image
    command: ["serve", "scripted", "--memory", "dynamem", "--listen", "tcp/server:7448",
              "--connect", "tcp/router:7447"]
    depends_on: [router]
  shard0:
    <<: *image
    command: ["eval", "--policy", "scripted", "--tasks", "PickPlace", "PressButtonN", "--episodes-per-task", "4",
              "--seeds", "100-103", "--shard", "0/2", "--connect", "tcp/router:7447", "-o", "/runs/compose"]
    volumes: ["../runs:/runs"]
    depends_on: [server]
  shard1:
    <<: *image
    command: ["eval", "--policy", "scripted", "--tasks", "PickPlace", "PressButtonN", "--episodes-per-task", "4",
              "--seeds", "100-103", "--shard", "1/2", "--connect", "tcp/router:7447", "-o", "/runs/compose"]
    volumes: ["../runs:/runs"]
    depends_on: [server]

