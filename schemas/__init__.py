"""classmap.schemas: wire messages (pydantic v2) and their msgpack codec."""
