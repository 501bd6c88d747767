"""Wire encoding: msgpack maps, size limits, and one error type.

:func:`decode` checks, in this order: payload type and size, msgpack
well-formedness, map at the top, ``schema_version``, ``kind``, the expected
kind, then the fields. Whatever the bytes, it raises only
:class:`ProtocolError`, whose ``code`` is an :class:`ErrorCode` ready to be
sent back in an :class:`ErrorReply` (:func:`error_reply_from`).
"""

from __future__ import annotations

import functools
import hashlib
import re
import reprlib
import threading
from math import isfinite
from typing import Any, Optional, Union

import msgpack
from pydantic import ValidationError

from .constants import (
    ID_PATTERN,
    MAX_ID_LENGTH,
    MAX_INDEX,
    MAX_INPUTS,
    MAX_STATES,
    MAX_TEXT_LENGTH,
    PROTOCOL_VERSION,
)
from .messages import MESSAGE_TYPES, ErrorCode, ErrorReply, ProtocolMessage

MAX_PAYLOAD_BYTES = 64 * 1024
"""Largest payload encoded or decoded, in bytes."""

# Unpacker limits. msgpack pre-allocates arrays and maps from their headers,
# so these stay near what a valid message needs (a 50 x 50 A_p is the largest).
_MAX_ARRAY_LEN = 64
_MAX_MAP_LEN = 32
_MAX_STR_BYTES = 4 * MAX_TEXT_LENGTH

_ID_RE = re.compile(ID_PATTERN)
_short = reprlib.Repr()  # bounded repr of offending input, safe on deep nesting
_short.maxlevel, _short.maxlist, _short.maxdict = 2, 4, 4
_short.maxstring = _short.maxother = 40

_CODE_BY_TYPE = {
    "finite_number": ErrorCode.NOT_FINITE,
    "bad_dimensions": ErrorCode.BAD_DIMENSIONS,
    "too_short": ErrorCode.BAD_DIMENSIONS,
    "too_long": ErrorCode.BAD_DIMENSIONS,
    "bad_schema_version": ErrorCode.BAD_SCHEMA_VERSION,
    "bad_value": ErrorCode.BAD_VALUE,
    "greater_than": ErrorCode.BAD_VALUE,
    "greater_than_equal": ErrorCode.BAD_VALUE,
    "less_than": ErrorCode.BAD_VALUE,
    "less_than_equal": ErrorCode.BAD_VALUE,
    "string_too_short": ErrorCode.BAD_VALUE,
    "string_too_long": ErrorCode.BAD_VALUE,
    "string_pattern_mismatch": ErrorCode.BAD_VALUE,
    "enum": ErrorCode.BAD_VALUE,
    "literal_error": ErrorCode.BAD_VALUE,
}
"""pydantic error type -> code; any other type (missing, wrong type) is BAD_FIELDS."""


class ProtocolError(Exception):
    """A message could not be encoded or decoded, or a request was refused.

    Parameters
    ----------
    code : ErrorCode
        Category, sent back as :attr:`ErrorReply.code`.
    message : str
        One human-readable line naming the offending field.
    request_id : str, optional
        The request this error answers, when known.
    """

    def __init__(self, code: ErrorCode, message: str, request_id: Optional[str] = None):
        super().__init__(code, message, request_id)
        self.code = ErrorCode(code)
        self.message = message
        self.request_id = request_id

    def __str__(self) -> str:
        return f"{self.code.value}: {self.message}"


# ------------------------------------------------------------------ encoding


def encode(msg: ProtocolMessage, revalidate: bool = True) -> bytes:
    """Encode a message as a msgpack map.

    The message is validated again first (its lists could have been mutated
    since construction), so an invalid message never leaves this process.
    Hot paths that encode a message they have just constructed (and so
    validated) pass ``revalidate=False``; the receiver validates in any case.

    Parameters
    ----------
    msg : ProtocolMessage
        Any message of :mod:`protocol.messages`.

    Returns
    -------
    bytes
        At most :data:`MAX_PAYLOAD_BYTES` long.

    Raises
    ------
    TypeError
        If ``msg`` is not a protocol message.
    ProtocolError
        If the message no longer validates, or is too large (``TOO_LARGE``).
    """
    if revalidate:
        plain = _plain(msg)
    elif isinstance(msg, ProtocolMessage):
        plain = msg.model_dump(mode="json")
    else:
        raise TypeError(f"expected a protocol message, got {type(msg).__name__}")
    payload = msgpack.packb(plain, use_bin_type=True)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ProtocolError(
            ErrorCode.TOO_LARGE,
            f"{msg.kind} encodes to {len(payload)} bytes, limit is {MAX_PAYLOAD_BYTES}",
        )
    return payload


def content_hash(msg: ProtocolMessage) -> str:
    """Return the sha256 (hex) of a canonical encoding of ``msg``.

    Canonical: map keys sorted, ``-0.0`` written as ``0.0``. Equal messages
    give equal hashes, so this serves as a contract id.
    """
    canonical = msgpack.packb(_canonical(_plain(msg)), use_bin_type=True)
    return hashlib.sha256(canonical).hexdigest()


def _plain(msg: ProtocolMessage) -> dict:
    """Re-validate ``msg`` and return it as plain msgpack-able types."""
    if not isinstance(msg, ProtocolMessage):
        raise TypeError(f"expected a protocol message, got {type(msg).__name__}")
    plain = msg.model_dump(mode="json")
    try:
        type(msg).model_validate(plain)   # the very dict that is packed is the one validated
    except ValidationError as exc:
        raise _from_validation_error(msg.kind, exc) from None
    return plain


def _canonical(value: Any) -> Any:
    if isinstance(value, dict):
        return {key: _canonical(value[key]) for key in sorted(value)}
    if isinstance(value, list):
        return [_canonical(item) for item in value]
    if isinstance(value, float):
        return value + 0.0  # -0.0 -> 0.0
    return value


# ------------------------------------------------------------------ decoding


def decode(
    payload: bytes,
    expected: Union[type, tuple[type, ...], None] = None,
) -> ProtocolMessage:
    """Decode and validate one message.

    Parameters
    ----------
    payload : bytes
        The received bytes (bytes, bytearray or memoryview).
    expected : type or tuple of types, optional
        Message classes acceptable here; any other kind is refused with
        ``UNKNOWN_KIND``. ``None`` accepts every kind.

    Returns
    -------
    ProtocolMessage
        An instance of one of the ``expected`` classes.

    Raises
    ------
    ProtocolError
        For every defect of the payload, whatever it contains.
    TypeError
        If ``expected`` is not a message class or tuple of them (a bug in
        the caller, not in the payload).
    """
    allowed = _allowed_kinds(expected)
    try:
        return _decode(payload, allowed)
    except ProtocolError:
        raise
    except Exception as exc:  # a bug of ours, never blamed on the sender
        raise ProtocolError(
            ErrorCode.INTERNAL, f"decoder failed unexpectedly ({type(exc).__name__})"
        ) from exc


@functools.lru_cache(maxsize=64)   # called on every decode with the same few arguments
def _allowed_kinds(expected: Union[type, tuple[type, ...], None]) -> Optional[tuple[str, ...]]:
    if expected is None:
        return None
    classes = expected if isinstance(expected, tuple) else (expected,)
    kinds = []
    for cls in classes:
        if not (isinstance(cls, type) and cls in MESSAGE_TYPES.values()):
            raise TypeError(f"expected must be message classes, got {cls!r}")
        kinds.append(cls.model_fields["kind"].default)
    return tuple(kinds)


def _decode(payload: Any, allowed: Optional[tuple[str, ...]]) -> ProtocolMessage:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError(
            ErrorCode.BAD_ENCODING, f"payload must be bytes, got {type(payload).__name__}"
        )
    size = len(payload) if type(payload) is bytes else memoryview(payload).nbytes
    if size > MAX_PAYLOAD_BYTES:
        raise ProtocolError(
            ErrorCode.TOO_LARGE, f"payload is {size} bytes, limit is {MAX_PAYLOAD_BYTES}"
        )
    if size == 0:
        raise ProtocolError(ErrorCode.BAD_ENCODING, "payload is empty")
    data = _unpack(payload)
    if not isinstance(data, dict):
        raise ProtocolError(
            ErrorCode.BAD_ENCODING, f"payload must be a msgpack map, got {type(data).__name__}"
        )
    request_id = data.get("request_id")
    if not (isinstance(request_id, str) and _is_identifier(request_id)):
        request_id = None

    version = data.get("schema_version")
    if type(version) is not int or version != PROTOCOL_VERSION:
        what = "missing" if "schema_version" not in data else f"is {_short.repr(version)}"
        raise ProtocolError(
            ErrorCode.BAD_SCHEMA_VERSION,
            f"schema_version {what}; this side speaks version {PROTOCOL_VERSION}",
            request_id,
        )

    kind = data.get("kind")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        what = "missing" if "kind" not in data else f"{_short.repr(kind)} is unknown"
        raise ProtocolError(ErrorCode.UNKNOWN_KIND, f"message kind {what}", request_id)
    if allowed is not None and kind not in allowed:
        raise ProtocolError(
            ErrorCode.UNKNOWN_KIND,
            f"expected {' or '.join(allowed)}, got {kind}",
            request_id,
        )
    fast = _HOT.get(kind)
    if fast is not None and fast(data):
        return _construct(cls, data)

    try:
        return cls.model_validate(data)
    except ValidationError as exc:
        raise _from_validation_error(kind, exc, request_id) from None


def _unpack(payload: Union[bytes, bytearray, memoryview]) -> Any:
    try:
        return msgpack.unpackb(
            payload,
            raw=False,
            use_list=True,
            strict_map_key=True,
            max_str_len=_MAX_STR_BYTES,
            max_bin_len=0,
            max_ext_len=0,
            max_array_len=_MAX_ARRAY_LEN,
            max_map_len=_MAX_MAP_LEN,
        )
    except Exception as exc:
        detail = str(exc) or "malformed data"
        raise ProtocolError(
            ErrorCode.BAD_ENCODING,
            f"payload is not valid msgpack ({type(exc).__name__}: {detail[:120]})",
        ) from None


# ------------------------------------------------------- the loop's fast path
#
# A plant state and a command cross once per sampling period, on the loop's latency path, where
# pydantic's validation is a third of the controller's in-callback time. These checks accept a
# strict SUBSET of what the models accept (exact types, no coercion, every bound of the field
# types), so a message they pass is one pydantic would build with the same values; anything else,
# valid or not, goes the full way (and gets pydantic's typed error). tests/test_codec.py checks
# the agreement on every field.

_HEX_AUTH = re.compile(r"[0-9a-f]{32,64}")   # fullmatch: "$" would also match before a trailing newline


def _floats(v, lo: int, hi: int) -> bool:
    if type(v) is not list or not lo <= len(v) <= hi:
        return False
    for x in v:             # a loop: on these few entries cheaper than all() over a generator
        if type(x) is not float or not isfinite(x):
            return False
    return True


def _auth(v) -> bool:
    return v is None or (type(v) is str and _HEX_AUTH.fullmatch(v) is not None)


_STATE_KEYS = frozenset({"schema_version", "kind", "loop_id", "seq", "k", "t", "x_p", "u_held", "auth", "realtime"})
_COMMAND_KEYS = frozenset({"schema_version", "kind", "loop_id", "seq", "k", "u", "auth"})


def _fast_state(d: dict) -> bool:
    # (the index checks inline: one call fewer each, on every state)
    seq, k, t = d.get("seq"), d.get("k"), d.get("t")
    return (d.keys() <= _STATE_KEYS and type(d.get("loop_id")) is str and _is_identifier(d["loop_id"])
            and type(seq) is int and 0 <= seq <= MAX_INDEX and type(k) is int and 0 <= k <= MAX_INDEX
            and type(t) is float and isfinite(t)
            and _floats(d.get("x_p"), 1, MAX_STATES)
            and (d.get("u_held") is None or _floats(d["u_held"], 1, MAX_INPUTS))
            and _auth(d.get("auth")) and (d.get("realtime") is None or type(d["realtime"]) is bool))


def _fast_command(d: dict) -> bool:
    seq, k = d.get("seq"), d.get("k")
    return (d.keys() <= _COMMAND_KEYS and type(d.get("loop_id")) is str and _is_identifier(d["loop_id"])
            and type(seq) is int and 0 <= seq <= MAX_INDEX and type(k) is int and 0 <= k <= MAX_INDEX
            and _floats(d.get("u"), 1, MAX_INPUTS) and _auth(d.get("auth")))


def decode_plant_state(payload: Any) -> Optional[dict]:
    """The loop's lane of :func:`decode` for a plant state: its map if the message passes the
    strict fast check that :func:`decode` applies to every plant state (bytes within the size
    limit, the version, the kind, :func:`_fast_state`), else None. None says nothing of
    validity: the caller then decodes with :func:`decode`, which builds the model or raises its
    typed error. The map is what :func:`decode` would build the model from, without the model
    (the lockstep controller reads a few fields, once)."""
    if type(payload) is not bytes or not 0 < len(payload) <= MAX_PAYLOAD_BYTES:
        return None
    try:
        d = _unpack(payload)
    except ProtocolError:
        return None
    if type(d) is not dict:
        return None
    version = d.get("schema_version")
    if type(version) is not int or version != PROTOCOL_VERSION or d.get("kind") != "plant_state":
        return None
    return d if _fast_state(d) else None


_HOT = {"plant_state": _fast_state, "command": _fast_command}

_NO_DEFAULT = object()


@functools.lru_cache(maxsize=8)
def _layout_of(cls) -> Optional[dict]:
    """Every field of ``cls`` in order, mapped to its default (:data:`_NO_DEFAULT` where it is
    required), or None where ``model_construct`` does more than fill defaults (aliases,
    post-init)."""
    if cls.__pydantic_post_init__ or cls.__pydantic_root_model__ or cls.model_config.get("extra") == "allow":
        return None
    out = {}
    for name, f in cls.__pydantic_fields__.items():
        if f.alias is not None or f.validation_alias is not None or f.default_factory is not None:
            return None
        out[name] = _NO_DEFAULT if f.is_required() else f.default
    return out


def _construct(cls, data: dict):
    """``cls.model_construct(**data)`` for the loop's two kinds, without its per-field alias
    look-ups (a quarter of a decode): the same ``__dict__`` (fields in order, defaults filled)
    and fields set. ``data`` passed the fast check, so it holds field names only, every
    required one among them (the check asks for each): updating a copy of the layout replaces
    every placeholder and keeps the fields' order."""
    layout = _layout_of(cls)
    if layout is None:
        return cls.model_construct(**data)
    values = layout.copy()
    values.update(data)
    m = cls.__new__(cls)
    object.__setattr__(m, "__dict__", values)
    object.__setattr__(m, "__pydantic_fields_set__", set(data))
    object.__setattr__(m, "__pydantic_extra__", None)
    object.__setattr__(m, "__pydantic_private__", None)
    return m


_local = threading.local()


def _packer() -> msgpack.Packer:
    """This thread's msgpack packer (the same bytes as ``msgpack.packb(d, use_bin_type=True)``,
    which builds a new Packer on every call: half of its time on these small maps)."""
    p = getattr(_local, "packer", None)
    if p is None:
        p = _local.packer = msgpack.Packer(use_bin_type=True)
    return p


def encode_command(loop_id: str, seq: int, k: int, u: list, auth: Optional[str]) -> bytes:
    """``encode(Command(loop_id=..., seq=..., k=..., u=..., auth=...))``, the same bytes, on the
    loop's path: the wire map is built directly and passes the fast check above (a strict subset
    of what the model accepts); anything else is built and validated by the model, so an
    invalid command still never leaves (pydantic's ValidationError, as from the constructor)."""
    d = {"schema_version": PROTOCOL_VERSION, "kind": "command", "loop_id": loop_id, "seq": seq, "k": k, "u": u}
    if auth is not None:
        d["auth"] = auth
    if not _fast_command(d):
        from .messages import Command

        return encode(Command(loop_id=loop_id, seq=seq, k=k, u=u, auth=auth), revalidate=False)
    return _packer().pack(d)


def encode_state(loop_id: str, seq: int, k: int, t: float, x_p: list, u_held: Optional[list],
                 auth: Optional[str], realtime: Optional[bool] = None) -> bytes:
    """``encode(PlantState(...))``, the same bytes, by the same route as :func:`encode_command`."""
    d = {"schema_version": PROTOCOL_VERSION, "kind": "plant_state", "loop_id": loop_id, "seq": seq, "k": k,
         "t": t, "x_p": x_p, "u_held": u_held}
    if auth is not None:
        d["auth"] = auth
    if realtime is not None:
        d["realtime"] = realtime
    if not _fast_state(d):
        from .messages import PlantState

        return encode(PlantState(loop_id=loop_id, seq=seq, k=k, t=t, x_p=x_p, u_held=u_held, auth=auth,
                                 realtime=realtime), revalidate=False)
    return _packer().pack(d)


def _is_identifier(value: str) -> bool:
    return 0 < len(value) <= MAX_ID_LENGTH and _id_matches(value)


@functools.lru_cache(maxsize=1024)   # the loop's messages repeat one loop id; only ids of a valid
def _id_matches(value: str) -> bool:  # length are kept, so a flood of long strings costs no memory
    # fullmatch: ID_PATTERN ends in "$", which in Python also matches before a trailing newline
    return _ID_RE.fullmatch(value) is not None


def _field_path(loc: tuple) -> str:
    path = ""
    for part in loc:
        if isinstance(part, int):
            path += f"[{part}]"
        else:
            path += ("." if path else "") + str(part)[:MAX_ID_LENGTH]
    return path


def _from_validation_error(
    kind: str, exc: ValidationError, request_id: Optional[str] = None
) -> ProtocolError:
    """Map the first pydantic error to a code and a one-line message."""
    errors = exc.errors(include_url=False)
    first = errors[0]
    code = _CODE_BY_TYPE.get(first["type"], ErrorCode.BAD_FIELDS)
    field = _field_path(tuple(first["loc"]))
    if first["type"] == "missing":
        text = f"missing field '{field}'"
    elif first["type"] == "extra_forbidden":
        text = f"unknown field '{field}'"
    elif field:
        text = f"field '{field}': {first['msg']} (got {_short.repr(first['input'])})"
    else:
        text = first["msg"]
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    message = " ".join(f"{kind}: {text}{more}".split())
    return ProtocolError(code, message[:MAX_TEXT_LENGTH], request_id)


# -------------------------------------------------------------- error replies


def error_reply_from(exc: BaseException, request_id: Optional[str] = None) -> ErrorReply:
    """Build the :class:`ErrorReply` to send back for ``exc``.

    A :class:`ProtocolError` keeps its code and message. Any other exception
    becomes ``INTERNAL`` with only its class name, so that nothing private
    to the responder (model parameters, state) leaks into the reply.

    Parameters
    ----------
    exc : BaseException
        What went wrong while serving the request.
    request_id : str, optional
        The request answered; defaults to ``exc.request_id`` when known.
        Dropped if it is not a valid identifier.
    """
    if isinstance(exc, ProtocolError):
        code, message = exc.code, exc.message
        request_id = request_id or exc.request_id
    else:
        code = ErrorCode.INTERNAL
        message = f"internal error while serving the request ({type(exc).__name__})"
    if not (isinstance(request_id, str) and _is_identifier(request_id)):
        request_id = None
    message = " ".join(str(message).split())[:MAX_TEXT_LENGTH]
    return ErrorReply(code=code, message=message, request_id=request_id)
