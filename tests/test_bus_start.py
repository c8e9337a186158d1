"""Starting a bus run by hand: too few agents (the supervisor says what it waits for, the
components that are up stay up), a physics server of another scene ("scene mismatch" at
once), and a run id used before (the refusal says what to do)."""
import subprocess
import threading

import zenoh

from edge_agent import protocol as p
from edge_agent.bus.zenoh_config import zenoh_config
from supervisor.runtime.launcher import Stack


def test_too_few_agents_the_supervisor_says_what_it_waits_for_and_the_rest_stay_up(clnet_router, tmp_path):
    with Stack("few", tmp_path) as stack, zenoh.open(zenoh_config(connect=[clnet_router])) as session:
        stack.endpoint = clnet_router
        physics = stack.start_physics("symmetry-sim", seed=1)
        agents = stack.start_agents(["0", "1", "2"])
        sup = stack.start_supervisor(["symmetry-sim", "--seed", "1", "--start-timeout", "7"],
                                     stdout=subprocess.PIPE)
        sup.communicate(timeout=120)
        log = stack.log("supervisor")
        assert sup.returncode == 1
        assert "waiting for the agents of edge(s) 3, 4 (3 of 5 agents up" in log
        assert "roster incomplete after 7 s: no agents of edge(s) 3, 4" in log
        assert physics.poll() is None and all(a.poll() is None for a in agents)  # no Halt was sent
        up = threading.Event()
        session.liveliness().declare_subscriber(p.physics_token(stack.run), lambda s: up.set(), history=True)
        assert up.wait(10)


def test_a_physics_server_of_another_scene_is_named_at_once(clnet_router, tmp_path):
    with Stack("mismatch", tmp_path) as stack:
        stack.endpoint = clnet_router
        stack.start_physics("symmetry-sim", seed=1)
        sup = stack.start_supervisor(["nonlinear-39", "--seed", "1", "--start-timeout", "60"],
                                     stdout=subprocess.PIPE)
        sup.communicate(timeout=50)  # well before the start timeout
        assert sup.returncode == 1
        assert "scene mismatch: the physics server" in stack.log("supervisor")
        assert "'symmetry-sim'" in stack.log("supervisor")


def test_a_run_id_used_before_gets_a_refusal_that_says_what_to_do(clnet_router, tmp_path):
    with Stack("again", tmp_path) as stack:
        stack.endpoint = clnet_router
        for attempt in range(2):
            stack.start_physics("motion-divider", seed=1)
            stack.start_agents(["0", "1"])
            sup = stack.start_supervisor(["motion-divider", "--seed", "1", "--steps", "3"], stdout=subprocess.PIPE)
            said = sup.communicate(timeout=120)[0].decode()
            if attempt == 0:
                assert sup.returncode == 0, stack.log("supervisor")
                for name in ("physics", "agent-0", "agent-1"):
                    stack.procs[name].wait(30)  # halted: they exit
        assert sup.returncode == 4  # the run's halt is latched (PROTOCOL.md section 4): nothing is driven
        said = stack.log("supervisor")
        assert "that run id was used before" in said and "new --run id" in said and "--resume" in said


def test_an_agent_for_an_edge_that_is_not_tunable_is_refused_at_once(clnet_router, tmp_path):
    import sys
    with Stack("stray", tmp_path) as stack, zenoh.open(zenoh_config(connect=[clnet_router])) as session:
        stack.endpoint = clnet_router
        stack.start_physics("nonlinear-39", seed=1)
        up = threading.Event()
        session.liveliness().declare_subscriber(p.physics_token(stack.run), lambda s: up.set(), history=True)
        assert up.wait(60)
        proc = subprocess.run([sys.executable, "-m", "edge_agent", "--run", stack.run, "--edge", "0", "--state-dir",
                               str(tmp_path / "s"), "--connect", clnet_router], capture_output=True, text=True,
                              timeout=60)
    assert proc.returncode == 2
    assert "edge(s) 0 not tunable in run" in proc.stderr and "30" in proc.stderr
