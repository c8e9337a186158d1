"""Zenoh's own user/password authentication on the router (docs/SECURITY.md).

With usrpwd on the router's config file, components given valid credentials in their
config files train normally; a client with wrong or no credentials can neither join the
roster (an agent exits non-zero) nor open a session to put a Configure (set a rest length).
"""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
import zenoh

from supervisor.runtime.launcher import Stack

USERS = {"clnet": "correct-horse", "observer": "battery-staple"}


def write_config(path, mode: str, **usrpwd) -> str:
    conf = {"mode": mode, "scouting": {"multicast": {"enabled": False}},
            "transport": {"auth": {"usrpwd": usrpwd}}}
    if mode == "router":
        conf["listen"] = {"endpoints": ["tcp/127.0.0.1:0"]}
    path.write_text(json.dumps(conf, indent=2))  # JSON is json5
    return str(path)


def client_config(path, endpoint: str, user=None, password=None) -> str:
    conf = {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}}}
    if user is not None:
        conf["transport"] = {"auth": {"usrpwd": {"user": user, "password": password}}}
    path.write_text(json.dumps(conf, indent=2))
    return str(path)


@pytest.fixture
def secured(tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:{pw}\n" for u, pw in USERS.items()))
    router_conf = write_config(tmp_path / "router.json5", "router", user="router", password="router-pw",
                               dictionary_file=str(users))
    stack = Stack("auth", tmp_path / "stack")
    try:
        endpoint = stack.start_router(config=router_conf)
        yield stack, endpoint, tmp_path
    finally:
        stack.close()


def test_valid_credentials_train_and_invalid_ones_can_neither_join_nor_set_L(secured):
    stack, endpoint, tmp = secured
    good = client_config(tmp / "good.json5", endpoint, "clnet", USERS["clnet"])
    bad = client_config(tmp / "bad.json5", endpoint, "clnet", "wrong-password")
    anonymous = client_config(tmp / "anon.json5", endpoint)
    for conf in (bad, anonymous):
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh.Config.from_file(conf))  # so no put of a Configure is possible either
    stack.start_physics("symmetry-sim", seed=1, config=good)
    stack.start_agents(["0", "1", "2", "3", "4"], config=good)
    intruder = subprocess.run([sys.executable, "-m", "edge_agent", "--edge", "0", "--run", stack.run,
                               "--config", bad, "--state-dir", str(tmp / "intruder")],
                              capture_output=True, text=True, timeout=60)
    assert intruder.returncode != 0 and "Unable to connect" in intruder.stderr
    sup = stack.start_supervisor(["symmetry-sim", "--seed", "1", "--steps", "3", "--json"], config=good,
                                 stdout=subprocess.PIPE)
    out, _ = sup.communicate(timeout=120)
    assert sup.returncode == 0, stack.log("supervisor")
    summary = json.loads(out.decode().strip().splitlines()[-1])
    assert summary["steps"] == 3 and summary["run"] == stack.run
