"""The contract between actuator_node and controller_node: nothing else is shared.

Import what you need from the submodule that defines it; this package imports nothing, so that
reading a case file loads neither pydantic nor msgpack nor Zenoh:

- the wire: :mod:`protocol.messages` (one pydantic model per message, versioned),
  :mod:`protocol.codec` (msgpack encode/decode, size limits, error replies),
  :mod:`protocol.keys` (the Zenoh key expressions), :mod:`protocol.auth` (session tags),
  :mod:`protocol.session` (Zenoh sessions; the only module that imports Zenoh);
- the files: :mod:`protocol.config` (TOML values, checked), :mod:`protocol.casefile` (the case
  file both nodes read), :mod:`protocol.composition` (several suppliers of one plant),
  :mod:`protocol.contract_store` (the agreed contract on disk);
- shared by both command lines: :mod:`protocol.cli`, :mod:`protocol.constants`.

See ``docs/protocol.md``.
"""
