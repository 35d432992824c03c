"""`trainer reproduce --tiny`: the whole pipeline (train, export, baselines, runtime trajectories, report)."""

from __future__ import annotations

import json
import re
from pathlib import Path

from quadnet.trainer.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_reproduce_tiny_writes_every_table_the_models_and_the_figures(tmp_path):
    args = ["reproduce", "--tiny", "--quiet", "--flights", str(ROOT / "data" / "flights")]
    args += ["--runs", str(tmp_path / "runs"), "--models", str(tmp_path / "models")]
    args += ["--reports", str(tmp_path / "reports")]
    assert main(args) == 0
    md = (tmp_path / "reports" / "paper_tables.md").read_text()
    for table in range(1, 9):
        assert f"Table {table}" in md or (table <= 2 and "Tables 1-2" in md)
    assert "offset correction" in md and "Full trajectories" in md
    manifest = json.loads((tmp_path / "models" / "manifest.json").read_text())
    names = {e["name"] for e in manifest["models"]}
    assert {"horizontal-distance", "vertical-distance", "vertical-height", "any-displacement"} <= names
    assert {e["precision"] for e in manifest["models"]} == {"float32", "int8"}
    assert "Displacement path (the runtime's default)" in md
    # the shipped table lists the displacement model with its vector RMSE on both test flights
    row = r"\| any-displacement \| any_displacement\.onnx \| float32 \| "
    row += r"horizontal/path_04 \d+\.\d{3} \(vector\), vertical/path_09 \d+\.\d{3} \(vector\) \|"
    assert re.search(row, md)
    pngs = ("fig7_D3-distance", "fig7_D4-height", "trajectory_horizontal", "trajectory_vertical")
    for png in (*pngs, "trajectory_displacement_horizontal_04", "trajectory_displacement_vertical_09"):
        assert (tmp_path / "reports" / f"{png}.png").stat().st_size > 10_000
    # The GNSS protocols on the test flights (reports/protocols.md, a plot per flight).
    assert "## The paper's test flights" in (tmp_path / "reports" / "protocols.md").read_text()
    for key in ("horizontal_04", "vertical_09"):
        assert (tmp_path / "reports" / f"protocols_{key}.png").stat().st_size > 10_000
    blob = json.loads((tmp_path / "reports" / "paper_tables.json").read_text())
    assert set(blob["displacement"]["protocols"]) == {"horizontal_04", "vertical_09"}
    assert set(blob["runs"]) == {
        "D1-distance", "D2-distance", "D2-height", "D3-distance", "D4-distance", "D4-height",
        "D3-distance-nooffset",
    }  # fmt: skip
    assert blob["runs"]["D3-distance-nooffset"]["samples"]["correct_offset"] is False
    assert blob["trajectories"]["horizontal-rda-sensor"]["epochs"] == 40
    assert blob["trajectories"]["horizontal-rda-sensor"]["within_1sigma"] is None  # the scalar path
    assert set(blob["displacement"]["test_flights"]) == {"horizontal_04", "vertical_09"}
