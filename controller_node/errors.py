"""The errors of the controller's Zenoh clients (:mod:`controller_node.remote`, which exports
them, and :mod:`controller_node.lockstep`)."""

from __future__ import annotations

__all__ = ["ActuatorUnavailable", "ActuatorLost", "BenchProtocolError", "RemoteError"]


class ActuatorUnavailable(RuntimeError):
    """No answer from the actuator within the timeout."""


class ActuatorLost(ActuatorUnavailable):
    """The actuator's liveliness token went away (the node died or lost its link)."""


class BenchProtocolError(RuntimeError):
    """The bench sent a genuine state (its session tag checks) that breaks the sequence rules: not
    the next k in lockstep, or k not above the last one in real time. The loop cannot go on."""


class RemoteError(RuntimeError):
    """The actuator refused a request; ``code`` is its machine-readable reason."""

    def __init__(self, code: str, message: str):
        super().__init__(f"actuator refused ({code}): {message}")
        self.code = code
