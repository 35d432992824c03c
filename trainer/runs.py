"""Run folders: ``runs/<experiment>-<task>[-<tag>]/`` holds ``best.pt`` (the model's state_dict) and
``summary.json`` (a ``RunSummary``: settings, window spec, model config, split, validation and test figures,
timings, the command). ``quadnet.trainer.experiments`` writes them (``write_run``, the one writer) and
``trainer export``, ``reproduce`` and ``crossval`` read them (``read_summary``, ``load_run``).

The summary is written after the weights, so a folder with a ``summary.json`` is a finished run. Its
window spec is the one the run was trained on; ``trainer export`` puts it into the manifest.
"""

from __future__ import annotations

import json
import os
import subprocess
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.windows import WindowSpec
from quadnet.trainer.recipe import TrainSettings
from quadnet.trainer.samples import SampleSettings
from quadnet.trainer.splits import Experiment, Split

RUNS_DIR = Path("runs")
SUMMARY = "summary.json"
CHECKPOINT = "best.pt"
RETRAIN = "re-train it with `trainer train` (or `trainer reproduce`)"


def source_commit() -> str:
    """The trainer's git commit (``+dirty`` with uncommitted changes); "" outside a git checkout."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10
        )
        if head.returncode != 0:
            return ""
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.TimeoutExpired):
        return ""
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def run_name(experiment: str, task: str, tag: str = "") -> str:
    return f"{experiment}-{task}" + (f"-{tag}" if tag else "")


@dataclass(frozen=True)
class RunSummary:
    """What a run was and how it scored. The figures (``validation``, ``test*``) are kept as JSON holds
    them: the evaluation tables by mode and IMU count (counts as strings), per-epoch series for plots."""

    experiment: Experiment  # its ``test`` is the split's
    settings: TrainSettings
    samples: SampleSettings  # window stride, offset correction and the window spec
    model_config: dict[str, Any]  # quadnet.trainer.model.ModelConfig fields
    members: int
    params: int
    split: Split
    member_folds: tuple[Split, ...]
    best_epoch: tuple[int, ...]  # per member
    validation: dict[str, float]  # pooled over the members' folds
    member_validation: tuple[dict[str, float], ...]
    test: dict[str, Any]  # flight, table, series
    test_paper_labels: dict[str, Any]  # table, labels without the offset correction
    test_60hz: dict[str, Any]  # table, the test flight as a 60 Hz stream
    validation_60hz: dict[str, Any]
    seconds: dict[str, float]  # windows, train, eval
    history: tuple[list[dict[str, float]], ...]  # per member, per epoch
    command: str = ""
    commit: str = ""  # the trainer's git commit (source_commit) when it trained

    @property
    def task(self) -> str:
        return self.settings.task

    @property
    def window(self) -> WindowSpec:
        return self.samples.spec

    def to_json(self) -> dict[str, Any]:
        return {
            "experiment": asdict(self.experiment),
            "settings": asdict(self.settings),
            **self.samples.to_json(),
            "model_config": self.model_config,
            "members": self.members,
            "params": self.params,
            "split": asdict(self.split),
            "member_folds": [asdict(f) for f in self.member_folds],
            "best_epoch": list(self.best_epoch),
            "validation": self.validation,
            "member_validation": list(self.member_validation),
            "test": self.test,
            "test_paper_labels": self.test_paper_labels,
            "test_60hz": self.test_60hz,
            "validation_60hz": self.validation_60hz,
            "seconds": self.seconds,
            "history": list(self.history),
            "command": self.command,
            "commit": self.commit,
        }

    @classmethod
    def from_json(cls, item: Any, where: str) -> RunSummary:
        keys = cls.__dataclass_fields__.keys() - {"command", "commit"} | {"window"}
        missing = sorted(keys - set(item)) if isinstance(item, dict) else ["everything"]
        if missing:
            raise QuadnetError(
                f"{where} is not a run summary of this trainer (no {', '.join(missing)}); {RETRAIN}"
            )
        try:
            e = item["experiment"]
            return cls(
                experiment=Experiment(
                    e["name"], e["folder"], int(e["test"]), _ids(e["imu_ids"]), tuple(e["tasks"])
                ),
                settings=TrainSettings.from_json(item["settings"]),
                samples=SampleSettings.from_json(item["samples"], item["window"]),
                model_config=dict(item["model_config"]),
                members=int(item["members"]),
                params=int(item["params"]),
                split=_split(item["split"]),
                member_folds=tuple(_split(f) for f in item["member_folds"]),
                best_epoch=tuple(int(b) for b in item["best_epoch"]),
                validation=dict(item["validation"]),
                member_validation=tuple(dict(v) for v in item["member_validation"]),
                test=dict(item["test"]),
                test_paper_labels=dict(item["test_paper_labels"]),
                test_60hz=dict(item["test_60hz"]),
                validation_60hz=dict(item["validation_60hz"]),
                seconds=dict(item["seconds"]),
                history=tuple(list(h) for h in item["history"]),
                command=str(item.get("command", "")),
                commit=str(item.get("commit", "")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise QuadnetError(f"{where}: malformed run summary ({exc!r}); {RETRAIN}") from exc

    def manifest_split(self) -> dict[str, Any]:
        """The manifest entry's ``split``: which flights trained, validated and tested the model."""
        e = self.experiment
        return {
            "experiment": e.name,
            "folder": e.folder,
            "imus": "all" if e.imu_ids is None else list(e.imu_ids),
            "train": sorted({p for f in self.member_folds for p in f.train}),
            # Members (one per fold) each early-stopped on their own validation flights, never the test one.
            "validation": [list(f.validation) for f in self.member_folds],
            "members": self.members,
            "test": self.split.test,
        }

    def manifest_metrics(self) -> dict[str, Any]:
        """The manifest entry's ``metrics``: validation and test per-epoch RMSE (m) of the run."""
        table = self.test["table"]
        n_all = str(max(int(n) for n in table["rda"]))
        return {
            "val_rmse_rda_all_m": round(self.validation["val_rmse_rda"], 4),
            "val_rmse_single_m": round(self.validation["val_rmse_single"], 4),
            "test_flight": self.test["flight"],
            "test_rmse_rda_all_m": round(table["rda"][n_all]["rmse"], 4),
            "test_rmse_ara_all_m": round(table["ara"][n_all]["rmse"], 4),
            "test_rmse_rda_1imu_m": round(table["rda"]["1"]["rmse"], 4),
            "test_max_error_rda_all_m": round(table["rda"][n_all]["max"], 4),
            "test_epochs": table["rda"][n_all]["epochs"],
            "test_rmse_rda_all_60hz_m": round(self.test_60hz["table"]["rda"][n_all]["rmse"], 4),
        }


def _ids(ids: Any) -> tuple[int, ...] | None:
    return None if ids is None else tuple(int(i) for i in ids)


def _split(item: dict[str, Any]) -> Split:
    return Split(tuple(item["train"]), tuple(item["validation"]), int(item["test"]))


@dataclass
class Run:
    model: Any  # quadnet.trainer.model.QuadNet or QuadNetEnsemble, in eval mode
    summary: RunSummary


def run_task(run_dir: Path) -> str:
    """The task a finished run was trained for (its summary's settings), before reading it as its type:
    a displacement run has its own summary (``quadnet.trainer.displacement_run``)."""
    path = Path(run_dir) / SUMMARY
    try:
        return str(json.loads(path.read_text())["settings"]["task"])
    except FileNotFoundError as exc:
        raise QuadnetError(f"{Path(run_dir)} is not a finished run (no {SUMMARY}); {RETRAIN}") from exc
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise QuadnetError(f"{path} is not a run summary of this trainer ({exc!r}); {RETRAIN}") from exc


def write_run(run_dir: Path, state_dict: dict, summary: RunSummary | Any) -> Path:
    """The run folder: the weights, then the summary (anything with ``to_json``; replaced in one step, so it
    marks a finished run)."""
    import torch

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.save(state_dict, run_dir / CHECKPOINT)
    tmp = run_dir / f"{SUMMARY}.tmp"
    tmp.write_text(json.dumps(summary.to_json(), indent=1))
    os.replace(tmp, run_dir / SUMMARY)
    return run_dir


def read_summary(run_dir: Path) -> RunSummary:
    path = Path(run_dir) / SUMMARY
    try:
        item = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise QuadnetError(f"{Path(run_dir)} is not a finished run (no {SUMMARY}); {RETRAIN}") from exc
    except (OSError, ValueError) as exc:
        raise QuadnetError(f"{path} is not readable JSON ({exc}); {RETRAIN}") from exc
    return RunSummary.from_json(item, str(path))


def load_run(run_dir: Path) -> Run:
    """The model and summary of a run folder (weights loaded with weights_only=True: no pickled code runs)."""
    import torch

    from quadnet.trainer.model import ModelConfig, QuadNet, QuadNetEnsemble

    run_dir = Path(run_dir)
    ckpt = run_dir / CHECKPOINT
    if not ckpt.is_file():
        raise QuadnetError(f"{run_dir} is not a finished run (needs {CHECKPOINT} and {SUMMARY}); {RETRAIN}")
    summary = read_summary(run_dir)
    cfg = ModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in summary.model_config.items()})
    model = QuadNet(cfg) if summary.members == 1 else QuadNetEnsemble(cfg, summary.members)
    model.load_state_dict(torch.load(ckpt, weights_only=True, map_location="cpu"))
    return Run(model.eval(), summary)
