"""The `trainer` subcommands through their entry point (``quadnet.trainer.cli.main``), on real data, tiny
configs: `import-dataset` (the cut dataset files), `train` and `export --int8` (a few real flights),
`crossval` (one fold), and `trainer --help` (light: no torch). `import-xsens` and `reproduce --tiny` have
theirs in test_import_xsens.py and test_reproduce.py."""

from __future__ import annotations

import contextlib
import io
import json
import re
import shlex
from collections import Counter
from pathlib import Path

import pytest
from _torch_free import run_without_torch

from quadnet.runtime.core.manifest import read_manifest
from quadnet.runtime.flightlog import read_flight, read_flight_meta
from quadnet.trainer.cli import build_parser, main
from quadnet.trainer.runs import load_run, read_summary

ROOT = Path(__file__).resolve().parents[1]
FLIGHTS = ROOT / "data" / "flights"
FEW = (1, 2, 3, 4, 5)  # horizontal flights: test flight 4, validation 3 (the split rule), training 1, 2, 5


@pytest.fixture(scope="module")
def few_flights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A flights folder holding five real horizontal flights (links to the committed logs)."""
    root = tmp_path_factory.mktemp("flights")
    (root / "horizontal").mkdir()
    for p in FEW:
        src = FLIGHTS / "horizontal" / f"path_{p:02d}.mcap"
        if not src.is_file():
            pytest.skip(f"{src} is missing: run `trainer import-dataset` first")
        (root / "horizontal" / src.name).symlink_to(src)
    return root


@pytest.fixture(scope="module")
def trained(few_flights: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """`trainer train D1 distance` (tiny, one epoch): its run folder and what it printed."""
    runs = tmp_path_factory.mktemp("runs")
    args = ["train", "D1", "distance", "--config", "tiny", "--epochs", "1", "--flights", str(few_flights)]
    args += ["--runs", str(runs), "--tag", "cli"]
    with contextlib.redirect_stdout(io.StringIO()) as out:
        assert main(args) == 0
    return runs / "D1-distance-cli", out.getvalue()


def test_import_dataset_writes_the_logs_and_counts_the_drops(
    fixture_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "flights"
    assert main(["import-dataset", str(fixture_dataset), "--out", str(out)]) == 0
    logs = sorted(out.glob("*/*.mcap"))
    assert [p.relative_to(out).as_posix() for p in logs] == [
        "horizontal/path_04.mcap", "straight/path_01.mcap", "vertical/path_21.mcap",
    ]  # fmt: skip
    dropped: Counter[str] = Counter()
    for path in logs:
        meta = read_flight_meta(path)
        dropped.update(meta["dropped"])
        assert read_flight(path).imus
    printed = capsys.readouterr().out
    assert f"imported 3 flights (1 horizontal, 1 vertical, 1 straight) into {out}" in printed
    assert f"rows dropped: {dict(sorted(dropped.items()))}" in printed and dropped["patched_duplicate"] == 2


def test_train_d1_distance_writes_a_run_that_loads(trained: tuple[Path, str]) -> None:
    """The command of the bug report (`trainer train D1 distance` crashed in settings_from_args)."""
    run_dir, printed = trained
    summary = read_summary(run_dir)
    assert summary.experiment.name == "D1" and summary.experiment.imu_ids == (1,)
    assert summary.task == "distance" and summary.settings.config == "tiny" and summary.members == 1
    assert summary.split.test == 4 and summary.split.validation == (3,) and summary.split.train == (1, 2, 5)
    assert summary.settings.max_epochs == 1 and len(summary.history[0]) == 1
    assert summary.command.startswith("trainer train D1 distance --config tiny --epochs 1 --flights ")
    # The summary round-trips through its one type byte for byte, and the printed figures are the summary's.
    assert json.dumps(summary.to_json(), indent=1) == (run_dir / "summary.json").read_text()
    m = summary.manifest_metrics()
    assert f"test horizontal/path_04 RMSE all-IMU RDA {m['test_rmse_rda_all_m']:.3f} m" in printed
    assert sorted(p.name for p in run_dir.iterdir()) == ["best.pt", "summary.json"]
    assert load_run(run_dir).model.config.name == "tiny"


def test_export_int8_writes_the_manifest_the_runtime_reads(
    trained: tuple[Path, str], few_flights: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_dir, _ = trained
    models = tmp_path / "models"
    args = ["export", "--runs", str(run_dir.parent), "--names", run_dir.name, "--models", str(models)]
    args += ["--flights", str(few_flights), "--int8"]
    assert main(args) == 0
    entries = read_manifest(models)
    assert [(e.name, e.precision) for e in entries] == [
        ("horizontal-distance", "float32"),
        ("horizontal-distance-int8", "int8"),
    ]
    summary = read_summary(run_dir)
    for e in entries:
        assert e.spec == summary.window and e.split == summary.manifest_split()
        assert e.command == f"{summary.command} && {shlex.join(['trainer', *args])}"
    assert entries[0].streaming is not None and entries[1].streaming is None
    assert f"wrote {models / 'manifest.json'}" in capsys.readouterr().out


def test_export_of_a_missing_run_is_one_error_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["export", "--runs", str(tmp_path), "--names", "D3-distance", "--models", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(
        f"trainer: error: no trained run {tmp_path / 'D3-distance'}"
    )


def test_crossval_one_fold_writes_its_report(
    few_flights: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["crossval", "--folders", "horizontal", "--config", "tiny", "--max-folds", "1", "--quiet"]
    args += ["--flights", str(few_flights), "--runs", str(tmp_path / "runs"), "--reports", str(tmp_path)]
    assert main(args) == 0
    results = json.loads((tmp_path / "crossval.json").read_text())
    (fold,) = results["horizontal-distance"]["folds"]
    assert fold["held_out"] == [1]  # 5 flights, 5 folds: leave one out, the first fold only
    (flight,) = fold["flights"]
    md = (tmp_path / "crossval.md").read_text()
    assert f"| horizontal | distance | 1 | {flight['rmse_rda_all']:.3f} ± 0.000" in md
    assert read_summary(Path(fold["run"])).split.test == 1
    assert f"wrote {tmp_path / 'crossval.md'}" in capsys.readouterr().out
    # A second call reuses the finished fold.
    assert main(args) == 0
    assert "holds out" not in capsys.readouterr().err


def test_help_lists_every_subcommand_with_its_help_and_imports_no_torch() -> None:
    # build_parser imports every subcommand's module, as `trainer --help` does.
    printed = run_without_torch(
        "from quadnet.trainer.cli import build_parser\nprint(build_parser().format_help())"
    )
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    helps = {c.dest: c.help for c in sub._choices_actions}
    for name, parser in sub.choices.items():
        assert helps[name] and re.search(rf"^\s+{re.escape(name)}\s", printed, re.M), name
        assert parser.description and len(parser.description) > 40, name
