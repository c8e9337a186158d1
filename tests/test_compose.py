"""docker-compose.yml (no Docker daemon here): it parses, every service's command is
accepted by the argument parser of the entry point it runs, with one run and one router,
and every service runs with the file `clnet security init` writes for its role (the
command in the compose file's header), mounted read-only."""
from __future__ import annotations

import json
import re
import shlex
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
    assert set(modules.values()) == set(PARSERS)


def scene_of(args) -> str:
    """SCENE or --scene SCENE (supervisor.cli.options.resolve_scene)."""
    return args.scene or getattr(args, "scene_option", None)


INIT_LINE = re.compile(r"^#\s+(clnet security init .*)$", re.M)


@pytest.fixture(scope="module")
def security_set(tmp_path_factory) -> tuple[Path, str]:
    """The files the header's `clnet security init` writes (into a temporary directory)."""
    from supervisor.cli import main as clnet
    line = INIT_LINE.search(COMPOSE.read_text())
    assert line, "docker-compose.yml says how to write its security set"
    argv = shlex.split(line.group(1))[1:]
    assert argv[:3] == ["security", "init", "security"]
    mounted = argv[argv.index("--mounted-at") + 1]
    out = tmp_path_factory.mktemp("compose-security")
    assert clnet([*argv[:2], str(out), *argv[3:]]) == 0
    return out, mounted


def config_of(service: dict, security_set) -> dict:
    directory, mounted = security_set
    command = service["command"]
    path = command[command.index("--config") + 1]
    assert path.startswith(mounted + "/"), path
    assert f"./security:{mounted}:ro" in service["volumes"]
    return json.loads((directory / path[len(mounted) + 1:]).read_text())


def test_services_share_one_run_and_reach_the_router(services, security_set):
    args = {name: parsed(svc)[1] for name, svc in services.items()}
    assert {a.run for name, a in args.items() if name != "router"} == {"demo"}
    router = config_of(services["router"], security_set)
    port = router["listen"]["endpoints"][0].rsplit(":", 1)[1]
    assert f"{port}:{port}" in services["router"]["ports"]
    for name, svc in services.items():
        if name != "router":
            assert args[name].connect is None, name  # from its file
            assert config_of(svc, security_set)["connect"]["endpoints"] == [f"tcp/router:{port}"], name
    assert scene_of(args["physics"]) == scene_of(args["supervisor"]) == "symmetry-sim"


def test_every_service_has_its_own_role(services, security_set):
    """The router's file holds the access control; each component logs in as its own user."""
    router = config_of(services["router"], security_set)
    acl = router["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert router["transport"]["auth"]["usrpwd"]["dictionary_file"].startswith(security_set[1] + "/")
    users = {s["id"]: s["usernames"][0] for s in acl["subjects"]}
    seen = set()
    for name, svc in services.items():
        if name == "router":
            continue
        module, a = parsed(svc)
        user = config_of(svc, security_set)["transport"]["auth"]["usrpwd"]["user"]
        expected = {"physics_server": "physics", "supervisor": "supervisor"}.get(module) or f"agent-{a.edge}"
        assert user == expected and user in users.values(), name
        seen.add(user)
    assert len(seen) == len(services) - 1  # nobody shares a user


def test_one_agent_service_per_tunable_edge(services):
    from physics_server.scenes import load_scene
    scene = load_scene(scene_of(parsed(services["physics"])[1]))
    edges = sorted(parsed(svc)[1].edge for svc in services.values() if parsed(svc)[0] == "edge_agent")
    assert edges == sorted(str(int(e)) for e in scene.tunable)
    assert set(services["supervisor"]["depends_on"]) == set(services) - {"supervisor"}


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
