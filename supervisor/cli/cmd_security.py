"""`clnet security init DIR --scene SCENE [--size N] [--seed S] [--run RUN]`: one run's users,
passwords and Zenoh configurations, for components started by hand or by docker-compose.yml.

It writes (every file mode 0600, DIR 0700; docs/SECURITY.md):

- ``users.txt``: the router's dictionary, one ``user:password`` per line (random passwords);
- ``router.json5``: the router's configuration: user/password authentication and an
  ``access_control`` block, default deny, one role per user (supervisor/security/policy.py);
- ``supervisor.json5``, ``physics.json5``, ``observer.json5``: each component's own user;
- ``agent-<edge>.json5``: one per tunable edge served alone (``python -m edge_agent --edge
  <edge>``): every edge by default, with ``--agents-per-process N`` only the edges left over;
- ``group-<id>.json5``: with ``--agents-per-process N``, one per process of N agents
  (``python -m edge_agent --edges a,b,...``; the file fixes the process's Zenoh id, which
  names its batch keys); ``agents.json5`` with ``--pool`` (``--all-of-run`` or
  ``--any-free-edge`` processes: one credential that may act as any agent of the run);
- with ``--tls``: ``ca.pem`` and the router's ``router-key.pem`` / ``router-cert.pem``
  (clients check the router; they are still told apart by their passwords).

Paths inside the files are DIR's absolute path, or ``--mounted-at PATH`` when the
components see DIR elsewhere (a container's read-only mount; a relative PATH is taken from
the component's working directory).

``--compose`` writes the set docker-compose.yml uses as it is: run ``demo`` (the file's),
the router listening on ``tcp/0.0.0.0:7447`` and reached by its service name
(``tcp/router:7447``), paths as the containers see them (``security/...`` from their
working directory /data, where ./security is mounted). Exit status 2 for a bad argument,
an unknown scene, or a DIR that already holds a set (unless ``--force``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional

from supervisor.cli.options import positive_int


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("security", help="users, passwords and access control of a run (Zenoh's own)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="security_command", metavar="ACTION")
    sub.required = True
    init = sub.add_parser("init", help="write one run's users file, router and component configurations")
    init.add_argument("dir", help="directory to write (created, mode 0700)")
    init.add_argument("--scene", required=True, help="scene name or scene file (its tunable edges get agents)")
    init.add_argument("--size", type=int, help="size of a generated scene (random)")
    init.add_argument("--seed", type=int, help="random: network seed (as given to the physics server)")
    init.add_argument("--run", dest="run_id", default="demo",
                      help="run id (the key namespace clnet/<run>/...), default demo")
    init.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                      help="the router's endpoint(s), default tcp/127.0.0.1:7447 (tls/... with --tls)")
    init.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                      help="where the components reach the router, default the --listen endpoint")
    init.add_argument("--agents-per-process", type=positive_int, default=1, metavar="N",
                      help="agents hosted N to a process (groups with batches), default 1")
    init.add_argument("--pool", action="store_true",
                      help="also agents.json5 for --all-of-run / --any-free-edge processes (any edge)")
    init.add_argument("--mounted-at", metavar="PATH", help="DIR as the components see it (e.g. /security)")
    init.add_argument("--tls", action="store_true", help="TLS endpoints, a CA and the router's certificate")
    init.add_argument("--force", action="store_true", help="overwrite a set already in DIR")
    init.add_argument("--compose", action="store_true",
                      help="the set docker-compose.yml uses as it is (run demo, router by its service name, "
                           "container paths)")
    init.set_defaults(run=run_init)


COMPOSE_RUN = "demo"                 # docker-compose.yml's --run
COMPOSE_LISTEN = "tcp/0.0.0.0:7447"  # the router service's
COMPOSE_CONNECT = "tcp/router:7447"  # the router by its service name
COMPOSE_MOUNT = "security"           # ./security as the containers see it from /data


def _compose_defaults(args: argparse.Namespace) -> Optional[str]:
    """``--compose``: the file's run, endpoints and mount; an error line if --run differs."""
    if args.run_id != COMPOSE_RUN:
        return f"--compose: docker-compose.yml runs run {COMPOSE_RUN}, not {args.run_id}"
    scheme = "tls" if args.tls else "tcp"
    args.listen = args.listen or [COMPOSE_LISTEN.replace("tcp/", f"{scheme}/")]
    args.connect = args.connect or [COMPOSE_CONNECT.replace("tcp/", f"{scheme}/")]
    args.mounted_at = args.mounted_at or COMPOSE_MOUNT
    return None


def run_init(args: argparse.Namespace) -> int:
    from physics_server.errors import PhysicsError
    from physics_server.scenes import load_scene
    from supervisor.runtime.launcher import agent_groups
    from supervisor.security.files import ROUTER_FILE, write_set
    from supervisor.security.policy import PolicyError, make_policy

    directory = Path(args.dir)
    problem = _compose_defaults(args) if args.compose else None
    if problem:
        print(f"clnet security init: {problem}", file=sys.stderr)
        return 2
    if (directory / ROUTER_FILE).exists() and not args.force:
        print(f"clnet security init: {directory} already holds a set ({ROUTER_FILE}); --force overwrites it",
              file=sys.stderr)
        return 2
    scheme = "tls" if args.tls else "tcp"
    listen = args.listen or [f"{scheme}/127.0.0.1:7447"]
    connect = args.connect or [ep.replace("0.0.0.0", "127.0.0.1") for ep in listen]
    for ep in listen + connect:
        if not ep.startswith(f"{scheme}/"):
            print(f"clnet security init: endpoint {ep!r} must be {scheme}/HOST:PORT"
                  f"{' (--tls)' if args.tls else ' (tls/... needs --tls)'}", file=sys.stderr)
            return 2
    try:
        scene = load_scene(args.scene, size=args.size, seed=args.seed)
        edges = [str(int(e)) for e in scene.tunable]
        # one credential a process (SECURITY.md): a group's for a process of several edges, an
        # agent's for an edge left alone; never both for one edge
        policy = make_policy(args.run_id, edges, agent_groups(edges, args.agents_per_process), pool=args.pool,
                             alone=False)
    except (PhysicsError, PolicyError, ValueError, LookupError) as exc:
        print(f"clnet security init: {exc}", file=sys.stderr)
        return 2
    hosts = sorted({ep.split("/", 1)[1].rsplit(":", 1)[0] for ep in listen + connect})
    files = write_set(directory, policy, listen, connect, args.mounted_at, args.tls, hosts)
    where = args.mounted_at or str(directory.resolve())
    print(f"clnet security init: run {args.run_id}, scene {scene.name}: {len(policy.roles)} users, "
          f"{len(files)} files in {directory} (mode 0600)")
    print(f"  router:     clnet router --config {where}/{ROUTER_FILE}")
    print(f"  physics:    python -m physics_server --scene {args.scene} --run {args.run_id} "
          f"--config {where}/physics.json5")
    print(f"  supervisor: python -m supervisor {args.scene} --run {args.run_id} --config {where}/supervisor.json5")
    for role in policy.roles.values():
        if role.kind == "agent":
            which = f"--edge {role.edges[0]}"
        elif role.kind == "group":
            which = f"--edges {','.join(role.edges)}"
        elif role.kind == "agents":
            which = "--all-of-run"
        else:
            continue
        print(f"  agent:      python -m edge_agent {which} --run {args.run_id} --config {where}/{role.user}.json5")
    if args.compose:
        print(f"  then:       docker compose up   (again: a new run, the last record moved aside in ./runs; "
              f"CLNET_RESUME=1 docker compose up goes on with it)")
        print(f"  observer:   clnet watch {args.run_id} --config {directory}/observer.json5 --connect "
              f"{scheme}/127.0.0.1:7447   (from this host, while it runs)")
        return 0
    print(f"  observer:   clnet watch {args.run_id} --config {where}/observer.json5")
    return 0
