# clnet over Zenoh: a router, the physics server, the supervisor and one agent per tunable
# edge, with the same entry points as on one host (`python -m ...`, see README), each with
# its own user and role on the router (Zenoh's user/password authentication and access
# control, default deny: docs/SECURITY.md). First write the run's users, passwords and
# configurations beside this file (mounted read-only; .dockerignore keeps them out of the
# image; never commit them), then start it:
#
#   clnet security init security --scene symmetry-sim --compose
#   docker compose up
#
# `docker compose up` again starts a new run: the `prepare` service moves the last run's
# record (./runs/demo, the agents' and the physics server's state inside it) aside to
# ./runs/demo-<when>. `CLNET_RESUME=1 docker compose up` goes on with the last run instead
# (a run whose processes stopped mid-run; its record says where it got to): `prepare` then
# removes its latched halt (PROTOCOL.md section 4), the operator's decision to go on, so that
# the physics server and the agents come up (and healthy) to be resumed.
#
# Every service runs in /data, where ./security and ./runs are mounted: the paths in the
# commands and in the security files are relative to it. Readiness is by healthchecks: the
# router's port, then each component's liveliness token, probed with the observer's
# credentials (`python -m supervisor.watch.probe`, which only listens); the supervisor
# starts once every agent and the physics server are up. The record is on this host, in
# ./runs/demo (`clnet watch --record runs/demo` replays it).
#
# Two images, both from the Dockerfile beside this file (`docker compose build` makes them):
# the router, the agents and the healthchecks' probe run in `clnet-agent` (msgpack and
# zenoh only, what a board beside a motor has; CLNET_AGENT_IMAGE names another), the
# physics server and the supervisor in `clnet` (numpy, scipy, MKL; CLNET_IMAGE). symmetry-sim has 5 tunable edges (0-4), so 5 agent
# services, each with its own agent-<edge>.json5: an agent may serve only its own edge.
# For a large network host many edges per process instead (`clnet security init ...
# --agents-per-process N` writes one group-<id>.json5 per process, `--edges a,b,...`).
# tests/test_compose.py runs this file's services as processes, twice, in a network
# namespace of its own where the service names resolve.

x-clnet: &clnet
  image: ${CLNET_IMAGE:-clnet:latest}
  build: {context: ., target: full}
  working_dir: /data
  restart: on-failure
  volumes: ["./security:/data/security:ro", "./runs:/data/runs"]

x-clnet-agent: &clnet-agent
  image: ${CLNET_AGENT_IMAGE:-clnet-agent:latest}
  build: {context: ., target: agent}
  working_dir: /data
  restart: on-failure
  volumes: ["./security:/data/security:ro", "./runs:/data/runs"]

x-after-router: &after-router
  prepare: {condition: service_completed_successfully}
  router: {condition: service_healthy}

x-health: &health
  interval: 2s
  timeout: 10s
  retries: 30
  start_period: 2s

services:
  prepare:
    <<: *clnet-agent
    restart: "no"
    environment: {CLNET_RESUME: "${CLNET_RESUME:-}"}
    volumes: ["./runs:/data/runs"]
    command: ["sh", "-c", "mkdir -p runs && case \"$$CLNET_RESUME\" in 1|yes|true) rm -f runs/demo/state/demo/halted; exit 0;; esac;
               if [ -e runs/demo ]; then mv runs/demo runs/demo-$$(date +%Y%m%d-%H%M%S)-$$$$; fi"]

  router:
    <<: *clnet-agent
    depends_on:
      prepare: {condition: service_completed_successfully}
    volumes: ["./security:/data/security:ro"]
    command: ["python", "-m", "supervisor.runtime.router", "--config", "security/router.json5"]
    ports: ["7447:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"]

  physics:
    <<: *clnet
    depends_on: *after-router
    command: ["python", "-m", "physics_server", "--scene", "symmetry-sim", "--run", "demo",
              "--state-dir", "runs/demo/state", "--config", "security/physics.json5"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "supervisor.watch.probe", "--config", "security/observer.json5", "--run", "demo",
             "alive/physics"]

  agent-0:
    <<: *clnet-agent
    depends_on: *after-router
    command: ["python", "-m", "edge_agent", "--edge", "0", "--run", "demo", "--state-dir", "runs/demo/state",
              "--config", "security/agent-0.json5"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "supervisor.watch.probe", "--config", "security/observer.json5", "--run", "demo",
             "agents/0"]

  agent-1:
    <<: *clnet-agent
    depends_on: *after-router
    command: ["python", "-m", "edge_agent", "--edge", "1", "--run", "demo", "--state-dir", "runs/demo/state",
              "--config", "security/agent-1.json5"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "supervisor.watch.probe", "--config", "security/observer.json5", "--run", "demo",
             "agents/1"]

  agent-2:
    <<: *clnet-agent
    depends_on: *after-router
    command: ["python", "-m", "edge_agent", "--edge", "2", "--run", "demo", "--state-dir", "runs/demo/state",
              "--config", "security/agent-2.json5"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "supervisor.watch.probe", "--config", "security/observer.json5", "--run", "demo",
             "agents/2"]

  agent-3:
    <<: *clnet-agent
    depends_on: *after-router
    command: ["python", "-m", "edge_agent", "--edge", "3", "--run", "demo", "--state-dir", "runs/demo/state",
              "--config", "security/agent-3.json5"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "supervisor.watch.probe", "--config", "security/observer.json5", "--run", "demo",
             "agents/3"]

  agent-4:
    <<: *clnet-agent
    depends_on: *after-router
    command: ["python", "-m", "edge_agent", "--edge", "4", "--run", "demo", "--state-dir", "runs/demo/state",
              "--config", "security/agent-4.json5"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "supervisor.watch.probe", "--config", "security/observer.json5", "--run", "demo",
             "agents/4"]

  supervisor:
    <<: *clnet
    restart: "no"
    environment: {CLNET_RESUME: "${CLNET_RESUME:-}"}
    depends_on:
      physics: {condition: service_healthy}
      agent-0: {condition: service_healthy}
      agent-1: {condition: service_healthy}
      agent-2: {condition: service_healthy}
      agent-3: {condition: service_healthy}
      agent-4: {condition: service_healthy}
    command: ["sh", "-c", "case \"$$CLNET_RESUME\" in 1|yes|true) resume=--resume;; *) resume=;; esac;
               exec python -m supervisor symmetry-sim --run demo --steps 10 --config security/supervisor.json5
               --out runs/demo --json $$resume"]
