"""Per-run roles on the Zenoh router (docs/SECURITY.md): ``policy`` (pure) builds the users,
passwords and configurations; ``files`` writes them (mode 0600) and the TLS certificates."""
