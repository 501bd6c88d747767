"""protocol.codec: round trips, error codes, and robustness to any bytes."""

import math
import sys

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import protocol.codec as codec
from protocol.codec import (
    MAX_PAYLOAD_BYTES,
    ProtocolError,
    content_hash,
    decode,
    encode,
    error_reply_from,
)
from protocol.messages import (
    MESSAGE_TYPES,
    ActuatorDeclaration,
    Command,
    ContractAcceptance,
    ContractAck,
    ErrorCode,
    ErrorReply,
    ErrorSetReply,
    ErrorSetRequest,
    PlantState,
)

# ---------------------------------------------------------------- strategies

finite = st.floats(allow_nan=False, allow_infinity=False)
nonneg = st.floats(min_value=0.0, allow_infinity=False)
positive = st.floats(min_value=0.0, exclude_min=True, allow_infinity=False)
ids = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
index = st.integers(min_value=0, max_value=2**63 - 1)
text = st.text(max_size=200)
n_states = st.integers(1, 6)
n_inputs = st.integers(1, 3)


def vec(elements, n):
    return st.lists(elements, min_size=n, max_size=n)


@st.composite
def declarations(draw):
    m = draw(n_inputs)
    pairs = draw(vec(st.tuples(finite, finite).filter(lambda p: p[0] != p[1]), m))
    return ActuatorDeclaration(
        actuator_id=draw(ids),
        n_inputs=m,
        u_min=[min(p) for p in pairs],
        u_max=[max(p) for p in pairs],
    )


@st.composite
def requests(draw):
    n, m = draw(n_states), draw(n_inputs)
    return ErrorSetRequest(
        request_id=draw(ids),
        du_max=draw(vec(positive, m)),
        ts=draw(positive),
        A_p=draw(vec(vec(finite, n), n)),
        B_p=draw(vec(vec(finite, m), n)),
    )


@st.composite
def replies(draw):
    n, m = draw(n_states), draw(n_inputs)
    return ErrorSetReply(
        request_id=draw(ids),
        du_max=draw(vec(positive, m)),
        ts=draw(positive),
        W_x=draw(vec(nonneg, n)),
        W_u=draw(vec(nonneg, m)),
        W_x_paper=draw(st.none() | vec(nonneg, n)),
        truncation=draw(index),
        tail_bound=draw(nonneg),
    )


@st.composite
def acceptances(draw):
    n, m = draw(n_states), draw(n_inputs)
    return ContractAcceptance(
        contract_id=draw(ids),
        du_max=draw(vec(positive, m)),
        ts=draw(positive),
        W_x=draw(vec(nonneg, n)),
        W_u=draw(vec(nonneg, m)),
        accepted=draw(st.booleans()),
    )


acks = st.builds(ContractAck, contract_id=ids, accepted=st.booleans(), message=text)
states = st.builds(
    PlantState,
    loop_id=ids,
    seq=index,
    k=index,
    t=finite,
    x_p=st.lists(finite, min_size=1, max_size=50),
)
commands = st.builds(
    Command, loop_id=ids, seq=index, k=index, u=st.lists(finite, min_size=1, max_size=10)
)
error_replies = st.builds(
    ErrorReply, code=st.sampled_from(ErrorCode), message=text, request_id=st.none() | ids
)
messages = st.one_of(
    declarations(), requests(), replies(), acceptances(), acks, states, commands, error_replies
)

# Random msgpack-able values, to put where a field's value should be.
junk = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5),
    max_leaves=20,
)


def valid_request() -> ErrorSetRequest:
    return ErrorSetRequest(
        request_id="req-7",
        du_max=[0.005],
        ts=0.3,
        A_p=[[-1.0, 0.5], [0.0, -2.0]],
        B_p=[[1.0], [0.5]],
    )


def fields_of(msg=None) -> dict:
    return (msg or valid_request()).model_dump(mode="json")


def code_of(payload: bytes, expected=None) -> ErrorCode:
    with pytest.raises(ProtocolError) as info:
        decode(payload, expected)
    assert info.value.message and "\n" not in info.value.message
    return info.value.code


# ---------------------------------------------------------------- round trips


@settings(max_examples=300)
@given(messages)
def test_round_trip(msg):
    payload = encode(msg)
    assert isinstance(payload, bytes) and len(payload) <= MAX_PAYLOAD_BYTES
    back = decode(payload)
    assert type(back) is type(msg)
    assert back == msg
    assert encode(back) == payload
    assert decode(payload, type(msg)) == msg


@given(messages)
def test_content_hash_is_stable(msg):
    digest = content_hash(msg)
    assert len(digest) == 64 and int(digest, 16) >= 0
    assert content_hash(decode(encode(msg))) == digest


def test_content_hash_distinguishes_and_normalises():
    a = valid_request()
    b = a.model_copy(update={"ts": 0.31})
    assert content_hash(a) != content_hash(b)
    c = a.model_copy(update={"A_p": [[-1.0, 0.5], [-0.0, -2.0]]})
    assert content_hash(a) == content_hash(c)
    assert len(content_hash(a)) <= 64  # usable as a contract_id
    ContractAck(contract_id=content_hash(a), accepted=True)


def test_payload_is_a_plain_map():
    data = msgpack.unpackb(encode(valid_request()), raw=False)
    assert data == fields_of()
    assert data["kind"] == "error_set_request" and data["schema_version"] == 1


def test_largest_legal_message_fits():
    n, m = 50, 10
    msg = ErrorSetRequest(
        request_id="r" * 64,
        du_max=[math.pi] * m,
        ts=math.pi,
        A_p=[[math.pi] * n] * n,
        B_p=[[math.pi] * m] * n,
    )
    assert decode(encode(msg)) == msg


def test_bytearray_and_memoryview_accepted():
    payload = encode(valid_request())
    assert decode(bytearray(payload)) == valid_request()
    assert decode(memoryview(payload)) == valid_request()


# ------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1",  # never used byte
        b"\x92\x01",  # truncated array
        encode(valid_request())[:-3],
        encode(valid_request()) + b"\x00",  # trailing data
        msgpack.packb([1, 2, 3]),
        msgpack.packb("text"),
        msgpack.packb(None),
        msgpack.packb({1: 2}),  # non-string key
        msgpack.packb({"kind": b"command"}, use_bin_type=True),  # bin
        msgpack.packb(msgpack.ExtType(5, b"xx")),  # ext
        b"\xdd\xff\xff\xff\xff",  # array header claiming 2**32 items
    ],
)
def test_bad_encoding(payload):
    assert code_of(payload) is ErrorCode.BAD_ENCODING


def test_not_bytes():
    assert code_of("a string") is ErrorCode.BAD_ENCODING


@pytest.mark.parametrize("version", [None, 0, 2, "1", 1.0, True])
def test_bad_schema_version(version):
    data = fields_of()
    if version is None:
        del data["schema_version"]
    else:
        data["schema_version"] = version
    assert code_of(msgpack.packb(data)) is ErrorCode.BAD_SCHEMA_VERSION


@pytest.mark.parametrize("kind", [None, "nonsense", 3, ["command"]])
def test_unknown_kind(kind):
    data = fields_of()
    if kind is None:
        del data["kind"]
    else:
        data["kind"] = kind
    assert code_of(msgpack.packb(data)) is ErrorCode.UNKNOWN_KIND


def test_unexpected_kind():
    payload = encode(valid_request())
    with pytest.raises(ProtocolError) as info:
        decode(payload, (ErrorSetReply, ErrorReply))
    assert info.value.code is ErrorCode.UNKNOWN_KIND
    assert "error_set_reply or error_reply" in info.value.message
    assert decode(payload, ErrorSetRequest) == valid_request()


def test_expected_must_be_message_classes():
    with pytest.raises(TypeError):
        decode(encode(valid_request()), dict)
    with pytest.raises(TypeError):
        decode(encode(valid_request()), ("error_set_request",))


@pytest.mark.parametrize(
    "change, code, field",
    [
        (dict(ts=math.nan), ErrorCode.NOT_FINITE, "ts"),
        (dict(ts=math.inf), ErrorCode.NOT_FINITE, "ts"),
        (dict(A_p=[[-1.0, -math.inf], [0.0, -2.0]]), ErrorCode.NOT_FINITE, "A_p[0][1]"),
        (dict(du_max=[math.nan]), ErrorCode.NOT_FINITE, "du_max[0]"),
        (dict(A_p=[[-1.0, 0.5], [0.0]]), ErrorCode.BAD_DIMENSIONS, "A_p[1]"),
        (dict(B_p=[[1.0, 2.0], [0.5, 1.0]]), ErrorCode.BAD_DIMENSIONS, "B_p[0]"),
        (dict(B_p=[[1.0]]), ErrorCode.BAD_DIMENSIONS, "B_p"),
        (dict(du_max=[]), ErrorCode.BAD_DIMENSIONS, "du_max"),
        (dict(A_p=[[0.0] * 51] * 51), ErrorCode.BAD_DIMENSIONS, "A_p"),
        (dict(ts=-0.3), ErrorCode.BAD_VALUE, "ts"),
        (dict(du_max=[0.0]), ErrorCode.BAD_VALUE, "du_max[0]"),
        (dict(request_id="bad id"), ErrorCode.BAD_VALUE, "request_id"),
        (dict(request_id=""), ErrorCode.BAD_VALUE, "request_id"),
        (dict(ts="0.3"), ErrorCode.BAD_FIELDS, "ts"),
        (dict(ts=None), ErrorCode.BAD_FIELDS, "ts"),
        (dict(A_p=3.0), ErrorCode.BAD_FIELDS, "A_p"),
        (dict(x_a=[0.0, 0.0]), ErrorCode.BAD_FIELDS, "x_a"),
    ],
)
def test_field_errors(change, code, field):
    data = fields_of()
    data.update(change)
    with pytest.raises(ProtocolError) as info:
        decode(msgpack.packb(data))
    assert info.value.code is code, info.value
    assert field in info.value.message
    assert info.value.message.startswith("error_set_request:")


def test_missing_field():
    data = fields_of()
    del data["B_p"]
    with pytest.raises(ProtocolError) as info:
        decode(msgpack.packb(data))
    assert info.value.code is ErrorCode.BAD_FIELDS
    assert "missing field 'B_p'" in info.value.message


def test_request_id_is_kept_for_the_error_reply():
    data = fields_of()
    data["ts"] = math.nan
    with pytest.raises(ProtocolError) as info:
        decode(msgpack.packb(data))
    assert info.value.request_id == "req-7"
    reply = error_reply_from(info.value)
    assert reply.code is ErrorCode.NOT_FINITE and reply.request_id == "req-7"
    assert decode(encode(reply)) == reply


def test_oversize_rejected_before_unpacking():
    assert code_of(b"\xc0" * (MAX_PAYLOAD_BYTES + 1)) is ErrorCode.TOO_LARGE
    # at the limit the size is fine; the content is not (trailing data)
    assert code_of(b"\xc0" * MAX_PAYLOAD_BYTES) is ErrorCode.BAD_ENCODING


def test_oversize_rejected_on_encode(monkeypatch):
    monkeypatch.setattr(codec, "MAX_PAYLOAD_BYTES", 40)
    with pytest.raises(ProtocolError) as info:
        encode(valid_request())
    assert info.value.code is ErrorCode.TOO_LARGE


def test_encode_revalidates_mutated_message():
    msg = valid_request()
    msg.du_max.append(math.nan)  # lists inside a frozen model are still lists
    with pytest.raises(ProtocolError) as info:
        encode(msg)
    assert info.value.code is ErrorCode.NOT_FINITE


def test_encode_rejects_non_messages():
    with pytest.raises(TypeError):
        encode({"kind": "command"})


def test_error_reply_from_hides_internal_details():
    reply = error_reply_from(RuntimeError("A_a = [[0, 1], [-21.1, -4.46]]"), "req-1")
    assert reply.code is ErrorCode.INTERNAL
    assert "A_a" not in reply.message and "RuntimeError" in reply.message
    assert reply.request_id == "req-1"
    assert error_reply_from(ValueError("x"), "not an id!").request_id is None
    infeasible = error_reply_from(ProtocolError(ErrorCode.INFEASIBLE, "no W for this Delta U"))
    assert infeasible.code is ErrorCode.INFEASIBLE
    long = error_reply_from(ProtocolError(ErrorCode.BAD_VALUE, "x\n" * 2000))
    assert len(long.message) <= 1024 and "\n" not in long.message


def test_protocol_error_str_and_pickle():
    import pickle

    exc = ProtocolError(ErrorCode.BAD_VALUE, "ts must be > 0", "r1")
    assert str(exc) == "BAD_VALUE: ts must be > 0"
    back = pickle.loads(pickle.dumps(exc))
    assert (back.code, back.message, back.request_id) == (exc.code, exc.message, "r1")


# --------------------------------------------------- decode never misbehaves


def assert_decodes_or_protocol_error(payload: bytes) -> None:
    try:
        msg = decode(payload)
    except ProtocolError as exc:
        assert isinstance(exc.code, ErrorCode)
        assert exc.code is not ErrorCode.INTERNAL, exc  # INTERNAL would be our bug
    else:
        assert type(msg) in MESSAGE_TYPES.values()


@settings(max_examples=1000)
@given(st.binary(max_size=512))
def test_random_bytes(payload):
    assert_decodes_or_protocol_error(payload)


@settings(max_examples=500)
@given(st.sampled_from(list(MESSAGE_TYPES)), st.dictionaries(st.text(max_size=12), junk, max_size=8))
def test_random_maps_with_a_known_kind(kind, data):
    data.update(kind=kind, schema_version=1)
    assert_decodes_or_protocol_error(msgpack.packb(data))


@settings(max_examples=500)
@given(messages, st.data())
def test_one_field_replaced_by_junk(msg, data):
    fields = msg.model_dump(mode="json")
    name = data.draw(st.sampled_from(sorted(fields)))
    fields[name] = data.draw(junk)
    assert_decodes_or_protocol_error(msgpack.packb(fields))


@settings(max_examples=500)
@given(messages, st.data())
def test_corrupted_bytes(msg, data):
    payload = bytearray(encode(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(payload) - 1))
        payload[i] = data.draw(st.integers(0, 255))
    assert_decodes_or_protocol_error(bytes(payload))


def test_deep_nesting():
    for depth in (10, 500, 2000, 30000):
        assert_decodes_or_protocol_error(b"\x91" * depth + b"\xc0")
        inner = b"\x91" * depth + b"\xc0"
        data = msgpack.packb({"schema_version": 1, "kind": "command", "loop_id": "L"})
        # replace the map header (3 entries) by 4 and append a deeply nested 'u'
        payload = b"\x84" + data[1:] + msgpack.packb("u") + inner
        assert_decodes_or_protocol_error(payload)


def test_importable_without_zenoh(procs):
    code = (
        "import sys; sys.modules['zenoh'] = None\n"
        "import protocol, protocol.messages, protocol.codec, protocol.keys\n"
        "assert 'zenoh' not in [m.split('.')[0] for m in sys.modules if sys.modules[m]]\n"
    )
    procs.run([sys.executable, "-c", code], check=True, timeout=60)


# --- the loop's fast path: it must agree with the full validation ------------------------------

def test_fast_path_for_states_and_commands_agrees_with_pydantic(monkeypatch):
    """decode() skips pydantic for a plant state or command whose fields are exactly of the
    accepted types; every variant below (valid or not) must give what the full validation gives."""
    import copy

    from protocol import codec
    from protocol.codec import _decode
    from protocol.messages import Command, PlantState

    def outcome(payload):
        try:
            return "ok", _decode(payload, None).model_dump()
        except ProtocolError as exc:
            return "err", exc.code

    good_state = {"schema_version": 1, "kind": "plant_state", "loop_id": "L-1", "seq": 3, "k": 3, "t": 0.9,
                  "x_p": [0.1, -0.2], "u_held": [0.01], "auth": "ab" * 16, "realtime": False}
    good_cmd = {"schema_version": 1, "kind": "command", "loop_id": "L-1", "seq": 3, "k": 3, "u": [0.01],
                "auth": "cd" * 16}
    bad_values = [None, True, 1, -1, 2**63, 1.0, math.nan, math.inf, "x", "", "L 1", "A" * 65, [], [1.0] * 51,
                  [1], [math.nan], [True], ["1.0"], "AB" * 16, "ab" * 15, "ab" * 33, {"a": 1},
                  "L-1\n", "ab" * 16 + "\n", "\nL"]
    for good, cls in ((good_state, PlantState), (good_cmd, Command)):
        variants = [good]
        for key in list(good) + ["extra"]:
            drop = copy.deepcopy(good)
            drop.pop(key, None)
            variants.append(drop)
            for v in bad_values:
                var = copy.deepcopy(good)
                var[key] = v
                variants.append(var)
        hot = dict(codec._HOT)
        fast_taken = 0
        for var in variants:
            payload = msgpack.packb(var, use_bin_type=True)
            fast = outcome(payload)
            monkeypatch.setattr(codec, "_HOT", {})
            full = outcome(payload)
            monkeypatch.setattr(codec, "_HOT", hot)
            assert fast == full, var
            fast_taken += fast[0] == "ok" and hot[var.get("kind", cls.model_fields["kind"].default)](var) \
                if isinstance(var.get("kind"), str) and var.get("kind") in hot else 0
        assert fast_taken >= 5        # the fast path did run, on the valid variants


def test_loop_encoders_and_constructor_agree_with_the_models():
    """encode_command / encode_state give the bytes of encode(Command(...)) / encode(PlantState(...))
    and refuse what the models refuse; decode's constructor builds what model_construct builds."""
    import pydantic

    from protocol import codec
    from protocol.messages import Command, PlantState

    for auth in (None, "ab" * 16):
        for u in ([0.1], [0.1, -2.5]):
            assert codec.encode_command("L-1", 3, 4, u, auth) == encode(Command(loop_id="L-1", seq=3, k=4, u=u,
                                                                                auth=auth))
        for u_held in (None, [0.0]):
            for realtime in (None, True, False):
                want = encode(PlantState(loop_id="L-1", seq=3, k=4, t=1.2, x_p=[0.1, -0.2], u_held=u_held, auth=auth,
                                         realtime=realtime))
                got = codec.encode_state("L-1", 3, 4, 1.2, [0.1, -0.2], u_held, auth, realtime)
                assert got == want
                a, b = decode(got, PlantState), PlantState.model_construct(**msgpack.unpackb(got))
                assert a == b and list(a.__dict__) == list(b.__dict__) and a.model_fields_set == b.model_fields_set
                assert encode(a) == encode(b) == want
    for bad in ([math.nan], [], [0.0] * 51):      # the model's error, nothing sent
        with pytest.raises(pydantic.ValidationError):
            codec.encode_command("L-1", 3, 4, bad, None)
    # off the fast path (an int), the model decides, as encode(Command(...)) would
    assert codec.encode_command("L-1", 3, 4, [1], None) == encode(Command(loop_id="L-1", seq=3, k=4, u=[1]))
    with pytest.raises(pydantic.ValidationError):
        codec.encode_state("L 1", 3, 4, 1.2, [0.1], None, None)


def test_the_loops_lane_for_plant_states_takes_only_what_decode_builds_the_same():
    """decode_plant_state (the lockstep controller's lane) returns a map only for a plant state
    that decode() accepts, and then exactly the fields decode() builds; for anything else it says
    None (the caller decodes the full way), and it never raises."""
    import copy

    from protocol.codec import decode_plant_state
    from protocol.messages import PlantState

    good = {"schema_version": 1, "kind": "plant_state", "loop_id": "L-1", "seq": 3, "k": 3, "t": 0.9,
            "x_p": [0.1, -0.2], "u_held": [0.01], "auth": "ab" * 16, "realtime": False}
    bad_values = [None, True, 1, -1, 2**63, 1.0, math.nan, math.inf, "x", "", "L 1", "A" * 65, [], [1.0] * 51,
                  [1], [math.nan], [True], ["1.0"], "AB" * 16, "ab" * 15, {"a": 1}, "L-1\n"]
    variants = [good, {**good, "kind": "command"}, {**good, "schema_version": True}, {**good, "schema_version": 2}]
    for key in list(good) + ["extra"]:
        drop = copy.deepcopy(good)
        drop.pop(key, None)
        variants.append(drop)
        for v in bad_values:
            variants.append({**copy.deepcopy(good), key: v})
    taken = 0
    for var in variants:
        payload = msgpack.packb(var, use_bin_type=True)
        d = decode_plant_state(payload)
        if d is None:
            continue
        taken += 1
        full = decode(payload, PlantState)       # raises if the lane took what decode refuses
        assert _fields(full) == _fields_of_map(PlantState, d), var
    assert taken >= 5 and decode_plant_state(msgpack.packb(good)) == good
    for junk_payload in (b"", b"\xc1", b"\x91" * 5000 + b"\xc0", bytearray(msgpack.packb(good)), memoryview(b"x"),
                         "text", None, b"\x00" * (64 * 1024 + 1), msgpack.packb([1, 2])):
        assert decode_plant_state(junk_payload) is None


@settings(max_examples=500)
@given(st.data())
def test_the_loops_lane_never_raises_and_agrees_on_corrupted_states(data):
    from protocol.codec import decode_plant_state
    from protocol.messages import PlantState

    payload = bytearray(encode(PlantState(loop_id="L-1", seq=3, k=3, t=0.9, x_p=[0.1, -0.2], u_held=[0.01],
                                          auth="ab" * 16)))
    for _ in range(data.draw(st.integers(1, 4))):
        payload[data.draw(st.integers(0, len(payload) - 1))] = data.draw(st.integers(0, 255))
    d = decode_plant_state(bytes(payload))
    if d is not None:
        assert _fields(decode(bytes(payload), PlantState)) == _fields_of_map(PlantState, d)


def _fields(msg) -> dict:
    return {name: getattr(msg, name) for name in type(msg).model_fields}


def _fields_of_map(cls, d: dict) -> dict:
    assert set(d) <= set(cls.model_fields)
    return {name: d[name] if name in d else f.default for name, f in cls.model_fields.items()}


def test_loop_tags_are_the_keyed_hash_of_the_whole_message():
    """protocol.auth's tags (LoopTags, which hashes each loop's constant prefix once) are keyed
    BLAKE2b-128 over the documented encoding of the whole message, computed here from scratch."""
    import hashlib
    import random
    import struct

    from protocol.auth import LoopTags, command_tag, new_session_key, state_tag

    def text(s):
        return struct.pack("<I", len(s.encode())) + s.encode()

    def mac(key, parts):
        return hashlib.blake2b(parts, key=bytes.fromhex(key), digest_size=16).hexdigest()

    rng = random.Random(5)
    for i in range(300):
        key, lid = new_session_key(), rng.choice(["L", "loop-7", "x" * 64])
        u = [rng.uniform(-1, 1) for _ in range(rng.randint(0, 4))]
        x = [rng.gauss(0, 1) for _ in range(rng.randint(1, 5))]
        held = None if i % 3 == 0 else u
        want_cmd = mac(key, b"cmd" + text(lid) + struct.pack(f"<QQI{len(u)}d", i, i + 1, len(u), *u))
        hu = [] if held is None else held
        want_st = mac(key, b"st" + text(lid) + struct.pack(f"<QQdI{len(x)}d?I{len(hu)}d", i, i, 0.1 * i, len(x), *x,
                                                         held is not None, len(hu), *hu))
        tags = LoopTags(key, lid)
        assert command_tag(key, lid, i, i + 1, u) == tags.command(i, i + 1, u) == want_cmd
        assert state_tag(key, lid, i, i, 0.1 * i, x, held) == tags.state(i, i, 0.1 * i, x, held) == want_st
        assert state_tag(key, lid, i, i, 0.1 * i, np.array(x), None if held is None else np.array(held)) == want_st
