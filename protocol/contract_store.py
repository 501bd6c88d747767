"""The agreed contract on disk, written atomically, so that a restarted node resumes with it.

One file per contract, ``<state_dir>/contract.json`` (the actuator keeps one per controller:
``contract.json`` for the default controller id, ``contract-<controller_id>.json`` for others):

    {"contract_id": "<sha256 of the ErrorSetReply>", "content": {...the reply...},
     "content_hash": "<sha256 of the canonical JSON of content>",
     "fingerprint": "<sha256 of the model and settings the contract was computed from>"}

Writes go to a temporary file ``.contract.*.tmp`` in the same folder, are fsync'ed and renamed
over the old file (``os.replace`` is atomic on POSIX), then the folder is fsync'ed: a crash leaves
the old or the new contract, never half of one. A crash between the two can leave the temporary
file; :func:`clean_temp` removes such leftovers and both nodes call it when they start.

On load the hash is checked (a damaged file is refused loudly) and so is the fingerprint: a
contract computed from another model or other settings than the caller's raises
:class:`ContractMismatch`, so a restart with another actuator (or plant) model never declares
the old W_x. A file written before fingerprints existed has none and is treated the same way.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

from .config import ConfigError
from .constants import DEFAULT_CONTROLLER_ID

__all__ = ["save_contract", "load_contract", "clean_temp", "fingerprint", "contract_file", "ContractMismatch",
           "CONTRACT_FILE"]

CONTRACT_FILE = "contract.json"
_TEMP_GLOB = ".contract.*.tmp"


class ContractMismatch(ConfigError):
    """The stored contract was computed from another model or other settings than the current ones."""


def _hash(content) -> str:
    return hashlib.sha256(json.dumps(content, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def fingerprint(**parts) -> str:
    """sha256 of the canonical JSON of ``parts`` (lists of floats, strings, numbers): the model
    and settings a contract is computed from. It stays on the node's own disk."""
    return _hash(parts)


def contract_file(controller_id: str | None = None) -> str:
    """The file name of the contract held for ``controller_id`` (None or the default id:
    ``contract.json``, the name used before there were several)."""
    return CONTRACT_FILE if controller_id in (None, DEFAULT_CONTROLLER_ID) else f"contract-{controller_id}.json"


def clean_temp(state_dir: str | Path) -> list[Path]:
    """Remove the temporary files an interrupted :func:`save_contract` left; return them."""
    d = Path(state_dir)
    gone = []
    if d.is_dir():
        for p in d.glob(_TEMP_GLOB):
            try:
                p.unlink()
                gone.append(p)
            except OSError:
                pass
    return gone


def save_contract(state_dir: str | Path, contract_id: str, content: dict, fingerprint: str | None = None,
                  name: str = CONTRACT_FILE) -> Path:
    d = Path(state_dir)
    d.mkdir(parents=True, exist_ok=True)
    doc = {"contract_id": contract_id, "content": content, "content_hash": _hash(content)}
    if fingerprint is not None:
        doc["fingerprint"] = fingerprint
    fd, tmp = tempfile.mkstemp(prefix=".contract.", suffix=".tmp", dir=d)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(doc, fh, indent=1, sort_keys=True)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, d / name)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dfd = os.open(d, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)
    return d / name


def load_contract(state_dir: str | Path, fingerprint: str | None = None,
                  name: str = CONTRACT_FILE) -> tuple[str, dict] | None:
    """(contract_id, content) from ``state_dir``, None if there is none; ConfigError if damaged,
    :class:`ContractMismatch` if ``fingerprint`` is given and the file's differs (or is missing)."""
    p = Path(state_dir) / name
    if not p.exists():
        return None
    try:
        doc = json.loads(p.read_text())
        cid, content, h = doc["contract_id"], doc["content"], doc["content_hash"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"{p}: damaged contract file ({type(exc).__name__}); remove it to renegotiate") from None
    if not isinstance(content, dict) or not isinstance(cid, str) or _hash(content) != h:
        raise ConfigError(f"{p}: contract file fails its hash check; remove it to renegotiate")
    if fingerprint is not None and doc.get("fingerprint") != fingerprint:
        why = ("has no fingerprint of the model it was computed from (written by an older version)"
               if doc.get("fingerprint") is None else "was computed from another model or other settings")
        raise ContractMismatch(f"{p}: the stored contract {cid[:12]} {why}; it is not used")
    return cid, content
