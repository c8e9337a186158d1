"""The agent core, pure: the rule and temporal memory (``agent``), the stiffness rule
(``stiffness``) and the state file's crash-safe slots (``slots``). No sockets, no clocks."""
