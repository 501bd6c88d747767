"""docs/api.md's worked example runs as written, and the packages export what they list."""

from __future__ import annotations

import re

import pytest
from helpers import ROOT

import actuator_node
import controller_node


def test_worked_example_runs(monkeypatch, capsys):
    text = (ROOT / "docs" / "api.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "no python block in docs/api.md"
    monkeypatch.chdir(ROOT)
    exec(compile("\n".join(blocks), "docs/api.md", "exec"), {"__name__": "api_doc"})
    out = capsys.readouterr().out
    assert "certified: True" in out and "reachable: False" in out and "solved: True" in out
    # the dozen lines: the robust design of Algorithm 1 violates nothing of the true cascade
    assert "violations: 0 " in out


@pytest.mark.parametrize("pkg", [controller_node, actuator_node])
def test_all_is_complete(pkg):
    for name in pkg.__all__:
        assert getattr(pkg, name) is not None


@pytest.mark.parametrize("pkg", [controller_node, actuator_node])
def test_no_export_hides_a_submodule(pkg):
    """``import actuator_node.core.error_sets as es`` must give the module, not an exported function."""
    from pathlib import Path

    here = Path(pkg.__file__).parent
    modules = {p.stem for p in here.glob("*.py")} | {p.name for p in here.iterdir() if (p / "__init__.py").exists()}
    assert not (set(pkg.__all__) & modules)
