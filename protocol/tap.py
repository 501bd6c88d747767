"""An optional wire tap: every payload a node sends or receives, appended to a file.

Set ``CASCADE_WIRE_TAP=/path/file`` in a node's environment to record each payload as one JSON
line ``{"node", "dir", "key", "payload" (hex)}``. The privacy test uses it to see queries and
replies, which a third Zenoh session subscribed to ``**`` cannot observe. Off (one environment
lookup at import) otherwise.
"""

from __future__ import annotations

import json
import os
import threading

_PATH = os.environ.get("CASCADE_WIRE_TAP") or None
_LOCK = threading.Lock()
#: whether the tap records (fixed at import); the loop's per-step call sites test it first, so
#: that with the tap off they do not even build tap()'s arguments (a sample's key expression is
#: a call into Zenoh)
ON = _PATH is not None


def enabled() -> bool:
    return _PATH is not None


def tap(node: str, direction: str, key, payload: bytes | None) -> None:
    """Record one payload (no-op unless CASCADE_WIRE_TAP is set)."""
    if _PATH is None:
        return
    line = json.dumps({"node": node, "dir": direction, "key": str(key),
                       "payload": (payload or b"").hex()})
    with _LOCK, open(_PATH, "a") as fh:
        fh.write(line + "\n")
