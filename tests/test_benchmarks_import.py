"""Every benchmark still imports after a change of the layout (``make bench`` is not part of
``make test``, so a moved module would otherwise only show there). One fresh interpreter imports
them all, so an import-time side effect cannot reach this test process."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_every_benchmark_module_imports():
    mods = sorted(p.stem for p in (ROOT / "benchmarks").glob("*.py") if p.stem != "__init__")
    assert "run" in mods and "bench_mpc" in mods
    code = ";".join(f"import benchmarks.{m}" for m in mods)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
