"""Wire messages: pydantic v2 models, one msgpack codec.

Every message is a msgpack map with two envelope fields, ``kind`` (the message
type) and ``schema_version``, plus the model's fields. Arrays travel as a
3-element msgpack array ``[dtype, shape, bytes]``: ``dtype`` a numpy type string
(``"<f4"``, ``"<f8"``, ``"<i8"``, ``"|b1"`` ...; little-endian), ``shape`` a list of
ints and ``bytes`` the C-order buffer. A message that does not decode, does not
validate, or holds NaN/Inf raises `MessageError` (a ValueError) whose ``reason``
says why; nothing is half-accepted.
"""
from __future__ import annotations

import math
import zlib
from typing import Annotated, Any, ClassVar, Literal

import msgpack
import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PlainSerializer,
    ValidationError,
    field_validator,
    model_validator,
)

from .keys import check_name

SCHEMA_VERSION = 1

# Little-endian fixed-size types only: every binding can read them without a
# numpy-specific parser.
ALLOWED_DTYPES = frozenset(
    {"<f4", "<f8", "<i1", "<i2", "<i4", "<i8", "<u2", "<u4", "<u8", "|i1", "|u1", "|b1"}
)
MAX_ARRAY_BYTES = 256 * 1024 * 1024


class MessageError(ValueError):
    """A message was rejected as a whole; ``reason`` is a short human-readable why."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


# ---------------------------------------------------------------- arrays

def _wire_layout(arr) -> np.ndarray:
    """The array as it travels: little-endian, C order."""
    arr = np.asarray(arr)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    return np.ascontiguousarray(arr)


def arrays_checksum(*arrays) -> int:
    """CRC-32 (zlib's) of the arrays' wire bytes, one after the other."""
    crc = 0
    for arr in arrays:
        crc = zlib.crc32(memoryview(_wire_layout(arr)).cast("B"), crc)
    return crc


def array_to_wire(arr: np.ndarray) -> list:
    """ndarray -> [dtype, shape, bytes] (little-endian, C order)."""
    arr = _wire_layout(arr)
    dtype = arr.dtype.str
    if dtype not in ALLOWED_DTYPES:
        raise ValueError(f"dtype {dtype} cannot go on the wire; use one of {sorted(ALLOWED_DTYPES)}")
    return [dtype, list(arr.shape), arr.tobytes()]


def array_from_wire(value: Any) -> np.ndarray:
    """[dtype, shape, bytes] -> read-only ndarray view (no copy); ndarrays pass."""
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, (list, tuple)) and len(value) == 3 and isinstance(value[0], str):
        dtype, shape, data = value
        if dtype not in ALLOWED_DTYPES:
            raise ValueError(f"array dtype {dtype!r} not allowed (allowed: {sorted(ALLOWED_DTYPES)})")
        if not isinstance(shape, (list, tuple)) or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape
        ):
            raise ValueError(f"array shape {shape!r} must be a list of non-negative ints")
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise ValueError("array data must be bytes")
        dt = np.dtype(dtype)
        expected = math.prod(shape) * dt.itemsize
        if expected > MAX_ARRAY_BYTES:
            raise ValueError(f"array of {expected} bytes exceeds the {MAX_ARRAY_BYTES} byte limit")
        if len(data) != expected:
            raise ValueError(f"array of shape {list(shape)} {dtype} needs {expected} bytes, got {len(data)}")
        return np.frombuffer(data, dtype=dt).reshape(shape)
    if isinstance(value, (list, tuple, int, float)):
        # Python-side convenience (never produced by encode()).
        return np.asarray(value)
    raise ValueError("expected an array as [dtype, shape, bytes]")


NDArray = Annotated[
    np.ndarray,
    BeforeValidator(array_from_wire),
    PlainSerializer(array_to_wire, when_used="always"),
]


def _float2d(a: np.ndarray, name: str) -> np.ndarray:
    if a.ndim != 2:
        raise ValueError(f"{name} must be 2-D (n, dims), got shape {a.shape}")
    if a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"{name} is empty (shape {a.shape})")
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be numeric, got {a.dtype}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError(f"{name} holds NaN or Inf")
    return a


def _vector(a: np.ndarray, name: str, n: int, kinds: str) -> np.ndarray:
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {a.shape}")
    if a.dtype.kind not in kinds:
        raise ValueError(f"{name} has dtype {a.dtype}, expected kind {kinds!r}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError(f"{name} holds NaN or Inf")
    return a


# ---------------------------------------------------------------- models

class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)


class Message(_Model):
    KIND: ClassVar[str] = ""
    schema_version: int = SCHEMA_VERSION


_WorkerId = Annotated[str, BeforeValidator(lambda v: check_name(v, "worker id"))]


class DimensionSpec(_Model):
    name: str = Field(min_length=1, max_length=128)
    kind: Literal["continuous", "circular", "categorical"] = "continuous"
    resolution: float = Field(gt=0, allow_inf_nan=False)
    # categorical values are the integers 0..n_categories-1 (None: not declared)
    n_categories: int | None = Field(default=None, ge=1)
    categories: list[str] | None = None  # optional names of those integers

    @model_validator(mode="after")
    def _categories(self):
        if self.categories is not None:
            if self.n_categories is None:
                self.n_categories = len(self.categories)
            elif self.n_categories != len(self.categories):
                raise ValueError(f"dimension {self.name!r}: n_categories {self.n_categories} but "
                                 f"{len(self.categories)} category names")
        return self


class SpaceDeclaration(Message):
    """What a worker declares before its first batch: the map's state and action space."""

    KIND: ClassVar[str] = "space"
    map: str
    sender: _WorkerId
    dims: list[DimensionSpec] = Field(min_length=1, max_length=4096)
    actions: list[str] = Field(min_length=1, max_length=4096)

    @field_validator("actions")
    @classmethod
    def _unique(cls, v):
        if len(set(v)) != len(v):
            raise ValueError("action names must be unique")
        return v

    def same_space(self, other: "SpaceDeclaration") -> bool:
        return self.dims == other.dims and self.actions == other.actions


class EpisodeSummary(_Model):
    length: int = Field(ge=1)
    episode_return: float = Field(allow_inf_nan=False)
    success: bool = False


class TransitionBatch(Message):
    """n transitions <s, a, s', r, done> of one worker, numbered by ``seq``.

    ``seq`` counts the worker's batches from 0; ``first_unacked`` is the lowest
    seq the worker still holds (everything below was acknowledged), so a map that
    restarted without them knows they are not a gap; ``sent_before`` is the number
    of transitions in this worker's batches before this one. ``incarnation`` is
    fresh each time the worker process starts (its seq restarts at 0), so a
    restarted worker that keeps its id is not taken for a stream of duplicates.
    ``checksum`` (optional) is the CRC-32 of the five arrays' bytes in field order
    (`arrays_checksum`): a batch whose bytes changed on the way is refused rather
    than applied, even where the damage leaves valid msgpack.
    """

    KIND: ClassVar[str] = "transitions"
    worker: _WorkerId
    incarnation: str = Field(default="0", min_length=1, max_length=32)  # new per process start
    seq: int = Field(ge=0)
    first_unacked: int = Field(ge=0)
    sent_before: int = Field(ge=0)
    states: NDArray
    actions: NDArray
    next_states: NDArray
    rewards: NDArray
    done: NDArray
    episodes: list[EpisodeSummary] = Field(default_factory=list, max_length=100000)
    sent_at: float = Field(default=0.0, allow_inf_nan=False)
    checksum: int | None = Field(default=None, ge=0, le=0xFFFFFFFF)

    @model_validator(mode="after")
    def _shapes(self):
        if self.first_unacked > self.seq:
            raise ValueError(f"first_unacked {self.first_unacked} > seq {self.seq}")
        s = _float2d(self.states, "states")
        n = s.shape[0]
        ns = _float2d(self.next_states, "next_states")
        if ns.shape != s.shape:
            raise ValueError(f"next_states shape {ns.shape} != states shape {s.shape}")
        a = _vector(self.actions, "actions", n, "iu")
        if a.size and a.min() < 0:
            raise ValueError("actions must be >= 0")
        _vector(self.rewards, "rewards", n, "fiu")
        _vector(self.done, "done", n, "bui")
        if self.checksum is not None:
            crc = arrays_checksum(self.states, self.actions, self.next_states, self.rewards, self.done)
            if crc != self.checksum:
                raise ValueError(f"checksum {self.checksum:#010x} does not match the arrays ({crc:#010x}): "
                                 "the batch was damaged on the way")
        return self

    @property
    def n(self) -> int:
        return int(self.states.shape[0])


class Ack(Message):
    """Published by the map to ``acks/<worker>``: every seq <= acked_through is applied."""

    KIND: ClassVar[str] = "ack"
    worker: _WorkerId
    incarnation: str = Field(default="0", min_length=1, max_length=32)
    acked_through: int = Field(ge=-1)
    missing: list[int] = Field(default_factory=list)  # seqs the map knows it lacks


class LookupRequest(Message):
    KIND: ClassVar[str] = "lookup"
    states: NDArray
    worker: _WorkerId | None = None  # if set, the reply says how far its batches are applied

    @model_validator(mode="after")
    def _check(self):
        _float2d(self.states, "states")
        return self


class LookupReply(Message):
    KIND: ClassVar[str] = "lookup_reply"
    contexts: NDArray
    margins: NDArray
    signatures: NDArray
    version: int
    n_transitions: int
    applied_through: int | None = None


class ActRequest(Message):
    KIND: ClassVar[str] = "act"
    states: NDArray
    mode: Literal["explore", "exploit"] = "explore"
    worker: _WorkerId | None = None

    @model_validator(mode="after")
    def _check(self):
        _float2d(self.states, "states")
        return self


class ActReply(Message):
    KIND: ClassVar[str] = "act_reply"
    actions: NDArray
    map_version: int
    policy: str


class WorkerIngest(_Model):
    """Per-worker ingest counters kept by the map service."""

    received_batches: int = 0
    applied_batches: int = 0
    applied_transitions: int = 0
    duplicate_batches: int = 0
    missing_batches: int = 0  # gaps still open (seqs not yet seen)
    rejected: int = 0
    last_reject_reason: str | None = None
    acked_through: int = -1
    sent_transitions: int = 0  # as reported by the worker's latest batch
    episodes: int = 0
    live: bool = False


class Stats(Message):
    KIND: ClassVar[str] = "stats"
    map: str
    declared: bool
    version: int = 0
    n_contexts: int = 0
    contexts_per_action: list[int] = Field(default_factory=list)
    memory_bytes: int = 0
    transitions_applied: int = 0
    transitions_received: int = 0
    batches_applied: int = 0
    ingest_rate: float = 0.0  # transitions applied per second, recent window
    workers: dict[str, WorkerIngest] = Field(default_factory=dict)
    rejected_total: int = 0
    rejected_by_sender: dict[str, int] = Field(default_factory=dict)
    recent_reject_reasons: list[str] = Field(default_factory=list)
    episodes: int = 0
    success_rate_last20: float | None = None
    learning_curve: list[list[float]] = Field(default_factory=list)  # [transitions, episodes, success20]
    refits: int = 0
    last_refit_s: float = 0.0
    pending_refit: bool = False
    uptime_s: float = 0.0
    space: SpaceDeclaration | None = None
    map_stats: dict[str, Any] = Field(default_factory=dict)
    timing: dict[str, float] = Field(default_factory=dict)  # seconds spent per ingest stage


class Health(Message):
    KIND: ClassVar[str] = "health"
    service: str
    ready: bool
    detail: str = ""
    pid: int = 0
    uptime_s: float = 0.0
    info: dict[str, Any] = Field(default_factory=dict)


class MapVersion(Message):
    KIND: ClassVar[str] = "map_version"
    version: int
    n_contexts: int
    transitions_applied: int


class SnapshotReply(Message):
    KIND: ClassVar[str] = "snapshot"
    version: int
    n_transitions: int
    space: SpaceDeclaration
    snapshot: bytes  # ContextMap.snapshot(): format version + checksum inside
    sample_states: NDArray  # a reservoir sample of ingested states, for plots


class ErrorReply(Message):
    KIND: ClassVar[str] = "error"
    reason: str


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.KIND: cls
    for cls in (
        SpaceDeclaration, TransitionBatch, Ack, LookupRequest, LookupReply, ActRequest,
        ActReply, Stats, Health, MapVersion, SnapshotReply, ErrorReply,
    )
}


# ---------------------------------------------------------------- codec

def encode(message: Message) -> bytes:
    """Model -> msgpack bytes with the ``kind`` and ``schema_version`` envelope."""
    if not isinstance(message, Message) or not message.KIND:
        raise TypeError(f"not a classmap message: {type(message).__name__}")
    body = message.model_dump()
    body["kind"] = message.KIND
    return msgpack.packb(body, use_bin_type=True)


def _short(err: ValidationError) -> str:
    parts = []
    for e in err.errors()[:3]:
        loc = ".".join(str(x) for x in e.get("loc", ())) or "message"
        parts.append(f"{loc}: {e.get('msg', '')}")
    more = "" if err.error_count() <= 3 else f" (+{err.error_count() - 3} more)"
    return "; ".join(parts) + more


_ACT_REQUEST_KEYS = frozenset({"kind", "schema_version", "states", "mode", "worker"})
_ACT_MODES = ("explore", "exploit")


def decode_act_request(data: Any) -> tuple[np.ndarray, str, str | None]:
    """``(states, mode, worker)`` of ``decode(data, ActRequest)``: the same requests accepted, with the
    same values, and the same reasons (MessageError) for the rest. A well-formed request (the fields
    of an ActRequest and nothing else, every check of its validation passed here: the states an array
    of the wire layout or numbers that `array_from_wire` takes, 2-D, non-empty, numeric, finite; a
    known mode; a valid worker id or none) is read without building a model (pydantic's pass and
    ``model_construct`` were ~17 of an act query's ~32 us of decoding here); anything else goes
    through `decode`, which says why it is refused."""
    raw = data.to_bytes() if hasattr(data, "to_bytes") else data
    if isinstance(raw, (bytes, bytearray, memoryview)):
        try:
            body = msgpack.unpackb(raw, raw=False, strict_map_key=True)
        except Exception:  # noqa: BLE001 - decode below says why
            body = None
        if (type(body) is dict and body.get("kind") == "act" and body.keys() <= _ACT_REQUEST_KEYS
                and type(body.get("schema_version")) is int and body["schema_version"] == SCHEMA_VERSION):
            mode = body.get("mode", "explore")
            worker = body.get("worker")
            if type(mode) is str and mode in _ACT_MODES and (worker is None or _valid_name(worker)):
                try:
                    states = _float2d(array_from_wire(body.get("states")), "states")
                except (ValueError, TypeError):
                    states = None
                if type(states) is np.ndarray:
                    return states, mode, worker
    req = decode(raw, ActRequest)
    return req.states, req.mode, req.worker


def _valid_name(value) -> bool:
    try:
        return type(value) is str and check_name(value) == value
    except ValueError:
        return False


def encode_act_reply(actions: np.ndarray, map_version: int, policy: str) -> bytes:
    """``encode(ActReply(actions=actions, map_version=map_version, policy=policy))``, the same bytes,
    without building and dumping the model for a reply whose fields are the service's own: a 1-D
    int64 array, an int and a str (anything else goes through the model, which validates it)."""
    if (type(actions) is np.ndarray and actions.dtype == np.int64 and actions.ndim == 1
            and type(map_version) is int and type(policy) is str):
        return msgpack.packb({"schema_version": SCHEMA_VERSION, "actions": array_to_wire(actions),
                              "map_version": map_version, "policy": policy, "kind": ActReply.KIND},
                             use_bin_type=True)
    return encode(ActReply(actions=actions, map_version=map_version, policy=policy))


def peek_transition_count(data: Any) -> int | None:
    """The number of transitions a TransitionBatch's bytes say they hold, from the msgpack alone
    (its ``actions`` array's shape), without the validation ``decode`` does (~10 of ~110 us for a
    batch of 256 16-dim transitions); None where the bytes do not look like a batch. For a
    consumer that skips batches past a rate limit: it counts what it skips without decoding it.
    A number here says nothing about the batch being valid."""
    if hasattr(data, "to_bytes"):  # zenoh.ZBytes
        data = data.to_bytes()
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception:  # noqa: BLE001 - msgpack raises several unrelated types: not a batch
        return None
    if not isinstance(body, dict) or body.get("kind") != TransitionBatch.KIND:
        return None
    actions = body.get("actions")
    if (isinstance(actions, (list, tuple)) and len(actions) == 3 and isinstance(actions[1], (list, tuple))
            and len(actions[1]) == 1 and type(actions[1][0]) is int and actions[1][0] >= 0):
        return actions[1][0]
    return None


def decode(data: Any, expected: type[Message] | tuple[type[Message], ...] | None = None) -> Message:
    """msgpack bytes -> model; raises MessageError(reason) for anything invalid."""
    if hasattr(data, "to_bytes"):  # zenoh.ZBytes
        data = data.to_bytes()
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(f"payload must be bytes, got {type(data).__name__}")
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise MessageError(f"not msgpack: {type(exc).__name__}: {exc}") from None
    if not isinstance(body, dict):
        raise MessageError(f"message must be a msgpack map, got {type(body).__name__}")
    kind = body.pop("kind", None)
    version = body.get("schema_version")
    if type(version) is not int or version != SCHEMA_VERSION:  # True == 1 in Python: not a version
        raise MessageError(f"schema_version {version!r} is not {SCHEMA_VERSION}")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise MessageError(f"unknown message kind {kind!r}")
    if expected is not None:
        allowed = expected if isinstance(expected, tuple) else (expected,)
        if cls not in allowed:
            names = ", ".join(c.KIND for c in allowed)
            raise MessageError(f"expected a {names} message, got {kind!r}")
    try:
        return cls.model_validate(body)
    except ValidationError as exc:
        raise MessageError(f"invalid {kind}: {_short(exc)}") from None
