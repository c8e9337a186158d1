"""The Zenoh shell: the node that hosts agents (``node``), the supervisor's liveliness
(``liveness``), who serves which edge (``roster``, ``roster_watch``), one-shot queries
(``queries``), session configuration (``zenoh_config``) and a long-running process's GC
settings (``gc_tuning``)."""
