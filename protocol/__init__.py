"""The contract between actuator_node and controller_node: nothing else is shared.

- :mod:`protocol.messages`: one pydantic model per message, versioned.
- :mod:`protocol.codec`: msgpack encode/decode, size limits, error replies.
- :mod:`protocol.keys`: the Zenoh key expressions.

Importable without Zenoh. See ``docs/protocol.md``.
"""

from .codec import (
    MAX_PAYLOAD_BYTES,
    ProtocolError,
    content_hash,
    decode,
    encode,
    error_reply_from,
)
from .keys import DEFAULT_ACTUATOR_ID, DEFAULT_PREFIX, Keys, check_id, check_prefix
from .messages import (
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    ActuatorDeclaration,
    BenchReport,
    Command,
    ContractAck,
    ContractAcceptance,
    ErrorCode,
    ErrorReply,
    ErrorSetReply,
    ErrorSetRequest,
    LoopStart,
    Message,
    PlantState,
    ProtocolMessage,
    SwitchBoundsReply,
    SwitchBoundsRequest,
)
from . import composition as _composition  # noqa: E402,F401  (registers CompositeAcceptance in MESSAGE_TYPES)

__all__ = [
    "MAX_PAYLOAD_BYTES",
    "MESSAGE_TYPES",
    "PROTOCOL_VERSION",
    "DEFAULT_ACTUATOR_ID",
    "DEFAULT_PREFIX",
    "ActuatorDeclaration",
    "BenchReport",
    "LoopStart",
    "Command",
    "ContractAck",
    "ContractAcceptance",
    "ErrorCode",
    "ErrorReply",
    "ErrorSetReply",
    "ErrorSetRequest",
    "Keys",
    "Message",
    "PlantState",
    "ProtocolError",
    "ProtocolMessage",
    "SwitchBoundsReply",
    "SwitchBoundsRequest",
    "check_id",
    "check_prefix",
    "content_hash",
    "decode",
    "encode",
    "error_reply_from",
]
