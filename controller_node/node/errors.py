"""The errors of the controller's Zenoh clients. Each carries what a caller decides on (a wire
error code, or its class); no caller reads a message."""

from __future__ import annotations

from protocol.messages import ErrorCode

__all__ = ["ActuatorUnavailable", "ActuatorLost", "BenchProtocolError", "RemoteError", "ContractRefused"]


class ActuatorUnavailable(RuntimeError):
    """No answer from the actuator within the timeout."""


class ActuatorLost(ActuatorUnavailable):
    """The actuator's liveliness token went away (the node died or lost its link)."""


class BenchProtocolError(RuntimeError):
    """The bench sent a genuine state (its session tag checks) that breaks the sequence rules: not
    the next k in lockstep, or k not above the last one in real time. The loop cannot go on."""


class RemoteError(RuntimeError):
    """The actuator refused a request, or answered one unusably; ``code`` is the machine-readable
    reason (:class:`protocol.messages.ErrorCode`), ``message`` its text for people."""

    def __init__(self, code: ErrorCode | str, message: str):
        self.code = ErrorCode(code)
        self.message = message
        super().__init__(f"actuator refused ({self.code}): {message}")


class ContractRefused(RemoteError):
    """The actuator answered an acceptance and declined the contract (``ContractAck.accepted`` is
    false): no wire error, so ``code`` is None."""

    def __init__(self, message: str):
        RuntimeError.__init__(self, f"actuator refused (REFUSED): {message}")
        self.code = None
        self.message = message
