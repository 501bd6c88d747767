"""Optional kernel trace markers on the lockstep loop's path, to see where its latency goes.

Set ``CASCADE_TRACE=1`` in a node's environment and each stage of a lockstep step writes a label
to the kernel's ``trace_marker`` (tracefs, root): the marker then sits in the kernel's trace with
the same clock as the scheduler's events (which thread ran where, who woke whom), so one trace
shows the two nodes' stages and Zenoh's threads in between. ``benchmarks/trace_loop.py`` turns
the tracing on, runs loops and prints the breakdown (docs/latency.md).

The labels (:data:`STAGES`) on the bench: ``B_pub`` just before a plant state's put, ``B_recv``
on a command's arrival; on the controller: ``C_got`` on a state's arrival, ``C_dec`` after its
fast decode, ``C_tag`` after its tag check, ``C_step`` after the handler's step, ``C_enc`` after
the command's encoding and tag, ``C_sent`` after its put.

Off (one environment lookup at import) otherwise: the call sites test :data:`ON` first. With the
tracing off in tracefs (``tracing_on`` 0) a write fails, and is ignored.
"""

from __future__ import annotations

import logging
import os

__all__ = ["ON", "STAGES", "MARKER", "mark"]

#: where the markers go (tracefs; an older kernel mounts it under /sys/kernel/debug/tracing)
MARKER = "/sys/kernel/tracing/trace_marker"
#: the labels, in the order of one step: the bench's state, the controller's stages, the command
STAGES = ("B_pub", "C_got", "C_dec", "C_tag", "C_step", "C_enc", "C_sent", "B_recv")

_fd: int | None = None
if os.environ.get("CASCADE_TRACE", "") not in ("", "0"):
    try:
        _fd = os.open(MARKER, os.O_WRONLY)
    except OSError as exc:
        logging.getLogger("protocol").warning("CASCADE_TRACE is set, but %s cannot be opened (%s): no "
                                              "markers (needs root and tracefs: docs/latency.md)", MARKER, exc)

#: whether the markers are written (fixed at import)
ON = _fd is not None


def mark(label: str) -> None:
    """Write ``label`` to the kernel's trace (no-op unless CASCADE_TRACE is set)."""
    if _fd is None:
        return
    try:
        os.write(_fd, label.encode())
    except OSError:          # tracing_on is 0 (EBADF): nothing is recorded now
        pass
