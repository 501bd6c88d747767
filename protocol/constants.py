"""The protocol's constants: limits, tolerances and default identifiers (no dependencies).

Kept apart from :mod:`protocol.messages` so that the file readers (:mod:`protocol.casefile`,
:mod:`protocol.keys`) load neither pydantic nor msgpack.
"""

__all__ = ['PROTOCOL_VERSION', 'MAX_STATES', 'MAX_INPUTS', 'MAX_SUPPLIERS', 'MAX_ID_LENGTH', 'MAX_TEXT_LENGTH', 'MAX_INDEX', 'MAX_INTERSAMPLE_CELLS', 'MAX_OFFERS', 'VIOLATION_TOL', 'DEFAULT_CONTROLLER_ID', 'ID_PATTERN']

PROTOCOL_VERSION = 1
"""Version of every message schema and of the key layout."""

MAX_STATES = 50
"""Largest plant state dimension n_p accepted."""

MAX_INPUTS = 10
"""Largest number of commands m accepted."""

MAX_SUPPLIERS = MAX_INPUTS
"""Most suppliers of a composite plant (each drives one input channel at least)."""

MAX_ID_LENGTH = 64
"""Longest identifier (actuator, request, contract, loop id)."""

MAX_TEXT_LENGTH = 1024
"""Longest free-text message (characters)."""

MAX_INDEX = 2**63 - 1
"""Largest sequence number or sampling index (fits a msgpack int64)."""

MAX_INTERSAMPLE_CELLS = 64
"""Most cells of [0, T_s] an error-set request may ask inter-sample bounds for."""

MAX_OFFERS = 64
"""Most (T_s, Delta U) offers of an actuator's menu (disclosure control)."""

VIOLATION_TOL = 1e-9
"""A true value counts as a constraint violation when |value| / limit > 1 + VIOLATION_TOL."""

DEFAULT_CONTROLLER_ID = "controller"
"""The controller id a message means when it names none (``controller-node run``'s default)."""

ID_PATTERN = r"^[A-Za-z0-9_-]+$"
"""Identifiers are also Zenoh key chunks, hence this small alphabet."""
