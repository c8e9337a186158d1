"""Every key expression of a run and the declaration thresholds (PROTOCOL.md section 3); the id rules are in validators."""
from __future__ import annotations

from typing import Iterable
from edge_agent.errors import InvalidId
from edge_agent.protocol.validators import check_id


# ---------------------------------------------------------------- key expressions
ROOT = "clnet"
EDGE_CHANNELS = ("configure", "free", "clamped", "reply", "state", "sample", "halted")  # sample: 6; halted: 7

def run_prefix(run: str) -> str:
    return f"{ROOT}/{check_id(run, 'run')}"


def edge_key(run: str, edge: str, channel: str) -> str:
    if channel not in EDGE_CHANNELS:
        raise InvalidId(f"edge channel must be one of {EDGE_CHANNELS}, got {channel!r}")
    return f"{run_prefix(run)}/edge/{check_id(edge, 'edge')}/{channel}"


def configure_key(run: str, edge: str) -> str:
    return edge_key(run, edge, "configure")


def free_key(run: str, edge: str) -> str:
    return edge_key(run, edge, "free")


def clamped_key(run: str, edge: str) -> str:
    return edge_key(run, edge, "clamped")


def sample_key(run: str, edge: str) -> str:
    """The temporal rule's length samples of one edge (schema 6)."""
    return edge_key(run, edge, "sample")


def reply_key(run: str, edge: str) -> str:
    return edge_key(run, edge, "reply")


def state_key(run: str, edge: str) -> str:
    return edge_key(run, edge, "state")


def edge_channels_key(run: str, edge: str) -> str:
    """Every channel of one edge, ``clnet/<run>/edge/<edge>/*`` (the agent's one queryable)."""
    return f"{run_prefix(run)}/edge/{check_id(edge, 'edge')}/*"


def edge_pattern(run: str, channel: str) -> str:
    """Every edge's key on one channel, e.g. ``clnet/<run>/edge/*/reply``."""
    if channel not in EDGE_CHANNELS:
        raise InvalidId(f"edge channel must be one of {EDGE_CHANNELS}, got {channel!r}")
    return f"{run_prefix(run)}/edge/*/{channel}"


def parse_edge_key(key: str) -> tuple[str, str, str]:
    """``clnet/<run>/edge/<edge>/<channel>`` -> (run, edge, channel)."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "edge" or parts[4] not in EDGE_CHANNELS:
        raise InvalidId(f"{key!r} is not an edge key clnet/<run>/edge/<edge>/<channel>")
    return check_id(parts[1], "run"), check_id(parts[3], "edge"), parts[4]


def agent_token(run: str, edge: str) -> str:
    """Liveliness token an agent declares while it holds ``edge``."""
    return f"{run_prefix(run)}/agents/{check_id(edge, 'edge')}"


def agents_pattern(run: str) -> str:
    return f"{run_prefix(run)}/agents/*"


def _token_of(key: str, kind: str, what: str, named: str) -> tuple[str, str]:
    """``clnet/<run>/<kind>/<id>`` -> (run, id), else InvalidId naming the expected form."""
    parts = str(key).split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[2] != kind:
        raise InvalidId(f"{key!r} is not {what} clnet/<run>/{kind}/<{named}>")
    return check_id(parts[1], "run"), check_id(parts[3], named)


def parse_agent_token(key: str) -> tuple[str, str]:
    """``clnet/<run>/agents/<edge>`` -> (run, edge)."""
    return _token_of(key, "agents", "an agent token", "edge")


def physics_token(run: str) -> str:
    return f"{run_prefix(run)}/alive/physics"


def supervisor_token(run: str) -> str:
    return f"{run_prefix(run)}/alive/supervisor"


def relax_key(run: str) -> str:
    """The physics server's queryable: RelaxRequest in, RelaxDone out."""
    return f"{run_prefix(run)}/physics/relax"


def control_key(run: str) -> str:
    """Broadcast of Halt (supervisor -> everyone) and Stop (the emergency stop -> every agent)."""
    return f"{run_prefix(run)}/control"


def group_key(run: str, group: str) -> str:
    """Batches for a group of agents served by one process."""
    return f"{run_prefix(run)}/group/{check_id(group, 'group')}/batch"


def group_member_token(run: str, group: str, edge: str) -> str:
    """Liveliness token declaring that ``edge`` is served by ``group`` (beside its agent token)."""
    return f"{run_prefix(run)}/members/{check_id(group, 'group')}/{check_id(edge, 'edge')}"


def group_members_pattern(run: str) -> str:
    return f"{run_prefix(run)}/members/*/*"


def parse_group_member_token(key: str) -> tuple[str, str, str]:
    """``clnet/<run>/members/<group>/<edge>`` -> (run, group, edge)."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "members":
        raise InvalidId(f"{key!r} is not a member token clnet/<run>/members/<group>/<edge>")
    return check_id(parts[1], "run"), check_id(parts[3], "group"), check_id(parts[4], "edge")


def group_reply_key(run: str, group: str) -> str:
    """Where a group publishes the batch of replies to a batch that came as a put."""
    return f"{run_prefix(run)}/group/{check_id(group, 'group')}/reply"


def group_reply_pattern(run: str) -> str:
    return f"{run_prefix(run)}/group/*/reply"


def group_token(run: str, group: str) -> str:
    """Liveliness token of a group that declares by group (section 17): its members are up."""
    return f"{run_prefix(run)}/groups/{check_id(group, 'group')}"


def groups_pattern(run: str) -> str:
    return f"{run_prefix(run)}/groups/*"


def parse_group_token(key: str) -> tuple[str, str]:
    """``clnet/<run>/groups/<group>`` -> (run, group)."""
    return _token_of(key, "groups", "a group token", "group")


def group_roster_key(run: str, group: str) -> str:
    """A group's queryable answering the ``roster`` of the edges it serves (section 17)."""
    return f"{run_prefix(run)}/group/{check_id(group, 'group')}/members"


def group_state_key(run: str, group: str) -> str:
    """Where a group that declares by group publishes its members' ``state`` (packed)."""
    return f"{run_prefix(run)}/group/{check_id(group, 'group')}/state"


def group_state_pattern(run: str) -> str:
    return f"{run_prefix(run)}/group/*/state"


def every_edge_channel(run: str) -> str:
    """``clnet/<run>/edge/*/*``: a group that declares by group serves its edges' queries here."""
    return f"{run_prefix(run)}/edge/*/*"


def physics_pattern(run: str) -> str:
    """Every queryable of the physics server (relax, call, roster, claim)."""
    return f"{run_prefix(run)}/physics/*"


def call_key(run: str) -> str:
    """The physics server's queryable: PhysicsCall in, PhysicsAnswer out."""
    return f"{run_prefix(run)}/physics/call"


def physics_halted_key(run: str) -> str:
    """The latched halt a physics server started into a halted run answers (schema 7)."""
    return f"{run_prefix(run)}/physics/halted"


def halted_keys(run: str) -> tuple[str, str]:
    """Where a starting supervisor asks for the run's latched halt: the physics server's, every agent's."""
    return physics_halted_key(run), f"{run_prefix(run)}/edge/*/halted"


def roster_key(run: str) -> str:
    """The physics server's queryable: the run's Roster (for ``--all-of-run`` agents)."""
    return f"{run_prefix(run)}/physics/roster"


def claim_key(run: str) -> str:
    """The physics server's queryable: Claim in, Claimed out (``--any-free-edge`` agents)."""
    return f"{run_prefix(run)}/physics/claim"


# Beyond this many edges a listener subscribes to ``edge/*/reply`` and a sender puts without
# declaring a publisher per edge: a Zenoh 1.10 declaration costs time in proportion to those
# already made (8,000 subscribers: 14 s on a lone session, 104 s through a router), so 10^4
# edges' exact keys took tens of minutes to declare. Per-edge replies are then rare (batches).
EXACT_KEYS_UP_TO = 256


# A process hosting more than this many edges declares by group (section 17): one token, one
# roster queryable and wildcard subscribers for the lot, instead of about seven declarations
# an edge (10^4 edges over eight routers never finished declaring those).
GROUP_DECLARATIONS_ABOVE = EXACT_KEYS_UP_TO


def reply_patterns(run: str, edges: Iterable[str]) -> list[str]:
    """What a listener for replies subscribes to: each edge's reply key and every group's
    (the one wildcard for all edges beyond ``EXACT_KEYS_UP_TO``)."""
    edges = list(edges)
    if len(edges) > EXACT_KEYS_UP_TO:
        return [edge_pattern(run, "reply"), group_reply_pattern(run)]
    return [reply_key(run, e) for e in edges] + [group_reply_pattern(run)]
