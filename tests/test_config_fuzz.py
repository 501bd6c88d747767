"""Property-based fuzzing of the configuration files (issue item 3, "Bad input": config files).

Hypothesis mutates ``cases/steering_actuator.toml`` and ``cases/vehicle_steering.toml``: keys and
tables deleted, renamed or added; values replaced by strings, NaN, inf, huge or negative numbers,
booleans, dates, empty or nested lists; matrix entries replaced and rows resized; the text
truncated, lines dropped or repeated, characters replaced; random bytes. Each loader
(``load_actuator``, ``load_bench_case``, ``load_case``, ``load_plant``) either loads the file, and
then every array it returns is finite, or raises ``ConfigError`` whose message is one line and
names the file. Nothing else may escape. A few fuzzed files also go through the command lines
(``actuator-node error-sets``, ``controller-node rci``, ``actuator-node serve``): exit status 0 or
2, and on 2 exactly one line on stderr, never a traceback.

The bugs found here (a huge TOML integer, signal names that are not a list, a file that is not
UTF-8) are fixed; their reproducers stay at the end as regression tests.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from actuator_node.files import load_actuator
from actuator_node.sim.bench import load_bench_case
from controller_node.design.case import load_case, load_plant
from protocol.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
ACT = ROOT / "cases" / "steering_actuator.toml"
CASE = ROOT / "cases" / "vehicle_steering.toml"
ACT_TEXT, CASE_TEXT = ACT.read_text(), CASE.read_text()
ACT_DOC, CASE_DOC = tomllib.loads(ACT_TEXT), tomllib.loads(CASE_TEXT)

FUZZ = settings(derandomize=True, database=None, deadline=None, print_blob=False,
                phases=[Phase.explicit, Phase.generate, Phase.shrink], suppress_health_check=list(HealthCheck))
N_DOC = 350      # structured mutations per file
N_TEXT = 200     # text-level mutations per file
N_CLI = 20       # subprocess runs in all

HUGE_INT = 10**400   # a valid TOML integer that no float can hold (see the regression tests)

# ------------------------------------------------------------------------- writing TOML


def _key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (datetime.date, datetime.datetime, datetime.time)):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(doc: dict) -> str:
    lines = [f"{_key(k)} = {_value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    for name, table in doc.items():
        if isinstance(table, dict):
            lines.append(f"[{_key(name)}]")
            lines += [f"{_key(k)} = {_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- strategies

VALUES = st.one_of(
    st.sampled_from([float("nan"), float("inf"), float("-inf"), 0.0, -0.0, -1.0, 1e308, -1e308, 5e-324, 1e300,
                     0, -1, 1, 2**63 - 1, -2**63, True, False, "", "1.0", "nan", "A", [], [[]], [[[1.0]]],
                     [[1.0, 2.0], [3.0]], ["a", "b"], [True], {}, {"A": 1.0}, [0.0] * 60,
                     datetime.date(2019, 7, 10), datetime.datetime(2019, 7, 10, 12, 0)]),
    st.floats(), st.integers(-2**63, 2**63 - 1), st.text(max_size=20),
    st.lists(st.floats(), max_size=5), st.lists(st.lists(st.floats(-100, 100), max_size=4), max_size=4),
)
"""Replacement values (integers within 64 bits; larger ones have their own regression tests)."""


def _leaves(value, path=()):
    yield path
    if isinstance(value, list):
        for i, v in enumerate(value):
            yield from _leaves(v, path + (i,))


@st.composite
def mutated_doc(draw, base: dict) -> str:
    d = json.loads(json.dumps(base, default=str))   # deep copy (the case files hold no dates)
    for _ in range(draw(st.integers(1, 3))):
        tables = [k for k, v in d.items() if isinstance(v, dict)]
        op = draw(st.sampled_from(["delete", "delete_table", "replace", "replace", "element", "element",
                                   "tweak", "resize", "add", "rename", "table_to_value"]))
        if not tables:
            op = "add"
        t = draw(st.sampled_from(tables)) if tables else None
        fields = sorted(d[t]) if t else []
        if op == "delete_table":
            del d[t]
        elif op == "table_to_value":
            d[t] = draw(VALUES)
        elif op == "add":
            target = d if t is None or draw(st.booleans()) else d[t]
            target[draw(st.sampled_from(["A", "D", "ts", "horizon", "extra", "secret", "plant"]) | st.text(
                alphabet="abcxyz_", min_size=1, max_size=6))] = draw(VALUES)
        elif not fields:
            del d[t]
        elif op == "delete":
            del d[t][draw(st.sampled_from(fields))]
        elif op == "replace":
            d[t][draw(st.sampled_from(fields))] = draw(VALUES)
        elif op == "rename":
            f = draw(st.sampled_from(fields))
            d[t][f + draw(st.sampled_from(["_", "s", "X"]))] = d[t].pop(f)
        else:
            f = draw(st.sampled_from(fields))
            path = draw(st.sampled_from(list(_leaves(d[t][f]))))
            parent, last = (d[t], f) if not path else (_get(d[t][f], path[:-1]), path[-1])
            old = parent[last]
            if op == "element":
                parent[last] = draw(VALUES)
            elif op == "tweak":   # often still a valid file, with other numbers
                if isinstance(old, bool):
                    parent[last] = not old
                elif isinstance(old, (int, float)):
                    parent[last] = draw(st.sampled_from([-1, 0, 2, 10, 1e6, 1e-9])) * old + draw(
                        st.sampled_from([0.0, 0.0, 1e-3, -1.0]))
                else:
                    parent[last] = draw(VALUES)
            elif isinstance(old, list):
                how = draw(st.sampled_from(["append", "pop", "clear", "wrap", "grow"]))
                if how == "append":
                    old.append(json.loads(json.dumps(old[-1])) if old else 1.0)
                elif how == "pop" and old:
                    old.pop()
                elif how == "clear":
                    old.clear()
                elif how == "wrap":
                    parent[last] = [old]
                else:
                    old.extend([json.loads(json.dumps(old[0])) if old else 1.0] * 40)
    return to_toml(d)


def _get(v, path):
    for p in path:
        v = v[p]
    return v


@st.composite
def mutated_text(draw, text: str) -> bytes:
    op = draw(st.sampled_from(["truncate", "drop_line", "repeat_line", "replace_char", "insert", "random",
                               "swap_lines", "latin1"]))
    data = text
    lines = text.splitlines(keepends=True)
    if op == "truncate":
        data = text[: draw(st.integers(0, len(text)))]
    elif op == "drop_line":
        i = draw(st.integers(0, len(lines) - 1))
        data = "".join(lines[:i] + lines[i + 1:])
    elif op == "repeat_line":
        i = draw(st.integers(0, len(lines) - 1))
        data = "".join(lines[: i + 1] + lines[i:])
    elif op == "swap_lines":
        i, j = draw(st.integers(0, len(lines) - 1)), draw(st.integers(0, len(lines) - 1))
        lines[i], lines[j] = lines[j], lines[i]
        data = "".join(lines)
    elif op == "replace_char":
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(data) - 1))
            data = data[:i] + draw(st.sampled_from(list("[]{}=\"',.0-e#\n ") + ["nan", "inf", "\x00"])) + data[i + 1:]
    elif op == "insert":
        i = draw(st.integers(0, len(data)))
        data = data[:i] + draw(st.text(max_size=10)) + data[i:]
    elif op == "latin1":   # not UTF-8
        return text.encode() + "\n# caf\u00e9\n".encode("latin-1")
    else:
        return draw(st.binary(max_size=400))
    return data.encode("utf-8", "surrogatepass")


# ------------------------------------------------------------------------------- the checks

#: bound vectors of a case, where +-inf is "no bound" (docs/cases.md)
BOUND_FIELDS = {"u_lo", "u_hi", "y_lo", "y_hi", "x_lo", "x_hi"}

LOADERS = {"actuator": [load_actuator], "case": [load_bench_case, load_case, load_plant]}


def check_load(fn, path: Path, stats: dict) -> None:
    try:
        obj = fn(path)
    except ConfigError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg and "\r" not in msg, f"{fn.__name__}: not one line: {msg!r}"
        assert str(path) in msg, f"{fn.__name__}: the message does not name the file: {msg!r}"
        stats["ConfigError"] = stats.get("ConfigError", 0) + 1
        return
    except Exception as exc:  # noqa: BLE001 - this is what the test is about
        pytest.fail(f"{fn.__name__} raised {type(exc).__name__}: {exc}\nfile:\n{path.read_bytes()[:1500]!r}")
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, float):
            assert math.isfinite(v), f"{fn.__name__} loaded a non-finite {f.name}: {v}"
        for arr in ([v] if isinstance(v, np.ndarray) else list(v) if isinstance(v, tuple) and v and
                    isinstance(v[0], np.ndarray) else []):
            if f.name in BOUND_FIELDS:   # +-inf means "no bound on this side"; NaN never loads
                assert not np.any(np.isnan(arr)), f"{fn.__name__} loaded a NaN bound {f.name}: {arr}"
            else:
                assert np.all(np.isfinite(arr)), f"{fn.__name__} loaded a non-finite {f.name}: {arr}"
    for sub in ("plant",):
        inner = getattr(obj, sub, None)
        if dataclasses.is_dataclass(inner):
            for f in dataclasses.fields(inner):
                v = getattr(inner, f.name)
                if isinstance(v, np.ndarray):
                    assert np.all(np.isfinite(v)), f"{fn.__name__} loaded a non-finite plant.{f.name}"
    stats["loaded"] = stats.get("loaded", 0) + 1


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("config-fuzz")


@pytest.mark.parametrize("which", ["actuator", "case"])
def test_fuzzed_config_files_load_or_fail_in_one_line(which, workdir):
    base_doc, base_text = (ACT_DOC, ACT_TEXT) if which == "actuator" else (CASE_DOC, CASE_TEXT)
    path = workdir / f"{which}.toml"
    stats: dict = {}
    with np.errstate(all="ignore"):
        for strategy, n in ((mutated_doc(base_doc).map(str.encode), N_DOC), (mutated_text(base_text), N_TEXT)):
            @settings(FUZZ, max_examples=n)
            @given(strategy)
            def fuzz(data: bytes):
                path.write_bytes(data)
                for fn in LOADERS[which]:
                    check_load(fn, path, stats)
                if which == "case":   # the wrong kind of file: refused in one line
                    check_load(load_actuator, path, stats)

            fuzz()
    print(f"\n{which}: {N_DOC + N_TEXT} fuzzed files, outcomes {stats}")
    assert stats.get("loaded", 0) > 0 and stats.get("ConfigError", 0) > 0


# ---------------------------------------------------------------------------- command lines

def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT) + (os.pathsep + os.environ["PYTHONPATH"]
                                                    if os.environ.get("PYTHONPATH") else ""))


def _outcome(fn, path: Path) -> str:
    """'loads' or 'refused' (ConfigError); any other exception fails the test."""
    try:
        with np.errstate(all="ignore"):
            fn(path)
        return "loads"
    except ConfigError:
        return "refused"


def test_fuzzed_config_files_on_the_command_lines(procs, workdir):
    """N_CLI runs, in parallel: exit 0 with JSON, or exit 2 with one line; a file the loader
    refuses must give 2. ``serve`` only gets files its loader refuses (else it would serve)."""
    pool: dict[str, list[bytes]] = {}
    for which, doc, text in (("actuator", ACT_DOC, ACT_TEXT), ("case", CASE_DOC, CASE_TEXT)):
        pool[which] = []

        @settings(FUZZ, max_examples=40)
        @given(st.one_of(mutated_doc(doc).map(str.encode), mutated_text(text)))
        def collect(data):
            pool[which].append(data)

        collect()
    # (command, file kind, loader it uses, how many loading files, how many refused files)
    plan = [("error-sets", "actuator", load_actuator, 3, 6), ("rci", "case", load_case, 3, 5),
            ("serve", "case", load_bench_case, 0, 3)]
    runs = []
    for command, which, loader, n_ok, n_bad in plan:
        ok = bad = 0
        for j, data in enumerate(pool[which]):
            p = workdir / f"cli-{command}-{j}.toml"
            p.write_bytes(data)
            loads = _outcome(loader, p) == "loads"
            if loads and ok < n_ok:
                ok += 1
            elif not loads and bad < n_bad:
                bad += 1
            else:
                continue
            args = {"error-sets": ["actuator_node", "error-sets", "--actuator", p, "--plant", CASE,
                                   "--ts", "0.3", "--du-max", "0.005"],
                    "rci": ["controller_node", "rci", "--case", p, "--du-max-deg", "0.3",
                            "--wx", "0.0178", "0.0240", "--wu", "0.0041"],
                    "serve": ["actuator_node", "serve", "--actuator", ACT, "--bench-case", p,
                              "--listen", "tcp/127.0.0.1:0"]}[command]
            runs.append((p, loads, args))
    assert len(runs) == N_CLI, f"only {len(runs)} command-line runs"
    started = [(p, loads, args, procs.popen([sys.executable, "-m", *map(str, args)], cwd=ROOT, env=_env(),
                                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
               for p, loads, args in runs]
    for p, loads, args, proc in started:
        try:
            out, err = proc.communicate(timeout=90)
        except subprocess.TimeoutExpired:
            procs.kill(proc)
            pytest.fail(f"{args[:2]} did not finish on {p.read_bytes()[:500]!r}")
        where = f"{' '.join(map(str, args[:2]))} on {p.name}: exit {proc.returncode}\nstderr: {err[-1500:]}\n" \
                f"file: {p.read_bytes()[:600]!r}"
        assert "Traceback" not in err, where
        assert proc.returncode in (0, 2), where
        if proc.returncode == 2:
            lines = err.splitlines()
            assert len(lines) == 1 and ": error: " in lines[0], where
        else:
            assert loads, f"a file the loader refuses was accepted: {where}"
            json.loads(out)
    print(f"\ncommand lines: {len(started)} runs, exit codes {sorted(proc.returncode for *_, proc in started)}")


# ------------------------------------------- regressions: bugs this file found (fixed)

def _write(tmp_path: Path, text: str, name: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("loader, src, pattern", [
    (load_actuator, ACT, r"^u_max = \[0\.5\]"),
    (load_bench_case, CASE, r"^ts = 0\.3"),
    (load_case, CASE, r"^t_end = 10\.0"),
], ids=["load_actuator u_max", "load_bench_case ts", "load_case t_end"])
def test_regression_huge_integer_in_config(tmp_path, loader, src, pattern):
    key = pattern.split()[0].lstrip("^")
    text, n = re.subn(pattern, f"{key} = {HUGE_INT}" if key != "u_max" else f"u_max = [{HUGE_INT}]",
                      src.read_text(), count=1, flags=re.M)
    assert n == 1
    with pytest.raises(ConfigError):
        loader(_write(tmp_path, text, "huge.toml"))


def test_regression_huge_integer_on_the_command_line(procs, tmp_path):
    p = _write(tmp_path, re.sub(r"^u_max = \[0\.5\]", f"u_max = [{HUGE_INT}]", ACT_TEXT, flags=re.M), "huge.toml")
    r = procs.run([sys.executable, "-m", "actuator_node", "error-sets", "--actuator", str(p), "--plant",
                   str(CASE), "--ts", "0.3", "--du-max", "0.005"], cwd=ROOT, env=_env(),
                  capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.splitlines()) == 1, r.stderr[-500:]


def test_regression_bench_case_signal_names_not_a_list(tmp_path):
    text, n = re.subn(r"^output_names = .*$", "output_names = 5", CASE_TEXT, count=1, flags=re.M)
    assert n == 1
    p = _write(tmp_path, text, "names.toml")
    with pytest.raises(ConfigError):
        load_case(p)   # the controller's loader: fine
    with pytest.raises(ConfigError):
        load_bench_case(p)


def test_regression_config_file_not_utf8(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes(ACT_TEXT.encode() + "# caf\u00e9\n".encode("latin-1"))
    with pytest.raises(ConfigError):
        load_actuator(p)
