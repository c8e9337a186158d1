# One image for every clnet component (router, physics server, supervisor, agents);
# docker-compose.yml picks the entry point per service.
FROM python:3.11-slim
WORKDIR /clnet
COPY pyproject.toml README.md ./
COPY physics_server ./physics_server
COPY edge_agent ./edge_agent
COPY supervisor ./supervisor
RUN pip install --no-cache-dir .
