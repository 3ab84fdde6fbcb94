"""Bad input, property-based: every generated bad message is rejected with a reason.

Two levels. The codec level runs hypothesis over >= 10k generated messages per
endpoint (transitions, lookup, act, declare) through the same checks the
services apply (`decode` with the expected model, then the map's own batch check
or the declared dimensions), cheaply in-process. The service level sends a
bounded sample of those messages to a real router + map + policy on 127.0.0.1,
interleaved with good traffic: each bad put is counted against its sender with a
reason, each bad get gets an error reply with a reason, the services stay up,
and every good transition is applied exactly once.
"""
import math
import os
import signal
import subprocess
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from classmap.schemas import (
    ActReply, ActRequest, DimensionSpec, Health, LookupReply, LookupRequest, MapKeys, MessageError,
    SpaceDeclaration, Stats, TransitionBatch, decode, encode,
)
from classmap.schemas.messages import MAX_ARRAY_BYTES
from classmap.services.map_service import MapService
from classmap.services.up import free_endpoint, service_command
from classmap.sim_worker.client import MapClient, RemoteError, open_session, query
from waiting import wait_until as _wait

D, A = 4, 8
MAP = "fuzz"
SENDER = "vandal"
SPACE = SpaceDeclaration(map=MAP, sender="probe", actions=[f"a{i}" for i in range(A)],
                         dims=[DimensionSpec(name=f"x{i}", resolution=0.05) for i in range(D)])
DRAWN = 10                # bad messages drawn per hypothesis example, plus
TRUNCATIONS = 15          # truncations of a good message at drawn points (cheap to make)
EXAMPLES = 420            # 420 x 25 = 10,500 messages per endpoint
SETTINGS = settings(max_examples=EXAMPLES, deadline=None, database=None,
                    suppress_health_check=list(HealthCheck))
SENT_PER_ENDPOINT = {"transitions": 400, "lookup": 150, "act": 150, "declare": 100}
RECORDED: dict[str, list[bytes]] = {k: [] for k in SENT_PER_ENDPOINT}  # for the service-level test


def arr(a):
    a = np.ascontiguousarray(a)
    return [a.dtype.str, list(a.shape), a.tobytes()]


def good_body(kind: str, n: int = 3) -> dict:
    rng = np.random.default_rng(n)
    if kind == "transitions":
        msg = TransitionBatch(worker=SENDER, seq=5, first_unacked=2, sent_before=10,
                              states=rng.normal(size=(n, D)), actions=rng.integers(0, A, n),
                              next_states=rng.normal(size=(n, D)), rewards=np.zeros(n),
                              done=np.zeros(n, bool), sent_at=1.0)
    elif kind == "lookup":
        msg = LookupRequest(states=rng.normal(size=(n, D)), worker=SENDER)
    elif kind == "act":
        msg = ActRequest(states=rng.normal(size=(n, D)), mode="explore", worker=SENDER)
    else:
        msg = SPACE.model_copy(update={"sender": SENDER})
    body = msg.model_dump()
    body["kind"] = msg.KIND
    return body


# ------------------------------------------------------------------ what the services check
def verdict(kind: str, payload: bytes) -> str | None:
    """The reason the service would reject `payload` with (None: it would accept it)."""
    expected = {"transitions": TransitionBatch, "lookup": LookupRequest, "act": ActRequest,
                "declare": SpaceDeclaration}[kind]
    try:
        msg = decode(payload, expected)
        if kind == "transitions":
            if msg.worker != SENDER:
                raise ValueError(f"worker id {msg.worker!r} differs from key {SENDER!r}")
            MapService._check_batch(SimpleNamespace(space=SPACE), msg)  # the map's own check
        elif kind in ("lookup", "act"):
            if msg.states.shape[1] != D:
                raise ValueError(f"states have {msg.states.shape[1]} dimensions, the map declares {D}")
        elif msg.map != MAP:
            raise ValueError(f"declaration is for map {msg.map!r}")
        elif not SPACE.same_space(msg):
            raise ValueError("map already holds a different space")
    except MessageError as exc:
        return exc.reason
    except ValueError as exc:
        return str(exc)
    return None


# ------------------------------------------------------------------ bad-message strategies
ARRAY_FIELDS = {"transitions": ["states", "actions", "next_states", "rewards", "done"],
                "lookup": ["states"], "act": ["states"], "declare": []}
REQUIRED = {"transitions": ["worker", "seq", "first_unacked", "sent_before", "states", "actions",
                            "next_states", "rewards", "done"],
            "lookup": ["states"], "act": ["states"], "declare": ["map", "sender", "dims", "actions"]}
# values that are wrong for a field whatever pydantic's lax coercions do
WRONG = {
    "int": st.sampled_from([None, "abc", [1], {"a": 1}, 1.5, -7, b"\x00"]),
    "str": st.sampled_from([None, 123, 1.5, [1], {"a": 1}, "", "bad/name", "x" * 65]),  # (bytes pass as UTF-8)
    "array": st.one_of(
        st.sampled_from([None, "x", b"bytes", {"a": 1}, [], ["<f8"], ["<f8", [2]],
                         ["<f8", [2, D], b"short"], ["<c16", [1], b"\x00" * 16], ["<f8", [-1, D], b""],
                         ["<f8", "shape", b""], ["<f8", [1, D], "not bytes"]]),
        st.builds(lambda k: ["<f8", [k, D], b"\x00" * (8 * k * D + 1)], st.integers(0, 4))),
    "float": st.sampled_from(["abc", None, [1.0], {"a": 1}, math.nan, math.inf, -math.inf]),
    "list": st.sampled_from(["x", 5, None, [{"length": 0}], [{"nope": 1}], [1, 2], {"a": 1}]),
    # an optional CRC-32: a wrong type, out of range, or a well-formed one that does not match
    "crc32": st.sampled_from(["abc", -1, 2**32, 1.5, [1], {"a": 1}, 12345]),
}
FIELD_TYPE = {"worker": "str", "seq": "int", "first_unacked": "int", "sent_before": "int",
              "incarnation": "str", "sent_at": "float", "episodes": "list", "map": "str", "sender": "str",
              "dims": "list", "actions": "list", "mode": "str", "checksum": "crc32"}


def msgpack_values():
    leaves = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(),
                       st.text(max_size=8), st.binary(max_size=16))
    return st.recursive(leaves, lambda kids: st.one_of(
        st.lists(kids, max_size=4), st.dictionaries(st.text(max_size=6), kids, max_size=4)), max_leaves=10)


@st.composite
def bad_message(draw, kind: str) -> bytes:
    body = good_body(kind, draw(st.integers(1, 6)))
    how = draw(st.sampled_from([
        "random_bytes", "truncated", "random_msgpack", "wrong_type", "missing", "extra",
        "schema_version", "kind", "nan_inf", "dimensions", "huge", "unknown_action", "not_a_map"]))
    if how == "random_bytes":
        data = draw(st.binary(min_size=0, max_size=64))
        if verdict(kind, data) is None:  # random bytes cannot form a valid message; be sure
            data = b"\xc1" + data
        return data
    if how == "truncated":
        full = msgpack.packb(body, use_bin_type=True)
        return full[:draw(st.integers(0, len(full) - 1))]
    if how == "random_msgpack":
        value = draw(msgpack_values())
        if isinstance(value, dict) and draw(st.booleans()):  # envelope right, body random
            value = {**value, "kind": body["kind"], "schema_version": 1}
        return msgpack.packb(value, use_bin_type=True)
    if how == "not_a_map":
        return msgpack.packb(draw(st.sampled_from([[body], list(body), "transitions", 1, None])),
                             use_bin_type=True)
    if how == "wrong_type":
        field = draw(st.sampled_from(sorted(set(body) - {"kind", "schema_version"})))
        if field in ARRAY_FIELDS[kind]:
            body[field] = draw(WRONG["array"])
        elif kind == "declare" and field == "actions":
            body[field] = draw(st.sampled_from([[], "a0", None, ["a0", "a0"], [1, 2]]))
        elif kind == "transitions" and field in ("incarnation", "sent_at", "episodes"):
            body[field] = draw(WRONG[FIELD_TYPE[field]])
            if field == "incarnation" and body[field] == "bad/name":  # no name rule, only 1-32 chars
                body[field] = "x" * 33
        elif field == "worker" and kind in ("lookup", "act"):
            body[field] = draw(st.sampled_from([123, "", "bad/name", "x" * 65, [1]]))
        else:
            body[field] = draw(WRONG[FIELD_TYPE.get(field, "str")])
        return msgpack.packb(body, use_bin_type=True)
    if how == "missing":
        del body[draw(st.sampled_from(REQUIRED[kind]))]
        return msgpack.packb(body, use_bin_type=True)
    if how == "extra":
        body[draw(st.sampled_from(["surprise", "Worker", "evil", "states2"]))] = draw(msgpack_values())
        return msgpack.packb(body, use_bin_type=True)
    if how == "schema_version":
        body["schema_version"] = draw(st.one_of(st.integers(-2**63, 2**63 - 1).filter(lambda v: v != 1),
                                                st.sampled_from(["1", 1.5, 1.0, None, [1], True])))
        return msgpack.packb(body, use_bin_type=True)
    if how == "kind":
        body["kind"] = draw(st.one_of(st.text(max_size=12).filter(
            lambda k: k not in ("transitions", "lookup", "act", "space")),
            st.sampled_from([None, 3, ["act"], "ack", "stats", "health"])))
        return msgpack.packb(body, use_bin_type=True)
    if how == "nan_inf":
        if kind == "declare":
            body["dims"][0]["resolution"] = draw(st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -1.0]))
            return msgpack.packb(body, use_bin_type=True)
        field = draw(st.sampled_from([f for f in ARRAY_FIELDS[kind] if f in ("states", "next_states", "rewards")]))
        values = np.array(decode_array(body[field]), dtype=np.float64)
        values.flat[draw(st.integers(0, values.size - 1))] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        body[field] = arr(values)
        return msgpack.packb(body, use_bin_type=True)
    if how == "dimensions":
        if kind == "declare":
            body["dims"] = draw(st.sampled_from([[], body["dims"][:2], body["dims"] + body["dims"][:1]]))
            return msgpack.packb(body, use_bin_type=True)
        n = np.asarray(decode_array(body["states"])).shape[0]
        shape = draw(st.sampled_from([(n, D + 1), (n, D - 1), (n,), (n, D, 1), (0, D), (n, 0)]))
        field = draw(st.sampled_from([f for f in ARRAY_FIELDS[kind] if f in ("states", "next_states")]))
        body[field] = arr(np.zeros(shape))
        if kind == "transitions" and draw(st.booleans()) and len(shape) == 2 and shape[0] > 0:
            body["next_states"] = arr(np.zeros(shape))  # consistent, but not the map's D
            body["states"] = arr(np.zeros(shape))
        return msgpack.packb(body, use_bin_type=True)
    if how == "huge":
        field = draw(st.sampled_from(ARRAY_FIELDS[kind] or ["dims"]))
        if field == "dims":
            body["dims"][0]["name"] = "x" * draw(st.integers(129, 1 << 20))  # over the 128-char limit
        else:
            k = draw(st.integers(MAX_ARRAY_BYTES // (8 * D) + 1, 2**40))
            body[field] = ["<f8", [k, D], b""]  # claims more than the byte limit; carries nothing
        return msgpack.packb(body, use_bin_type=True)
    # unknown_action
    if kind == "transitions":
        n = len(decode_array(body["actions"]))
        bad = draw(st.sampled_from([A, A + 1, 2**31, -1]))
        a = np.zeros(n, np.int64)
        a[draw(st.integers(0, n - 1))] = bad
        body["actions"] = arr(a)
    elif kind == "act":
        body["mode"] = draw(st.sampled_from(["dance", "", "EXPLORE", None, 3]))
    elif kind == "lookup":
        body["mode"] = "explore"  # lookup has no mode: an unknown field
    else:
        body["actions"] = body["actions"][:-1] + [body["actions"][0]]  # a duplicate action name
    return msgpack.packb(body, use_bin_type=True)


def decode_array(wire):
    dtype, shape, data = wire
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _check_and_record(kind, payloads):
    for p in payloads:
        reason = verdict(kind, p)
        assert isinstance(reason, str) and reason.strip(), f"{kind}: accepted a bad message {p[:80]!r}"
        rec = RECORDED[kind]
        if len(rec) < SENT_PER_ENDPOINT[kind]:
            rec.append(p)
        elif np.random.random() < 0.05:  # keep a spread of the whole run, not just its start
            rec[np.random.randint(len(rec))] = p


@pytest.mark.parametrize("kind", list(SENT_PER_ENDPOINT))
def test_codec_and_checks_reject_every_generated_bad_message(kind):
    counter = {"n": 0}

    full = msgpack.packb(good_body(kind, 4), use_bin_type=True)

    @SETTINGS
    @given(st.lists(bad_message(kind), min_size=DRAWN, max_size=DRAWN),
           st.lists(st.integers(0, len(full) - 1), min_size=TRUNCATIONS, max_size=TRUNCATIONS))
    def run(payloads, cuts):
        payloads = payloads + [full[:c] for c in cuts]
        _check_and_record(kind, payloads)
        counter["n"] += len(payloads)

    run()
    assert counter["n"] >= 10_000
    assert verdict(kind, msgpack.packb(good_body(kind), use_bin_type=True)) is None  # good still passes


def test_a_boolean_schema_version_is_rejected():
    body = good_body("transitions")
    body["schema_version"] = True
    assert verdict("transitions", msgpack.packb(body, use_bin_type=True)) is not None


# ------------------------------------------------------------------ against the real services
def _start(kind, *args, log_dir):
    log = open(os.path.join(log_dir, f"{kind}.log"), "ab")
    return subprocess.Popen(service_command(kind, *args), stdout=log, stderr=subprocess.STDOUT,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)


def _healthy(session, keys, service):
    try:
        h = query(session, keys.health(service), None, Health, timeout=1.0)
    except RemoteError:
        return False
    return h is not None and (h.ready or service == "map")


def _stats(session, keys):
    return query(session, keys.stats, None, Stats, timeout=3.0)


def test_services_reject_bad_traffic_with_reasons_and_apply_all_good_traffic(tmp_path):
    for kind in SENT_PER_ENDPOINT:  # run alone (e.g. -k), the codec test has not filled these
        if len(RECORDED[kind]) < SENT_PER_ENDPOINT[kind]:
            settings(max_examples=SENT_PER_ENDPOINT[kind] // 10 + 1, deadline=None, database=None,
                     suppress_health_check=list(HealthCheck))(
                given(st.lists(bad_message(kind), min_size=10, max_size=10))(
                    lambda payloads, kind=kind: _check_and_record(kind, payloads)))()
    logs = str(tmp_path)
    endpoint = free_endpoint()
    keys = MapKeys(MAP)
    procs = [_start("router", "--listen", endpoint, "--map", MAP, log_dir=logs)]
    session = open_session(endpoint)
    good = vandal = None
    try:
        _wait(lambda: _healthy(session, keys, "router"), 30, "router")
        procs.append(_start("map", "--connect", endpoint, "--map", MAP, "--refit-every", "1",
                            "--max-points-per-action", "256", log_dir=logs))
        procs.append(_start("policy", "--connect", endpoint, "--map", MAP, "--name", "pol", log_dir=logs))
        _wait(lambda: _healthy(session, keys, "map"), 60, "map")
        good = MapClient(session, MAP, "probe", liveliness=False)
        vandal = MapClient(session, MAP, SENDER, liveliness=False)
        good.declare_space(SPACE, timeout=30)
        assert good.wait_for_map(10) and vandal.wait_for_map(10)
        _wait(lambda: _healthy(session, keys, "pol"), 60, "policy ready")

        rng = np.random.default_rng(0)
        n = 32
        bad_puts = RECORDED["transitions"]
        # A few really large bad batches too (4 MB of states with the wrong dimensionality).
        big = good_body("transitions")
        big.update(states=arr(np.zeros((131072, D + 1))), next_states=arr(np.zeros((131072, D + 1))),
                   actions=arr(np.zeros(131072, np.int64)), rewards=arr(np.zeros(131072)),
                   done=arr(np.zeros(131072, bool)))
        bad_puts = bad_puts + [msgpack.packb(big, use_bin_type=True)] * 3
        queries = [(k, p) for k in ("lookup", "act", "declare") for p in RECORDED[k]]
        key_of = {"lookup": keys.lookup, "act": keys.act, "declare": keys.declare}
        expected = {"lookup": LookupReply, "act": ActReply, "declare": SpaceDeclaration}
        good_queries = 0
        for i in range(max(len(bad_puts), len(queries))):
            if i < len(bad_puts):
                vandal.put_raw(bad_puts[i])
            if i < len(queries):
                kind, payload = queries[i]
                with pytest.raises(RemoteError) as err:
                    query(session, key_of[kind], payload, expected[kind], timeout=5.0)
                assert str(err.value).strip(), f"{kind}: an error reply without a reason"
            if i % 4 == 0:  # good traffic interleaved
                good.send(rng.normal(size=(n, D)), rng.integers(0, A, n), rng.normal(size=(n, D)),
                          rng.normal(size=n), rng.random(n) < 0.05)
            if i % 25 == 0:
                reply = query(session, keys.lookup, encode(LookupRequest(states=rng.normal(size=(3, D)))),
                              LookupReply, timeout=5.0)
                assert reply.contexts.shape == (3, A)
                act = query(session, keys.act, encode(ActRequest(states=rng.normal(size=(2, D)))),
                            ActReply, timeout=5.0)
                assert act.actions.shape == (2,) and act.actions.max() < A
                good_queries += 2
        assert good.flush(30)
        stats = _wait(lambda: (lambda s: s if s and s.rejected_by_sender.get(SENDER, 0) >= len(bad_puts)
                               else None)(_stats(session, keys)), 60, "every bad put counted")
        assert stats.rejected_by_sender[SENDER] == len(bad_puts)
        assert all(r.split(": ", 1)[1].strip() for r in stats.recent_reject_reasons)
        probe = stats.workers["probe"]
        assert probe.applied_transitions == good.sent_transitions == probe.sent_transitions
        assert probe.duplicate_batches == 0 and probe.missing_batches == 0
        assert stats.transitions_applied == good.sent_transitions  # nothing of the vandal's got in
        assert good_queries > 0
        for proc in procs:
            assert proc.poll() is None, "a service died"
        assert _healthy(session, keys, "map") and _healthy(session, keys, "pol")
    finally:
        for c in (good, vandal):
            if c is not None:
                c.close()
        session.close()
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)
