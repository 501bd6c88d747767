"""The Docker deployment, checked without a Docker engine.

docker-compose.yml, the Dockerfile, .dockerignore and the Zenoh configs under deploy/ are read
and checked against the code: the three services exist, the router image is pinned, every
command is a real invocation of the package's command lines (``--help`` works, argparse takes the
exact argument list), the files the commands name exist in the repository and get into the
image, the configs are valid Zenoh configs, the clients connect to the router's service name and
port, and the mounts put the configs where the commands look for them.

The last test rehearses the compose run on this host: a Zenoh router opened from
deploy/router.json5 (in this process: there is no zenohd here), the two nodes as processes with
the compose commands, container paths mapped to their sources and only the router's address
replaced. What it cannot show: that the images build, and that the name ``router`` resolves on
the compose network.

The compose file is read by :func:`yaml_subset.load_yaml_subset`, a small parser for the plain block YAML the
file is kept in (the project does not depend on PyYAML).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from fnmatch import fnmatch
from pathlib import Path, PurePosixPath

import pytest
import zenoh

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
DOCKERIGNORE = ROOT / ".dockerignore"
DEPLOY = ROOT / "deploy"

APP_SERVICES = ("actuator", "controller")
ROUTER = "router"


from yaml_subset import YamlSubsetError, load_yaml_subset  # noqa: E402


def test_yaml_subset_loader():
    sample = """
# comment
a:
  b: 1
  c: "x # not a comment"   # a comment
  d:
    - plain
    - "quoted: yes"
    - 'it''s'
    - ./x.json5:/etc/x.json5:ro
  e:
  f: true
list_at_key_indent:
- 1
- "2"
"""
    assert load_yaml_subset(sample) == {
        "a": {"b": 1, "c": "x # not a comment", "d": ["plain", "quoted: yes", "it's", "./x.json5:/etc/x.json5:ro"],
              "e": None, "f": True},
        "list_at_key_indent": [1, "2"],
    }
    for bad in ("a: [1, 2]\n", "a: &x 1\n", "a:\n  - b: 1\n", "a: 1\na: 2\n", "a:\n  b: 1\n c: 2\n", "a: |\n  x\n"):
        with pytest.raises(YamlSubsetError):
            load_yaml_subset(bad)


# ---------------------------------------------------------------- the files, parsed once


@pytest.fixture(scope="module")
def compose() -> dict:
    doc = load_yaml_subset(COMPOSE.read_text())
    try:  # not a dependency; when it is there, the subset parser must agree with it
        import yaml
    except ImportError:
        pass
    else:
        assert yaml.safe_load(COMPOSE.read_text()) == doc
    return doc


@pytest.fixture(scope="module")
def services(compose) -> dict:
    return compose["services"]


def scripts() -> dict[str, str]:
    """Console scripts of the package: name -> module (``actuator-node`` -> ``actuator_node.cli``)."""
    table = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    return {name: target.split(":")[0] for name, target in table.items()}


def parser_for(executable: str):
    return importlib.import_module(scripts()[executable]).build_parser()


def mounts(service: dict) -> dict[str, str]:
    """Volume target in the container -> source (a ./path on the host or a named volume)."""
    out = {}
    for v in service.get("volumes") or []:
        parts = v.split(":")
        assert len(parts) in (2, 3), f"volume {v!r}: expected SOURCE:TARGET[:MODE]"
        out[parts[1]] = parts[0]
    return out


def env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + (os.pathsep + e["PYTHONPATH"] if e.get("PYTHONPATH") else "")
    e["MPLBACKEND"] = "Agg"
    return e


def option(args: list[str], flag: str) -> str:
    assert args.count(flag) == 1, f"expected {flag} once in {args}"
    return args[args.index(flag) + 1]


def router_listen_port() -> int:
    eps = json.loads(zenoh.Config.from_file(str(DEPLOY / "router.json5")).get_json("listen/endpoints"))
    assert isinstance(eps, list) and len(eps) == 1, f"router.json5: expected one listen endpoint, got {eps}"
    m = re.fullmatch(r"tcp/0\.0\.0\.0:(\d+)", eps[0])
    assert m, f"router.json5: expected tcp/0.0.0.0:PORT (all interfaces of the container), got {eps[0]!r}"
    return int(m.group(1))


# ---------------------------------------------------------------- compose: services and the router


def test_compose_has_the_three_services(compose, services):
    assert set(services) == {ROUTER, *APP_SERVICES}
    # the parse is right: known values, with their types
    assert services[ROUTER]["init"] is True
    assert services["controller"]["command"][-2:] == ["--wait", "60"]
    assert services["actuator"]["depends_on"] == {ROUTER: {"condition": "service_started"}}
    assert compose["volumes"] == {"results": None}


def test_router_image_is_pinned(services):
    image = services[ROUTER]["image"]
    repo, _, tag = image.partition(":")
    assert repo == "eclipse/zenoh", image
    assert tag and tag != "latest" and re.fullmatch(r"\d+\.\d+\.\d+", tag), f"pin an exact release, got {image!r}"
    tested = importlib.metadata.version("eclipse-zenoh")  # the binding these tests ran with
    dockerfile_pin = re.search(r"ARG ZENOH_VERSION=(\S+)", DOCKERFILE.read_text())
    assert dockerfile_pin, "the Dockerfile pins eclipse-zenoh with ARG ZENOH_VERSION"
    assert dockerfile_pin.group(1).split(".")[:2] == tag.split(".")[:2], \
        "router image and eclipse-zenoh in the image should be the same minor series"
    assert tested.split(".")[0] == tag.split(".")[0], f"router {tag} and the tested eclipse-zenoh {tested}: same major"


def test_router_command_reads_the_mounted_config(services):
    router = services[ROUTER]
    cmd = router["command"]
    assert all(isinstance(a, str) for a in cmd)
    cfg = option(cmd, "-c")
    source = mounts(router).get(cfg)
    assert source == "./deploy/router.json5", f"{cfg} must be mounted from ./deploy/router.json5"
    assert (ROOT / source).is_file()
    assert any(v.endswith(":ro") for v in router["volumes"])
    port = router_listen_port()
    assert any(str(p).endswith(f":{port}:{port}") or str(p) == f"{port}:{port}" for p in router.get("ports", [])), \
        "the router's listen port is published for nodes on the host"


def test_depends_on_orders_the_start(services):
    assert set(services["actuator"]["depends_on"]) == {ROUTER}
    assert set(services["controller"]["depends_on"]) == {ROUTER, "actuator"}


# ---------------------------------------------------------------- compose: the two nodes


@pytest.mark.parametrize("name", APP_SERVICES)
def test_app_service_builds_the_image(services, name):
    svc = services[name]
    assert svc["build"] == {"context": ".", "dockerfile": "Dockerfile"}
    assert svc["image"] == services[APP_SERVICES[0]]["image"], "both nodes run the same image"


@pytest.mark.parametrize("name, executable, subcommand",
                         [("actuator", "actuator-node", "serve"), ("controller", "controller-node", "run")])
def test_command_is_a_real_cli_invocation(procs, services, name, executable, subcommand):
    cmd = services[name]["command"]
    assert isinstance(cmd, list) and all(isinstance(a, str) for a in cmd), "exec form: a list of strings"
    assert cmd[0] == executable and cmd[1] == subcommand
    assert executable in scripts(), f"{executable} is not a console script in pyproject.toml"
    # argparse takes the exact argument list (container paths are only strings to it)
    args = parser_for(executable).parse_args(cmd[1:])
    assert args.command == subcommand
    # and the command line's --help for that subcommand works
    module = scripts()[executable].removesuffix(".__main__")
    r = procs.run([sys.executable, "-m", module, subcommand, "--help"], cwd=ROOT, env=env(),
                  capture_output=True, text=True, timeout=60, fresh=True)        # a fresh interpreter
    assert r.returncode == 0, r.stderr
    assert f"usage: {executable} {subcommand}" in r.stdout
    # each flag spelled out in full (argparse would also take an abbreviation)
    for flag in (a for a in cmd[2:] if a.startswith("--")):
        assert re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", r.stdout), \
            f"{flag} is not an option of '{executable} {subcommand}' (see its --help)"


@pytest.mark.parametrize("name", APP_SERVICES)
def test_files_the_command_names_exist_and_get_into_the_image(services, name):
    cmd = services[name]["command"]
    targets = mounts(services[name])
    ignore = [p.strip() for p in DOCKERIGNORE.read_text().splitlines() if p.strip() and not p.startswith("#")]
    named = 0
    for arg in cmd[2:]:
        if arg.startswith("-") or "/" not in arg and "." not in arg:
            continue
        if arg.startswith("/"):  # a container path: must come from a mount
            assert arg in targets, f"{arg} is neither in the image nor mounted"
            continue
        named += 1
        assert (ROOT / arg).is_file(), f"{name}: {arg} does not exist in the repository"
        for pat in ignore:
            parts = PurePosixPath(arg).parts
            prefixes = ["/".join(parts[: k + 1]) for k in range(len(parts))]
            assert not any(fnmatch(p, pat.lstrip("/").removeprefix("**/")) for p in prefixes), \
                f".dockerignore pattern {pat!r} leaves {arg} out of the image"
    assert named >= 1


@pytest.mark.parametrize("name", APP_SERVICES)
def test_zenoh_config_is_mounted_from_deploy(services, name):
    svc = services[name]
    args = parser_for(svc["command"][0]).parse_args(svc["command"][1:])
    source = mounts(svc).get(args.zenoh_config)
    assert source == f"./deploy/{name}.json5", f"{args.zenoh_config} must be mounted from ./deploy/{name}.json5"
    assert (ROOT / source).is_file()
    assert f"{source}:{args.zenoh_config}:ro" in svc["volumes"], "configs are mounted read-only"
    assert args.listen is None and args.connect is None, "the endpoints come from the config file"


def test_results_go_to_a_named_volume(compose, services):
    ctl = services["controller"]
    args = parser_for(ctl["command"][0]).parse_args(ctl["command"][1:])
    source = mounts(ctl).get(args.out)
    assert source is not None, f"--out {args.out} is not a mounted volume: the results would die with the container"
    assert source in (compose.get("volumes") or {}), f"named volume {source!r} is not declared"
    assert args.wait >= 30, "the controller waits for the actuator long enough for a cold start"


# ---------------------------------------------------------------- the Zenoh configs


def deploy_configs() -> list[Path]:
    return sorted(DEPLOY.glob("*.json5"))


def test_deploy_has_the_three_configs():
    assert {p.name for p in deploy_configs()} == {"router.json5", "actuator.json5", "controller.json5"}


@pytest.mark.parametrize("path", deploy_configs(), ids=lambda p: p.name)
def test_config_parses_as_a_zenoh_config(path):
    cfg = zenoh.Config.from_file(str(path))
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False, "explicit endpoints, no multicast"


@pytest.mark.parametrize("name", APP_SERVICES)
def test_client_config_connects_to_the_router_service(name):
    cfg = zenoh.Config.from_file(str(DEPLOY / f"{name}.json5"))
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/endpoints")) == [f"tcp/{ROUTER}:{router_listen_port()}"]
    listen = json.loads(cfg.get_json("listen/endpoints"))
    assert listen in ([], {}) or (isinstance(listen, dict) and "client" not in listen), \
        f"a client listens on nothing, got {listen}"
    # compose starts the router's container, not zenohd: the client keeps trying for a while
    assert json.loads(cfg.get_json("connect/timeout_ms")) >= 10_000


def test_router_config_is_a_router():
    cfg = zenoh.Config.from_file(str(DEPLOY / "router.json5"))
    assert json.loads(cfg.get_json("mode")) == "router"
    router_listen_port()


# ---------------------------------------------------------------- Dockerfile and .dockerignore


def test_dockerfile_installs_the_package_on_python_311_or_later():
    text = DOCKERFILE.read_text()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    froms = [ln for ln in lines if ln.upper().startswith("FROM ")]
    assert len(froms) == 1
    m = re.fullmatch(r"FROM python:3\.(\d+)(?:\.\d+)?-slim\S*", froms[0])
    assert m and int(m.group(1)) >= 11, f"python >= 3.11 (pyproject requires-python), got {froms[0]!r}"
    workdir = [ln.split()[1] for ln in lines if ln.upper().startswith("WORKDIR ")]
    assert workdir, "a WORKDIR: the compose commands use paths relative to it"
    assert any(re.fullmatch(rf"COPY \. ({re.escape(workdir[-1])}|\.)/?", ln) for ln in lines), \
        "the repository (cases/ included) is copied into the WORKDIR"
    run = " ".join(ln for ln in lines if ln.upper().startswith("RUN ") or not ln[:1].isupper())
    assert re.search(r"pip install [^&]*(?<=\s)\.(\s|$)", run), "pip install . (the package and its console scripts)"
    cmd = [ln for ln in lines if ln.startswith("CMD ")]
    assert cmd and json.loads(cmd[-1][4:]) == ["actuator-node", "--help"]
    user = [ln.split()[1] for ln in lines if ln.upper().startswith("USER ")]
    assert user and user[-1] not in ("root", "0")


def test_image_default_command_works(procs):
    r = procs.run([sys.executable, "-m", "actuator_node", "--help"], cwd=ROOT, env=env(),
                  capture_output=True, text=True, timeout=60, fresh=True)          # a fresh interpreter
    assert r.returncode == 0 and "usage: actuator-node" in r.stdout, r.stderr


def test_dockerignore_keeps_what_the_image_needs():
    ignore = [p.strip() for p in DOCKERIGNORE.read_text().splitlines() if p.strip() and not p.startswith("#")]
    assert not any(p.startswith("!") for p in ignore), "keep it to plain exclusions (checked here by fnmatch)"
    found = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    needed = ["pyproject.toml", "cases", *(p for p in found if "." not in p)]   # the top-level packages
    for path in needed:
        assert (ROOT / path).exists()
        for pat in ignore:
            assert not fnmatch(path, pat.removeprefix("**/")), f".dockerignore {pat!r} excludes {path}"
    assert ".git" in ignore and ".venv" in ignore


# ---------------------------------------------------------------- the compose run, rehearsed here


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _host_command(service: dict, out_dir: Path, router_endpoint: str) -> list[str]:
    """The compose command as it would run here: executable -> python -m, mounted paths -> their
    sources, the named volume -> out_dir, and the router's address replaced (nothing else)."""
    cmd = service["command"]
    module = scripts()[cmd[0]].removesuffix(".__main__")
    targets = mounts(service)
    args = []
    for a in cmd[1:]:
        src = targets.get(a)
        if src is None:
            args.append(a)
        elif src.startswith("./"):
            args.append(str(ROOT / src))
        else:
            args.append(str(out_dir))
    return [sys.executable, "-m", module, *args, "--connect", router_endpoint]


def test_compose_run_rehearsed_with_the_deploy_configs(procs, services, tmp_path):
    """Router from deploy/router.json5, the nodes as clients from their configs, the exact
    compose commands. The actuator starts before the router listens (compose gives no readiness
    order), so its config's connect retry is exercised too."""
    port = _free_port()
    endpoint = f"tcp/localhost:{port}"  # a host name, as 'router' is on the compose network
    out = tmp_path / "results"
    act_cmd = _host_command(services["actuator"], out, endpoint)
    ctl_cmd = _host_command(services["controller"], out, endpoint)

    act = procs.popen(act_cmd, cwd=ROOT, env=env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    serving = threading.Event()

    def pump():
        for line in act.stdout:
            lines.append(line)
            if "serving" in line:
                serving.set()

    threading.Thread(target=pump, daemon=True).start()
    router = None
    try:
        time.sleep(0.5)
        assert act.poll() is None, "".join(lines)
        cfg = zenoh.Config.from_file(str(DEPLOY / "router.json5"))
        cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        router = zenoh.open(cfg)
        assert serving.wait(30), "actuator-node did not connect to the router:\n" + "".join(lines)[-2000:]

        r = procs.run(ctl_cmd, cwd=ROOT, env=env(), capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr[-2000:]
        doc = json.loads((out / "summary.json").read_text())
        case = tomllib.loads((ROOT / option(services["controller"]["command"], "--plant")).read_text())
        assert doc["transport"] == "zenoh"
        assert [run["design"] for run in doc["runs"]] == ["robust"] * len(case["negotiation"]["du_max_deg"]) + ["nominal"]
        assert sorted(p.name for p in out.glob("fig*.png")) == \
            ["fig2_states.png", "fig3_steering.png", "fig4_slip.png", "fig5_rai_section.png"]
    finally:
        if act.poll() is None:
            act.send_signal(signal.SIGTERM)
            try:
                act.wait(10)
            except subprocess.TimeoutExpired:
                act.kill()
                act.wait(5)
        if router is not None:
            router.close()
    assert act.returncode == 0, "actuator-node did not stop cleanly on SIGTERM:\n" + "".join(lines)[-2000:]
