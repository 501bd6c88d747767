"""Contract sessions: the secret an accepted contract opens, and the tags that prove it.

Every error-set reply carries the actuator's :func:`issuer_tag`; an acceptance repeats it, so the
actuator can check that it declared the accepted sets without keeping its replies.

When the actuator accepts a contract for controller ``c`` it draws a fresh 256-bit session key and
returns it in the :class:`~protocol.messages.ContractAck`. Zenoh routes a query's reply to the
querier alone, so only that controller (and the actuator) learn the key; it never appears in a
published message. Every message of the controller's bench loop then carries a tag: keyed
BLAKE2b with a 128-bit digest (RFC 7693's MAC mode: one C call, about three times faster
than HMAC-SHA256 here, which matters on the loop's path), over an unambiguous encoding of its
fields:

* :func:`request_tag` on ``bench/reset`` and ``bench/report`` (purpose and loop id);
* :func:`command_tag` on every :class:`~protocol.messages.Command` (loop id, seq, k, u);
* :func:`state_tag` on every :class:`~protocol.messages.PlantState` the bench publishes.

A peer without the key can read these messages (on a plain TCP link) but cannot make one that
passes, so it cannot start, command, report on or feed states into another controller's loop. A
replayed genuine message fails the strict sequence rules instead (seq and k only move forward).
On plain TCP an eavesdropper on the link sees the key in the acknowledgement; use TLS
(docs/security.md) where that matters.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import struct
from functools import lru_cache
from typing import Iterable

__all__ = ["new_session_key", "request_tag", "command_tag", "state_tag", "issuer_tag", "tag_ok", "TAG_HEX",
           "LoopTags", "loop_tags"]

#: Hex digits of a tag (128 bits).
TAG_HEX = 32


def new_session_key() -> str:
    """A fresh session key: 64 lowercase hex digits (256 bits from :mod:`secrets`)."""
    return secrets.token_hex(32)


@lru_cache(maxsize=256)
def _key(key: str) -> bytes:
    return bytes.fromhex(key)


def _mac(key: bytes, parts: bytes) -> str:
    return hashlib.blake2b(parts, key=key, digest_size=TAG_HEX // 2).hexdigest()


def _text(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


@lru_cache(maxsize=64)
def _command_layout(n: int) -> struct.Struct:
    return struct.Struct(f"<QQI{n}d")


@lru_cache(maxsize=64)
def _state_layout(n: int, m: int) -> struct.Struct:
    return struct.Struct(f"<QQdI{n}d?I{m}d")


class LoopTags:
    """The tags of one loop's commands and states under one session key: :func:`command_tag` and
    :func:`state_tag` for a caller that makes many (the loop's path, every period). The keyed
    BLAKE2b state after each kind's constant prefix (b"cmd" or b"st", then the loop id) is
    computed once; a tag copies it and hashes the variable fields, which gives the digest of the
    whole message at once (the hash is a stream)."""

    __slots__ = ("_cmd", "_st")

    def __init__(self, key: str, loop_id: str):
        k = _key(key)
        self._cmd = hashlib.blake2b(b"cmd" + _text(loop_id), key=k, digest_size=TAG_HEX // 2)
        self._st = hashlib.blake2b(b"st" + _text(loop_id), key=k, digest_size=TAG_HEX // 2)

    def command(self, seq: int, k: int, u: list) -> str:
        """:func:`command_tag` of this loop; ``u`` a list of floats."""
        h = self._cmd.copy()
        h.update(_command_layout(len(u)).pack(seq, k, len(u), *u))
        return h.hexdigest()

    def state(self, seq: int, k: int, t: float, x_p: list, u_held: list | None) -> str:
        """:func:`state_tag` of this loop; ``x_p`` and ``u_held`` lists of floats (or None)."""
        h = self._st.copy()
        if u_held is None:
            h.update(_state_layout(len(x_p), 0).pack(seq, k, t, len(x_p), *x_p, False, 0))
        else:
            h.update(_state_layout(len(x_p), len(u_held)).pack(seq, k, t, len(x_p), *x_p, True, len(u_held),
                                                               *u_held))
        return h.hexdigest()


@lru_cache(maxsize=256)
def loop_tags(key: str, loop_id: str) -> LoopTags:
    """The :class:`LoopTags` of loop ``loop_id`` under ``key`` (kept for the last 256 pairs)."""
    return LoopTags(key, loop_id)


def request_tag(key: str, purpose: str, loop_id: str) -> str:
    """Tag of a ``bench/reset`` (purpose ``"reset"``) or ``bench/report`` (``"report"``) request."""
    return _mac(_key(key), b"req" + _text(purpose) + _text(loop_id))


def command_tag(key: str, loop_id: str, seq: int, k: int, u: Iterable[float]) -> str:
    """Tag of the command u(k) with sequence number ``seq`` of loop ``loop_id``: keyed BLAKE2b over
    b"cmd", the loop id (length first), then seq, k, len(u), u (little-endian u64, u64, u32,
    float64s)."""
    return loop_tags(key, loop_id).command(seq, k, list(u))


def state_tag(key: str, loop_id: str, seq: int, k: int, t: float, x_p: Iterable[float],
              u_held: Iterable[float] | None) -> str:
    """Tag of the plant state x_p(k) (with its time t and the held command) of loop ``loop_id``:
    keyed BLAKE2b over b"st", the loop id, then seq, k, t, len(x_p), x_p, whether u_held is
    given, len(u_held), u_held."""
    return loop_tags(key, loop_id).state(seq, k, t, list(x_p), None if u_held is None else list(u_held))


def issuer_tag(secret: bytes, du_max, ts: float, W_x, W_u) -> str:
    """The actuator's tag on an error-set reply, under a secret only the actuator process holds,
    over the contract's substance (Delta U, T_s, W_x, W_u). An acceptance that carries it proves
    that this actuator declared exactly these sets, so the actuator keeps no reply in memory to
    check an acceptance against."""
    du, wx, wu = list(du_max), list(W_x), list(W_u)
    parts = struct.pack(f"<I{len(du)}ddI{len(wx)}dI{len(wu)}d", len(du), *du, ts, len(wx), *wx, len(wu), *wu)
    return _mac(secret, b"iss" + parts)


def tag_ok(expected: str, got: str | None) -> bool:
    """Constant-time comparison of a received tag with the expected one (None never passes)."""
    return got is not None and hmac.compare_digest(expected, got)
