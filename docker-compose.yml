# clnet over Zenoh: a router, the physics server, the supervisor and one agent per tunable
# edge, with the same entry points as on one host (`python -m ...`, see README), each with
# its own user and role on the router (Zenoh's user/password authentication and access
# control, default deny: docs/SECURITY.md). First write the run's users, passwords and
# configurations beside this file (they are mounted read-only; never commit them):
#
#   clnet security init security --scene symmetry-sim --run demo --listen tcp/0.0.0.0:7447 --connect tcp/router:7447 --mounted-at /security
#   docker compose up
#
# The image is this package installed (Dockerfile beside this file: `docker compose build`
# makes it; CLNET_IMAGE names another). symmetry-sim has 5 tunable edges (0-4), so 5 agent
# services, each with its own agent-<edge>.json5: an agent may serve only its own edge.
# For a large network host many edges per process instead (`clnet security init ...
# --agents-per-process N` writes one group-<id>.json5 per process, `--edges a,b,...`).
# tests/test_compose.py checks that every command below parses with the component's own
# argument parser and uses the file `clnet security init` writes for its role.

x-clnet: &clnet
  image: ${CLNET_IMAGE:-clnet:latest}
  build: .
  restart: on-failure
  depends_on: [router]
  volumes: ["./security:/security:ro"]

x-agent: &agent
  <<: *clnet
  volumes: ["./security:/security:ro", "agent-state:/state"]

services:
  router:
    image: ${CLNET_IMAGE:-clnet:latest}
    build: .
    command: ["python", "-m", "supervisor.runtime.router", "--config", "/security/router.json5"]
    volumes: ["./security:/security:ro"]
    ports: ["7447:7447"]

  physics:
    <<: *clnet
    command: ["python", "-m", "physics_server", "--scene", "symmetry-sim", "--run", "demo",
              "--config", "/security/physics.json5"]

  agent-0:
    <<: *agent
    command: ["python", "-m", "edge_agent", "--edge", "0", "--run", "demo", "--state-dir", "/state",
              "--config", "/security/agent-0.json5"]

  agent-1:
    <<: *agent
    command: ["python", "-m", "edge_agent", "--edge", "1", "--run", "demo", "--state-dir", "/state",
              "--config", "/security/agent-1.json5"]

  agent-2:
    <<: *agent
    command: ["python", "-m", "edge_agent", "--edge", "2", "--run", "demo", "--state-dir", "/state",
              "--config", "/security/agent-2.json5"]

  agent-3:
    <<: *agent
    command: ["python", "-m", "edge_agent", "--edge", "3", "--run", "demo", "--state-dir", "/state",
              "--config", "/security/agent-3.json5"]

  agent-4:
    <<: *agent
    command: ["python", "-m", "edge_agent", "--edge", "4", "--run", "demo", "--state-dir", "/state",
              "--config", "/security/agent-4.json5"]

  supervisor:
    <<: *clnet
    restart: "no"
    depends_on: [router, physics, agent-0, agent-1, agent-2, agent-3, agent-4]
    command: ["python", "-m", "supervisor", "symmetry-sim", "--run", "demo", "--steps", "10",
              "--config", "/security/supervisor.json5", "--out", "/runs/demo", "--json"]
    volumes: ["./security:/security:ro", "runs:/runs"]

volumes:
  agent-state:
  runs:
