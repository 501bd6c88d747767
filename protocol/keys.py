"""Every Zenoh key expression of the project, built in one place.

Layout, for prefix ``cascade`` and actuator ``steering``::

    cascade/actuator/steering/declaration    ActuatorDeclaration (queryable)
    cascade/actuator/steering/error_sets     ErrorSetRequest -> ErrorSetReply (queryable)
    cascade/actuator/steering/switch_bounds  SwitchBoundsRequest -> SwitchBoundsReply (queryable)
    cascade/actuator/steering/contract       ContractAcceptance -> ContractAck (queryable)
    cascade/actuator/steering/alive          actuator liveliness token
    cascade/actuator/steering/bench/state    PlantState (published by the bench)
    cascade/actuator/steering/bench/command  Command (published by the controller)
    cascade/actuator/steering/events         free-form events (published)
    cascade/controller/<controller_id>/alive controller liveliness token
    cascade/**                               everything
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .constants import ID_PATTERN, MAX_ID_LENGTH

DEFAULT_PREFIX = "cascade"
DEFAULT_ACTUATOR_ID = "steering"
MAX_PREFIX_LENGTH = 200

_ID_RE = re.compile(ID_PATTERN)
_SPECIAL = set("*$#?@")
"""Zenoh wildcards (``*``, ``**``), DSL and selector characters, verbatim ``@``."""


def check_prefix(prefix: str) -> str:
    """Return ``prefix`` if it is a plain Zenoh key (no wildcards), else raise.

    Parameters
    ----------
    prefix : str
        One or more ``/``-separated chunks, e.g. ``"cascade"`` or ``"lab/rig1"``.

    Raises
    ------
    ValueError
        If it is empty, too long, has an empty chunk (leading, trailing or
        double ``/``), whitespace, or any of ``* $ # ? @``.
    """
    if not isinstance(prefix, str) or not prefix:
        raise ValueError(f"key prefix must be a non-empty string, got {prefix!r}")
    if len(prefix) > MAX_PREFIX_LENGTH:
        raise ValueError(f"key prefix is longer than {MAX_PREFIX_LENGTH} characters")
    if any(chunk == "" for chunk in prefix.split("/")):
        raise ValueError(
            f"key prefix {prefix!r} has an empty chunk (leading, trailing or double '/')"
        )
    bad = sorted({c for c in prefix if c in _SPECIAL or c.isspace() or not c.isprintable()})
    if bad:
        raise ValueError(f"key prefix {prefix!r} contains forbidden characters {bad}")
    return prefix


def check_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a valid single key chunk, else raise.

    Ids use the alphabet of the message identifiers: ``[A-Za-z0-9_-]``,
    1 to 64 characters, so the id in a key and in a message always agree.

    Raises
    ------
    ValueError
        With ``what`` naming the id in the message.
    """
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what} must be a non-empty string, got {value!r}")
    if len(value) > MAX_ID_LENGTH or not _ID_RE.fullmatch(value):
        raise ValueError(
            f"{what} {value!r} must be 1 to {MAX_ID_LENGTH} characters "
            "from A-Z, a-z, 0-9, '_' and '-'"
        )
    return value


@dataclass(frozen=True)
class Keys:
    """Key expressions of one actuator under one prefix.

    Parameters
    ----------
    prefix : str
        Common root of all keys, default ``"cascade"``.
    actuator_id : str
        The actuator served, default ``"steering"``; equals
        :attr:`ActuatorDeclaration.actuator_id`.
    """

    prefix: str = DEFAULT_PREFIX
    actuator_id: str = DEFAULT_ACTUATOR_ID

    def __post_init__(self) -> None:
        check_prefix(self.prefix)
        check_id(self.actuator_id, "actuator_id")

    @property
    def actuator(self) -> str:
        """Root of this actuator's keys: ``<prefix>/actuator/<id>``."""
        return f"{self.prefix}/actuator/{self.actuator_id}"

    @property
    def declaration(self) -> str:
        """Queryable answering with the :class:`ActuatorDeclaration`."""
        return f"{self.actuator}/declaration"

    @property
    def error_sets(self) -> str:
        """Queryable: :class:`ErrorSetRequest` in, :class:`ErrorSetReply` out."""
        return f"{self.actuator}/error_sets"

    @property
    def switch_bounds(self) -> str:
        """Queryable: :class:`SwitchBoundsRequest` in, :class:`SwitchBoundsReply` out (issue 9)."""
        return f"{self.actuator}/switch_bounds"

    @property
    def contract(self) -> str:
        """Queryable: :class:`ContractAcceptance` in, :class:`ContractAck` out."""
        return f"{self.actuator}/contract"

    @property
    def contract_current(self) -> str:
        """Queryable: no payload in, :class:`ContractAck` naming the contract this actuator holds."""
        return f"{self.actuator}/contract/current"

    @property
    def liveliness(self) -> str:
        """Liveliness token of the actuator node."""
        return f"{self.actuator}/alive"

    @property
    def plant_state(self) -> str:
        """The bench publishes :class:`PlantState` here."""
        return f"{self.actuator}/bench/state"

    @property
    def command(self) -> str:
        """The controller publishes :class:`Command` here."""
        return f"{self.actuator}/bench/command"

    @property
    def bench_reset(self) -> str:
        """Queryable: :class:`LoopStart` in, the :class:`PlantState` at k = 0 out."""
        return f"{self.actuator}/bench/reset"

    @property
    def bench_report(self) -> str:
        """Queryable: :class:`LoopStart` in, :class:`BenchReport` out."""
        return f"{self.actuator}/bench/report"

    @property
    def ping(self) -> str:
        """Queryable that echoes its payload (the raw round-trip baseline of ``make bench``)."""
        return f"{self.actuator}/ping"

    @property
    def events(self) -> str:
        """Human-readable events of the actuator node (logging over the wire)."""
        return f"{self.actuator}/events"

    @property
    def all(self) -> str:
        """Everything under the prefix: ``<prefix>/**``."""
        return f"{self.prefix}/**"

    @property
    def any_actuator_liveliness(self) -> str:
        """Matches every actuator's liveliness token: ``<prefix>/actuator/*/alive`` (discovery of
        all suppliers under the prefix, ``controller-node select``)."""
        return f"{self.prefix}/actuator/*/alive"

    @property
    def any_controller_liveliness(self) -> str:
        """Matches every controller's liveliness token: ``<prefix>/controller/*/alive``."""
        return f"{self.prefix}/controller/*/alive"

    def controller_liveliness(self, controller_id: str) -> str:
        """Liveliness token of one controller: ``<prefix>/controller/<id>/alive``.

        Raises
        ------
        ValueError
            If ``controller_id`` is not a valid id (see :func:`check_id`).
        """
        check_id(controller_id, "controller_id")
        return f"{self.prefix}/controller/{controller_id}/alive"
