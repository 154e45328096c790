# The plan of compose.yml as Ray tasks: a Ray head, a Ray worker and a `dynamem eval --ray` driver (it alone
# writes runs/compose-ray); the Ray workers reach the server through compose.yml's router.
#   docker compose -f docker/compose.yml -f docker/compose.ray.yml up --build router server rayhead rayworker raydriver
# Checked by tests/test_docker_compose.py (merged with compose.yml); not run here (docker/README.md).
x-ray-image: &ray-image
  build: { context: .., dockerfile: docker/Dockerfile, target: runtime, args: { EXTRAS: "sim,torch,ray" } }
  image: dynamem:ray

services:
  rayhead:
    <<: *ray-image
    entrypoint: ["ray"]
    command: ["start", "--head", "--port", "6379", "--num-cpus", "1", "--block"]
  rayworker:
    <<: *ray-image
    entrypoint: ["ray"]
    command: ["start", "--address", "rayhead:6379", "--num-cpus", "2", "--block"]
    depends_on: [rayhead]
  raydriver:
    <<: *ray-image
    command: ["eval", "--policy", "scripted", "--tasks", "PickPlace", "PressButtonN", "--episodes-per-task", "4",
              "--seeds", "100-103", "--ray", "rayhead:6379", "--ray-connect", "tcp/router:7447",
              "--connect", "tcp/router:7447", "-o", "/runs/compose-ray"]
    volumes: ["../runs:/runs"]
    depends_on: [rayworker, server]
