"""Edge agent: one agent per edge, local rule and temporal memory. Needs no numpy or scipy.

Subpackages, one role each: ``core`` (the agent as a pure state machine), ``protocol`` (the
wire format, PROTOCOL.md), ``actuators`` (what turns the turnbuckle), ``bus`` (the Zenoh
shell) and ``bank`` (many edges in numpy arrays, for group processes).
"""
