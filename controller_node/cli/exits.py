"""Which exit status each kind of failure of ``controller-node`` ends with: one table, read by
every command (:class:`protocol.cli.ExitCode` names the statuses)."""

from __future__ import annotations

from protocol.cli import ExitCode

from ..core.negotiation import NegotiationError
from ..node.errors import ActuatorLost, ActuatorUnavailable, BenchProtocolError, RemoteError
from ..node.substitution import SubstitutionRefused

__all__ = ["exit_code_for", "EXIT_FOR"]

#: the first entry whose class the error is an instance of decides (subclasses before their bases)
EXIT_FOR: tuple[tuple[type[BaseException], ExitCode], ...] = (
    (ActuatorLost, ExitCode.ACTUATOR_LOST),
    (ActuatorUnavailable, ExitCode.NO_ACTUATOR),
    (BenchProtocolError, ExitCode.BENCH_PROTOCOL),
    (SubstitutionRefused, ExitCode.SUBSTITUTION_REFUSED),
    (RemoteError, ExitCode.NEGOTIATION),
    (NegotiationError, ExitCode.NEGOTIATION),
)


def exit_code_for(exc: BaseException) -> ExitCode:
    """The exit status a command ends with after ``exc`` (FAILED for anything not in the table)."""
    for cls, code in EXIT_FOR:
        if isinstance(exc, cls):
            return code
    return ExitCode.FAILED
