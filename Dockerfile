# Two images from one file; docker-compose.yml picks the target and the entry point per service.
#   agent: the edge agents, the router and the healthchecks' probe. What a small board beside
#          a motor has: the package's code with msgpack and eclipse-zenoh only (pyproject's
#          `agent` extra), no numpy, scipy or MKL (about 60 MB of packages against 1.3 GB).
#   full (the default target): the physics server and the supervisor, the package with its
#          dependencies (MKL's PARDISO where Intel ships the wheel).
FROM python:3.11-slim AS source
WORKDIR /clnet
COPY pyproject.toml README.md ./
COPY physics_server ./physics_server
COPY edge_agent ./edge_agent
COPY supervisor ./supervisor
COPY clnet ./clnet

FROM source AS agent
RUN pip install --no-cache-dir --no-deps . && pip install --no-cache-dir "msgpack>=1.0" "eclipse-zenoh>=1.0,<2"

FROM source AS full
RUN pip install --no-cache-dir .
