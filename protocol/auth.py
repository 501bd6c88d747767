"""Contract sessions: the secret an accepted contract opens, and the tags that prove it.

Every error-set reply carries the actuator's :func:`issuer_tag`; an acceptance repeats it, so the
actuator can check that it declared the accepted sets without keeping its replies.

When the actuator accepts a contract for controller ``c`` it draws a fresh 256-bit session key and
returns it in the :class:`~protocol.messages.ContractAck`. Zenoh routes a query's reply to the
querier alone, so only that controller (and the actuator) learn the key; it never appears in a
published message. Every message of the controller's bench loop then carries a tag, HMAC-SHA256
under the key truncated to 128 bits, over an unambiguous encoding of its fields:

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
from typing import Iterable

__all__ = ["new_session_key", "request_tag", "command_tag", "state_tag", "issuer_tag", "tag_ok", "TAG_HEX"]

#: Hex digits of a tag (128 bits).
TAG_HEX = 32


def new_session_key() -> str:
    """A fresh session key: 64 lowercase hex digits (256 bits from :mod:`secrets`)."""
    return secrets.token_hex(32)


def _tag(key: str, parts: bytes) -> str:
    return hmac.digest(bytes.fromhex(key), parts, hashlib.sha256)[: TAG_HEX // 2].hex()


def _floats(values: Iterable[float]) -> bytes:
    v = list(values)
    return struct.pack(f"<I{len(v)}d", len(v), *v)


def _text(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def request_tag(key: str, purpose: str, loop_id: str) -> str:
    """Tag of a ``bench/reset`` (purpose ``"reset"``) or ``bench/report`` (``"report"``) request."""
    return _tag(key, b"req" + _text(purpose) + _text(loop_id))


def command_tag(key: str, loop_id: str, seq: int, k: int, u: Iterable[float]) -> str:
    """Tag of the command u(k) with sequence number ``seq`` of loop ``loop_id``."""
    return _tag(key, b"cmd" + _text(loop_id) + struct.pack("<QQ", seq, k) + _floats(u))


def state_tag(key: str, loop_id: str, seq: int, k: int, t: float, x_p: Iterable[float],
              u_held: Iterable[float] | None) -> str:
    """Tag of the plant state x_p(k) (with its time t and the held command) of loop ``loop_id``."""
    held = b"\x00" if u_held is None else b"\x01" + _floats(u_held)
    return _tag(key, b"st" + _text(loop_id) + struct.pack("<QQd", seq, k, t) + _floats(x_p) + held)


def issuer_tag(secret: bytes, du_max, ts: float, W_x, W_u) -> str:
    """The actuator's tag on an error-set reply: HMAC-SHA256 (128 bits) under a secret only the
    actuator process holds, over the contract's substance (Delta U, T_s, W_x, W_u). An
    acceptance that carries it proves that this actuator declared exactly these sets, so the
    actuator keeps no reply in memory to check an acceptance against."""
    parts = b"iss" + _floats(du_max) + struct.pack("<d", ts) + _floats(W_x) + _floats(W_u)
    return hmac.digest(secret, parts, hashlib.sha256)[: TAG_HEX // 2].hex()


def tag_ok(expected: str, got: str | None) -> bool:
    """Constant-time comparison of a received tag with the expected one (None never passes)."""
    return got is not None and hmac.compare_digest(expected, got)
