"""The plumbing every actuator-side queryable shares (the contract service and the composite
bench): exactly one typed answer per query, a size check before the payload is copied, error
replies that never take the node down, and rate-limited events about refused peers.

A class that mixes it in has ``counters`` (with ``requests`` and ``errors``), ``keys``,
``_events`` (a publisher) and ``_event_budget`` (a (t0, n) pair).
"""

from __future__ import annotations

import logging
import signal
import threading
import time

from protocol.codec import MAX_PAYLOAD_BYTES, ProtocolError, encode
from protocol.config import ConfigError
from protocol.messages import ErrorCode, ErrorReply
from protocol.session import open_session
from protocol.tap import tap

from ..core.errors import RequestError, RequestShapeError

log = logging.getLogger("actuator_node")

EVENTS_PER_SECOND = 20         # events about refused peers, at most (the rest are counted only)

__all__ = ["QueryPlumbing", "EVENTS_PER_SECOND", "payload_of", "reply_with", "serve_until_stopped",
           "request_error_code"]


def request_error_code(exc: Exception) -> ErrorCode:
    """The wire's code for a request the actuator cannot answer: BAD_DIMENSIONS for sizes that do
    not fit (:class:`~actuator_node.core.errors.RequestShapeError`), BAD_VALUE otherwise."""
    return ErrorCode.BAD_DIMENSIONS if isinstance(exc, RequestShapeError) else ErrorCode.BAD_VALUE


def payload_of(q) -> bytes:
    """A query's payload bytes (empty if none)."""
    data = b"" if q.payload is None else q.payload.to_bytes()
    tap("actuator", "query-in", q.key_expr, data)
    return data


def reply_with(query, data: bytes) -> None:
    tap("actuator", "reply-out", query.key_expr, data)
    query.reply(query.key_expr, data)


class QueryPlumbing:
    """Mixin: :meth:`_answer`, :meth:`_too_large`, :meth:`_guard`, :meth:`_reply_err`, :meth:`_event`."""

    def _answer(self, query, handler, data: bytes) -> None:
        """Exactly one answer to ``query``; nothing escapes (the caller finalises the query)."""
        self.counters["requests"] += 1
        try:
            reply = handler(data)
            reply_with(query, encode(reply, revalidate=False))   # just built, hence validated
        except ProtocolError as exc:
            self._reply_err(query, exc.code, exc.message, exc.request_id)
        except (RequestError, ConfigError) as exc:   # a request the model cannot answer: its kind's code
            self._reply_err(query, request_error_code(exc), str(exc))
        except Exception as exc:  # never crash, never leak internals
            log.exception("internal error answering %s", query.key_expr)
            self._reply_err(query, ErrorCode.INTERNAL, f"internal error ({type(exc).__name__})")

    def _too_large(self, query) -> bool:
        """Refuse a payload over MAX_PAYLOAD_BYTES before it is copied (True if refused; the
        caller finalises the query). Zenoh itself drops anything over MAX_MESSAGE_BYTES."""
        size = 0 if query.payload is None else len(query.payload)
        if size <= MAX_PAYLOAD_BYTES:
            return False
        self._reply_err(query, ErrorCode.TOO_LARGE, f"payload is {size} bytes, limit is {MAX_PAYLOAD_BYTES}")
        return True

    def _guard(self, handler):
        def run(query):
            with query:
                if not self._too_large(query):
                    self._answer(query, handler, payload_of(query))

        return run

    def _reply_err(self, query, code: ErrorCode, message: str, request_id: str | None = None) -> None:
        self.counters["errors"] += 1
        log.debug("refused %s: %s %s", query.key_expr, code, message)
        try:
            data = encode(ErrorReply(code=code, message=message[:1000], request_id=request_id))
            tap("actuator", "reply-err-out", query.key_expr, data)
            query.reply_err(data)
        except Exception:  # the reply itself must never take the node down
            log.exception("could not send error reply")

    def _event(self, text: str, peer: bool = False) -> None:
        """Publish an event (never blocks: DROP). Events about refused peers are rate limited, so a
        flood of bad messages cannot become a flood of events."""
        if peer:
            now = time.monotonic()
            t0, n = self._event_budget
            if now - t0 >= 1.0:
                t0, n = now, 0
            self._event_budget = (t0, n + 1)
            if n >= EVENTS_PER_SECOND:
                return
        log.info(text)
        try:
            tap("actuator", "put", self.keys.events, text.encode())
            self._events.put(text.encode())
        except Exception:
            pass


def serve_until_stopped(cfg, start, ready_line: str) -> int:
    """Open a session on ``cfg``, ``start(session)`` a service (it has ``close()`` and
    ``counters``), print ``ready_line`` (what the demo and the tests wait for), and serve until
    SIGINT or SIGTERM; then close the service and the session. Returns the exit status 0."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = open_session(cfg)
    try:
        svc = start(session)
        print(ready_line, flush=True)
        # a timed wait: after SIGSTOP/SIGCONT a signal may land on a Zenoh thread, and an untimed
        # wait in the main thread would then never see it (found by tests/test_faults.py)
        while not stop.wait(0.5):
            pass
        svc.close()
        log.info("stopped: %s", svc.counters)
    finally:
        session.close()
    return 0

