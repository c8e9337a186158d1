# clnet over Zenoh: a router, the physics server, the supervisor and a scalable agents
# service, with the same entry points as on one host (`python -m ...`, see README).
#
#   docker compose up --scale agents=5        # symmetry-sim has 5 tunable edges
#
# The image is this package installed (Dockerfile beside this file: `docker compose build`
# makes it; CLNET_IMAGE names another). Each agents replica holds one
# edge nobody holds yet (--any-free-edge); for a large network give one replica many
# edges instead (--all-of-run, or --edges 0,1,2,...). Authentication and TLS: mount a
# Zenoh json5 file and pass --config (docs/SECURITY.md). tests/test_compose.py checks that
# every command below parses with the component's own argument parser.

x-clnet: &clnet
  image: ${CLNET_IMAGE:-clnet:latest}
  build: .
  restart: on-failure
  depends_on: [router]

services:
  router:
    image: ${CLNET_IMAGE:-clnet:latest}
    build: .
    command: ["python", "-m", "supervisor.runtime.router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]

  physics:
    <<: *clnet
    command: ["python", "-m", "physics_server", "--scene", "symmetry-sim", "--run", "demo",
              "--connect", "tcp/router:7447"]

  agents:
    <<: *clnet
    command: ["python", "-m", "edge_agent", "--any-free-edge", "--run", "demo",
              "--connect", "tcp/router:7447", "--state-dir", "/state"]
    volumes: ["agent-state:/state"]
    deploy:
      replicas: 5

  supervisor:
    <<: *clnet
    restart: "no"
    depends_on: [router, physics, agents]
    command: ["python", "-m", "supervisor", "symmetry-sim", "--run", "demo", "--steps", "10",
              "--connect", "tcp/router:7447", "--out", "/runs/demo", "--json"]
    volumes: ["runs:/runs"]

volumes:
  agent-state:
  runs:
