"""The displacement model's trainer commands through their entry point (``quadnet.trainer.cli.main``), tiny
configs on a few real flights: `train HV displacement`, `export` of its run (+ int8) into a manifest the
runtime runs, `crossval --model displacement` (one fold, both paths and the GNSS protocols through the
runtime), `reproduce --only displacement` (its section put into an existing report, the rest kept) and
`reproduce --only protocols` (the shipped models' test flights through the protocols, no training)."""

from __future__ import annotations

import contextlib
import io
import json
import re
import shutil
from pathlib import Path

import pytest

from quadnet.runtime.core.labels import DISPLACEMENT_FRAME
from quadnet.runtime.core.manifest import DISPLACEMENT_COLUMNS, read_manifest
from quadnet.runtime.edge.inference import load_models
from quadnet.runtime.edge.runner import run_log_detailed, summarize
from quadnet.trainer.cli import main
from quadnet.trainer.displacement_run import read_displacement_summary

ROOT = Path(__file__).resolve().parents[1]
FLIGHTS = ROOT / "data" / "flights"
# test flights H4 and V9 (held out), the others train (tiny: the first three of each folder)
FEW = {"horizontal": (1, 2, 3, 4, 5), "vertical": (9, 10, 11, 13, 14)}


def run_main(args: list[str]) -> str:
    with contextlib.redirect_stdout(io.StringIO()) as out:
        assert main(args) == 0
    return out.getvalue()


@pytest.fixture(scope="module")
def few_flights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("flights")
    for folder, paths in FEW.items():
        (root / folder).mkdir()
        for p in paths:
            src = FLIGHTS / folder / f"path_{p:02d}.mcap"
            if not src.is_file():
                pytest.skip(f"{src} is missing: run `trainer import-dataset` first")
            (root / folder / src.name).symlink_to(src)
    return root


@pytest.fixture(scope="module")
def trained(few_flights: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    runs = tmp_path_factory.mktemp("runs")
    args = ["train", "HV", "displacement", "--config", "tiny", "--epochs", "2", "--members", "2"]
    out = run_main([*args, "--flights", str(few_flights), "--runs", str(runs)])
    return runs / "HV-displacement", out


def test_train_hv_displacement_writes_a_run_scored_on_both_test_flights(trained) -> None:
    run_dir, out = trained
    s = read_displacement_summary(run_dir)
    assert s.members == 2 and s.settings.task == "displacement" and len(s.history) == 2
    assert [h["loss"] for h in s.history[0]] == ["mse", "nll"]  # tiny: one warm-up epoch
    assert set(s.split.test) == {"horizontal", "vertical"} and 4 not in s.split.train["horizontal"]
    metrics = s.manifest_metrics()
    assert set(metrics) == {"horizontal/path_04", "vertical/path_09"}
    for m in metrics.values():
        assert len(m["rmse_forward_left_up_m"]) == 3 and all(0 <= w <= 1 for w in m["within_1sigma"])
    assert "within 1 sigma" in out and str(run_dir) in out


def test_train_refuses_displacement_on_a_paper_split(few_flights: Path, capsys) -> None:
    assert main(["train", "D3", "displacement", "--config", "tiny", "--flights", str(few_flights)]) == 2
    assert "trainer train HV displacement" in capsys.readouterr().err


def test_export_writes_the_displacement_entry_the_runtime_runs(trained, few_flights: Path, tmp_path) -> None:
    run_dir, _ = trained
    models = tmp_path / "models"
    args = ["export", "--runs", str(run_dir.parent), "--names", run_dir.name, "--models", str(models)]
    out = run_main([*args, "--flights", str(few_flights), "--int8"])
    assert "any-displacement" in out
    entries = {e.name: e for e in read_manifest(models)}
    assert set(entries) == {"any-displacement", "any-displacement-int8"}
    blob = json.loads((models / "manifest.json").read_text())["models"]
    float_entry = next(e for e in blob if e["name"] == "any-displacement")
    assert float_entry["frame"] == DISPLACEMENT_FRAME
    assert float_entry["output"]["columns"] == list(DISPLACEMENT_COLUMNS)
    assert float_entry["streaming"] and float_entry["metrics"]["onnx_vs_torch_max_rel"] < 1e-3
    for precision in ("float32", "int8"):
        ms = load_models(models, None, precision)
        assert ms.vector and ms.trajectory == "any"
    log = few_flights / "horizontal" / "path_04.mcap"
    s = summarize(log, run_log_detailed(log, models, "rda"))
    assert s.within_1sigma is not None and s.final_error_pct is not None


def test_crossval_displacement_one_fold_runs_both_paths(few_flights: Path, tmp_path: Path) -> None:
    reports = tmp_path / "reports"
    reports.mkdir()
    (reports / "crossval.md").write_text("# Cross-validation\n\nthe scalar tables\n")
    args = ["crossval", "--model", "displacement", "--config", "tiny", "--members", "1", "--max-folds", "1"]
    args += ["--flights", str(few_flights), "--runs", str(tmp_path / "runs"), "--reports", str(reports)]
    run_main([*args, "--quiet"])
    md = (reports / "crossval.md").read_text()
    assert md.startswith("# Cross-validation\n\nthe scalar tables\n")
    assert "Displacement path vs scalar path" in md and "| horizontal/path_01 |" in md
    blob = json.loads((reports / "crossval_displacement.json").read_text())
    rows = blob["folds"][0]["flights"]
    assert {r["flight"] for r in rows} == {"horizontal/path_01", "vertical/path_09"}
    scalar = {
        "horizontal/path_01": "horizontal-distance",
        "vertical/path_09": "vertical-distance,vertical-height",
    }
    for r in rows:
        assert r["models"].startswith("any-displacement") and r["scalar_models"] == scalar[r["flight"]]
        assert r["final_pct"] > 0 and r["scalar_final_pct"] > 0 and r["within_1sigma"] is not None
        for path in ("displacement", "distance"):  # the GNSS protocols, both paths
            p = r["protocols"][path]
            assert set(p) >= {"A", "B", "C", "D"} and p["A"]["final_pct"] > 0 and p["D"]["jumps"] > 0
            assert p["D"]["jumps_rejected"] <= p["D"]["jumps"] and p["B"]["fused"] > p["A"]["fused"]
    protocols = (reports / "protocols.md").read_text()
    assert "## Cross-validation: 2 held-out flights" in protocols and "| vertical/path_09 |" in protocols
    assert "Targets (issue 18" in protocols and "### Scalar path" in protocols
    # Run again: the fold's models are reused, not trained again; the same tables (its timing aside), and
    # the scalar crossval's rewrite keeps the section.
    manifest = next((tmp_path / "runs").rglob("manifest.json"))
    trained_at = manifest.stat().st_mtime_ns
    run_main([*args, "--quiet"])
    untimed = lambda text: re.sub(r"\(\d+ s\)", "", text)  # noqa: E731
    assert untimed((reports / "crossval.md").read_text()) == untimed(md)
    assert manifest.stat().st_mtime_ns == trained_at and (reports / "protocols.md").read_text() == protocols


def test_reproduce_only_displacement_puts_its_section_into_the_report(few_flights: Path, tmp_path) -> None:
    models, reports = tmp_path / "models", tmp_path / "reports"
    shutil.copytree(ROOT / "models", models)
    for name in ("any_displacement", "any_displacement_int8"):  # the shipped one is replaced
        for f in models.glob(f"{name}*.onnx"):
            f.unlink()
    reports.mkdir()
    (reports / "paper_tables.md").write_text("# tables\n\nthe paper's\n\n## Figures\n\n![a](a.png)\n")
    args = ["reproduce", "--only", "displacement", "--tiny", "--no-int8", "--quiet"]
    args += ["--flights", str(few_flights), "--runs", str(tmp_path / "runs"), "--models", str(models)]
    run_main([*args, "--reports", str(reports)])
    md = (reports / "paper_tables.md").read_text()
    assert md.startswith("# tables\n\nthe paper's\n") and md.rstrip().endswith("![a](a.png)")
    assert md.index("Displacement path (the runtime's default)") < md.index("## Figures")
    for key in ("horizontal_04", "vertical_09"):
        assert (reports / f"trajectory_displacement_{key}.png").stat().st_size > 10_000
    blob = json.loads((reports / "paper_tables.json").read_text())["displacement"]
    assert set(blob["test_flights"]) == {"horizontal_04", "vertical_09"} and blob["tiny"] is True
    names = {e.name for e in read_manifest(models)}
    assert {"any-displacement", "horizontal-distance", "vertical-height"} <= names


def test_reproduce_only_protocols_runs_the_shipped_models_through_them(tmp_path: Path) -> None:
    """No training: the test flights through the runtime on both paths (paper_tables.md's displacement
    section) and through protocols A-D (protocols.md, a plot per test flight)."""
    reports = tmp_path / "reports"
    reports.mkdir()
    (reports / "paper_tables.md").write_text("# tables\n\nthe paper's\n\n## Figures\n\n![a](a.png)\n")
    args = ["reproduce", "--only", "protocols", "--quiet", "--models", str(ROOT / "models")]
    run_main([*args, "--flights", str(FLIGHTS), "--reports", str(reports)])
    text = (reports / "protocols.md").read_text()
    assert text.startswith("# Navigating with GNSS while it lasts") and "## The paper's test flights" in text
    for key in ("horizontal_04", "vertical_09"):
        assert (reports / f"protocols_{key}.png").stat().st_size > 10_000
    assert "| horizontal/path_04 | 4 | 40 |" in text and "B on test flight vertical_09" in text
    blob = json.loads((reports / "paper_tables.json").read_text())["displacement"]
    assert set(blob["protocols"]) == {"horizontal_04", "vertical_09"}
    assert (
        blob["protocols"]["horizontal_04"]["D"]["jumps_rejected"]
        == blob["protocols"]["horizontal_04"]["D"]["jumps"]
    )
    assert "Displacement path (the runtime's default)" in (reports / "paper_tables.md").read_text()
