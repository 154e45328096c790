# Router + policy server + two sharded rollout clients on one Docker network:
#   docker compose -f docker/compose.yml up --build
# and the same plan on a Ray cluster (a head and a worker container; the driver writes runs/compose-ray):
#   docker compose -f docker/compose.yml --profile ray up --build router server ray-head ray-worker ray-driver
# Inside the compose network the router listens on the container interface (not loopback): that is the one
# place a non-loopback bind is intended. Add TLS / user-password with --zenoh-config (zenoh_config in
# configs/server_example.toml). tests/test_docker_compose.py parses this file and every service's command with
# dynamem's own argument parser; nothing here has been run with a container runtime (docker/README.md).
x-image: &image
  build: { context: .., dockerfile: docker/Dockerfile, target: runtime }
  image: dynamem:latest
x-ray-image: &ray-image
  build: { context: .., dockerfile: docker/Dockerfile, target: runtime, args: { EXTRAS: "sim,torch,ray" } }
  image: dynamem:ray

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

  # --- profile ray: the work items as Ray tasks; the workers reach the server through the router
  ray-head:
    <<: *ray-image
    profiles: [ray]
    entrypoint: ["ray"]
    command: ["start", "--head", "--port", "6379", "--num-cpus", "1", "--block"]
  ray-worker:
    <<: *ray-image
    profiles: [ray]
    entrypoint: ["ray"]
    command: ["start", "--address", "ray-head:6379", "--num-cpus", "2", "--block"]
    depends_on: [ray-head]
  ray-driver:
    <<: *ray-image
    profiles: [ray]
    command: ["eval", "--policy", "scripted", "--tasks", "PickPlace", "PressButtonN", "--episodes-per-task", "4",
              "--seeds", "100-103", "--ray", "ray-head:6379", "--ray-connect", "tcp/router:7447",
              "--connect", "tcp/router:7447", "-o", "/runs/compose-ray"]
    volumes: ["../runs:/runs"]
    depends_on: [ray-worker, server]
