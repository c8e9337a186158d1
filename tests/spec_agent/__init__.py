"""An edge agent written from PROTOCOL.md alone (stdlib, msgpack, zenoh), as a check of that text."""
