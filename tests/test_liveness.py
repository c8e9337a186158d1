"""A component that loses its supervisor keeps its state and waits; it gives up only after
the grace period (and not if the supervisor comes back). The rule alone, then the Zenoh
watch and the physics server against a real router."""
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from edge_agent import protocol as p
from edge_agent.bus.liveness import GraceRule, SupervisorWatch
from edge_agent.bus.zenoh_config import zenoh_config


def test_the_rule():
    rule = GraceRule(10.0)
    assert rule.left(0.0) is None  # before the supervisor was ever seen: nothing to wait out
    rule.up(1.0)
    rule.down(5.0)
    assert rule.left(7.5) == pytest.approx(7.5)
    rule.down(6.0)  # a second "gone" does not restart the clock
    assert rule.left(15.0) == pytest.approx(0.0)
    rule.up(16.0)
    assert rule.left(100.0) is None
    with pytest.raises(ValueError):
        GraceRule(0.0)


@pytest.fixture
def session(clnet_router):
    with zenoh.open(zenoh_config(connect=[clnet_router])) as s:
        yield s


def test_the_watch_gives_up_after_the_grace_and_not_when_the_supervisor_returns(clnet_router, session):
    gave_up = threading.Event()
    with zenoh.open(zenoh_config(connect=[clnet_router])) as supervisor:
        token = supervisor.liveliness().declare_token(p.supervisor_token("live1"))
        watch = SupervisorWatch(session, "live1", 0.5, lambda why: gave_up.set(), who="test")
        try:
            token.undeclare()  # gone ...
            token = supervisor.liveliness().declare_token(p.supervisor_token("live1"))  # ... and back at once
            assert not gave_up.wait(1.5)
            started = time.monotonic()
            token.undeclare()  # gone for good
            assert gave_up.wait(10)
            assert time.monotonic() - started >= 0.45
            assert "no supervisor of run live1 for 0.5 s" in watch.gave_up
        finally:
            watch.close()


def test_the_physics_server_keeps_serving_then_gives_up(clnet_router, session, tmp_path):
    token = session.liveliness().declare_token(p.supervisor_token("live2"))
    log = open(tmp_path / "physics.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "physics_server", "--scene", "motion-divider", "--run", "live2",
                             "--grace", "1", "--connect", clnet_router], stderr=log)
    try:
        up = threading.Event()
        sub = session.liveliness().declare_subscriber(p.physics_token("live2"), lambda s: up.set(), history=True)
        assert up.wait(60)
        token.undeclare()
        assert proc.wait(60) == 5
        sub.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
    text = (tmp_path / "physics.log").read_text()
    assert "is gone" in text and "giving up" in text


def test_an_agent_whose_supervisor_stays_away_gives_up_with_its_state_saved(clnet_router, session, tmp_path):
    from edge_agent.bus.node import StateFile, state_path
    token = session.liveliness().declare_token(p.supervisor_token("live3"))
    config = p.Configure(run="live3", step=0, edge="0", alpha=0.5, L=1.0, L_min=0.5, L_max=1.5, quantum=0.0)
    log = open(tmp_path / "agent.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "edge_agent", "--run", "live3", "--edge", "0", "--grace", "1",
                             "--state-dir", str(tmp_path / "state"), "--connect", clnet_router], stderr=log)
    try:
        up = threading.Event()
        sub = session.liveliness().declare_subscriber(p.agent_token("live3", "0"), lambda s: up.set(), history=True)
        assert up.wait(60)
        replies = [r for r in session.get(p.configure_key("live3", "0"), payload=config.to_wire(), timeout=10)
                   if r.ok is not None]
        assert isinstance(p.decode(replies[0].ok.payload.to_bytes()), p.Configured)
        token.undeclare()
        assert proc.wait(60) == 5
        sub.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
    assert "giving up" in (tmp_path / "agent.log").read_text()
    snap = StateFile(state_path(tmp_path / "state", "live3", "0")).load()
    assert snap["config"]["L"] == 1.0 and snap["completed"] == 0  # a restart resumes from it
