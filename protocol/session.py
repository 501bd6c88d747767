"""Zenoh sessions as both nodes open them: peer mode, explicit endpoints, multicast scouting off.

Kept apart from the rest of ``protocol`` so that the message code imports without Zenoh.
A configuration file (JSON5, ``--zenoh-config`` or the ``ZENOH_CONFIG`` variable) is taken as
is; command-line ``--listen`` / ``--connect`` endpoints are applied on top of it. Without a file
the node listens on the given endpoint only (never Zenoh's default of all interfaces), and
reassembles no message above MAX_MESSAGE_BYTES (:func:`bound_messages`; the shipped TLS configs
in deploy/tls set the same two keys).
"""

from __future__ import annotations

import json
import os
import time

import zenoh

from .config import ConfigError

__all__ = ["make_config", "open_session", "wait_for_liveliness", "bound_messages", "DEFAULT_LISTEN",
           "MAX_MESSAGE_BYTES"]

#: A node that is given no listen endpoint listens on loopback, on a port the OS picks.
DEFAULT_LISTEN = "tcp/127.0.0.1:0"

#: Largest Zenoh message a node reassembles (bytes). Every message of the protocol is at most
#: MAX_PAYLOAD_BYTES (64 KiB); a peer's larger one is dropped by Zenoh before it is allocated
#: whole. It bounds what a peer can make a node allocate: without it, six 50 MiB pings left
#: the actuator's RSS ~90 MB higher (glibc keeps the pages), with it 0 (make bench, sessions).
MAX_MESSAGE_BYTES = 256 * 1024


def _endpoint(ep: str, flag: str) -> str:
    if not isinstance(ep, str) or "/" not in ep or ep.startswith("/") or any(c.isspace() for c in ep):
        raise ConfigError(f"{flag}: not a Zenoh endpoint (expected e.g. tcp/127.0.0.1:7447), got {ep!r}")
    return ep


def make_config(config_file: str | None = None, listen: list[str] | None = None,
                connect: list[str] | None = None, mode: str | None = None) -> "zenoh.Config":
    """A Zenoh configuration; raises :class:`ConfigError` with a one-line message on bad input."""
    config_file = config_file or os.environ.get("ZENOH_CONFIG") or None
    if config_file:
        if not os.path.isfile(config_file):
            raise ConfigError(f"--zenoh-config: file not found: {config_file}")
        try:
            cfg = zenoh.Config.from_file(config_file)
        except Exception as exc:  # zenoh raises its own error type with a long message
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ConfigError(f"--zenoh-config: {config_file}: not a valid Zenoh config: {first}") from None
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(mode or "peer"))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        bound_messages(cfg)
        listen = listen or [DEFAULT_LISTEN]
    if mode and config_file:
        cfg.insert_json5("mode", json.dumps(mode))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps([_endpoint(e, "--listen") for e in listen]))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps([_endpoint(e, "--connect") for e in connect]))
    return cfg


def bound_messages(cfg: "zenoh.Config") -> None:
    """Cap the size of a message Zenoh reassembles (MAX_MESSAGE_BYTES), and turn shared memory
    off, without which a peer on the same host hands over payloads up to 16 MiB as shared-memory
    segments that bypass the cap (zenoh 1.10: the defragmentation buffer enforces
    ``transport/link/rx/max_message_size``; shared-memory payloads never reach it). Both are set
    on the receiving side, so they hold against any sender."""
    cfg.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_BYTES))
    cfg.insert_json5("transport/shared_memory/enabled", "false")


def open_session(cfg: "zenoh.Config") -> "zenoh.Session":
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"cannot open the Zenoh session: {first}") from None


def wait_for_liveliness(session: "zenoh.Session", key: str, timeout: float, poll: float = 0.05) -> bool:
    """Wait until a liveliness token matching ``key`` is visible; False after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return False
        for reply in session.liveliness().get(key, timeout=min(1.0, max(remaining, 0.01))):
            if reply.ok is not None:
                return True
        time.sleep(min(poll, max(deadline - time.monotonic(), 0)))
