"""Helpers of tests/test_security.py: test certificates, the TLS compose file, attacker sessions.

Imported explicitly (``import tls_helpers``), like ``helpers``; it has no tests of its own.

- :func:`make_certs` runs ``deploy/tls/make-certs.sh`` (the script docs/security.md tells
  people to use) with the ``openssl`` CLI into a temporary folder. No key is ever committed.
- :func:`load_yaml_subset` reads the plain block YAML that ``docker-compose.tls.yml`` is kept in
  (the project does not depend on PyYAML).
- :func:`rehearse` turns a compose service into a command line and a Zenoh config for this
  host: every container path is replaced by the source the compose file mounts there.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MAKE_CERTS = ROOT / "deploy" / "tls" / "make-certs.sh"
COMPOSE_TLS = ROOT / "docker-compose.tls.yml"

#: Why the TLS tests cannot run, or None.
OPENSSL_MISSING = None if shutil.which("openssl") else (
    "the openssl CLI is not installed (Debian/Ubuntu: apt-get install openssl); "
    "it generates the test certificates")

#: The console scripts of pyproject.toml, run from this checkout.
CONSOLE_SCRIPTS = {"actuator-node": "actuator_node", "controller-node": "controller_node"}


def make_certs(procs, folder: Path, *names: str, san: str = "") -> Path:
    """A CA in ``folder`` (made once) and, for each name, ``name.key`` + ``name.pem`` (CN=name);
    ``procs`` (tests/processes.py) owns the processes."""
    env = dict(os.environ, CERT_DAYS="2")
    if san:
        env["CERT_SAN"] = san
    done = procs.run(["sh", str(MAKE_CERTS), str(folder), *names], env=env, capture_output=True,
                     text=True, timeout=60)
    if done.returncode != 0:
        raise RuntimeError(f"make-certs.sh failed ({done.returncode}): {done.stderr.strip()[-500:]}")
    return folder


def cert_subject_and_san(procs, pem: Path) -> tuple[str, str]:
    out = procs.run(["openssl", "x509", "-in", str(pem), "-noout", "-subject", "-ext", "subjectAltName"],
                    capture_output=True, text=True, check=True, timeout=60).stdout
    subject = re.search(r"subject=\s*(.*)", out).group(1).strip()
    san = out.split("Subject Alternative Name:", 1)[1].strip() if "Subject Alternative Name:" in out else ""
    return subject, san


from yaml_subset import load_yaml_subset  # noqa: E402  (the loader test_deploy.py uses)


def load_compose_tls() -> dict:
    return load_yaml_subset(COMPOSE_TLS.read_text())


_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?[-?][^}]*)?\}")


def mounts(service: dict, env: dict | None = None) -> dict[str, tuple[str, str]]:
    """``{container path: (source with ${VAR} expanded from env, mode)}`` of a service's volumes."""
    out = {}
    for v in service.get("volumes") or []:
        src = _VAR.sub(lambda m: (env or {}).get(m.group(1), m.group(0)), v)
        parts = src.rsplit(":", 2) if src.endswith((":ro", ":rw")) else src.rsplit(":", 1) + [""]
        source, target, mode = parts
        out[target] = (source, mode)
    return out


def rehearse(name: str, service: dict, tls_dir: Path, work: Path) -> list[str]:
    """The service's command as a process on this host, with every container path replaced.

    The Zenoh config that the command names is copied to ``work`` with its certificate paths
    replaced by the files the compose file mounts there (from ``$CASCADE_TLS_DIR`` = ``tls_dir``);
    repository paths are relative to the image's WORKDIR /app, i.e. to ROOT here; a named volume
    (``/results``) becomes a folder in ``work``.
    """
    table = mounts(service, {"CASCADE_TLS_DIR": str(tls_dir)})
    host = {}
    for target, (source, _mode) in table.items():
        if source.startswith(("./", "../", "/")):
            host[target] = str((ROOT / source).resolve()) if not source.startswith("/") else source
        else:   # a named volume
            host[target] = str(work / f"{name}-{source}")
            Path(host[target]).mkdir(parents=True, exist_ok=True)
    argv = list(service["command"])
    config_at = argv.index("--zenoh-config") + 1
    text = Path(host[argv[config_at]]).read_text()
    for target, path in host.items():
        if target != argv[config_at]:
            text = text.replace(f'"{target}"', json.dumps(path))
    rendered = work / f"{name}.json5"
    rendered.write_text(text)
    argv[config_at] = str(rendered)
    argv = [host.get(a, a) for a in argv]
    return [sys.executable, "-m", CONSOLE_SCRIPTS[argv[0]], *argv[1:]]


# ------------------------------------------------------------------ sessions of the tests


def tls_config(config_file: Path, connect: str, **tls_overrides):
    """The project's config for ``config_file`` (``protocol.session.make_config``), connecting to
    ``connect``; ``tls_overrides`` replace ``transport/link/tls/<key>``. The connection is tried once
    and a failure leaves an open session without peers (no retrying, no exit), so that a test can
    ask it for the actuator's keys either way."""
    from protocol.session import make_config

    cfg = make_config(str(config_file), None, [connect])
    cfg.insert_json5("connect/timeout_ms", "0")
    cfg.insert_json5("connect/exit_on_failure", "false")
    for key, value in tls_overrides.items():
        cfg.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    return cfg


def get_all(session, requests: dict[str, bytes | None], timeout: float) -> dict[str, list]:
    """Send every query at once, then collect: ``{key: [reply, ...]}`` (ok and error replies)."""
    pending = {key: session.get(key, payload=payload, timeout=timeout) for key, payload in requests.items()}
    return {key: list(handler) for key, handler in pending.items()}
