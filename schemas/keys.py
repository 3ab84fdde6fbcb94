"""Key expressions of one shared map (see docs/protocol.md).

Pure strings, no zenoh import: a robot in any language builds the same keys.
"""
from __future__ import annotations

import re

PREFIX = "classmap"
DEFAULT_MAP = "default"

_NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


def check_name(name: str, what: str = "name") -> str:
    """A map, worker or service name is one key chunk: no '/', '*', '$', '?', '#'."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"invalid {what} {name!r}: use 1-64 characters of [A-Za-z0-9_.-]")
    return name


class MapKeys:
    """All key expressions under `classmap/<map>/`."""

    def __init__(self, map_name: str = DEFAULT_MAP):
        self.map = check_name(map_name, "map name")
        self.root = f"{PREFIX}/{self.map}"

    # puts
    def transitions(self, worker: str) -> str:
        return f"{self.root}/transitions/{check_name(worker, 'worker id')}"

    @property
    def transitions_all(self) -> str:
        return f"{self.root}/transitions/*"

    def acks(self, worker: str) -> str:
        return f"{self.root}/acks/{check_name(worker, 'worker id')}"

    @property
    def version(self) -> str:
        return f"{self.root}/map/version"

    # liveliness
    def worker_token(self, worker: str) -> str:
        return f"{self.root}/workers/{check_name(worker, 'worker id')}"

    @property
    def workers_all(self) -> str:
        return f"{self.root}/workers/*"

    # queryables
    @property
    def declare(self) -> str:
        return f"{self.root}/map/declare"

    @property
    def lookup(self) -> str:
        return f"{self.root}/map/lookup"

    @property
    def stats(self) -> str:
        return f"{self.root}/map/stats"

    @property
    def snapshot(self) -> str:
        return f"{self.root}/map/snapshot"

    @property
    def act(self) -> str:
        return f"{self.root}/policy/act"

    def health(self, service: str) -> str:
        return f"{self.root}/health/{check_name(service, 'service name')}"

    @staticmethod
    def last_chunk(key: str) -> str:
        return str(key).rsplit("/", 1)[-1]
