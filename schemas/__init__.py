"""classmap.schemas: wire messages (pydantic v2) and their msgpack codec."""
from .keys import DEFAULT_MAP, MapKeys, check_name
from .messages import (
    ALLOWED_DTYPES,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    Ack,
    ActReply,
    ActRequest,
    DimensionSpec,
    EpisodeSummary,
    ErrorReply,
    Health,
    LookupReply,
    LookupRequest,
    MapVersion,
    Message,
    MessageError,
    SnapshotReply,
    SpaceDeclaration,
    Stats,
    TransitionBatch,
    WorkerIngest,
    array_from_wire,
    array_to_wire,
    arrays_checksum,
    decode,
    encode,
)

__all__ = [
    "ALLOWED_DTYPES", "MESSAGE_TYPES", "SCHEMA_VERSION", "DEFAULT_MAP", "MapKeys", "check_name",
    "Ack", "ActReply", "ActRequest", "DimensionSpec", "EpisodeSummary", "ErrorReply", "Health",
    "LookupReply", "LookupRequest", "MapVersion", "Message", "MessageError", "SnapshotReply",
    "SpaceDeclaration", "Stats", "TransitionBatch", "WorkerIngest",
    "array_from_wire", "array_to_wire", "arrays_checksum", "decode", "encode",
]
