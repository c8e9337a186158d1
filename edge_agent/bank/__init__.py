"""Many edges' agents of one process in numpy arrays: the bank (``arrays``), its host behind
the bus node (``host``), its crash-safe state file (``state_file``) and where a packed id
column's ids sit in a roster (``positions``, also used by the supervisor and the physics
server). numpy: never imported by a one-edge agent."""
