"""Command-line pieces both nodes use: one-line usage errors, checked numbers, Zenoh options,
and the start-up of every command (:func:`run_command`), which pins BLAS to one thread.

Every bad input ends as one line on stderr and exit status 2; every exit status of both command
lines is an :class:`ExitCode`.
"""

from __future__ import annotations

import argparse
import enum
import math
import sys
from typing import Callable

import numpy  # noqa: F401  (loads numpy's OpenBLAS)
import scipy.linalg  # noqa: F401  (loads scipy's OpenBLAS)
from threadpoolctl import threadpool_limits

from .config import ConfigError
from .keys import DEFAULT_ACTUATOR_ID

__all__ = ["ExitCode", "BLAS_EPILOG", "OneLineParser", "number_arg", "add_zenoh_args", "actuator_id",
           "run_command", "pin_blas_threads"]


class ExitCode(enum.IntEnum):
    """The exit statuses of ``actuator-node``, ``controller-node`` and the case-study scripts."""

    OK = 0
    """Done."""
    FAILED = 1
    """A demo's process failed (its own status says why)."""
    BAD_INPUT = 2
    """Bad input: a flag, a case or actuator file (one line on stderr names the field)."""
    NO_ACTUATOR = 3
    """The actuator is absent or does not answer (select: no actuator found)."""
    NEGOTIATION = 4
    """The negotiation failed or was refused, the two sides hold different contracts, or the bench
    refused this controller's session (select: no acceptable contract)."""
    ACTUATOR_LOST = 5
    """The actuator was lost during a closed loop."""
    BENCH_PROTOCOL = 6
    """The bench broke the state sequence rules."""
    SUBSTITUTION_REFUSED = 7
    """``--substitution check``: the replacement actuator is not inside the agreed terms."""
    INTERRUPTED = 130
    """Interrupted (Ctrl-C)."""

BLAS_EPILOG = ("BLAS (numpy's and scipy's OpenBLAS) runs on one thread in this process: the matrices are "
               "small, and a second BLAS thread only makes their timing bimodal.")
"""Shown at the end of ``--help`` of both command lines (see :func:`run_command`)."""


class OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line and exit status 2; a top-level parser (not a
    subcommand's) gets :data:`BLAS_EPILOG` unless it sets its own epilog."""

    def __init__(self, *args, **kwargs):
        if kwargs.get("epilog") is None and " " not in str(kwargs.get("prog") or ""):
            kwargs["epilog"] = BLAS_EPILOG
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.exit(ExitCode.BAD_INPUT, f"{self.prog}: error: {message}\n")


def number_arg(positive: bool = True) -> Callable[[str], float]:
    """An argparse ``type``: a finite float, > 0 (``positive``) or >= 0."""

    def conv(s: str) -> float:
        try:
            x = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {s!r}") from None
        if not math.isfinite(x):
            raise argparse.ArgumentTypeError(f"must be finite, got {s}")
        if positive and x <= 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {s}")
        if not positive and x < 0:
            raise argparse.ArgumentTypeError(f"must be >= 0, got {s}")
        return x

    return conv


def add_zenoh_args(p: argparse.ArgumentParser, connect_example: str = "tcp/127.0.0.1:7447") -> None:
    """--zenoh-config, --listen, --connect, --prefix, --id."""
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh configuration (JSON5); default: $ZENOH_CONFIG, else peer mode, multicast off")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; default tcp/127.0.0.1:0)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"endpoint of a peer or router to connect to, e.g. {connect_example} (repeatable)")
    p.add_argument("--prefix", default="cascade", help="key expression prefix (default: cascade)")
    p.add_argument("--id", default=None,
                   help=f"the actuator's id in the key expressions (default: {DEFAULT_ACTUATOR_ID}; for a composite "
                        "case, the id of its bench, [composition] bench)")


def actuator_id(args, composition=None) -> str:
    """The actuator id of ``--id``: as given, else a composite case's bench id, else the default."""
    if args.id is not None:
        return args.id
    if composition is not None and composition.bench:
        return composition.bench
    return DEFAULT_ACTUATOR_ID


#: How long a node in a lockstep loop polls for the other's next message without sleeping, after
#: each message it sends (seconds; both nodes' ``--busy-poll-ms``). A core that sleeps between two
#: messages wakes up slowly and with cold caches (benchmarks/bench_latency.py measures it).
BUSY_POLL = 0.005
BUSY_POLL_MAX = 60.0


def checked_busy_poll(seconds) -> float:
    """``seconds`` as a busy-poll duration: a number in [0, BUSY_POLL_MAX]; ValueError otherwise."""
    if not (isinstance(seconds, (int, float)) and 0 <= seconds <= BUSY_POLL_MAX):
        raise ValueError(f"busy_poll must be a number of seconds in [0, {BUSY_POLL_MAX:g}], got {seconds!r}")
    return float(seconds)


def add_busy_poll_arg(p: argparse.ArgumentParser, waits_for: str) -> None:
    """--busy-poll-ms: how long a lockstep loop polls without sleeping for ``waits_for``."""
    p.add_argument("--busy-poll-ms", type=number_arg(positive=False), default=BUSY_POLL * 1000, metavar="MS",
                   help=f"in a lockstep loop, poll for {waits_for} without sleeping for this long (ms, at most "
                        f"{BUSY_POLL_MAX * 1000:g}; 0: sleep in between instead). Keeps a core busy while the loop "
                        f"runs; a core that idles between two messages wakes up slow and with cold caches "
                        f"(default {BUSY_POLL * 1000:g})")


def busy_poll_seconds(args) -> float:
    """``--busy-poll-ms`` in seconds, checked."""
    if args.busy_poll_ms > BUSY_POLL_MAX * 1000:
        raise ConfigError(f"--busy-poll-ms: at most {BUSY_POLL_MAX * 1000:g} (one minute), got {args.busy_poll_ms:g}")
    return args.busy_poll_ms / 1000.0


_blas_limits = None   # the threadpoolctl limiter, kept for the life of the process


def pin_blas_threads() -> None:
    """Limit every BLAS/OpenMP thread pool loaded in this process to one thread (once).

    numpy and scipy each bring their own OpenBLAS, each with one thread per core (2 here). For
    the small matrices of both nodes (a few states, a few inputs) the second thread brings no
    speed, only a bimodal cost: the same call takes 0.6 ms or 12 ms depending on whether the
    threads hand over. threadpoolctl limits only the libraries already loaded, so scipy.linalg
    (which loads scipy's OpenBLAS) is imported first.
    """
    global _blas_limits
    if _blas_limits is not None:
        return
    _blas_limits = threadpool_limits(limits=1)


def run_command(prog: str, fn: Callable[[], int], bad_input: tuple[type[Exception], ...] = ()) -> int:
    """Run a command body: a :class:`ConfigError` (or one of ``bad_input``, the node's own errors
    of bad input) becomes one line and status 2.

    This is the start-up of both command lines (actuator-node and controller-node run every
    command through here), so BLAS is pinned to one thread here, once, before the body runs
    (:func:`pin_blas_threads`; said in both ``--help`` epilogs, :data:`BLAS_EPILOG`).
    """
    pin_blas_threads()
    try:
        return fn()
    except (ConfigError, *bad_input) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return ExitCode.BAD_INPUT
    except KeyboardInterrupt:
        return ExitCode.INTERRUPTED
