"""Wire schemas: round trips, and every kind of bad message rejected with a reason."""
import msgpack
import numpy as np
import pytest

from classmap.schemas import (
    SCHEMA_VERSION, Ack, ActReply, ActRequest, DimensionSpec, EpisodeSummary, ErrorReply, Health,
    LookupReply, LookupRequest, MapKeys, MapVersion, MessageError, SnapshotReply, SpaceDeclaration,
    Stats, TransitionBatch, WorkerIngest, array_from_wire, array_to_wire, arrays_checksum, decode, encode,
)


def batch(n=8, d=3, **kw):
    rng = np.random.default_rng(0)
    fields = dict(worker="w-1", seq=4, first_unacked=2, sent_before=32,
                  states=rng.normal(size=(n, d)), actions=rng.integers(0, 4, n),
                  next_states=rng.normal(size=(n, d)).astype(np.float32), rewards=rng.normal(size=n),
                  done=rng.random(n) > 0.5, episodes=[EpisodeSummary(length=3, episode_return=1.0, success=True)])
    fields.update(kw)
    return TransitionBatch(**fields)


def space():
    return SpaceDeclaration(map="m", sender="w-1",
                            dims=[DimensionSpec(name="x", resolution=0.1),
                                  DimensionSpec(name="th", kind="circular", resolution=0.05),
                                  DimensionSpec(name="colour", kind="categorical", resolution=1.0,
                                                categories=["red", "green"])],
                            actions=["fwd", "left"])


def raw(msg):
    body = msg.model_dump()
    body["kind"] = msg.KIND
    return body


def test_transition_batch_round_trip_keeps_arrays_exactly():
    b = batch()
    out = decode(encode(b), TransitionBatch)
    for f in ("states", "actions", "next_states", "rewards", "done"):
        got, want = getattr(out, f), getattr(b, f)
        assert got.dtype == want.dtype and got.shape == want.shape
        assert np.array_equal(got, want)
    assert (out.worker, out.seq, out.first_unacked, out.sent_before) == ("w-1", 4, 2, 32)
    assert out.episodes == b.episodes and out.n == 8


@pytest.mark.parametrize("msg", [
    space(),
    Ack(worker="w", acked_through=7, missing=[3, 5]),
    LookupRequest(states=np.zeros((2, 3)), worker="w"),
    LookupReply(contexts=np.zeros((2, 4), np.int64), margins=np.ones((2, 4)),
                signatures=np.arange(2), version=3, n_transitions=10, applied_through=4),
    ActRequest(states=np.ones((1, 3)), mode="exploit"),
    ActReply(actions=np.array([1, 0]), map_version=2, policy="p"),
    Stats(map="m", declared=True, workers={"w": WorkerIngest(received_batches=2)}, space=space(),
          learning_curve=[[1.0, 2.0, 0.5]]),
    Health(service="map", ready=True, info={"a": 1}),
    MapVersion(version=1, n_contexts=3, transitions_applied=9),
    SnapshotReply(version=1, n_transitions=2, space=space(), snapshot=b"\x00\x01",
                  sample_states=np.zeros((0, 3))),
    ErrorReply(reason="no"),
])
def test_every_message_round_trips(msg):
    out = decode(encode(msg))
    assert type(out) is type(msg)
    assert encode(out) == encode(msg)


def test_array_wire_format_is_dtype_shape_bytes():
    a = np.arange(6, dtype=">i4").reshape(2, 3)  # big-endian input goes out little-endian
    dtype, shape, data = array_to_wire(a)
    assert (dtype, shape, data) == ("<i4", [2, 3], np.arange(6, dtype="<i4").tobytes())
    assert np.array_equal(array_from_wire([dtype, shape, data]), a)
    with pytest.raises(ValueError, match="cannot go on the wire"):
        array_to_wire(np.array(["a"]))


def test_categorical_dimension_counts_its_categories():
    assert space().dims[2].n_categories == 2
    with pytest.raises(ValueError, match="n_categories 3 but 2"):
        DimensionSpec(name="c", kind="categorical", resolution=1.0, n_categories=3, categories=["a", "b"])
    with pytest.raises(ValueError):
        DimensionSpec(name="c", kind="weird", resolution=1.0)
    with pytest.raises(ValueError):
        DimensionSpec(name="c", resolution=0.0)
    with pytest.raises(ValueError):
        SpaceDeclaration(map="m", sender="w", dims=[DimensionSpec(name="x", resolution=1)], actions=["a", "a"])


def _reason(data, expected=None):
    with pytest.raises(MessageError) as info:
        decode(data, expected)
    assert isinstance(info.value, ValueError) and info.value.reason
    return info.value.reason


def test_bad_bytes_and_envelopes_are_rejected_with_reasons():
    assert "not msgpack" in _reason(b"\xc1")
    assert "msgpack map" in _reason(msgpack.packb([1, 2]))
    body = raw(batch())
    assert "schema_version" in _reason(msgpack.packb({**body, "schema_version": SCHEMA_VERSION + 1}))
    assert "schema_version" in _reason(msgpack.packb({**body, "schema_version": True}))
    assert "schema_version" in _reason(msgpack.packb({**body, "schema_version": 1.0}))
    assert "unknown message kind" in _reason(msgpack.packb({**body, "kind": "nope"}))
    assert "expected a act" in _reason(encode(batch()), ActRequest)
    assert "payload must be bytes" in _reason("text")


@pytest.mark.parametrize("change, words", [
    (lambda b: b.update(states=["<f8", [8, 3], b"\0" * 10]), "needs 192 bytes"),
    (lambda b: b.update(states=["<c16", [8, 3], b"\0" * 384]), "not allowed"),
    (lambda b: b.update(states=["<f8", [8, -3], b""]), "non-negative"),
    (lambda b: b.update(states=array_to_wire(np.full((8, 3), np.nan))), "NaN or Inf"),
    (lambda b: b.update(rewards=array_to_wire(np.array([np.inf] * 8))), "NaN or Inf"),
    (lambda b: b.update(next_states=array_to_wire(np.zeros((8, 4)))), "next_states shape"),
    (lambda b: b.update(actions=array_to_wire(np.zeros(7, np.int64))), "actions must have shape"),
    (lambda b: b.update(actions=array_to_wire(np.full(8, -1))), "actions must be >= 0"),
    (lambda b: b.update(actions=array_to_wire(np.zeros(8))), "actions has dtype"),
    (lambda b: b.update(states=array_to_wire(np.zeros(8))), "must be 2-D"),
    (lambda b: b.update(worker="a/b"), "invalid worker id"),
    (lambda b: b.update(seq=-1), "seq"),
    (lambda b: b.update(first_unacked=9), "first_unacked"),
    (lambda b: b.update(extra=1), "extra"),
    (lambda b: b.pop("states"), "states"),
    (lambda b: b.update(checksum=arrays_checksum(np.ones((8, 3)))), "damaged on the way"),
    (lambda b: b.update(checksum=-1), "checksum"),
])
def test_invalid_batches_are_rejected_as_a_whole(change, words):
    body = raw(batch())
    change(body)
    assert words in _reason(msgpack.packb(body, use_bin_type=True), TransitionBatch)


def test_keys_refuse_wildcards_and_separators():
    keys = MapKeys("m1")
    assert keys.transitions("w-1") == "classmap/m1/transitions/w-1"
    assert keys.act == "classmap/m1/policy/act"
    for bad in ("a/b", "*", "", "x" * 65, "a$b"):
        with pytest.raises(ValueError):
            keys.transitions(bad)


def test_checksum_covers_the_array_bytes_a_sender_computes():
    b = batch()
    crc = arrays_checksum(b.states, b.actions, b.next_states, b.rewards, b.done)
    signed = b.model_copy(update={"checksum": crc})
    back = decode(encode(signed), TransitionBatch)
    assert back.checksum == crc
    # one flipped bit inside a float leaves valid msgpack; the checksum catches it
    body = raw(signed)
    damaged = bytearray(body["states"][2])
    damaged[5] ^= 0x10
    body["states"] = [body["states"][0], body["states"][1], bytes(damaged)]
    assert "damaged on the way" in _reason(msgpack.packb(body, use_bin_type=True), TransitionBatch)
    # big-endian input checks against the little-endian wire bytes
    assert arrays_checksum(b.states.astype(">f8")) == arrays_checksum(b.states)


def test_a_batchs_transition_count_is_read_from_its_msgpack_alone():
    from classmap.schemas import peek_transition_count

    assert peek_transition_count(encode(batch(n=37))) == 37
    assert peek_transition_count(encode(batch(n=1))) == 1
    body = raw(batch(n=5))
    body["actions"] = array_to_wire(np.zeros((5, 2), np.int64))  # a 2-D actions array: not a count
    for data in (b"\xc1", b"not msgpack at all", msgpack.packb([1, 2]), encode(ActRequest(states=np.zeros((2, 3)))),
                 msgpack.packb(body, use_bin_type=True), encode(space())):
        assert peek_transition_count(data) is None
