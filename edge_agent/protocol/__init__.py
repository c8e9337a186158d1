"""The clnet wire protocol, sans I/O: schema version, messages, msgpack codec, key expressions.

Every message is a frozen dataclass validated on construction, so an invalid message cannot
exist in memory: ``to_wire()`` gives its msgpack bytes and :func:`decode` turns bytes back
into a message or raises a :class:`~edge_agent.errors.ProtocolError` naming the problem.
The format is specified in PROTOCOL.md (top level); this package is its reference
implementation and imports only the standard library and msgpack. Its modules, one role
each: ``schema`` (version, limits, codes), ``validators`` (field checks), ``messages`` (the
kinds), ``codec`` (bytes <-> messages), ``keys`` (key expressions), ``deliveries`` (a phase's
lengths and their routing), ``tally`` (barrier bookkeeping), ``identity`` (does a message
speak for its key: section 3), ``packed`` (packed batches, section 15). This module is the front door: ``from edge_agent import protocol as p``.
"""
from __future__ import annotations

from edge_agent.errors import (  # noqa: F401  (the decoder's errors, as the flat protocol.py had them)
    ProtocolError,
    Oversized,
    MalformedMessage,
    UnknownKind,
    WrongVersion,
    WrongRun,
    MisaddressedMessage,
    InvalidId,
)
from edge_agent.protocol.schema import (  # noqa: F401
    SCHEMA_VERSION,
    READ_VERSIONS,
    MAX_MESSAGE_BYTES,
    MAX_BULK_BYTES,
    MAX_NAME_CHARS,
    MAX_TEXT_CHARS,
    PHASES,
    RESUMABLE_HALTS,
    RULES,
    TEMPORAL_FIELDS,
    Validator,
    Reason,
    ErrorCode,
)
from edge_agent.protocol.validators import (  # noqa: F401
    DOFS,
    STIFFNESS_DOFS,
)
from edge_agent.protocol.messages import (  # noqa: F401
    KINDS,
    Message,
    Configure,
    Configured,
    FreeLength,
    FreeAck,
    ClampedLength,
    Actuated,
    Sample,
    Sampled,
    Refused,
    AgentState,
    RELAX_OPTIONS,
    RelaxRequest,
    RelaxDone,
    Halt,
    Unhalt,
    Stop,
    CALL_ARGS,
    CALL_OPS,
    PhysicsCall,
    PhysicsAnswer,
    Roster,
    Claim,
    Claimed,
    Batch,
    phase_of,
)
from edge_agent.protocol.codec import (  # noqa: F401
    from_map,
    decode,
    expect,
    pack_f64,
    unpack_f64,
)
from edge_agent.protocol.tally import (  # noqa: F401
    REPLY_KIND,
    ReplyTally,
    edges_text,
    tally_summary,
)
from edge_agent.protocol.keys import (  # noqa: F401
    ROOT,
    EDGE_CHANNELS,
    check_id,
    run_prefix,
    edge_key,
    configure_key,
    free_key,
    clamped_key,
    sample_key,
    reply_key,
    state_key,
    edge_channels_key,
    edge_pattern,
    parse_edge_key,
    agent_token,
    agents_pattern,
    parse_agent_token,
    physics_token,
    supervisor_token,
    relax_key,
    control_key,
    group_key,
    group_member_token,
    group_members_pattern,
    parse_group_member_token,
    group_reply_key,
    group_reply_pattern,
    group_token,
    groups_pattern,
    parse_group_token,
    group_roster_key,
    group_state_key,
    group_state_pattern,
    every_edge_channel,
    physics_pattern,
    call_key,
    roster_key,
    physics_halted_key,
    halted_keys,
    claim_key,
    EXACT_KEYS_UP_TO,
    GROUP_DECLARATIONS_ABOVE,
    reply_patterns,
)
from edge_agent.protocol.deliveries import (  # noqa: F401
    unpack_replies,
    LENGTH_KINDS,
    length_messages,
    sample_messages,
    request_id,
    plan_deliveries,
)
from edge_agent.protocol import packed  # noqa: E402,F401  (registers the packed kind: last)
