"""docker-compose.yml (no Docker here): its services' commands parse with their entry points'
argument parsers and use, as they are, the files the README's `clnet security init` line
writes; and, as root with `ip netns`, the services run as the processes compose would
start (each in its working directory with its volumes as directories, in a network
namespace of the test's own where the service names resolve, readiness by the file's
healthchecks), twice: both runs train, the second a new run beside the first's record."""
from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Mapping

import pytest

yaml = pytest.importorskip("yaml")

from edge_agent.__main__ import build_parser as agent_parser  # noqa: E402
from physics_server.__main__ import build_parser as physics_parser  # noqa: E402
from supervisor.__main__ import build_parser as supervisor_parser  # noqa: E402
from supervisor.runtime.router import build_parser as router_parser  # noqa: E402
from supervisor.watch.probe import build_parser as probe_parser  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
PARSERS = {"supervisor.runtime.router": router_parser, "physics_server": physics_parser, "edge_agent": agent_parser,
           "supervisor": supervisor_parser}
INIT_LINE = re.compile(r"^[#\s]*(clnet security init [^#\n]*?)\s*(#.*)?$", re.M)


# ---------------------------------------------------------------- compose's own rules, as far as this file uses them
def interpolate(value, env: Mapping[str, str]):
    """Compose's variable substitution: ``$$`` is a ``$``, ``${VAR:-default}``, ``${VAR}``."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def one(m: re.Match) -> str:
        if m.group(0) == "$$":
            return "$"
        name, default = m.group(1), m.group(3)
        return env.get(name) or (default if default is not None else "")
    return re.sub(r"\$\$|\$\{([A-Za-z_][A-Za-z0-9_]*)(:-([^}]*))?\}", one, value)


def load(env: Mapping[str, str] = {}) -> dict:  # noqa: B006 (read only)
    return interpolate(yaml.safe_load(COMPOSE.read_text()), env)["services"]


def entry_argv(service: dict) -> list[str]:
    """The ``python -m MODULE ...`` a service runs (from its ``sh -c`` script's ``exec``)."""
    command = service["command"]
    if command[0] == "sh":
        script = command[2]
        command = shlex.split(script[script.index("exec python") + len("exec "):])
        command = [a for a in command if not a.startswith("$")]  # the script's own variables
    return command


@pytest.fixture(scope="module")
def services() -> dict:
    return load()


def parsed(service: dict):
    command = entry_argv(service)
    assert command[:2] == ["python", "-m"], command
    return command[2], PARSERS[command[2]]().parse_args(command[3:])


def components(services: dict) -> dict:
    return {name: svc for name, svc in services.items() if name != "prepare"}


def scene_of(args) -> str:
    """SCENE or --scene SCENE (supervisor.cli.options.resolve_scene)."""
    return args.scene or getattr(args, "scene_option", None)


def readme_line() -> list[str]:
    lines = [m.group(1) for m in INIT_LINE.finditer((ROOT / "README.md").read_text())]
    assert len(lines) == 1, lines
    return shlex.split(lines[0])


@pytest.fixture(scope="module")
def security_set(tmp_path_factory) -> Path:
    """The files the README's `clnet security init` line writes, in a compose project directory."""
    project = tmp_path_factory.mktemp("compose-project")
    write_security(project)
    return project / "security"


def write_security(project: Path) -> None:
    from supervisor.cli import main as clnet
    argv = readme_line()
    assert argv[:4] == ["clnet", "security", "init", "security"], argv
    here = os.getcwd()
    os.chdir(project)  # the line is run beside docker-compose.yml
    try:
        assert clnet(argv[1:]) == 0
    finally:
        os.chdir(here)


def in_container(service: dict, path: str) -> tuple[str, str]:
    """(volume source, path below it) of a relative ``path`` in the service's working directory."""
    full = f"{service['working_dir']}/{path}"
    for volume in service["volumes"]:
        source, target = volume.split(":")[:2]
        if full.startswith(target + "/"):
            return source, full[len(target) + 1:]
    raise AssertionError(f"{path} is on no volume of the service: {service['volumes']}")


def config_of(service: dict, security_set: Path) -> dict:
    command = entry_argv(service)
    source, rest = in_container(service, command[command.index("--config") + 1])
    assert source == "./security" and any(v == f"{source}:{service['working_dir']}/security:ro"
                                          for v in service["volumes"])
    return json.loads((security_set / rest).read_text())


# ---------------------------------------------------------------- the file, read
def test_the_readme_and_the_file_say_the_same_security_line():
    header = [m.group(1) for m in INIT_LINE.finditer(COMPOSE.read_text())]
    assert [shlex.split(h) for h in header] == [readme_line()]


def test_every_component_is_a_service_and_its_command_parses(services):
    modules = {name: parsed(svc)[0] for name, svc in components(services).items()}
    assert set(modules.values()) == set(PARSERS)
    for name, svc in services.items():
        check = svc.get("healthcheck", {}).get("test")
        if check and check[1:4] == ["python", "-m", "supervisor.watch.probe"]:
            probe_parser().parse_args(check[4:])


def test_services_share_one_run_and_reach_the_router_by_its_service_name(services, security_set):
    args = {name: parsed(svc)[1] for name, svc in components(services).items()}
    assert {a.run for name, a in args.items() if name != "router"} == {"demo"}
    router = config_of(services["router"], security_set)
    assert router["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"] and "7447:7447" in services["router"]["ports"]
    # the users file as the router's container sees it (relative to its working directory)
    source, rest = in_container(services["router"], router["transport"]["auth"]["usrpwd"]["dictionary_file"])
    assert source == "./security" and (security_set / rest).is_file()
    for name, svc in components(services).items():
        if name != "router":
            assert args[name].connect is None, name  # from its file
            assert config_of(svc, security_set)["connect"]["endpoints"] == ["tcp/router:7447"], name
    assert scene_of(args["physics"]) == scene_of(args["supervisor"]) == "symmetry-sim"
    # the record and every state file on the host (./runs), inside the run's record
    assert in_container(services["supervisor"], args["supervisor"].out) == ("./runs", "demo")
    for name in [n for n in args if n.startswith(("agent", "physics"))]:
        assert in_container(services[name], args[name].state_dir) == ("./runs", "demo/state"), name


def test_every_service_has_its_own_role(services, security_set):
    """The router's file holds the access control; each component logs in as its own user."""
    router = config_of(services["router"], security_set)
    acl = router["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    users = {s["id"]: s["usernames"][0] for s in acl["subjects"]}
    seen = set()
    for name, svc in components(services).items():
        if name == "router":
            continue
        module, a = parsed(svc)
        user = config_of(svc, security_set)["transport"]["auth"]["usrpwd"]["user"]
        expected = {"physics_server": "physics", "supervisor": "supervisor"}.get(module) or f"agent-{a.edge}"
        assert user == expected and user in users.values(), name
        seen.add(user)
    assert len(seen) == len(components(services)) - 1  # nobody shares a user


def test_one_agent_service_per_tunable_edge_and_readiness_by_healthchecks(services):
    from physics_server.scenes import load_scene
    scene = load_scene(scene_of(parsed(services["physics"])[1]))
    agents = {name: parsed(svc)[1].edge for name, svc in components(services).items()
              if parsed(svc)[0] == "edge_agent"}
    assert sorted(agents.values()) == sorted(str(int(e)) for e in scene.tunable)
    for name, edge in agents.items():  # each agent's probe asks for its own token
        assert services[name]["healthcheck"]["test"][-1] == f"agents/{edge}"
    assert services["physics"]["healthcheck"]["test"][-1] == "alive/physics"
    waits = services["supervisor"]["depends_on"]
    assert set(waits) == set(components(services)) - {"supervisor", "router"}
    assert {w["condition"] for w in waits.values()} == {"service_healthy"}
    for name, svc in components(services).items():
        if name != "supervisor":
            assert "healthcheck" in svc, name
        for dep, cond in svc.get("depends_on", {}).items():
            assert cond["condition"] in ("service_healthy", "service_completed_successfully"), (name, dep)


# ---------------------------------------------------------------- the agent image: msgpack and zenoh, nothing else
AGENT_IMAGE_PACKAGES = {"msgpack", "zenoh", "edge_agent", "supervisor", "physics_server", "clnet"}
LEAN_PYTHON = (  # `python -m MODULE ...` as in the agent image: an import beyond what it installs fails
    "import importlib.abc, runpy, sys\n"
    "allowed = set(sys.stdlib_module_names) | %r\n"
    "class AgentImage(importlib.abc.MetaPathFinder):\n"
    "    def find_spec(self, name, path=None, target=None):\n"
    "        if name.split('.')[0] not in allowed:\n"
    "            raise ImportError(f'{name} is not installed in the agent image')\n"
    "sys.meta_path.insert(0, AgentImage())\n"
    "runpy.run_module(sys.argv.pop(1), run_name='__main__', alter_sys=True)\n" % AGENT_IMAGE_PACKAGES)


def target_of(service: dict) -> str:
    build = service["build"]
    return build.get("target", "") if isinstance(build, dict) else ""


def lean(argv: list[str]) -> list[str]:
    """``python -m MODULE ARGS`` run as the agent image would run it (shell commands as they are)."""
    if argv[:2] != ["python", "-m"]:
        return argv
    return ["python", "-c", LEAN_PYTHON, *argv[2:]]


def dockerfile_stages() -> dict[str, list[list[str]]]:
    """Each ``FROM ... AS name`` stage's instruction lines, split into words."""
    stages: dict[str, list[list[str]]] = {}
    current: list[list[str]] = []
    for line in (ROOT / "Dockerfile").read_text().splitlines():
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        if words[0] == "FROM":
            current = stages.setdefault(words[-1], [])
        current.append(words)
    return stages


def test_the_agent_image_installs_the_agent_extra_and_nothing_more():
    import tomllib
    extra = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["agent"]
    run = [w for ln in dockerfile_stages()["agent"] if ln[0] == "RUN" for w in ln]
    assert "--no-deps" in run  # the package's own code without its numerics
    installed = {w.strip('"') for w in run if w.startswith('"')}
    assert installed == set(extra), (installed, extra)


def run_lean(argv: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}"}
    return subprocess.run(lean(argv), capture_output=True, text=True, timeout=60, env=env)


def test_agents_router_and_probes_run_in_the_agent_image(services):
    """Every service of the agent target starts (its ``--help``, then its healthcheck's probe)
    with only what that image installs: no numpy, scipy or MKL on a board."""
    lean_ones = [n for n, svc in services.items() if target_of(svc) == "agent"]
    assert {"router", "agent-0", "agent-4"} <= set(lean_ones)
    assert {n for n, svc in services.items() if target_of(svc) == "full"} == {"physics", "supervisor"}
    for name in lean_ones:
        svc = services[name]
        argvs = [svc["command"], svc.get("healthcheck", {}).get("test", [])[1:]]
        for argv in (a for a in argvs if a[:2] == ["python", "-m"]):  # (prepare: mkdir and mv; router: a socket)
            done = run_lean(argv + ["--help"])
            assert done.returncode == 0 and "usage:" in done.stdout, (name, argv, done.stderr[-2000:])
    numeric = run_lean(["python", "-m", "physics_server.energy"])  # numpy at its top
    assert numeric.returncode != 0 and "not installed in the agent image" in numeric.stderr  # the check can fail


def test_the_image_leaves_the_secrets_and_runs_out(services):
    ignored = [ln.strip() for ln in (ROOT / ".dockerignore").read_text().splitlines()
               if ln.strip() and not ln.startswith("#")]
    assert "security" in ignored and "runs" in ignored
    lines = [ln.split() for ln in (ROOT / "Dockerfile").read_text().splitlines() if ln and not ln.startswith("#")]
    copied = {ln[1] for ln in lines if ln[0] == "COPY"}
    assert {"pyproject.toml", "physics_server", "edge_agent", "supervisor", "clnet"} <= copied
    assert not any("security" in c for c in copied)
    assert any(ln[0] == "RUN" and "pip" in ln and "install" in ln for ln in lines)
    stages = dockerfile_stages()
    for name, svc in services.items():
        assert (ROOT / svc["build"]["context"] / "Dockerfile").is_file(), name
        assert target_of(svc) in stages, name


def test_the_compose_preset_refuses_another_run_id(tmp_path, capsys):
    from supervisor.cli import main as clnet
    assert clnet(["security", "init", str(tmp_path / "s"), "--scene", "symmetry-sim", "--compose", "--run", "r1"]) == 2
    assert "docker-compose.yml runs run demo" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


# ---------------------------------------------------------------- the file, run twice
NEEDS_NETNS = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None, reason="needs root and ip netns")


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@pytest.fixture
def namespace(services):
    """A network namespace with loopback up whose /etc/hosts (``ip netns exec`` mounts
    /etc/netns/<ns>/hosts there) gives every service name 127.0.0.1."""
    ns = f"clnetc{os.getpid() % 100000}"
    etc = Path("/etc/netns") / ns
    ip("netns", "add", ns)
    try:
        ip("netns", "exec", ns, "ip", "link", "set", "lo", "up")
        etc.mkdir(parents=True)
        etc.joinpath("hosts").write_text("127.0.0.1 localhost " + " ".join(services) + "\n")
        yield ns
    finally:
        shutil.rmtree(etc, ignore_errors=True)
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


class Compose:
    """`docker compose up` as processes: services in the order their ``depends_on`` says,
    each started once its dependencies' conditions hold (healthy: the healthcheck's command
    exits 0; completed: exit status 0), in ``ip netns exec NS``, in its own working directory
    where each volume target is a link to the project's directory. Stopped by pid."""

    def __init__(self, project: Path, ns: str, env: Mapping[str, str]):
        self.project, self.ns = project, ns
        self.services = load(env)
        self.env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}"}
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs = project / "logs"
        self.logs.mkdir(exist_ok=True)

    def container(self, name: str) -> Path:
        svc = self.services[name]
        root = self.project / "containers" / name
        shutil.rmtree(root, ignore_errors=True)
        work = root / svc["working_dir"].lstrip("/")
        for volume in svc.get("volumes", []):
            source, target = volume.split(":")[:2]
            host = (self.project / source).resolve()
            host.mkdir(parents=True, exist_ok=True)  # as Docker makes a missing bind source
            link = root / target.lstrip("/")
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(host)
        work.mkdir(parents=True, exist_ok=True)
        return work

    def _run(self, name: str, argv: list[str], **kw) -> subprocess.Popen:
        env = {**self.env, **{k: str(v) for k, v in (self.services[name].get("environment") or {}).items()}}
        if target_of(self.services[name]) == "agent":
            argv = lean(argv)
        return subprocess.Popen(["ip", "netns", "exec", self.ns, *argv], cwd=self.cwd[name], env=env,
                                stdin=subprocess.DEVNULL, start_new_session=True, **kw)

    def healthy(self, name: str) -> bool:
        check = self.services[name]["healthcheck"]
        test = check["test"]
        assert test[0] == "CMD", test
        deadline = time.monotonic() + 2.0 * int(check["retries"]) + 10
        while time.monotonic() < deadline:
            if self.procs[name].poll() not in (None, 0):
                return False
            probe = self._run(name, test[1:], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                if probe.wait(timeout=float(check["timeout"].rstrip("s")) + 20) == 0:
                    return True
            except subprocess.TimeoutExpired:  # as compose, a check that hangs counts as failed
                os.killpg(probe.pid, signal.SIGKILL)
                probe.wait()
            time.sleep(0.5)
        return False

    def ready(self, name: str, condition: str) -> bool:
        if condition == "service_completed_successfully":
            return self.procs[name].wait(timeout=60) == 0
        if condition == "service_healthy":
            return self.healthy(name)
        return True

    def up(self, cut_after_rows: int = 0) -> int:
        """Every service started; the supervisor's exit status (``cut_after_rows``: SIGKILL
        it once its record holds that many steps, as a crash would)."""
        order = topological(self.services)
        self.cwd = {name: self.container(name) for name in order}
        for name in order:
            for dep, cond in (self.services[name].get("depends_on") or {}).items():
                assert self.ready(dep, cond["condition"]), f"{dep} not {cond['condition']}: {self.log(dep)}"
            log = open(self.logs / f"{name}.log", "ab")
            self.procs[name] = self._run(name, list(self.services[name]["command"]), stdout=log, stderr=log)
            log.close()
        if cut_after_rows:
            self.cut(cut_after_rows)
        return self.procs["supervisor"].wait(timeout=180)

    def cut(self, rows: int) -> None:
        steps = self.project / "runs" / "demo" / "steps.jsonl"
        sup = self.procs["supervisor"]
        while sup.poll() is None:
            if steps.exists() and steps.read_text().count("\n") >= rows:
                os.killpg(sup.pid, signal.SIGKILL)
                return
            time.sleep(0.005)

    def log(self, name: str) -> str:
        path = self.logs / f"{name}.log"
        return path.read_text(errors="replace")[-3000:] if path.exists() else ""

    def down(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)


def topological(services: dict) -> list[str]:
    order: list[str] = []

    def visit(name: str, path: tuple = ()) -> None:
        assert name not in path, f"depends_on cycle {path + (name,)}"
        if name in order:
            return
        for dep in services[name].get("depends_on") or {}:
            visit(dep, path + (name,))
        order.append(name)
    for name in services:
        visit(name)
    return order


def compose_up(project: Path, ns: str, env: Mapping[str, str] = {}, cut_after_rows: int = 0  # noqa: B006
               ) -> tuple[int, str]:
    compose = Compose(project, ns, env)
    try:
        code = compose.up(cut_after_rows)
        return code, compose.log("supervisor")
    finally:
        compose.down()


@NEEDS_NETNS
@pytest.mark.slow
@pytest.mark.netns
def test_compose_up_twice_trains_twice_and_resume_is_asked_for(namespace, tmp_path):
    from supervisor.pytest_plugin import inproc_summary
    write_security(tmp_path)  # the README's line, beside the compose file
    ref = inproc_summary("symmetry-sim", steps=10, seed=0)  # the supervisor's default seed
    records = []
    for up in (1, 2):
        code, log = compose_up(tmp_path, namespace)
        assert code == 0, log
        summary = json.loads((tmp_path / "runs" / "demo" / "summary.json").read_text())
        assert summary["steps"] == 10 and summary["L_final"] == ref["L_final"], up  # it trained, as in process
        records.append(sorted(p.name for p in (tmp_path / "runs").iterdir()))
    # the second up was a new run: the first's record moved aside, whole, with its state
    assert records[0] == ["demo"]
    old = [name for name in records[1] if name != "demo"]
    assert len(old) == 1 and old[0].startswith("demo-")
    first = json.loads((tmp_path / "runs" / old[0] / "summary.json").read_text())
    assert first["steps"] == 10 and (tmp_path / "runs" / old[0] / "state").is_dir()
    # CLNET_RESUME=1: the last run is gone on with, not moved; a finished one is said to be so
    code, log = compose_up(tmp_path, namespace, {"CLNET_RESUME": "1"})
    assert code == 2 and "has finished" in log, log
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == records[1]


def _prepare(project: Path, env: Mapping[str, str]) -> list[str]:
    """The prepare service's command, run in a project directory as its container would
    (its working directory holding ./runs); the runs there afterwards."""
    svc = load(env)["prepare"]
    (project / "runs").mkdir(exist_ok=True)
    full = {**os.environ, **{k: str(v) for k, v in svc["environment"].items()}}
    subprocess.run(svc["command"], cwd=project, env=full, check=True, capture_output=True)
    return sorted(p.name for p in (project / "runs").iterdir())


def test_a_new_run_moves_the_last_record_aside_and_resume_keeps_it(tmp_path):
    assert _prepare(tmp_path, {}) == []  # the first up: nothing to move
    (tmp_path / "runs" / "demo" / "state").mkdir(parents=True)
    (tmp_path / "runs" / "demo" / "summary.json").write_text("{}")
    assert _prepare(tmp_path, {"CLNET_RESUME": "1"}) == ["demo"]  # go on with it: left as it is
    moved = _prepare(tmp_path, {})
    assert len(moved) == 1 and moved[0].startswith("demo-")  # a new run: the last one's record aside, whole
    assert (tmp_path / "runs" / moved[0] / "summary.json").exists() and (tmp_path / "runs" / moved[0] / "state").is_dir()
    supervisor = load({"CLNET_RESUME": "1"})["supervisor"]
    assert supervisor["environment"] == {"CLNET_RESUME": "1"} and "$resume" in supervisor["command"][2]


@NEEDS_NETNS
@pytest.mark.slow
@pytest.mark.netns
def test_compose_resumes_a_run_cut_short_when_asked(namespace, tmp_path):
    from supervisor.pytest_plugin import inproc_summary
    write_security(tmp_path)
    code, log = compose_up(tmp_path, namespace, cut_after_rows=2)  # the supervisor dies mid-run
    record = tmp_path / "runs" / "demo"
    assert code == -signal.SIGKILL and not (record / "summary.json").exists(), log
    cut = (record / "steps.jsonl").read_text().count("\n")
    assert 2 <= cut < 10
    code, log = compose_up(tmp_path, namespace, {"CLNET_RESUME": "1"})
    assert code == 0, log
    summary = json.loads((record / "summary.json").read_text())
    ref = inproc_summary("symmetry-sim", steps=10, seed=0)
    assert summary["steps"] == 10 and summary["L_final"] == ref["L_final"]  # the uninterrupted run's L, to the bit
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["demo"]  # gone on with, in place
