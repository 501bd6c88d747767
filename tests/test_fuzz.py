"""Property-based fuzzing of both running nodes over Zenoh (issue item 3, "Bad input"), and of the
contract sessions of the actuator (one contract per controller; no peer can stall, swap or trick it).

The actuator runs as a real process (``actuator-node serve``); the controller as a real
``controller-node run``. Hypothesis generates the payloads: random bytes, msgpack of random
nested objects, maps that look like messages, and mutations of valid messages (bytes flipped,
inserted, deleted or truncated; fields dropped, added or replaced by NaN, inf, huge, negative,
strings, nested lists; wrong schema_version or kind; oversize). The valid messages mutated include
requests tagged with the keys of real sessions (``protocol.auth``), so mutations land on both sides
of every session rule. Generation is derandomized, so a run is reproducible (up to the session keys
the node draws, which only change the hex digits of the tags).

The oracles:

* every query gets exactly one reply within its timeout (5 s for the valid requests, as the
  controller's default; 10 s for fuzz payloads; the maximum latency is printed). An error reply is an
  ``ErrorReply`` with a code of ``ErrorCode``, never ``INTERNAL``, and one line of text. When the
  payload does not decode as the key's request (``protocol.codec.decode``, the spec), the code and request
  id are the decoder's. A payload that does decode is a valid request and gets the answer a model of
  the node (:class:`NodeOracle`) says it must: an ``ErrorSetReply`` equal to the in-process
  ``error_sets`` reference; a ``SwitchBoundsReply`` that answers the request, its rows equal to the
  in-process ``switch_bounds`` (W_x_to, W_u_to to the error sets for du_to), or a refusal with the
  request's id (``BAD_DIMENSIONS`` for m inputs, ``BAD_VALUE`` for a channel the gains refuse,
  ``INFEASIBLE``, ``TOO_LARGE`` for steps + 1 rows over the payload limit); a contract acknowledged
  (with a fresh session key) or refused as ``UNKNOWN_CONTRACT`` or ``CONFLICT``; a reset or report
  refused ``FORBIDDEN`` without the tag of a session held for its controller id, ``LOOP_RUNNING``
  while another session's loop runs, ``CONFLICT`` for another session's loop id, else a ``PlantState`` at k = 0 tagged with
  the session's key, or a report with the counts the model has;
* acceptances are judged exactly: the node keeps no reply, it checks the reply's ``issuer_tag``
  (``protocol.auth.issuer_tag`` under a secret of its process, over du_max, ts, W_x and W_u), so an
  acceptance is genuine iff it repeats the four fields of SOME reply the node sent (any time, to any
  requester: the model knows every one) with that reply's tag; ``contract_id`` is the controller's
  name for the contract (recorded, reported by ``contract/current``, checked against nothing). Any
  other acceptance (missing or wrong tag, a tag of another reply, one field changed by one ulp) is
  ``UNKNOWN_CONTRACT``; a genuine one is ``CONFLICT`` while its controller's loop
  runs, else acknowledged (a fresh session key; declined: no key and no session change). Every reply
  carries a tag, the same for the same four fields and another for others. However many requesters
  and replies came before (a crowd of ids one peer can make in a second, a flood of one requester),
  every reply stays acceptable;
* a valid switch-bounds and error-set request (and its contract acceptance) every 50 fuzz payloads
  get the reference bounds and W_x, with the session rules around it (a contract cannot change under
  its running loop; the report ends the loop and frees the bench); switch_rules and a burst through
  the fair queue (BUSY) reach every switch-bounds refusal of the node once;
* the new optional fields (``auth``, ``controller_id``, ``issuer_tag``) get a fuzz of their own: a
  value of the wrong length, alphabet or type is refused by the decoder (``BAD_VALUE`` /
  ``BAD_FIELDS``) and by the node with the same code, never ``INTERNAL``; a well-formed but wrong tag is ``FORBIDDEN``, on a
  command counted as foreign, on an acceptance (or none, or another reply's) an unknown contract;
* the bench applies exactly the commands that the lockstep rule of docs/protocol.md says it must
  (this loop, the owner's tag, this k, a seq above the last applied one, m entries), counts every
  other decodable command for the loop as stale or (without the owner's tag) foreign: the plant
  states received (all genuine) and the bench reports are compared with the model after the flood;
* ``controller-node run`` flooded on its plant-state subscriber (and on ``cascade/controller/**``)
  exits 0 with the same verdicts as a clean run, dropping every state without its session's tag;
* the actuator never logs a traceback and stops on SIGTERM with status 0.

Bugs found while writing this file are fixed; their reproducers stay at the end as regression tests
(one was not, outside the node: test_regression_the_longest_switch_reply_decodes).
"""

from __future__ import annotations

import copy
import json
import math
import queue
import re
import struct
import subprocess
import threading
import time
import tomllib
from collections import OrderedDict

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from actuator_node.core.error_sets import error_sets
from actuator_node.core.errors import RequestError, RequestShapeError
from actuator_node.core.switching import switch_bounds
from actuator_node.files import load_actuator
from actuator_node.node.bench_service import (
    LOOP_IDLE_SECONDS,
    LOOPS_KEPT,
    SESSIONS_KEPT,
)
from casestudy.processes import free_port
from protocol.auth import command_tag, request_tag, state_tag, tag_ok
from protocol.codec import (
    MAX_PAYLOAD_BYTES,
    ProtocolError,
    content_hash,
    decode,
    encode,
)
from protocol.constants import (
    DEFAULT_CONTROLLER_ID,
    ID_PATTERN,
    MAX_INDEX,
    MAX_TEXT_LENGTH,
)
from protocol.keys import Keys
from protocol.messages import (
    MAX_SWITCH_STEPS,
    MESSAGE_TYPES,
    ActuatorDeclaration,
    BenchReport,
    Command,
    ContractAcceptance,
    ContractAck,
    ContractQuery,
    ErrorCode,
    ErrorReply,
    ErrorSetReply,
    ErrorSetRequest,
    LoopStart,
    PlantState,
    SwitchBoundsReply,
    SwitchBoundsRequest,
)

from helpers import ACTUATOR, CASE, genuine_state, wait_alive, zenoh_session

KEYS = Keys()
TIMEOUT = 5.0            # per query, as the controller uses it (and for every valid request here)
FUZZ_TIMEOUT = 10.0      # per fuzz query (generous; the slowest refusal is printed)
N_QUERIES = 1500         # fuzz examples sent to the queryables (>= 1000 distinct payloads)
N_COMMANDS = 700         # ... published on the bench's command subscriber (>= 500 distinct)
N_CONTROLLER = 900       # ... generated for the controller flood (>= 500 distinct)
N_FIELDS = 360           # ... of the optional fields (auth, controller_id, issuer_tag) on the queryables
N_FIELD_COMMANDS = 150   # ... and of Command.auth on the command subscriber
INTERLEAVE = 50          # a valid request every this many fuzz payloads
MIN_TOTAL = 2000         # distinct payloads over the three targets

ORACLE_ID = "fuzz-q"     # the controller id of the oracle's own session in the queryable fuzz
OTHER_ID = "fuzz-a"      # a second controller id of the acceptance templates (tweaks make more)
FIELDS_ID = "fuzz-o"     # the session of the optional-field fuzz
ISSUER_ID = "fuzz-t"     # ... and a controller id without a loop, for its acceptances (issuer_tag)
CROWD = 80               # requesters in the crowd tests (more than the 64 the old reply store held)
FLOOD = 40               # replies to one requester in the flood tests
DUMMY_KEY = "ab" * 32    # tags under this key never pass (no session has it)

COUNTS: dict[str, int] = {}

FUZZ = settings(derandomize=True, database=None, deadline=None, print_blob=False,
                phases=[Phase.explicit, Phase.generate, Phase.shrink], suppress_health_check=list(HealthCheck))
# the fuzz is stateful (sessions open and close, loops start and end, the bench advances): a shrinking
# replay would run against another state. Templates built from that state keep the shape of
# generation fixed (fixed-length ids and tags, fixed-width integers): Hypothesis requires it.
FUZZ_STATEFUL = settings(FUZZ, phases=[Phase.explicit, Phase.generate])

PLANT = tomllib.loads(CASE.read_text())["plant"]
DU = float(np.deg2rad(0.3))
TS = 0.3
MODEL = load_actuator(ACTUATOR)
with np.errstate(all="ignore"):
    REF = error_sets(MODEL, np.array(PLANT["A"]), np.array(PLANT["B"]), TS, np.array([DU]))

def _request(rid: str = "ref", du: float = DU, ts: float = TS, A=None, B=None) -> ErrorSetRequest:
    return ErrorSetRequest(request_id=rid, du_max=[du], ts=ts, A_p=PLANT["A"] if A is None else A,
                           B_p=PLANT["B"] if B is None else B)


def _big_request() -> ErrorSetRequest:
    """The largest plant the protocol allows (n_p = 50), stable, one input: a valid request."""
    n = 50
    A = -np.diag(np.linspace(1.0, 8.0, n)) + 0.05 * np.eye(n, k=1)
    return _request("big-50", A=A.tolist(), B=np.ones((n, 1)).tolist())


def _switch_request(rid: str = "sw", du_from=(DU,), du_to=(DU / 3,), steps: int = 40, ts: float = TS, A=None,
                    B=None) -> SwitchBoundsRequest:
    """A switch from Delta U = du_from to du_to on the case's plant channel (or A, B)."""
    return SwitchBoundsRequest(request_id=rid, du_from=list(du_from), du_to=list(du_to), ts=ts, steps=steps,
                               A_p=PLANT["A"] if A is None else A, B_p=PLANT["B"] if B is None else B)


def _dict(msg) -> dict:
    return msg.model_dump(mode="json")


# ------------------------------------------------------------------------------ strategies

SPECIAL = [
    float("nan"), float("inf"), float("-inf"), -0.0, 0.0, -1.0, -1e-300, 5e-324, 1e-300, 1e300,
    1.7976931348623157e308, -1e308, 0, 1, -1, 2, 2**31, 2**53 + 1, 2**63 - 1, 2**63, 2**64 - 1, -2**63,
    True, False, None, "", "0.3", "nan", "1e308", "steering", "fuzz", "\u00fc" * 10, "x" * 5000, "a/b*$",
    b"\x00\x01", [], [[]], [[[]]], [[[0.1]]], [None], ["0.1"], {}, {"a": 1}, [float("nan")], [0.1] * 65,
    [[0.1] * 3] * 3, [[0.1, 0.2], [0.3]],
]
FIELD_NAMES = sorted({name for cls in MESSAGE_TYPES.values() for name in cls.model_fields}
                     | {"A_a", "B_a", "omega_n", "zeta", "x_a", "secret"})
KINDS = sorted(MESSAGE_TYPES) + ["", "launch_missiles", "Command", "error_set_request "]
IDS = st.from_regex(ID_PATTERN.replace("+", "{1,64}"), fullmatch=True)
SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(),
                    st.text(max_size=16), st.binary(max_size=16))
OBJECTS = st.recursive(SCALARS, lambda c: st.one_of(st.lists(c, max_size=5),
                                                     st.dictionaries(st.text(max_size=8), c, max_size=5)),
                       max_leaves=25)
VALUES = st.one_of(st.sampled_from(SPECIAL), st.sampled_from(SPECIAL), st.floats(),
                   st.integers(-2**63, 2**64 - 1), st.text(max_size=70),
                   st.lists(st.floats(width=64), max_size=66), OBJECTS)


NUMBERS = st.one_of(st.sampled_from([float("nan"), float("inf"), float("-inf"), -0.0, 0.0, -1.0, 5e-324, -5e-324,
                                      1e308, -1e308, 2**63, -2**63, 1, -1, True, None, "1.0"]),
                     st.floats(-10.0, 10.0), st.floats())
"""Replacements for one entry of a vector or matrix: mostly numbers, many of them out of range."""


def _pack(obj, single: bool = False) -> bytes:
    """msgpack as ``encode`` writes it; ``single`` writes float32 where a float fits in one."""
    if single:
        try:
            return msgpack.packb(obj, use_bin_type=True, use_single_float=True)
        except OverflowError:
            pass
    return msgpack.packb(obj, use_bin_type=True)


def _pack_fixed_width(d: dict) -> bytes:
    """A message map with every integer written as a msgpack uint64 / int64 (valid msgpack that
    ``decode`` reads like any other). The encoding's length then does not depend on seq and k, so
    byte mutations of templates built from the bench's state draw the same choices every time
    (Hypothesis requires the shape of generation not to depend on external state)."""
    out = bytearray(b"\xde" + struct.pack(">H", len(d)))
    for key, value in d.items():
        out += _pack(key)
        if isinstance(value, int) and not isinstance(value, bool):
            out += b"\xcf" + struct.pack(">Q", value) if value >= 0 else b"\xd3" + struct.pack(">q", value)
        else:
            out += _pack(value)
    return bytes(out)


def _paths(value, path=()):
    """Paths to every leaf and every list inside ``value`` (a field's value)."""
    yield path
    if isinstance(value, list):
        for i, v in enumerate(value):
            yield from _paths(v, path + (i,))


def _get(d, path):
    for p in path:
        d = d[p]
    return d


def _set(d, path, value):
    _get(d, path[:-1])[path[-1]] = value


@st.composite
def mutated_message(draw, bases):
    """A valid message dict with 1 to 3 field-level edits, packed (sometimes with float32).

    Drawn values are copied before use: the edits below change lists in place, and a shared sample
    of VALUES changed in place once grew into a list that contains itself (a RecursionError in a
    later example, depending on how many examples ran before)."""
    d = copy.deepcopy(draw(bases))
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["delete", "add", "replace", "element", "element", "element", "tweak", "tweak",
                                   "tweak", "resize", "resize", "version", "kind", "reorder"]))
        fields = sorted(set(d) - {"schema_version", "kind"})   # the head has its own two ops
        if op == "delete" and fields:
            del d[draw(st.sampled_from(fields))]
        elif op == "add":
            d[draw(st.one_of(st.sampled_from(FIELD_NAMES), st.text(max_size=12)))] = copy.deepcopy(draw(VALUES))
        elif op == "replace" and fields:
            d[draw(st.sampled_from(fields))] = copy.deepcopy(draw(VALUES))
        elif op in ("element", "tweak", "resize") and fields:
            name = draw(st.sampled_from(fields))
            paths = list(_paths(d[name]))
            path = (name,) + draw(st.sampled_from(paths))
            old = _get(d, path)
            if op == "element":
                _set(d, path, copy.deepcopy(draw(st.one_of(NUMBERS, NUMBERS, VALUES))))
            elif op == "tweak":   # a change that may well keep the message valid
                if isinstance(old, bool):
                    new = not old
                elif isinstance(old, int):
                    new = draw(st.one_of(st.integers(0, 3), st.integers(0, MAX_INDEX), st.just(min(old + 1, 2**64 - 1))))
                elif isinstance(old, float):
                    new = old * draw(st.floats(0.25, 4.0)) if old else draw(st.floats(-1.0, 1.0))
                elif isinstance(old, str):
                    new = draw(IDS)
                else:
                    new = copy.deepcopy(draw(VALUES))
                _set(d, path, new)
            elif isinstance(old, list):   # resize a vector, a matrix or a row
                how = draw(st.sampled_from(["append", "pop", "clear", "wrap", "grow"]))
                if how == "append":
                    old.append(copy.deepcopy(old[-1]) if old else 0.1)
                elif how == "pop" and old:
                    old.pop(draw(st.integers(0, len(old) - 1)))
                elif how == "clear":
                    old.clear()
                elif how == "wrap":
                    _set(d, path, [old])
                else:
                    old.extend([copy.deepcopy(old[0]) if old else 0.1] * 65)
        elif op == "version":
            d["schema_version"] = draw(st.sampled_from([0, 2, -1, 99, "1", 1.0, True, None, 2**64 - 1, [1]]))
        elif op == "kind":
            d["kind"] = draw(st.sampled_from(KINDS + [None, 1, ["command"]]))
        elif op == "reorder":   # map order carries no meaning: still valid
            d = dict(reversed(list(d.items())))
    return _pack(d, single=draw(st.integers(0, 9)) == 0)


@st.composite
def mutated_bytes(draw, packed):
    """A valid encoding with 1 to 4 byte-level edits."""
    b = bytearray(draw(packed))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate", "append", "repeat"]))
        if not b:
            op = "append"
        i = draw(st.integers(0, max(len(b) - 1, 0)))
        if op == "flip":
            b[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "set":
            b[i] = draw(st.integers(0, 255))
        elif op == "insert":
            b[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del b[i:i + draw(st.integers(1, 8))]
        elif op == "truncate":
            del b[i:]
        elif op == "append":
            b += draw(st.binary(min_size=1, max_size=8))
        else:
            j = draw(st.integers(i, len(b)))
            b[j:j] = b[i:j]
    return bytes(b)


@st.composite
def oversize(draw, bases):
    """Payloads at and just above the 64 KiB limit, valid-looking or not."""
    n = draw(st.sampled_from([MAX_PAYLOAD_BYTES, MAX_PAYLOAD_BYTES + 1]) | st.integers(MAX_PAYLOAD_BYTES + 1, 3 * MAX_PAYLOAD_BYTES))
    d = draw(bases)
    how = draw(st.sampled_from(["pad", "zeros", "string", "vector"]))
    if how == "pad":          # a valid message followed by padding
        data = _pack(d)
        return data + bytes(max(n - len(data), 1))
    if how == "zeros":
        return bytes(n)
    if how == "string":       # one huge string field
        return _pack({**d, draw(st.sampled_from(sorted(d))): "a" * n})
    return _pack({**d, draw(st.sampled_from(sorted(d))): [[0.5] * 50] * (n // 450 + 1)})


@st.composite
def deeply_nested(draw, bases):
    """A field (or the whole payload) nested thousands of arrays deep."""
    depth = draw(st.integers(1, 5000))
    nested = b"\x91" * depth + draw(st.sampled_from([b"\xc0", b"\x01", b"\xcb" + bytes(8), b"\x90"]))
    if draw(st.booleans()):
        return nested
    d = draw(bases)
    data = _pack({**d, draw(st.sampled_from(sorted(d))): "@@DEEP@@"})
    return data.replace(_pack("@@DEEP@@"), nested)


def payloads(templates: list[dict], pack=_pack):
    """Every kind of bad (and some good) payload, around the valid ``templates`` of one key."""
    bases = st.sampled_from(templates)
    packed = bases.map(pack)
    looks_like_message = st.builds(
        lambda head, body: {**head, **body},
        st.fixed_dictionaries({"schema_version": st.sampled_from([1, 1, 2]), "kind": st.sampled_from(KINDS)}),
        st.dictionaries(st.one_of(st.sampled_from(FIELD_NAMES), st.text(max_size=12)), VALUES, max_size=8))
    return st.one_of(
        st.sampled_from([None, b"", b"\xc0", b"\x80", b"\x90", b"\xc1", b"\xff" * 8]),
        st.binary(max_size=300),
        OBJECTS.map(_pack),
        st.dictionaries(st.one_of(st.integers(-3, 3), st.booleans()), SCALARS, min_size=1, max_size=3).map(_pack),
        looks_like_message.map(_pack),
        *[mutated_message(bases) for _ in range(7)],
        *[mutated_bytes(packed) for _ in range(3)],
        packed,
        oversize(bases),
        deeply_nested(bases),
    )



# --------------------------------------------------------------------------------- helpers

@pytest.fixture(scope="module")
def node(module_procs):
    """A real actuator node; at the end it must stop on SIGTERM with status 0 and no traceback."""
    port = free_port()
    proc = module_procs.start_actuator(port, ACTUATOR, CASE)
    err: list[str] = []
    threading.Thread(target=lambda: err.extend(proc.stderr), daemon=True).start()   # never let the pipe fill
    s = zenoh_session(port)
    wait_alive(s, KEYS.liveliness)
    yield proc, s, port
    s.close()
    status = module_procs.stop(proc)
    time.sleep(0.2)
    text = "".join(err)
    assert status == 0, f"actuator-node exited with {status}: {text[-2000:]}"
    assert "Traceback" not in text, f"actuator-node logged a traceback:\n{text[-4000:]}"


@pytest.fixture(scope="module")
def oracle(node):
    """The model of the node above, shared by the tests that query it (they run in file order)."""
    return NodeOracle()


def ask(session, key, payload, timeout=TIMEOUT):
    """One query; ('ok', bytes, seconds) or ('err', ErrorReply, seconds). Exactly one reply, typed errors."""
    t0 = time.perf_counter()
    replies = list(session.get(key, payload=payload, timeout=timeout))
    dt = time.perf_counter() - t0
    assert len(replies) == 1, f"{len(replies)} replies on {key} for {_show(payload)}"
    r = replies[0]
    if r.ok is not None:
        return "ok", r.ok.payload.to_bytes(), dt
    raw = r.err.payload.to_bytes()
    try:
        err = decode(raw, ErrorReply)
    except ProtocolError:
        pytest.fail(f"no ErrorReply on {key} after {dt:.2f} s (Zenoh timeout?): {raw[:60]!r} for {_show(payload)}")
    return "err", err, dt


def _show(payload) -> str:
    if payload is None:
        return "no payload"
    return f"{len(payload)} bytes {payload[:80]!r}{'...' if len(payload) > 80 else ''}"


def _decodes(payload, cls):
    try:
        return decode(b"" if payload is None else payload, cls), None
    except ProtocolError as exc:
        return None, exc


def _check_error(err: ErrorReply, where: str) -> None:
    assert err.code in set(ErrorCode), where
    assert err.code != ErrorCode.INTERNAL, f"INTERNAL error: {where}: {err.message}"
    assert err.message and "\n" not in err.message and len(err.message) <= MAX_TEXT_LENGTH, where


def _refused(kind, value, code: ErrorCode, where: str, text: str | None = None) -> None:
    """The reply is an error reply with this code (and this text in its message)."""
    assert kind == "err", f"expected {code}, got an answer: {where}"
    _check_error(value, where)
    assert value.code == code, f"expected {code}, got {value.code} {value.message!r}: {where}"
    assert text is None or text in value.message, f"expected {text!r} in {value.message!r}: {where}"


_REFERENCE_CACHE: dict = {}


def _reference(req: ErrorSetRequest):
    """The in-process error sets for a request (cached per channel and du)."""
    key = (json.dumps(req.A_p), json.dumps(req.B_p), req.ts, tuple(req.du_max))
    if key not in _REFERENCE_CACHE:
        with np.errstate(all="ignore"):
            _REFERENCE_CACHE[key] = error_sets(MODEL, np.array(req.A_p), np.array(req.B_p), req.ts,
                                               np.array(req.du_max))
    return _REFERENCE_CACHE[key]


_SWITCH_CACHE: dict = {}


def _switch_reference(req: SwitchBoundsRequest):
    """The in-process ``switch_bounds`` for a decoded request with m inputs, or the RequestError it
    raises (an overflowing channel, an actuator too slow for ts); cached per request less its id."""
    key = (json.dumps(req.A_p), json.dumps(req.B_p), req.ts, tuple(req.du_from), tuple(req.du_to), req.steps)
    if key not in _SWITCH_CACHE:
        try:
            with np.errstate(all="ignore"):
                _SWITCH_CACHE[key] = switch_bounds(MODEL, np.array(req.A_p), np.array(req.B_p), req.ts,
                                                   np.array(req.du_from), np.array(req.du_to), req.steps)
        except RequestError as exc:
            _SWITCH_CACHE[key] = exc
    return _SWITCH_CACHE[key]


CODEC_ARRAY_LIMIT = 64
"""protocol.codec reads msgpack arrays of at most this many entries (its unpacker limit)."""


def _switch_reply(value: bytes) -> SwitchBoundsReply:
    """``decode(value, SwitchBoundsReply)``: every reply the node may send decodes at a peer (the
    steps + 1 rows of MAX_SWITCH_STEPS fit the codec's CODEC_ARRAY_LIMIT entries per array)."""
    return decode(value, SwitchBoundsReply)


_OWN = object()


def _acceptance(rep: ErrorSetReply, accepted: bool = True, controller_id: str | None = None, tag=_OWN,
                contract_id: str | None = None) -> ContractAcceptance:
    """The acceptance of ``rep`` as ``controller-node`` sends it (its issuer tag repeated; the content
    hash as the contract id), or with another ``tag`` (None: none) or ``contract_id``."""
    return ContractAcceptance(contract_id=contract_id or content_hash(rep), du_max=rep.du_max, ts=rep.ts,
                              W_x=rep.W_x, W_u=rep.W_u, accepted=accepted, controller_id=controller_id,
                              issuer_tag=rep.issuer_tag if tag is _OWN else tag)


def _terms(msg) -> tuple:
    """The four fields an issuer tag covers (du_max, ts, W_x, W_u), bit for bit (-0.0 is not 0.0)."""
    return (tuple(float(v).hex() for v in msg.du_max), float(msg.ts).hex(), tuple(float(v).hex() for v in msg.W_x),
            tuple(float(v).hex() for v in msg.W_u))


def _loop_start(key: str | None, loop_id: str, purpose: str, controller_id: str | None = None) -> LoopStart:
    """A loop start tagged under ``key`` for ``purpose`` (untagged without a key)."""
    cid = None if controller_id == DEFAULT_CONTROLLER_ID else controller_id
    return LoopStart(loop_id=loop_id, controller_id=cid, auth=None if key is None else request_tag(key, purpose, loop_id))


def _command(key: str | None, loop_id: str, seq: int, k: int, u: list[float]) -> Command:
    return Command(loop_id=loop_id, seq=seq, k=k, u=u, auth=None if key is None else command_tag(key, loop_id, seq, k, u))


REQUEST_TYPE = {KEYS.error_sets: ErrorSetRequest, KEYS.switch_bounds: SwitchBoundsRequest,
                KEYS.contract: ContractAcceptance, KEYS.contract_current: ContractQuery, KEYS.bench_reset: LoopStart,
                KEYS.bench_report: LoopStart}


# ------------------------------------------------------------------------------ the model

class SessionModel:
    """A contract session the node holds: its controller, key, contract and latest loop. ``gen``
    numbers the sessions in the order they were opened (loop ids of the templates are made from it)."""

    def __init__(self, controller_id: str, key: str, contract_id: str, gen: int):
        self.controller_id, self.key, self.contract_id, self.gen = controller_id, key, contract_id, gen
        self.loop: LoopModel | None = None


class LoopModel:
    """One bench loop as the lockstep bench must run it (docs/protocol.md), owned by ``sess``."""

    def __init__(self, loop_id: str, sess: SessionModel):
        self.loop_id, self.sess = loop_id, sess
        self.k, self.last_seq, self.applied, self.stale, self.foreign = 0, -1, 0, 0, 0
        self.ended = False
        self.active = time.monotonic()   # reset or last applied command

    def running(self) -> bool:
        """Does the loop still block the bench (and its owner's contract)? Not once it ended; else
        until LOOP_IDLE_SECONDS without a command, a limit this file never comes near."""
        if self.ended:
            return False
        idle = time.monotonic() - self.active
        assert idle < LOOP_IDLE_SECONDS - 10, f"loop {self.loop_id} idle for {idle:.0f} s: the model cannot tell"
        return True


class NodeOracle:
    """What the actuator node must answer, given every request this process sent it so far.

    It mirrors the sessions (one per controller id, at most SESSIONS_KEPT, an idle one out first),
    the bench's loops (at most LOOPS_KEPT; the current one), and the issuer tag of every reply the
    node sent (by the four fields it covers): an acceptance is genuine iff it repeats one of them.
    (A contract restored from ``--state-dir`` is acceptable without a tag too; this node has none.)"""

    def __init__(self):
        self.sessions: OrderedDict[str, SessionModel] = OrderedDict()
        self.loops: OrderedDict[str, LoopModel] = OrderedDict()
        self.current: LoopModel | None = None
        self.tags: dict[tuple, str] = {}                # _terms -> the issuer tag of every reply received
        self.terms_of: dict[str, tuple] = {}            # ... and back
        self.keys_seen: set[str] = set()
        self.ever: set[str] = set()                     # controller ids that ever had a session
        self.gen = 0
        self.rounds = 0
        self.latest: ErrorSetReply | None = None        # the reply of the last valid round
        self.mine: list[ErrorSetReply] = []
        self.first: ErrorSetReply | None = None         # ... of the first
        self.alt: ErrorSetReply | None = None           # a reply with other sets (du_max / 2): another tag
        self.labels: dict[str, int] = {}
        self.latency = self.valid_latency = 0.0

    # queries ----------------------------------------------------------------------------------
    def query(self, s, key, payload, timeout=TIMEOUT):
        """Send one query and judge its reply; returns (label, kind, value, seconds)."""
        kind, value, dt = ask(s, key, payload, timeout=timeout)
        label = self.check(key, payload, kind, value)
        self.labels[label] = self.labels.get(label, 0) + 1
        self.latency = max(self.latency, dt)
        return label, kind, value, dt

    def expect(self, s, key, msg, label: str):
        """A valid request whose outcome the caller knows: the model must agree, and say ``label``."""
        got, kind, value, dt = self.query(s, key, encode(msg))
        self.valid_latency = max(self.valid_latency, dt)
        assert got == label, f"{key} <- {msg}: expected {label}, got {got}: {value}"
        return value

    def open_session(self, s, controller_id: str) -> SessionModel:
        """A fresh reply (requester ``oracle``) accepted for ``controller_id``: its session."""
        self.reply(s)
        self.expect(s, KEYS.contract, _acceptance(self.latest, True, controller_id), "contract ok")
        return self.sessions[controller_id]

    def reply(self, s) -> ErrorSetReply:
        """A valid error-set request of requester ``oracle``: the reference answer, every time."""
        n, self.rounds = self.rounds, self.rounds + 1
        value = self.expect(s, KEYS.error_sets, _request(f"oracle-{n}"), "error sets ok")
        rep = decode(value, ErrorSetReply)
        np.testing.assert_allclose(rep.W_x, REF.W_x, rtol=1e-12)
        np.testing.assert_allclose(rep.W_u, REF.W_u, rtol=1e-12)
        np.testing.assert_allclose(rep.W_x, [0.0178, 0.0240], rtol=0.01)
        self.latest, self.first = rep, self.first or rep
        self.mine.append(rep)   # (alive: strategies are cached by id(latest))
        return rep

    def other_reply(self, s) -> ErrorSetReply:
        """A reply with other sets than the oracle's rounds (du_max / 2; made once): its tag is another."""
        if self.alt is None:
            value = self.expect(s, KEYS.error_sets, _request("oracle-alt", du=DU / 2), "error sets ok")
            self.alt = decode(value, ErrorSetReply)
        return self.alt

    def free_bench(self, s) -> None:
        """End the running loop, if any, with its owner's report."""
        cur = self.current
        if cur is not None and cur.running():
            self.expect(s, KEYS.bench_report, _loop_start(cur.sess.key, cur.loop_id, "report", cur.sess.controller_id),
                        "report ok")

    @staticmethod
    def loop_id(prefix: str, sess: SessionModel | None) -> str:
        """A loop id of session ``sess`` (fixed length: templates keep their shape)."""
        gen = f"{0 if sess is None else sess.gen:04d}"
        return ("Q" * (64 - len(gen)) if prefix == "Q" else prefix) + gen

    # sessions and loops -------------------------------------------------------------------------
    def _open(self, owner: str, key: str, contract_id: str) -> None:
        old = self.sessions.get(owner)
        if old is not None and old.loop is not None:
            old.loop.ended = True
        self.gen += 1
        self.sessions[owner] = SessionModel(owner, key, contract_id, self.gen)
        self.sessions.move_to_end(owner)
        self.ever.add(owner)
        for cid in list(self.sessions):   # at most SESSIONS_KEPT: the oldest without a running loop out first
            if len(self.sessions) <= SESSIONS_KEPT:
                break
            loop = self.sessions[cid].loop
            if loop is None or not loop.running():
                del self.sessions[cid]

    def _session(self, msg: LoopStart, purpose: str) -> SessionModel | None:
        """The session this request proves, or None (FORBIDDEN)."""
        sess = self.sessions.get(msg.owner)
        ok = sess is not None and tag_ok(request_tag(sess.key, purpose, msg.loop_id), msg.auth)
        return sess if ok else None

    def command(self, payload) -> str:
        """What the bench does with this payload on the command key: the model advances with it."""
        cmd, err = _decodes(payload, Command)
        if err is not None:
            return "undecodable"
        cur = self.current
        if cur is None:
            return "no loop"
        if cur.ended or cmd.loop_id != cur.loop_id:
            cur.stale += 1
            return "stale"
        if not tag_ok(command_tag(cur.sess.key, cmd.loop_id, cmd.seq, cmd.k, cmd.u), cmd.auth):
            cur.foreign += 1
            return "foreign"
        if cmd.k != cur.k or cmd.seq <= cur.last_seq or len(cmd.u) != MODEL.m:
            cur.stale += 1
            return "stale"
        cur.k, cur.last_seq, cur.applied, cur.active = cur.k + 1, cmd.seq, cur.applied + 1, time.monotonic()
        return "applied"

    # the judge ----------------------------------------------------------------------------------
    def check(self, key: str, payload, kind, value) -> str:
        """Judge one reply against the spec and the model (and advance the model); returns a label."""
        where = f"{key} <- {_show(payload)}"
        if payload is not None and len(payload) > MAX_PAYLOAD_BYTES:   # on every key, whatever the payload
            _refused(kind, value, ErrorCode.TOO_LARGE, where)
            return "err TOO_LARGE"
        if key == KEYS.ping:   # echoes up to MAX_PAYLOAD_BYTES
            assert kind == "ok" and value == (payload or b""), f"ping did not echo: {where}"
            return "ping echo"
        if key == KEYS.declaration:   # takes no payload, ignores any
            assert kind == "ok", f"{where}: {value}"
            d = decode(value, ActuatorDeclaration)
            assert (d.actuator_id, d.u_min, d.u_max) == ("steering", MODEL.u_min.tolist(), MODEL.u_max.tolist())
            return "declaration ok"
        if key == KEYS.contract_current and not payload:   # no payload: the default controller id
            msg, local = ContractQuery(controller_id=DEFAULT_CONTROLLER_ID), None
        else:
            msg, local = _decodes(payload, REQUEST_TYPE[key])
        if local is not None:   # not a valid request: the decoder's verdict, passed on unchanged
            assert kind == "err", f"a payload that does not decode ({local}) was answered ok: {where}"
            _check_error(value, where)
            assert (value.code, value.request_id) == (local.code, local.request_id), \
                f"{where}: node says {value.code} {value.message!r}, decoder says {local}"
            return f"err {value.code}"
        if kind == "err":
            _check_error(value, where)
        handler = {KEYS.error_sets: self._error_sets, KEYS.switch_bounds: self._switch_bounds,
                   KEYS.contract: self._contract, KEYS.contract_current: self._current, KEYS.bench_reset: self._reset,
                   KEYS.bench_report: self._report}
        return handler[key](msg, kind, value, where)

    def _error_sets(self, msg: ErrorSetRequest, kind, value, where) -> str:
        if kind == "err":   # one query at a time: never BUSY
            assert value.code in (ErrorCode.BAD_DIMENSIONS, ErrorCode.BAD_VALUE, ErrorCode.INFEASIBLE), where
            assert value.request_id in (None, msg.request_id), where
            if msg.n_inputs != MODEL.m:
                assert value.code == ErrorCode.BAD_DIMENSIONS, where
            return f"refused {value.code}"
        rep = decode(value, ErrorSetReply)
        assert rep.answers(msg), where
        ref = _reference(msg)
        for name, got, want in (("W_x", rep.W_x, ref.W_x), ("W_u", rep.W_u, ref.W_u),
                                ("W_x_paper", rep.W_x_paper, ref.W_x_paper)):
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=0, err_msg=f"{name}: {where}")
        assert rep.truncation == ref.horizon, where
        # the issuer tag: on every reply; a function of the four fields it covers (the same again for
        # the same sets, whoever asks; another for other sets)
        terms, tag = _terms(rep), rep.issuer_tag
        assert tag is not None and re.fullmatch(r"[0-9a-f]{32}", tag), f"issuer_tag {tag!r}: {where}"
        assert self.tags.setdefault(terms, tag) == tag, f"another issuer tag for the same sets: {where}"
        assert self.terms_of.setdefault(tag, terms) == terms, f"one issuer tag for other sets: {where}"
        return "error sets ok"

    def _switch_bounds(self, msg: SwitchBoundsRequest, kind, value, where) -> str:
        """A decoded request: the local ``switch_bounds`` exactly (this node has no disclosure
        control), else one refusal with the request's id. m inputs (BAD_DIMENSIONS) are checked on
        Zenoh's thread; a channel that check_request or the gains refuse (overflow, actuator too slow
        for ts) is BAD_VALUE, non-finite bounds INFEASIBLE, a reply over the limit TOO_LARGE. One
        query at a time: never BUSY. (No menu here: no off-menu refusal.)"""
        code, ref = None, None
        if len(msg.du_to) != MODEL.m:
            code = ErrorCode.BAD_DIMENSIONS
        else:
            ref = _switch_reference(msg)
            if isinstance(ref, RequestError):
                code = ErrorCode.BAD_DIMENSIONS if isinstance(ref, RequestShapeError) else ErrorCode.BAD_VALUE
            elif not all(np.all(np.isfinite(w)) for w in (ref.W_x, ref.W_u, ref.W_x_to, ref.W_u_to)):
                code = ErrorCode.INFEASIBLE
            else:
                want = SwitchBoundsReply(request_id=msg.request_id, du_from=msg.du_from, du_to=msg.du_to, ts=msg.ts,
                                         W_x=ref.W_x.tolist(), W_u=ref.W_u.tolist(), W_x_to=ref.W_x_to.tolist(),
                                         W_u_to=ref.W_u_to.tolist())
                if len(msgpack.packb(_dict(want), use_bin_type=True)) > MAX_PAYLOAD_BYTES:
                    code = ErrorCode.TOO_LARGE   # steps + 1 rows of n_p over the payload limit (not reachable at 64 x 50)
        if code is not None:
            _refused(kind, value, code, where)
            assert value.request_id == msg.request_id, \
                f"request_id {value.request_id!r} in the {code} refusal of {msg.request_id!r}: {where}"
            return f"switch bounds refused {code}"
        assert kind == "ok", f"{where}: {value}"
        rep = _switch_reply(value)
        assert rep.answers(msg), where
        assert (rep.du_from, rep.du_to, len(rep.W_u)) == (msg.du_from, msg.du_to, msg.steps + 1), where
        for name, got, w in (("W_x", rep.W_x, ref.W_x), ("W_u", rep.W_u, ref.W_u), ("W_x_to", rep.W_x_to, ref.W_x_to),
                             ("W_u_to", rep.W_u_to, ref.W_u_to)):
            np.testing.assert_allclose(np.array(got), w, rtol=1e-12, atol=0, err_msg=f"{name}: {where}")
        # the target's own W is the error-set answer for du_to (the same gains, the same node)
        es = _reference(ErrorSetRequest(request_id="x", du_max=msg.du_to, ts=msg.ts, A_p=msg.A_p, B_p=msg.B_p))
        np.testing.assert_allclose(rep.W_x_to, es.W_x, rtol=1e-12, atol=0, err_msg=f"W_x_to vs error sets: {where}")
        np.testing.assert_allclose(rep.W_u_to, es.W_u, rtol=1e-12, atol=0, err_msg=f"W_u_to vs error sets: {where}")
        return "switch bounds ok"

    def _contract(self, msg: ContractAcceptance, kind, value, where) -> str:
        # genuine iff it repeats the four fields of a reply this node sent (any, ever) and that reply's
        # issuer tag; the contract id is the controller's name for it, checked against nothing
        if self.tags.get(_terms(msg)) != msg.issuer_tag or msg.issuer_tag is None:
            _refused(kind, value, ErrorCode.UNKNOWN_CONTRACT, where, "unknown contract id")
            return "contract unknown"
        old = self.sessions.get(msg.owner)
        if old is not None and old.loop is not None and old.loop.running():
            _refused(kind, value, ErrorCode.CONFLICT, where)   # no swap under a running loop
            return "contract conflict"
        assert kind == "ok", f"{where}: {value}"
        ack = decode(value, ContractAck)
        assert (ack.contract_id, ack.accepted) == (msg.contract_id, msg.accepted), where
        if not msg.accepted:
            assert ack.session_key is None, where
            return "contract declined"
        key = ack.session_key
        assert key is not None and re.fullmatch(r"[0-9a-f]{64}", key), f"session key {key!r}: {where}"
        assert key not in self.keys_seen, f"a session key came back twice: {where}"
        self.keys_seen.add(key)
        self._open(msg.owner, key, msg.contract_id)
        return "contract ok"

    def _current(self, msg: ContractQuery, kind, value, where) -> str:
        sess = self.sessions.get(msg.controller_id)
        if sess is None:
            _refused(kind, value, ErrorCode.BAD_VALUE, where)
            return "contract none"
        assert kind == "ok", f"{where}: {value}"
        ack = decode(value, ContractAck)
        assert (ack.contract_id, ack.accepted, ack.session_key) == (sess.contract_id, True, None), where
        return "contract held"

    def _reset(self, msg: LoopStart, kind, value, where) -> str:
        sess = self._session(msg, "reset")
        if sess is None:
            _refused(kind, value, ErrorCode.FORBIDDEN, where)
            return "reset forbidden"
        known = self.loops.get(msg.loop_id)
        if known is not None and known.sess is not sess:
            _refused(kind, value, ErrorCode.CONFLICT, where)   # another session's loop id: for good
            return "reset loop conflict"
        cur = self.current
        if cur is not None and cur.running() and cur.sess is not sess:
            _refused(kind, value, ErrorCode.LOOP_RUNNING, where)   # the bench runs another session's loop
            return "reset conflict"
        assert kind == "ok", f"{where}: {value}"
        st0 = decode(value, PlantState)
        assert (st0.loop_id, st0.k, st0.seq, st0.t, st0.x_p, st0.u_held, st0.realtime) == \
            (msg.loop_id, 0, 0, 0.0, [0.0] * len(PLANT["A"]), [0.0] * MODEL.m, False), where
        assert genuine_state(sess.key, st0), f"the state at k = 0 does not carry the session's tag: {where}"
        if cur is not None and cur.sess is sess:
            cur.ended = True   # the owner restarts
        loop = LoopModel(msg.loop_id, sess)
        self.loops[msg.loop_id] = loop
        self.loops.move_to_end(msg.loop_id)
        while len(self.loops) > LOOPS_KEPT:
            self.loops.popitem(last=False)
        sess.loop = self.current = loop
        return "reset ok"

    def _report(self, msg: LoopStart, kind, value, where) -> str:
        sess = self._session(msg, "report")
        if sess is None:
            _refused(kind, value, ErrorCode.FORBIDDEN, where)
            return "report forbidden"
        loop = self.loops.get(msg.loop_id)
        if loop is None or loop.sess is not sess:
            _refused(kind, value, ErrorCode.BAD_VALUE, where)   # never started, long evicted, or not its own
            return "report unknown loop"
        assert kind == "ok", f"{where}: {value}"
        rep = decode(value, BenchReport)
        assert (rep.loop_id, rep.steps, rep.stale_commands, rep.foreign_commands, rep.contract_breaches,
                rep.missing_commands, rep.deadline_misses, rep.controller_lost) == \
            (msg.loop_id, loop.applied, loop.stale, loop.foreign, 0, 0, 0, False), \
            f"{where}: {rep}, model: applied {loop.applied}, stale {loop.stale}, foreign {loop.foreign}"
        loop.ended = True   # the owner has its verdict: the bench is free
        return "report ok"


def valid_round(s, ora: NodeOracle) -> None:
    """A valid error-set request and its acceptance by the oracle's controller, with the session rules
    around it: a contract cannot change under its running loop, the owner's report ends the loop,
    an untagged reset is FORBIDDEN; every other round leaves the oracle's loop running for the fuzz."""
    ora.other_reply(s)
    n = ora.rounds
    ora.expect(s, KEYS.switch_bounds, _switch_request(f"oracle-sw-{n}"), "switch bounds ok")   # still served
    rep = ora.reply(s)
    cur = ora.current
    if cur is not None and cur.running():
        ora.expect(s, KEYS.contract, _acceptance(rep, True, cur.sess.controller_id), "contract conflict")
        ora.free_bench(s)
    if n % 4 == 1:   # a session of the default controller id too: its tagged templates then apply
        ora.expect(s, KEYS.contract, _acceptance(rep, True), "contract ok")
    sess = ora.open_session(s, ORACLE_ID)
    ora.expect(s, KEYS.contract_current, ContractQuery(controller_id=ORACLE_ID), "contract held")
    lid = ora.loop_id("fq", sess)
    ora.expect(s, KEYS.bench_reset, LoopStart(loop_id=lid, controller_id=ORACLE_ID), "reset forbidden")
    if n % 2 == 0:
        ora.expect(s, KEYS.bench_reset, _loop_start(sess.key, lid, "reset", ORACLE_ID), "reset ok")
        other = ora.sessions.get(DEFAULT_CONTROLLER_ID)
        if other is not None:   # another session cannot take the bench while the loop runs
            ora.expect(s, KEYS.bench_reset, _loop_start(other.key, ora.loop_id("fd", other), "reset"), "reset conflict")


def session_rules(s, ora: NodeOracle) -> None:
    """Every session rule once, in order (the fuzz reaches them too, but not surely in every run)."""
    ora.free_bench(s)
    a = ora.open_session(s, ORACLE_ID)
    b = ora.open_session(s, OTHER_ID)
    la, lb = ora.loop_id("fs", a), ora.loop_id("fs", b)
    ora.expect(s, KEYS.bench_reset, LoopStart(loop_id=la, controller_id=ORACLE_ID), "reset forbidden")    # no tag
    ora.expect(s, KEYS.bench_reset, _loop_start(b.key, la, "reset", ORACLE_ID), "reset forbidden")        # b's key
    ora.expect(s, KEYS.bench_reset, _loop_start(a.key, la, "report", ORACLE_ID), "reset forbidden")       # purpose
    ora.expect(s, KEYS.bench_reset, _loop_start(a.key, la, "reset", OTHER_ID), "reset forbidden")         # owner
    ora.expect(s, KEYS.bench_reset, _loop_start(a.key, la, "reset", ORACLE_ID), "reset ok")
    ora.expect(s, KEYS.bench_reset, _loop_start(b.key, lb, "reset", OTHER_ID), "reset conflict")          # a's runs
    ora.expect(s, KEYS.bench_report, _loop_start(b.key, la, "report", OTHER_ID), "report unknown loop")   # not b's
    ora.expect(s, KEYS.bench_report, _loop_start(a.key, la, "reset", ORACLE_ID), "report forbidden")      # purpose
    ora.expect(s, KEYS.contract, _acceptance(ora.reply(s), False, ORACLE_ID), "contract conflict")       # no swap
    ora.expect(s, KEYS.contract, _acceptance(ora.latest, True, OTHER_ID), "contract ok")                 # b swaps
    b = ora.sessions[OTHER_ID]
    ora.expect(s, KEYS.bench_reset, _loop_start(a.key, la, "reset", ORACLE_ID), "reset ok")               # restart
    ora.expect(s, KEYS.bench_report, _loop_start(a.key, la, "report", ORACLE_ID), "report ok")            # the end
    ora.expect(s, KEYS.bench_report, _loop_start(a.key, la, "report", ORACLE_ID), "report ok")            # again
    ora.expect(s, KEYS.bench_reset, _loop_start(b.key, la, "reset", OTHER_ID), "reset loop conflict")     # a's id
    lb = ora.loop_id("fs", b)
    ora.expect(s, KEYS.bench_reset, _loop_start(b.key, lb, "reset", OTHER_ID), "reset ok")                # free now
    ora.expect(s, KEYS.contract, _acceptance(ora.latest, True, ORACLE_ID), "contract ok")                # a swaps
    ora.expect(s, KEYS.bench_report, _loop_start(a.key, la, "report", ORACLE_ID), "report forbidden")     # old key
    ora.expect(s, KEYS.bench_report, _loop_start(b.key, lb, "report", OTHER_ID), "report ok")


def acceptance_rules(s, ora: NodeOracle) -> None:
    """The issuer tag, once each: every reply the node ever sent stays acceptable (no store: a flood
    of one requester and a crowd of CROWD requesters push nothing out), with its own tag only and its
    four fields exactly; the contract id is the controller's (any id); a declined contract changes no
    session."""
    ora.free_bench(s)
    mine = ora.reply(s)
    flood = [decode(ora.expect(s, KEYS.error_sets, _request(f"flood-{i}", du=DU * (1 + (i + 1) / 64)),
                               "error sets ok"), ErrorSetReply) for i in range(FLOOD)]    # other sets each
    crowd = [decode(ora.expect(s, KEYS.error_sets, _request(f"crowd{i:02d}-1", du=DU * (2 + i / 64)),
                               "error sets ok"), ErrorSetReply) for i in range(CROWD)]
    assert len({r.issuer_tag for r in [mine, *flood, *crowd]}) == 1 + FLOOD + CROWD
    for r in [ora.first, mine, ora.alt, *flood, *crowd]:   # every one, in any order, as often as asked
        ora.expect(s, KEYS.contract, _acceptance(r, False, OTHER_ID), "contract declined")
    r, other = crowd[-1], flood[0]
    for bad in (_acceptance(r, True, OTHER_ID, tag=None),                         # no tag
                _acceptance(r, True, OTHER_ID, tag=other.issuer_tag),             # another reply's
                _acceptance(r, True, OTHER_ID, tag=request_tag(DUMMY_KEY, "iss", "x")),   # well-formed, made up
                _acceptance(r, True, OTHER_ID, tag=r.issuer_tag[:-1] + ("1" if r.issuer_tag[-1] == "0" else "0")),
                _acceptance(r, True, OTHER_ID, tag=r.issuer_tag + r.issuer_tag)):  # 64 digits: an Auth, not it
        ora.expect(s, KEYS.contract, bad, "contract unknown")
    for field in ("du_max", "W_x", "W_u"):   # one ulp off, with the genuine tag
        d = _dict(_acceptance(r, True, OTHER_ID))
        d[field] = [math.nextafter(d[field][0], math.inf)] + d[field][1:]
        ora.expect(s, KEYS.contract, ContractAcceptance(**d), "contract unknown")
    d = _dict(_acceptance(r, True, OTHER_ID))
    ora.expect(s, KEYS.contract, ContractAcceptance(**{**d, "ts": math.nextafter(d["ts"], 0.0)}), "contract unknown")
    ora.expect(s, KEYS.contract, _acceptance(other, True, OTHER_ID, tag=r.issuer_tag), "contract unknown")
    # the contract id is the controller's name for the contract: any one, reported back as given
    ora.expect(s, KEYS.contract, _acceptance(r, True, OTHER_ID, contract_id="my-name-for-it"), "contract ok")
    held = ora.expect(s, KEYS.contract_current, ContractQuery(controller_id=OTHER_ID), "contract held")
    assert decode(held, ContractAck).contract_id == "my-name-for-it"
    sess = ora.sessions[OTHER_ID]
    # declined with a valid tag: acknowledged, no key, the session as it was (its key still starts loops)
    ack = ora.expect(s, KEYS.contract, _acceptance(other, False, OTHER_ID, contract_id="declined-one"),
                     "contract declined")
    assert decode(ack, ContractAck).session_key is None
    assert ora.sessions[OTHER_ID] is sess
    held = ora.expect(s, KEYS.contract_current, ContractQuery(controller_id=OTHER_ID), "contract held")
    assert decode(held, ContractAck).contract_id == "my-name-for-it"
    lid = ora.loop_id("fr", sess)
    ora.expect(s, KEYS.bench_reset, _loop_start(sess.key, lid, "reset", OTHER_ID), "reset ok")
    # a running loop: a genuine acceptance for its controller is CONFLICT, accepted or declined; an
    # acceptance that is not genuine is still an unknown contract
    ora.expect(s, KEYS.contract, _acceptance(other, True, OTHER_ID), "contract conflict")
    ora.expect(s, KEYS.contract, _acceptance(other, False, OTHER_ID), "contract conflict")
    ora.expect(s, KEYS.contract, _acceptance(other, True, OTHER_ID, tag=None), "contract unknown")
    ora.free_bench(s)


def _switch_cases() -> list[tuple[SwitchBoundsRequest, str]]:
    """Switch-bounds requests that decode, with the outcome the model gives each: the fuzz templates."""
    big = _big_request()
    return [(_switch_request("sw-1"), "switch bounds ok"),
            (_switch_request("sw-0", steps=0), "switch bounds ok"),                   # the switch instant only
            (_switch_request("sw-400", steps=MAX_SWITCH_STEPS), "switch bounds ok"),  # the most rows
            (_switch_request("sw-up", du_from=(DU / 3,), du_to=(DU,), steps=20, ts=0.1), "switch bounds ok"),
            (_switch_request("sw-m2", du_from=(DU, DU), du_to=(DU / 3, DU / 3), B=[[0.0, 0.0], [1.0, 0.5]]),
             "switch bounds refused BAD_DIMENSIONS"),                                  # m = 2 for a 1-input actuator
            (_switch_request("sw-ovf", **OVERFLOWING), "switch bounds refused BAD_VALUE"),   # expm overflows
            (_switch_request("sw-big", steps=MAX_SWITCH_STEPS, A=big.A_p, B=big.B_p),
             "switch bounds ok")]             # the largest reply: 64 rows of 50, ~30 kB, under the payload limit


def switch_rules(s, ora: NodeOracle) -> None:
    """Every switch-bounds outcome once (the fuzz reaches them, not surely all in every run), each
    followed by a valid request (the node keeps serving); the shape of the bounds on the two sides."""
    for msg, label in _switch_cases():
        value = ora.expect(s, KEYS.switch_bounds, msg, label)
        if label == "switch bounds ok":
            rep = _switch_reply(value)
            W, to = np.array(rep.W_x), np.array(rep.W_x_to)
            if msg.du_from[0] > msg.du_to[0]:   # to a smaller Delta U: the larger steps are remembered
                assert np.all(W[0] >= to) and np.all(np.diff(W, axis=0) <= 0), rep
            else:                               # to a larger one: within the target's W from the start
                assert np.all(W <= to), rep
        ora.expect(s, KEYS.switch_bounds, _switch_request(f"sw-after-{msg.request_id}"), "switch bounds ok")


# ----------------------------------------------------------------------------- queryables

def _query_templates(ora: NodeOracle) -> dict[str, list[dict]]:
    """Valid (and near-valid) requests for each queryable, from the model's state: tagged with the keys
    of the sessions it holds. Same shapes whatever the state (Hypothesis requires it)."""
    q, d = ora.sessions.get(ORACLE_ID), ora.sessions.get(DEFAULT_CONTROLLER_ID)
    kq, kd = (DUMMY_KEY if x is None else x.key for x in (q, d))
    lq, lQ, lx, ld = ora.loop_id("fq", q), ora.loop_id("Q", q), ora.loop_id("fx", q), ora.loop_id("fd", d)

    def starts(purpose: str) -> list[dict]:
        wrong = "report" if purpose == "reset" else "reset"
        return [_dict(_loop_start(kq, lq, purpose, ORACLE_ID)), _dict(_loop_start(kq, lQ, purpose, ORACLE_ID)),
                _dict(_loop_start(kd, ld, purpose)),                 # the default controller's session
                _dict(_loop_start(None, lq, purpose, ORACLE_ID)),    # untagged
                _dict(_loop_start(kq, lx, wrong, ORACLE_ID))]        # the other request's tag
    rep, alt = ora.latest, ora.alt
    accs = [_dict(_acceptance(rep, True, ORACLE_ID)), _dict(_acceptance(rep, False, ORACLE_ID)),
            _dict(_acceptance(rep)), _dict(_acceptance(rep, True, OTHER_ID)),
            _dict(_acceptance(ora.first, True, OTHER_ID)),                   # long ago: acceptable still
            _dict(_acceptance(alt, True, OTHER_ID)),                         # other sets, their own tag
            _dict(_acceptance(rep, True, ORACLE_ID, tag=alt.issuer_tag)),    # another reply's tag
            _dict(_acceptance(alt, False, OTHER_ID, tag=rep.issuer_tag)),    # ... the other way round
            _dict(_acceptance(rep, True, ORACLE_ID, tag=None))]              # none
    resets = starts("reset")
    return {
        KEYS.error_sets: [_dict(_request()), _dict(_request("r-2", du=DU / 3, ts=0.1)), _dict(_big_request())],
        KEYS.switch_bounds: [_dict(m) for m, _ in _switch_cases()] + [_dict(_request())],   # + another key's kind
        KEYS.contract: accs,
        KEYS.bench_reset: resets,
        KEYS.bench_report: starts("report"),
        KEYS.declaration: [resets[0], _dict(_request())],
        KEYS.contract_current: [_dict(ContractQuery(controller_id=ORACLE_ID)),
                                _dict(ContractQuery(controller_id=DEFAULT_CONTROLLER_ID)), resets[0], accs[0]],
        KEYS.ping: [_dict(_request())],
    }


_STRATEGIES: dict = {}


def _payloads_for(templates: list[dict], pack=_pack, state=None):
    """``payloads(templates)``, built once per distinct set of templates (named by ``state`` if given)."""
    key = (pack.__name__, repr(templates) if state is None else state)
    if key not in _STRATEGIES:
        if len(_STRATEGIES) > 256:
            _STRATEGIES.clear()
        _STRATEGIES[key] = payloads(templates, pack=pack)
    return _STRATEGIES[key]


def _query_payloads(ora: NodeOracle, key: str):
    """The payload strategy of one queryable for the model's current state."""
    q, d = ora.sessions.get(ORACLE_ID), ora.sessions.get(DEFAULT_CONTROLLER_ID)
    state = (key, None if q is None else q.key, None if d is None else d.key, id(ora.latest), id(ora.first),
             id(ora.alt))
    if (_pack.__name__, state) not in _STRATEGIES:
        return _payloads_for(_query_templates(ora)[key], state=state)
    return _STRATEGIES[(_pack.__name__, state)]


def test_fuzz_every_queryable(node, oracle):
    proc, s, _ = node
    ora = oracle
    ctx = {"n": 0, "labels": {}, "switch": {}, "slow": [], "distinct": set(), "latency": 0.0}
    valid_round(s, ora)
    weighted = [KEYS.error_sets] * 6 + [KEYS.switch_bounds] * 3 + [KEYS.contract] * 3 + [KEYS.bench_reset] * 2 + \
               [KEYS.bench_report] * 2 + [KEYS.declaration, KEYS.ping] + [KEYS.contract_current] * 2

    @settings(FUZZ_STATEFUL, max_examples=N_QUERIES)
    @given(st.data())
    def fuzz(data):
        key = data.draw(st.sampled_from(weighted), label="key")
        payload = data.draw(_query_payloads(ora, key), label="payload")
        label, _, _, dt = ora.query(s, key, payload, timeout=FUZZ_TIMEOUT)
        ctx["n"] += 1
        ctx["distinct"].add((key, payload))
        ctx["labels"][label] = ctx["labels"].get(label, 0) + 1
        if key == KEYS.switch_bounds:
            ctx["switch"][label] = ctx["switch"].get(label, 0) + 1
        ctx["latency"] = max(ctx["latency"], dt)
        if dt > 0.5:
            ctx["slow"].append((round(dt, 2), key.rsplit("/", 1)[-1], label, _show(payload)[:100]))
        if ctx["n"] % INTERLEAVE == 0:
            valid_round(s, ora)

    fuzz()
    valid_round(s, ora)
    session_rules(s, ora)
    acceptance_rules(s, ora)
    switch_rules(s, ora)
    ora.free_bench(s)
    COUNTS["queryables"] = len(ctx["distinct"])
    print(f"\nqueryables: {ctx['n']} fuzz payloads ({len(ctx['distinct'])} distinct), {ora.rounds} valid error-set "
          f"requests of the oracle, max latency {ctx['latency']:.3f} s (valid requests: {ora.valid_latency:.3f} s); "
          f"{len(ora.ever)} controller ids had a session; fuzz outcomes {dict(sorted(ctx['labels'].items()))}; "
          f"on switch_bounds {dict(sorted(ctx['switch'].items()))}")
    for item in ctx["slow"]:
        print("  slow reply:", item)
    assert len(ctx["distinct"]) >= 1000
    assert ctx["latency"] < FUZZ_TIMEOUT and ora.valid_latency < TIMEOUT
    assert ctx["labels"].get("error sets ok", 0) > 10, "the mutations never produced a valid error-set request"
    for label in ("contract ok", "contract unknown", "contract held", "contract none", "reset ok", "reset forbidden",
                  "report ok", "report forbidden"):   # the fuzz itself reaches these in every run
        assert ctx["labels"].get(label, 0) > 0, f"the fuzz never reached {label!r}: {ctx['labels']}"
    for label in ("contract declined", "contract conflict", "reset conflict", "reset loop conflict",
                  "report unknown loop"):             # ... and these with the valid rounds and session_rules
        assert ora.labels.get(label, 0) > 0, f"never reached {label!r}: {ora.labels}"
    # switch_bounds: answered and refused (by the decoder or the node) with at least two codes in the
    # fuzz itself; every refusal of the node once with switch_rules
    refusals = {label.rsplit(" ", 1)[-1] for label in ctx["switch"]
                if label.startswith(("err ", "switch bounds refused"))}
    assert ctx["switch"].get("switch bounds ok", 0) > 0, f"the fuzz never got switch bounds: {ctx['switch']}"
    assert len(refusals) >= 2, f"switch_bounds refused with {refusals} only: {ctx['switch']}"
    for code in ("BAD_DIMENSIONS", "BAD_VALUE"):
        assert ora.labels.get(f"switch bounds refused {code}", 0) > 0, f"never refused {code}: {ora.labels}"
    assert proc.poll() is None


# ----------------------------------------------------------------------- the optional fields

HEX = "0123456789abcdef"
AUTH_FORMAT = (r"[0-9a-f]+", 32, 64)            # protocol.messages.Auth
ID_FORMAT = (r"[A-Za-z0-9_-]+", 1, 64)          # protocol.messages.Identifier
ODD_VALUES = [None, 0, 1, -1, 2**64 - 1, 1.5, float("nan"), float("inf"), True, False, b"\x00" * 16, b"", [], {},
              ["0" * 32], {"auth": "0" * 32}, [[]]]
TAG_VARIANTS = ["genuine", "genuine", "genuine", "upper", "longer", "shorter", "doubled", "too long", "non-hex",
                "newline", "space", "empty", "flipped", "other key"]
ISSUER_VARIANTS = TAG_VARIANTS + ["other reply", "other reply", "absent"]   # + another reply's tag, none
ID_VARIANTS = ["own", "own", "oracle", "default", "other"]
BAD_IDS = ["", " ", "a b", "a\n", "\na", "x" * 64, "x" * 65, "\u00fc", "a/b", "a*", "$", "-", "_", "a.b", "a\x00"]


def _tag_variant(tag: str, how: str) -> str:
    """A tag made from the genuine one: the same, or wrong in length, alphabet or a digit."""
    return {"genuine": tag, "upper": tag.upper(), "longer": tag + "0", "shorter": tag[:-1], "doubled": tag * 2,
            "too long": tag * 2 + "0", "non-hex": tag[:-1] + "g", "newline": tag + "\n", "space": " " + tag[1:],
            "empty": "", "flipped": tag[:-1] + ("1" if tag[-1] == "0" else "0"),
            "other key": request_tag(DUMMY_KEY, "reset", "x")}[how]


def _auth_values(variants: list[str]):
    """("variant", name) of a tag made from the genuine one, or ("value", v) of any value at all."""
    return st.one_of(*[st.sampled_from(variants).map(lambda v: ("variant", v))] * 3,
                     st.text(HEX, max_size=80).map(lambda v: ("value", v)),
                     st.text(HEX + "ABCDEFgxz-_ \n\u00e9\x00", max_size=70).map(lambda v: ("value", v)),
                     st.sampled_from(ODD_VALUES).map(lambda v: ("value", v)))


AUTH_VALUES = _auth_values(TAG_VARIANTS)
ISSUER_VALUES = _auth_values(ISSUER_VARIANTS)
ID_VALUES = st.one_of(st.sampled_from(ID_VARIANTS).map(lambda v: ("variant", v)),
                      IDS.map(lambda v: ("value", v)),
                      st.sampled_from(BAD_IDS).map(lambda v: ("value", v)),
                      st.text(max_size=70).map(lambda v: ("value", v)),
                      st.sampled_from(ODD_VALUES).map(lambda v: ("value", v)))


def _field_verdict(value, fmt, required: bool = False) -> ErrorCode | None:
    """What the spec says of ``value`` in a field of this format: None (it decodes) or the code.
    msgpack bin is refused before the fields (BAD_ENCODING; the empty one passes, as a value of the
    wrong type); a value of another type is BAD_FIELDS; a string of the wrong length or alphabet
    BAD_VALUE."""
    pattern, lo, hi = fmt
    if value is None:
        return ErrorCode.BAD_FIELDS if required else None
    if isinstance(value, bytes) and value:
        return ErrorCode.BAD_ENCODING
    if not isinstance(value, str):
        return ErrorCode.BAD_FIELDS
    return None if lo <= len(value) <= hi and re.fullmatch(pattern, value) else ErrorCode.BAD_VALUE


def _check_field(payload, cls, field: str, value, fmt, required: bool = False) -> None:
    """The decoder agrees with the spec on a valid message whose ``field`` was set to ``value``."""
    want = _field_verdict(value, fmt, required)
    _, err = _decodes(payload, cls)
    if want is None:
        assert err is None, f"{cls.__name__}.{field} = {value!r} is valid, the decoder says {err}"
    else:
        assert err is not None and err.code == want, f"{cls.__name__}.{field} = {value!r}: want {want}, got {err}"
        if want in (ErrorCode.BAD_VALUE, ErrorCode.BAD_FIELDS):
            assert field in err.message, f"{cls.__name__}.{field} = {value!r}: {err.message!r}"


def test_fuzz_optional_fields(node, oracle):
    """auth, controller_id and issuer_tag on every message that has them: values of every length,
    alphabet and type, the genuine tag among them (and for issuer_tag another reply's, or none). The
    node answers what the decoder and the model say."""
    proc, s, _ = node
    ora = oracle
    ora.free_bench(s)
    alt = ora.other_reply(s)
    ora.open_session(s, FIELDS_ID)
    labels: dict[str, int] = {}
    distinct: set = set()

    def ids(how: str) -> str | None:
        return {"own": FIELDS_ID, "oracle": ORACLE_ID, "default": DEFAULT_CONTROLLER_ID, "other": OTHER_ID}[how]

    @settings(FUZZ_STATEFUL, max_examples=N_FIELDS)
    @given(st.data())
    def fuzz_requests(data):
        sess = ora.sessions.get(FIELDS_ID) or ora.open_session(s, FIELDS_ID)   # (SESSIONS_KEPT newer ones evict it)
        lid = ora.loop_id("fo", sess)
        target = data.draw(st.sampled_from(["reset.auth", "report.auth", "reset.controller_id", "report.controller_id",
                                            "contract.controller_id", "current.controller_id", "contract.issuer_tag",
                                            "contract.issuer_tag"]), label="target")
        where, field = target.split(".")
        what, v = data.draw({"auth": AUTH_VALUES, "issuer_tag": ISSUER_VALUES}.get(field, ID_VALUES), label="value")
        genuine = ora.latest.issuer_tag
        if where in ("reset", "report"):
            tag = request_tag(sess.key, where, lid)
            value = (_tag_variant(tag, v) if field == "auth" else ids(v)) if what == "variant" else v
            d = _dict(LoopStart(loop_id=lid, controller_id=FIELDS_ID, auth=tag))
            cls, key = LoopStart, KEYS.bench_reset if where == "reset" else KEYS.bench_report
        elif field == "issuer_tag":   # the latest reply's acceptance, with another tag (or none)
            value = v if what == "value" else None if v == "absent" else alt.issuer_tag if v == "other reply" \
                else _tag_variant(genuine, v)
            owner = data.draw(st.sampled_from([FIELDS_ID, ISSUER_ID]), label="owner")   # its loop runs, or none
            d = _dict(_acceptance(ora.latest, data.draw(st.booleans(), label="accepted"), owner))
            cls, key = ContractAcceptance, KEYS.contract
        elif where == "contract":
            value = ids(v) if what == "variant" else v
            d = _dict(_acceptance(ora.latest, data.draw(st.booleans(), label="accepted"), FIELDS_ID))
            cls, key = ContractAcceptance, KEYS.contract
        else:
            value = ids(v) if what == "variant" else v
            d = _dict(ContractQuery(controller_id=FIELDS_ID))
            cls, key = ContractQuery, KEYS.contract_current
        if (what, v) == ("variant", "absent"):
            d.pop(field, None)
        else:
            d[field] = value
        payload = _pack(d)
        _check_field(payload, cls, field, value, ID_FORMAT if field == "controller_id" else AUTH_FORMAT,
                     required=cls is ContractQuery)
        label, _, _, _ = ora.query(s, key, payload, timeout=FUZZ_TIMEOUT)
        if field == "issuer_tag" and _field_verdict(value, AUTH_FORMAT) is None:   # it decodes: genuine or not
            assert (label == "contract unknown") == (value != genuine), (value, genuine, label)
        labels[f"{target}: {label}"] = labels.get(f"{target}: {label}", 0) + 1
        distinct.add(payload)

    fuzz_requests()

    # SESSIONS_KEPT: the oldest idle sessions go first, never the one whose loop runs
    ora.free_bench(s)
    sess = ora.sessions.get(FIELDS_ID) or ora.open_session(s, FIELDS_ID)
    lid = ora.loop_id("fo", sess)
    ora.expect(s, KEYS.bench_reset, _loop_start(sess.key, lid, "reset", FIELDS_ID), "reset ok")
    rep = ora.reply(s)
    for i in range(SESSIONS_KEPT + 2):
        ora.expect(s, KEYS.contract, _acceptance(rep, True, f"fuzz-many-{i}"), "contract ok")
    assert FIELDS_ID in ora.sessions and len(ora.sessions) == SESSIONS_KEPT
    swept = {}
    for cid in sorted(ora.ever):
        label, _, _, _ = ora.query(s, KEYS.contract_current, encode(ContractQuery(controller_id=cid)))
        swept[label] = swept.get(label, 0) + 1
    assert swept == {"contract held": SESSIONS_KEPT, "contract none": len(ora.ever) - SESSIONS_KEPT}, swept

    # Command.auth on the running loop: applied with the genuine tag only; foreign if well-formed
    inbox: "queue.Queue[bytes]" = queue.Queue()
    sub = s.declare_subscriber(KEYS.plant_state, lambda smp: inbox.put(smp.payload.to_bytes()))
    pub = s.declare_publisher(KEYS.command, congestion_control=zenoh.CongestionControl.BLOCK)
    loop = ora.current
    outcomes: dict[str, int] = {}

    @settings(FUZZ_STATEFUL, max_examples=N_FIELD_COMMANDS)
    @given(st.data())
    def fuzz_commands(data):
        what, v = data.draw(AUTH_VALUES, label="value")
        seq, k = loop.last_seq + 1, loop.k
        tag = command_tag(sess.key, lid, seq, k, [0.001])
        value = _tag_variant(tag, v) if what == "variant" else v
        d = _dict(Command(loop_id=lid, seq=seq, k=k, u=[0.001], auth=tag))
        d["auth"] = value
        payload = _pack_fixed_width(d)
        _check_field(payload, Command, "auth", value, AUTH_FORMAT)
        pub.put(payload)
        got = ora.command(payload)
        assert got == ("applied" if value == tag else "foreign" if _field_verdict(value, AUTH_FORMAT) is None
                       else "undecodable"), (value, got)
        outcomes[got] = outcomes.get(got, 0) + 1
        distinct.add(payload)

    try:
        fuzz_commands()
        seq, k = loop.last_seq + 1, loop.k
        payload = encode(_command(sess.key, lid, seq, k, [0.0]))
        pub.put(payload)
        assert ora.command(payload) == "applied"
        seen = []
        deadline = time.monotonic() + TIMEOUT
        while not seen or seen[-1].k != loop.k:
            assert time.monotonic() < deadline, f"no plant state k={loop.k} within {TIMEOUT} s (got {seen[-1:]})"
            try:
                seen.append(decode(inbox.get(timeout=0.2), PlantState))
            except queue.Empty:
                pass
    finally:
        sub.undeclare()
        pub.undeclare()
    assert [(x.loop_id, x.k) for x in seen] == [(lid, i) for i in range(1, loop.applied + 1)]
    assert all(genuine_state(sess.key, x) for x in seen)
    ora.expect(s, KEYS.bench_report, _loop_start(sess.key, lid, "report", FIELDS_ID), "report ok")
    print(f"\noptional fields: {len(distinct)} distinct payloads; outcomes {dict(sorted(labels.items()))}; "
          f"commands {outcomes}; sessions swept {swept}")
    for label in ("reset.auth: reset ok", "reset.auth: reset forbidden", "report.auth: report ok",
                  "reset.controller_id: reset forbidden", "contract.controller_id: contract ok",
                  "current.controller_id: contract held", "current.controller_id: contract none",
                  "contract.issuer_tag: contract unknown", "contract.issuer_tag: err BAD_VALUE",
                  "contract.issuer_tag: err BAD_FIELDS"):
        assert labels.get(label, 0) > 0, f"the fuzz never reached {label!r}: {labels}"
    assert any(labels.get(f"contract.issuer_tag: contract {x}", 0) for x in ("ok", "declined")), \
        f"the genuine issuer tag never got through: {labels}"
    assert set(outcomes) == {"applied", "foreign", "undecodable"}, outcomes
    assert proc.poll() is None


def test_regression_newcomer_accepted_after_a_crowd(node, oracle):
    """Found by the previous version of this file: the node kept replies for 64 requesters at most, so
    a crowd of request ids (one peer makes 64 in a second) pushed out the reply of a new controller
    before it could accept it. Fixed by design: the node keeps no reply; the acceptance carries the
    reply's issuer tag. After a crowd of CROWD requesters and a flood of one, a newcomer that accepts
    its reply at once gets its contract, and the crowd's first reply is still acceptable."""
    _, s, _ = node
    ora = oracle
    ora.free_bench(s)
    crowd = [decode(ora.expect(s, KEYS.error_sets, _request(f"crowd2-{i:02d}-1", du=DU * (3 + i / 64)),
                               "error sets ok"), ErrorSetReply) for i in range(CROWD)]
    for i in range(FLOOD):
        ora.expect(s, KEYS.error_sets, _request(f"flood2-{i}", du=DU * (5 + i / 64)), "error sets ok")
    rep = decode(ora.expect(s, KEYS.error_sets, _request("newcomer-0"), "error sets ok"), ErrorSetReply)
    label, kind, value, _ = ora.query(s, KEYS.contract, encode(_acceptance(rep, True, "newcomer")))
    assert label == "contract ok", f"a new requester's reply, accepted at once, was refused: {value}"
    label, kind, value, _ = ora.query(s, KEYS.contract, encode(_acceptance(crowd[0], False, OTHER_ID)))
    assert label == "contract declined", f"the crowd's first reply is no longer acceptable: {value}"


# ------------------------------------------------------------------------- command subscriber

def _command_templates(loop: LoopModel, previous: str, intruder: SessionModel) -> list[dict]:
    """Commands around the next one the bench must apply (same shapes whatever the state)."""
    key, lid, k = loop.sess.key, loop.loop_id, loop.k
    seq = min(loop.last_seq + 1, MAX_INDEX)
    return [_dict(_command(key, lid, seq, k, [0.001])),                       # applicable as it is
            _dict(_command(key, lid, seq, k + 1, [0.001])),                   # a future instant
            _dict(_command(key, lid, max(loop.last_seq, 0), k, [0.0])),       # a repeated seq
            _dict(_command(key, previous, seq, k, [0.001])),                  # another (the previous) loop
            _dict(_command(key, lid, seq, k, [0.001, 0.002])),                # m = 2
            _dict(_command(None, lid, seq, k, [0.001])),                      # untagged
            _dict(_command(intruder.key, lid, seq, k, [0.001]))]              # another session's tag


def test_fuzz_command_subscriber(node, oracle):
    proc, s, _ = node
    ora = oracle
    ora.free_bench(s)
    me = ora.open_session(s, "fuzz-cmd")              # the owner of the loops
    intruder = ora.open_session(s, "fuzz-intruder")   # holds a session too, but not the loop's
    inbox: "queue.Queue[bytes]" = queue.Queue()
    sub = s.declare_subscriber(KEYS.plant_state, lambda smp: inbox.put(smp.payload.to_bytes()))
    pub = s.declare_publisher(KEYS.command, congestion_control=zenoh.CongestionControl.BLOCK)
    loops: list[LoopModel] = []
    states: dict[str, list[tuple[int, int]]] = {}
    sent = {"fuzz": 0, "valid": 0}
    outcomes: dict[str, int] = {}
    distinct: set = set()

    def new_loop():
        lid = f"fuzz-c{len(loops)}"
        ora.expect(s, KEYS.bench_reset, _loop_start(me.key, lid, "reset", me.controller_id), "reset ok")
        loops.append(ora.current)
        states[lid] = []

    def collect(until=None, timeout=TIMEOUT):
        deadline = time.monotonic() + timeout
        while True:
            try:
                data = inbox.get(timeout=max(deadline - time.monotonic(), 0.0) if until else 0.2)
            except queue.Empty:
                assert until is None, f"no plant state {until} within {timeout} s"
                return
            st1 = decode(data, PlantState)
            assert st1.loop_id in states, f"a state for an unknown loop: {st1}"
            assert genuine_state(me.key, st1), f"a state without the session's tag: {st1}"
            states[st1.loop_id].append((st1.k, st1.seq))
            if until == (st1.loop_id, st1.k):
                return

    def valid_command():
        o = ora.current
        payload = encode(_command(me.key, o.loop_id, o.last_seq + 1, o.k, [0.0]))
        pub.put(payload)
        assert ora.command(payload) == "applied"
        sent["valid"] += 1
        collect(until=(o.loop_id, o.k))
        assert [k for k, _ in states[o.loop_id]] == list(range(1, o.applied + 1))

    new_loop()

    @settings(FUZZ_STATEFUL, max_examples=N_COMMANDS)
    @given(st.data())
    def fuzz(data):
        previous = loops[-2].loop_id if len(loops) > 1 else "fuzz-cX"
        templates = _command_templates(ora.current, previous, intruder)
        payload = data.draw(_payloads_for(templates, pack=_pack_fixed_width), label="payload")
        pub.put(b"" if payload is None else payload)
        got = ora.command(b"" if payload is None else payload)
        outcomes[got] = outcomes.get(got, 0) + 1
        sent["fuzz"] += 1
        distinct.add(payload)
        if sent["fuzz"] % INTERLEAVE == 0:
            valid_command()
            if sent["fuzz"] == N_COMMANDS // 2:   # the owner restarts: commands for its old loop are stale
                new_loop()

    try:
        fuzz()
        valid_command()
        collect()   # anything late
    finally:
        sub.undeclare()
        pub.undeclare()
    cur = ora.current
    # the intruder's session proves nothing about this loop: no reset while it runs, no report of it
    ora.expect(s, KEYS.bench_reset, _loop_start(intruder.key, "fuzz-i0", "reset", intruder.controller_id),
               "reset conflict")
    ora.expect(s, KEYS.bench_report, _loop_start(intruder.key, cur.loop_id, "report", intruder.controller_id),
               "report unknown loop")
    ora.expect(s, KEYS.contract, _acceptance(ora.reply(s), True, me.controller_id), "contract conflict")
    for o in reversed(loops):   # the reports hold the model's counts (the last one ends the running loop)
        assert [k for k, _ in states[o.loop_id]] == list(range(1, o.applied + 1)), o.loop_id
        seqs = [q for _, q in states[o.loop_id]]
        assert seqs == sorted(set(seqs)), f"{o.loop_id}: repeated or reordered states"
        ora.expect(s, KEYS.bench_report, _loop_start(me.key, o.loop_id, "report", me.controller_id), "report ok")
    COUNTS["commands"] = len(distinct)
    print(f"\ncommand subscriber: {sent['fuzz']} fuzz payloads ({len(distinct)} distinct; outcomes {outcomes}), "
          f"{sent['valid']} interleaved valid commands; per loop (applied, stale, foreign) "
          f"{[(o.loop_id, o.applied, o.stale, o.foreign) for o in loops]}")
    assert len(distinct) >= 500
    assert {"applied", "stale", "foreign", "undecodable"} <= set(outcomes), outcomes
    assert proc.poll() is None


# --------------------------------------------------------------------------- controller node

def _controller(procs, port: int, out) -> subprocess.Popen:
    return procs.controller(port, out, "--designs", "nominal", "--wait", "30")


def _nominal_run(proc: subprocess.Popen, out) -> dict:
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, f"controller-node run exited {proc.returncode}: {stderr[-2000:]}"
    assert "Traceback" not in stderr, stderr[-3000:]
    (run,) = json.loads((out / "summary.json").read_text())["runs"]
    return run


COMPARED = ("violations", "max_constraint_ratio", "intersample_max_ratio", "max_equilibrium_yaw_rate", "rci_facets",
            "infeasible_steps", "steps_outside_C", "commands_not_applied", "bench_stale_commands",
            "bench_contract_breaches", "bench_foreign_commands")


def test_fuzz_controller_subscribers(procs, node, tmp_path):
    proc, s, port = node
    clean = _nominal_run(_controller(procs, port, tmp_path / "clean"), tmp_path / "clean")
    assert clean["violations"] == 2 and clean["max_equilibrium_yaw_rate"] == pytest.approx(0.2852, rel=1e-3)
    assert clean["forged_states_dropped"] == 0 and clean["bench_foreign_commands"] == 0

    controller_keys = [f"{KEYS.prefix}/controller/controller/alive", f"{KEYS.prefix}/controller/fuzz/alive",
                       f"{KEYS.prefix}/controller/controller/state"]
    pool: list[tuple[str, bytes]] = []
    # states the bench never sent: without a tag, with a well-formed wrong one, for loop ids like the
    # controller's own (it must drop every one of them: only its session's tag makes a state genuine)
    templates = [_dict(PlantState(loop_id=lid, seq=k, k=k, t=TS * k, x_p=[0.01 * k, 0.02], u_held=[0.001 * k]))
                 for lid, k in (("fuzz-ctl", 1), ("fuzz-ctl", 7), ("nominal-300mdeg-x", 1), ("robust-300mdeg-fuzz", 2))]
    templates.append(_dict(PlantState(loop_id="fuzz-ctl", seq=3, k=3, t=0.9, x_p=[0.0, 0.0])))
    templates.append(_dict(PlantState(loop_id="nominal-300mdeg-1", seq=1, k=1, t=TS, x_p=[0.0, 0.0], u_held=[0.0],
                                      auth=state_tag(DUMMY_KEY, "nominal-300mdeg-1", 1, 1, TS, [0.0, 0.0], [0.0]))))
    templates.append(_dict(PlantState(loop_id="nominal-300mdeg-2", seq=0, k=0, t=0.0, x_p=[0.0, 0.0], u_held=[0.0],
                                      auth="0" * 32, realtime=True)))

    @settings(FUZZ, max_examples=N_CONTROLLER)
    @given(key=st.sampled_from([KEYS.plant_state] * 4 + controller_keys), payload=payloads(templates))
    def generate(key, payload):
        pool.append((key, b"" if payload is None else payload))

    generate()
    distinct = len({p for _, p in pool})
    assert distinct >= 500, f"only {distinct} distinct payloads for the controller"

    commands: list[float] = []
    loop_ids: set[str] = set()       # the controller's loops, learnt from its commands
    latest: list[bytes] = []         # the bench's last state of such a loop, as published
    forgeries: set[bytes] = set()

    def on_command(smp):
        commands.append(time.monotonic())
        cmd, _ = _decodes(smp.payload.to_bytes(), Command)
        if cmd is not None:
            loop_ids.add(cmd.loop_id)

    def on_state(smp):
        data = smp.payload.to_bytes()
        st1, _ = _decodes(data, PlantState)
        if st1 is not None and st1.loop_id in loop_ids and data not in forgeries:
            latest[:] = [data]

    def forge() -> list[bytes]:
        """States of the controller's own loop that the bench never sent: its last one replayed,
        tampered with (same tag, other x_p), and the next instant untagged or with a made-up tag."""
        if not latest:
            return []
        g = decode(latest[0], PlantState)
        nxt = dict(_dict(g), seq=g.seq + 1, k=g.k + 1, t=g.t + TS, x_p=[0.5, -0.5])
        out = [latest[0], _pack(dict(_dict(g), x_p=[x + 0.25 for x in g.x_p])), _pack({**nxt, "auth": "0" * 32}),
               _pack({k: v for k, v in nxt.items() if k != "auth"}), _pack({**nxt, "auth": g.auth})]
        forgeries.update(out[1:])
        return out

    watch = s.declare_subscriber(KEYS.command, on_command)
    spy = s.declare_subscriber(KEYS.plant_state, on_state)
    # DROP, not BLOCK: a BLOCK publisher stalls while a receiver's queue is full, and once (in CI, on a
    # loaded machine) it stalled for the whole closed loop, so no fuzz payload arrived while the loop
    # ran. The flood must keep going; a payload Zenoh drops is simply one fewer.
    pubs = {key: s.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
            for key in {k for k, _ in pool} | {KEYS.plant_state}}
    puts: list[float] = []
    forged: list[float] = []

    def attempt(out) -> tuple[dict, int, int]:
        """One controller run under the flood: its record, and how many fuzz payloads and forged
        states of its loop were sent while its closed loop ran."""
        commands.clear()
        loop_ids.clear()
        latest.clear()
        puts.clear()
        forged.clear()
        done = threading.Event()

        def flood():
            i = 0
            while not done.is_set():
                key, payload = pool[i % len(pool)]
                pubs[key].put(payload)
                puts.append(time.monotonic())
                i += 1
                if i % 10 == 0:
                    for data in forge():
                        pubs[KEYS.plant_state].put(data)
                        forged.append(time.monotonic())
                    time.sleep(0.0005)

        ctl = _controller(procs, port, out)
        flooder = threading.Thread(target=flood, daemon=True)
        flooder.start()
        try:
            run = _nominal_run(ctl, out)
        finally:
            done.set()
            flooder.join(10)
        in_loop = sum(commands[0] <= t <= commands[-1] for t in puts) if commands else 0
        forged_in = sum(commands[0] <= t <= commands[-1] for t in forged) if commands else 0
        return run, in_loop, forged_in

    try:
        # The closed loop lasts some 50 ms in lockstep; if the scheduler kept the flood thread off
        # the CPU for all of it, nothing was tested, so run again (at most 3 times), never pass.
        # The same when the forged states sent while it ran were still queued behind the flood's
        # payloads when it ended (seen once on a loaded machine, two test workers): they then
        # reached no loop, and none was counted.
        for n in range(3):
            fuzzed, during_loop, forged_in_loop = attempt(tmp_path / f"fuzzed{n}")
            if during_loop and forged_in_loop and fuzzed["forged_states_dropped"] > 0:
                break
    finally:
        watch.undeclare()
        spy.undeclare()
        for p in pubs.values():
            p.undeclare()
    COUNTS["controller"] = distinct
    print(f"\ncontroller: {distinct} distinct fuzz payloads, {len(puts)} puts during the run "
          f"({during_loop} while its closed loop ran), it dropped {fuzzed['stale_states_dropped']} states (undecodable, other loops', "
          f"replays) and {fuzzed['forged_states_dropped']} without its session's tag (clean run: "
          f"{clean['stale_states_dropped']}, "
          f"{clean['forged_states_dropped']}); {len(forged)} forged or replayed states of its own loop sent "
          f"({forged_in_loop} while it ran)")
    assert len(puts) >= len(pool), "the run ended before every fuzz payload was sent"
    assert fuzzed["stale_states_dropped"] > clean["stale_states_dropped"], "the flood never reached the controller"
    assert forged_in_loop > 0 and fuzzed["forged_states_dropped"] > 0, \
        f"no forged state of its loop reached the controller ({forged_in_loop} sent while it ran)"
    for name in COMPARED:
        assert fuzzed.get(name) == clean.get(name), f"{name}: {fuzzed.get(name)} with the flood, {clean.get(name)} without"
    assert proc.poll() is None


def test_total_fuzz_payloads():
    if set(COUNTS) != {"queryables", "commands", "controller"}:
        pytest.skip("runs with the three fuzz tests above")
    total = sum(COUNTS.values())
    print(f"\ntotal distinct fuzz payloads: {total} {COUNTS}")
    assert total >= MIN_TOTAL


# -------------------------------------------------------------------------------- known bugs

OVERFLOWING = dict(A=[[1e300, 0.0], [0.0, 1e300]])
"""A plant channel whose matrix exponential overflows. Found by this file: expm returned NaN and the
horizon loop ran to its cap (~1.5 s of CPU) before refusing; now refused at once with BAD_VALUE."""


def _get_one(session, key, payload, timeout=TIMEOUT):
    t0 = time.perf_counter()
    replies = list(session.get(key, payload=payload, timeout=timeout))
    return replies, time.perf_counter() - t0


def test_regression_overflowing_requests_do_not_starve_valid_ones(procs):
    """Fixed: an overflowing channel is refused at once (the exponential is checked), not after a
    horizon loop of ~1.5 s, so a burst of them cannot make a valid request time out."""
    port = free_port()
    proc = procs.start_actuator(port, ACTUATOR, CASE)
    s = zenoh_session(port)
    try:
        wait_alive(s, KEYS.liveliness)
        replies, t1 = _get_one(s, KEYS.error_sets, encode(_request("ovf-0", **OVERFLOWING)))
        assert len(replies) == 1 and replies[0].err is not None
        # enough of them to keep the node busy for 1.5 timeouts if it serves them one by one
        n = min(20, math.ceil(1.5 * TIMEOUT / max(t1, 1e-3)) + 1)
        results: list = []
        threads = [threading.Thread(target=lambda i=i: results.append(
            _get_one(s, KEYS.error_sets, encode(_request(f"ovf-{i}", **OVERFLOWING))))) for i in range(1, n + 1)]
        for t in threads:
            t.start()
        time.sleep(0.1)
        replies, dt = _get_one(s, KEYS.error_sets, encode(_request("valid-after-overflow")))
        assert len(replies) == 1 and replies[0].ok is not None, (
            f"the valid request got {replies[0].err.payload.to_bytes()[:40]!r} after {dt:.2f} s, behind {n} "
            f"overflowing requests of {t1:.2f} s each" if replies else "no reply")
        assert dt < TIMEOUT
        for t in threads:
            t.join()
    finally:
        s.close()
        proc.kill()   # deliberately overloaded; clean stops are checked on the fuzzed node
        proc.wait(10)


def test_regression_refusal_after_decoding_keeps_request_id(node):
    _, s, _ = node
    kind, err, dt = ask(s, KEYS.error_sets, encode(_request("ovf-id", **OVERFLOWING)))
    assert kind == "err" and err.code == ErrorCode.BAD_VALUE and dt < TIMEOUT
    assert err.request_id == "ovf-id", f"request_id {err.request_id!r} in {err}"


def test_regression_busy_refusal_of_any_request_id(node):
    """Found in the first version of the fair queue: a BUSY refusal echoed the payload's raw request
    id when it had at most 64 characters, identifier or not. ErrorReply refused to be built for one
    like "bad id!", so the query got no reply at all and the node logged a traceback. A burst of
    queries sent at once (Zenoh's get does not wait) fills the queue: fresh 50-state channels of one
    requester, and requests with that id; each gets exactly one typed reply with a valid id."""
    proc, s, _ = node
    n = 50

    def hog(i: int) -> bytes:   # a fresh 50-state channel each (no cached gains): work for the queue
        A = -np.diag(np.linspace(1.0, 8.0, n)) + 0.05 * np.eye(n, k=1) - 1e-3 * (i + 1) * np.eye(n)
        return encode(_request(f"hog-{i}", A=A.tolist(), B=np.ones((n, 1)).tolist()))

    bad = _pack({**_dict(_big_request()), "request_id": "bad id!"})   # 20 kB to decode, one requester
    plan = [(f"hog-{i}", hog(i)) for i in range(16)] + [("bad id!", bad)] * 16 + \
        [(f"burst-{i}", encode(_request(f"burst-{i}"))) for i in range(8)]
    pending = [(name, s.get(KEYS.error_sets, payload=payload, timeout=FUZZ_TIMEOUT)) for name, payload in plan]
    busy = 0
    for name, handler in pending:
        replies = list(handler)
        assert len(replies) == 1, f"{len(replies)} replies to request {name!r}"
        if replies[0].ok is not None:
            assert decode(replies[0].ok.payload.to_bytes(), ErrorSetReply).request_id == name
            continue
        err = decode(replies[0].err.payload.to_bytes(), ErrorReply)
        _check_error(err, name)
        busy += err.code == ErrorCode.BUSY
        if name == "bad id!":
            assert err.code in (ErrorCode.BUSY, ErrorCode.BAD_VALUE) and err.request_id is None, err
        else:
            assert err.code == ErrorCode.BUSY and err.request_id == name, err
    print(f"\nbusy: {busy} of {len(plan)} requests refused BUSY")
    assert busy > 0, "the burst never filled the queue: the test did not test anything"
    kind, data, _ = ask(s, KEYS.error_sets, encode(_request("after-busy")))
    assert kind == "ok", data
    assert proc.poll() is None


def test_switch_bounds_busy_through_the_fair_queue(node):
    """switch_bounds goes through the error sets' fair queue: a burst of one requester (sent at once,
    behind fresh 50-state error-set channels of another) gets exactly one reply per query, the
    local switch_bounds or BUSY with its request id, never INTERNAL; the next request is served."""
    proc, s, _ = node
    n = 50
    hogs = [encode(_request(f"swhog-{i}", A=(-np.diag(np.linspace(1.0, 8.0, n)) - 2e-3 * (i + 1) * np.eye(n)).tolist(),
                            B=np.ones((n, 1)).tolist())) for i in range(4)]
    burst = [_switch_request(f"swburst-{i}", steps=60, du_to=(DU / (2 + i),)) for i in range(12)]
    pending = [(None, s.get(KEYS.error_sets, payload=h, timeout=FUZZ_TIMEOUT)) for h in hogs] + \
        [(msg, s.get(KEYS.switch_bounds, payload=encode(msg), timeout=FUZZ_TIMEOUT)) for msg in burst]
    outcomes: dict[str, int] = {}
    for msg, handler in pending:
        replies = list(handler)
        assert len(replies) == 1, f"{len(replies)} replies to {msg}"
        if msg is None:
            continue
        if replies[0].ok is not None:
            rep = _switch_reply(replies[0].ok.payload.to_bytes())
            assert rep.answers(msg), rep
            np.testing.assert_allclose(rep.W_x, _switch_reference(msg).W_x, rtol=1e-12, atol=0)
            outcomes["ok"] = outcomes.get("ok", 0) + 1
            continue
        err = decode(replies[0].err.payload.to_bytes(), ErrorReply)
        _check_error(err, msg.request_id)
        assert (err.code, err.request_id) == (ErrorCode.BUSY, msg.request_id), err
        outcomes["BUSY"] = outcomes.get("BUSY", 0) + 1
    print(f"\nswitch_bounds burst: {outcomes}")
    assert outcomes.get("ok", 0) > 0 and outcomes.get("BUSY", 0) > 0, outcomes
    kind, data, _ = ask(s, KEYS.switch_bounds, encode(_switch_request("after-swburst")))
    assert kind == "ok", data
    assert proc.poll() is None


def test_regression_the_longest_switch_reply_decodes(node):
    """Fixed: MAX_SWITCH_STEPS was 400, but every decoder reads arrays of at most 64 entries, so a
    valid request with steps >= 64 got a reply of steps + 1 rows that no controller could decode
    (BAD_ENCODING "exceeds max_array_len(64)"). Found by this file; MAX_SWITCH_STEPS is now 63."""
    assert MAX_SWITCH_STEPS + 1 <= CODEC_ARRAY_LIMIT
    _, s, _ = node
    for steps in (0, CODEC_ARRAY_LIMIT // 2, MAX_SWITCH_STEPS):
        kind, data, _ = ask(s, KEYS.switch_bounds, encode(_switch_request(f"long-{steps}", steps=steps)))
        assert kind == "ok", data
        assert len(decode(data, SwitchBoundsReply).W_x) == steps + 1
