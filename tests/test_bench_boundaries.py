"""Where the benchmark stops: the service never imports it, the runtime's own process loads only its
argument registration, no bench module imports torch, and the torch comparison is skipped with a line
where torch is not installed."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

from _runtime_support import ROOT

BENCH = ROOT / "runtime" / "bench"
BENCH_MODULES = sorted(f"quadnet.runtime.bench.{p.stem}" for p in BENCH.glob("*.py") if p.stem != "__init__")
SERVICE_PACKAGES = ("runtime/edge", "runtime/core", "runtime/flightlog")


def run_python(code: str) -> str:
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    return result.stdout.strip()


def imported_names(path: Path) -> set[str]:
    """Every module an ``import`` or ``from ... import`` in the file names, at any depth (lazy ones too)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def test_no_service_module_imports_the_bench() -> None:
    files = [p for package in SERVICE_PACKAGES for p in sorted((ROOT / package).glob("*.py"))]
    assert len(files) > 25
    offenders = {
        str(p.relative_to(ROOT)): sorted(
            n for n in imported_names(p) if n.split(".")[:3] == ["quadnet", "runtime", "bench"]
        )
        for p in files
    }
    assert not {p: n for p, n in offenders.items() if n}
    # the check sees imports at all: the service's modules import one another
    assert "quadnet.runtime.edge.worker" in imported_names(ROOT / "runtime" / "edge" / "service.py")


def test_the_runtime_process_loads_only_the_bench_subcommand_registration() -> None:
    modules = sorted(
        f"runtime.{package.split('/')[1]}.{p.stem}"
        for package in SERVICE_PACKAGES
        for p in (ROOT / package).glob("*.py")
        if p.stem != "__init__"
    )
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}: importlib.import_module(name)\n"
        "from quadnet.runtime.cli import build_parser\n"
        "build_parser()\n"
        "prefixes = ('quadnet.runtime.bench', 'quadnet.trainer', 'torch')\n"
        "print(sorted(m for m in sys.modules if m.startswith(prefixes)))\n"
    )
    assert run_python(code) == str(["quadnet.runtime.bench", "quadnet.runtime.bench.command"])


def test_the_bench_modules_and_the_torch_bench_module_never_import_torch() -> None:
    assert {
        "quadnet.runtime.bench.command",
        "quadnet.runtime.bench.scenario",
        "quadnet.runtime.bench.subscriber",
    } <= set(BENCH_MODULES)
    code = (
        "import importlib, sys\n"
        f"for name in {[*BENCH_MODULES, 'quadnet.trainer.torch_bench']!r}: importlib.import_module(name)\n"
        "assert 'quadnet.trainer.torch_bench' in sys.modules\n"
        "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.'))[:3])\n"
    )
    assert run_python(code) == "[]"


def test_without_torch_the_comparison_is_skipped_with_a_line(tmp_path: Path) -> None:
    code = (
        "import json, sys\n"
        "from pathlib import Path\n"
        "sys.modules['torch'] = None  # as on the edge install: torch cannot be imported\n"
        "from quadnet.runtime.bench.inference_timing import torch_vs_onnxruntime\n"
        "from quadnet.runtime.bench.plan import QUICK\n"
        f"print(json.dumps(torch_vs_onnxruntime([], QUICK, Path({str(tmp_path)!r}))))\n"
    )
    result = json.loads(run_python(code))
    assert list(result) == ["*"]
    assert result["*"]["skipped"].startswith("skipped: torch (or onnx) is not installed here")
    assert not list(tmp_path.iterdir())  # no child started, nothing written
