"""The policy's act codec (decode_act_request, encode_act_reply) against the models' decode and
encode: every request, good or bad, gets the same model or the same reason; every reply the same
bytes."""
import msgpack
import numpy as np
import pytest

from classmap.schemas import (
    SCHEMA_VERSION, ActReply, ActRequest, MessageError, array_to_wire, decode, decode_act_request, encode,
    encode_act_reply,
)


def body(**change):
    out = {"schema_version": SCHEMA_VERSION, "states": array_to_wire(np.arange(6.0).reshape(2, 3)),
           "mode": "explore", "worker": None, "kind": "act"}
    for k, v in change.items():
        if v is KeyError:
            out.pop(k, None)
        else:
            out[k] = v
    return out


F8 = lambda a: array_to_wire(np.asarray(a, np.float64))  # noqa: E731
CASES = [
    body(), body(mode="exploit"), body(mode=KeyError), body(worker=KeyError), body(worker="w-1.a_B"),
    body(states=array_to_wire(np.ones((1, 4), np.float32))), body(states=array_to_wire(np.ones((5, 2), np.int64))),
    body(states=[[1.0, 2.0], [3.0, 4.0]]), body(states=[[1, 2]]),
    # refused: each for its own reason
    body(mode="greedy"), body(mode=1), body(mode=None), body(worker="a/b"), body(worker=""), body(worker=3),
    body(worker="x" * 65), body(states=F8([[np.nan, 1.0]])), body(states=F8([[np.inf]])), body(states=F8([1.0, 2.0])),
    body(states=F8(np.zeros((0, 3)))), body(states=F8(np.zeros((2, 0)))), body(states=array_to_wire(np.ones((2, 2), bool))),
    body(states=["<f8", [2, 3], b"\x00" * 8]), body(states=["<c16", [1, 1], b"\x00" * 16]), body(states=None),
    body(states=KeyError), body(states="abc"), body(states=[["a", "b"]]), body(states=[[1.0], [1.0, 2.0]]),
    body(extra=1), body(kind="lookup"), body(kind="nope"), body(kind=KeyError), body(schema_version=2),
    body(schema_version=True), body(schema_version=1.0), body(schema_version=KeyError),
]


def outcome(fn, data):
    try:
        states, mode, worker = fn(data)
    except MessageError as exc:
        return ("refused", exc.reason)
    assert type(states) is np.ndarray
    return ("accepted", states.dtype.str, states.shape, states.tobytes(), mode, worker)


def model_fields(data):
    msg = decode(data, ActRequest)
    assert type(msg) is ActRequest and msg.schema_version == SCHEMA_VERSION
    return msg.states, msg.mode, msg.worker


@pytest.mark.parametrize("i", range(len(CASES)))
def test_decode_act_request_accepts_and_refuses_as_decode(i):
    data = msgpack.packb(CASES[i], use_bin_type=True)
    assert outcome(decode_act_request, data) == outcome(model_fields, data)


def test_decode_act_request_refuses_what_is_not_a_request():
    for data in (b"", b"\xc1", b"\x93\x01\x02", msgpack.packb([1, 2]), msgpack.packb({1: 2}), "text", None):
        with pytest.raises(MessageError) as fast:
            decode_act_request(data)
        with pytest.raises(MessageError) as slow:
            decode(data, ActRequest)
        assert fast.value.reason == slow.value.reason
    # a known good case is accepted (the table above is not all refusals)
    assert outcome(decode_act_request, msgpack.packb(body(), use_bin_type=True))[0] == "accepted"


@pytest.mark.parametrize("actions, version, policy", [
    (np.array([0, 3, 1], np.int64), 7, "counts-rmax"), (np.zeros(0, np.int64), 0, ""),
    (np.array([2**40], np.int64), 2**40, "class-agent"), (np.arange(64, dtype=np.int64), 1, "p"),
])
def test_encode_act_reply_writes_the_models_bytes(actions, version, policy):
    fast = encode_act_reply(actions, version, policy)
    assert fast == encode(ActReply(actions=actions, map_version=version, policy=policy))
    back = decode(fast, ActReply)
    assert back.actions.tolist() == actions.tolist() and back.map_version == version and back.policy == policy


def test_encode_act_reply_validates_what_is_not_its_own_layout():
    # other dtypes, numpy ints and the like go through the model (the same bytes, or its refusal)
    assert encode_act_reply(np.array([1, 2], np.int32), 1, "p") == encode(
        ActReply(actions=np.array([1, 2], np.int32), map_version=1, policy="p"))
    assert encode_act_reply(np.array([1]), np.int64(3), "p") == encode(
        ActReply(actions=np.array([1]), map_version=np.int64(3), policy="p"))
    with pytest.raises(ValueError):
        encode_act_reply(np.array([1]), "three", "p")
