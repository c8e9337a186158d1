"""docker-compose.yml (no Docker daemon here): it parses, and every service's command is
accepted by the argument parser of the entry point it runs, with one run and one router."""
from __future__ import annotations

from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")

from edge_agent.__main__ import build_parser as agent_parser  # noqa: E402
from physics_server.__main__ import build_parser as physics_parser  # noqa: E402
from supervisor.__main__ import build_parser as supervisor_parser  # noqa: E402
from supervisor.runtime.router import build_parser as router_parser  # noqa: E402

COMPOSE = Path(__file__).resolve().parents[1] / "docker-compose.yml"
PARSERS = {"supervisor.runtime.router": router_parser, "physics_server": physics_parser, "edge_agent": agent_parser,
           "supervisor": supervisor_parser}


@pytest.fixture(scope="module")
def services() -> dict:
    return yaml.safe_load(COMPOSE.read_text())["services"]


def parsed(service: dict):
    command = service["command"]
    assert command[:2] == ["python", "-m"], command
    return command[2], PARSERS[command[2]]().parse_args(command[3:])


def test_every_component_is_a_service_and_its_command_parses(services):
    modules = {name: parsed(svc)[0] for name, svc in services.items()}
    assert sorted(modules.values()) == sorted(PARSERS)


def test_services_share_one_run_and_reach_the_router(services):
    args = {parsed(svc)[0]: parsed(svc)[1] for svc in services.values()}
    router = args.pop("supervisor.runtime.router")
    port = router.listen[0].rsplit(":", 1)[1]
    assert {a.run for a in args.values()} == {"demo"}
    for module, a in args.items():
        assert a.connect == [f"tcp/router:{port}"], module
    assert args["physics_server"].scene == args["supervisor"].scene


def test_agents_service_scales_to_the_scene_roster(services):
    from physics_server.scenes import load_scene
    agents = services["agents"]
    module, a = parsed(agents)
    assert a.any_free_edge or a.all_of_run
    scene = load_scene(parsed(services["physics"])[1].scene)
    if a.any_free_edge:
        assert agents["deploy"]["replicas"] == len(scene.tunable)


def test_a_wrong_option_would_be_caught():
    with pytest.raises(SystemExit):
        agent_parser().parse_args(["--edge", "0"])  # --run is required


def test_every_service_builds_from_the_dockerfile_that_installs_the_package(services):
    root = COMPOSE.parent
    for name, svc in services.items():
        assert (root / svc["build"] / "Dockerfile").is_file(), name
    lines = [ln.split() for ln in (root / "Dockerfile").read_text().splitlines() if ln and not ln.startswith("#")]
    copied = {ln[1] for ln in lines if ln[0] == "COPY"}
    assert {"pyproject.toml", "physics_server", "edge_agent", "supervisor"} <= copied
    assert any(ln[0] == "RUN" and "pip" in ln and "install" in ln for ln in lines)
    # what the services run is what the package provides
    assert all((root / module.split(".")[0]).is_dir() for module in PARSERS)
