# Router + policy server + two sharded rollout clients on one Docker network.
#   docker compose -f docker/compose.yml up --build
# Inside the compose network the router listens on the container interface (not loopback): that is the one
# place a non-loopback bind is intended. Add TLS / user-password with --zenoh-config (zenoh_config in configs/server_example.toml).
services:
  router:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["router", "--listen", "tcp/router:7447"]
  server:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["serve", "scripted", "--memory", "dynamem", "--listen", "tcp/server:7448",
              "--connect", "tcp/router:7447"]
    depends_on: [router]
  shard0:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["eval", "--policy", "scripted", "--tasks", "PickPlace", "PressButtonN", "--episodes-per-task", "4",
              "--seeds", "100-103", "--shard", "0/2", "--connect", "tcp/router:7447", "-o", "/runs/compose"]
    volumes: ["../runs:/runs"]
    depends_on: [server]
  shard1:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["eval", "--policy", "scripted", "--tasks", "PickPlace", "PressButtonN", "--episodes-per-task", "4",
              "--seeds", "100-103", "--shard", "1/2", "--connect", "tcp/router:7447", "-o", "/runs/compose"]
    volumes: ["../runs:/runs"]
    depends_on: [server]
