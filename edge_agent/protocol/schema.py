"""The schema: its version, the versions read, size limits, phases, reason and error codes."""
from __future__ import annotations

from typing import Any, Callable


SCHEMA_VERSION = 7  # 2: the physics channel (physics_call, physics_answer, roster) and typed error codes; 3: packed;
#                    4: the relax option free_of (a clamped relax asked for before its free state's answer);
#                    5: the stop kind (emergency stop on the control key);
#                    6: the temporal rule (sample, sampled; configure's rule fields; the relax option tick);
#                    7: the relax options on_acks (the clamped lengths delivered on the free barrier the server
#                       counts) and next_task (the next free state relaxed on the agents' reports); the latched
#                       halt (halt's field by; unhalt, the resume's clearing of the latch)
# Versions a receiver reads: a message of version 2 to 6 means what it meant (3 to 7 only added).
READ_VERSIONS = (2, 3, 4, 5, 6, 7)
_KIND_SINCE = {"packed": 3, "stop": 5, "sample": 6, "sampled": 6, "unhalt": 7}  # kinds newer than the oldest version read
LATCH_SINCE = 7
_HALT_FIELD_SINCE = {"by": LATCH_SINCE}  # halt fields newer than the oldest version read
_RELAX_OPTION_SINCE = {"free_of": 4, "tick": 6, "on_acks": 7, "next_task": 7}  # relax_request options newer than the oldest version read
# configure fields newer than the oldest version read (the temporal rule and its parameters)
TEMPORAL_FIELDS = ("tau_s", "tau_f", "tau_K", "theta", "rate", "ticks")
RULES = ("contrastive", "temporal")
TEMPORAL_SINCE = 6
_CONFIGURE_FIELD_SINCE = {name: TEMPORAL_SINCE for name in ("rule",) + TEMPORAL_FIELDS}
# the stiffness fields of section 16 (schema 3), per kind: a version-2 message holding one is WrongVersion
_STIFFNESS_SINCE = 3
_STIFFNESS_FIELDS = {"configure": ("dof", "l", "slack", "k", "k_min", "k_max", "k_quantum", "alpha_k"),
                     "configured": ("k",), "state": ("k",),
                     "actuated": ("k", "dk_requested", "dk_done", "k_saturated")}
# Per-edge messages are about 100 bytes; the default limit leaves room and refuses floods.
MAX_MESSAGE_BYTES = 1 << 16
# Receivers of RelaxDone and Batch (whole-network arrays) pass this limit explicitly.
MAX_BULK_BYTES = 1 << 26
MAX_NAME_CHARS = 128
MAX_TEXT_CHARS = 4096
_MAX_EXACT_INT = 2**53  # ints given for float fields must convert exactly
_MAX_STEP = 2**63 - 1

PHASES = ("free", "clamped")

Validator = Callable[[str, Any], Any]


class Reason:
    """Reason codes carried by :class:`Refused` (stable strings; the text explains)."""

    NOT_CONFIGURED = "not_configured"
    WRONG_RUN = "wrong_run"
    WRONG_EDGE = "wrong_edge"
    STALE_STEP = "stale_step"
    NO_FREE_LENGTH = "no_free_length"
    BAD_VALUE = "bad_value"
    BUSY = "busy"
    UNEXPECTED_KIND = "unexpected_kind"

    ALL = (NOT_CONFIGURED, WRONG_RUN, WRONG_EDGE, STALE_STEP, NO_FREE_LENGTH, BAD_VALUE, BUSY,
           UNEXPECTED_KIND)


# A halt whose reason starts with one of these words ("failed: ...") ended a run that can be
# resumed (`clnet train --resume`): its components keep their state and memory.
RESUMABLE_HALTS = ("failed", "stopped", "interrupted")


class ErrorCode:
    """Why the physics server failed a request (``relax_done.code``, ``physics_answer.code``):
    stable strings a caller branches on; the text beside them is for people."""

    NONE = ""                     # success
    NOT_SET_UP = "not_set_up"     # the server has no run set up (it restarted): send setup
    WRONG_SCENE = "wrong_scene"   # setup for another scene (fingerprint differs)
    UNKNOWN_TASK = "unknown_task"
    UNKNOWN_STATE = "unknown_state"  # a state id the server no longer keeps (restarted or evicted)
    BAD_VALUE = "bad_value"       # a value out of its range (e.g. L outside [L_min, L_max])
    NOT_CONVERGED = "not_converged"  # the relaxation did not reach ftol
    NONE_FREE = "none_free"       # a claim found every edge held or claimed
    FAILED = "failed"             # any other physics failure (the text says what)

    ALL = (NONE, NOT_SET_UP, WRONG_SCENE, UNKNOWN_TASK, UNKNOWN_STATE, BAD_VALUE, NOT_CONVERGED, NONE_FREE, FAILED)


# ---------------------------------------------------------------- field validators
