"""The displacement model's run: one model for horizontal and vertical flights (experiment ``HV``).

On validation flights one joint model did better per epoch than one per trajectory type (what was tried:
reports/crossval.md, "Displacement path vs scalar path"), so the shipped model is trained on every non-test
flight of both folders (the paper's test flights, horizontal 4 and vertical 9, held out) and the runtime
needs no trajectory for it. The run folder
``runs/HV-displacement/`` holds ``best.pt`` and ``summary.json`` (a ``DisplacementSummary``: the recipe, the
split, the per-epoch figures on the test flights, at 120 Hz and as a 60 Hz stream); ``trainer export``
(``quadnet.trainer.displacement_export``) turns it into ``models/any_displacement*.onnx``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.labels import DISPLACEMENT
from quadnet.runtime.core.windows import WindowSpec
from quadnet.trainer.recipe import Recipe, TrainSettings
from quadnet.trainer.runs import CHECKPOINT, RETRAIN, SUMMARY, source_commit, write_run
from quadnet.trainer.samples import SampleSettings, flight_paths
from quadnet.trainer.splits import FLIGHTS_DIR, flight_file, get_experiment

EXPERIMENT = "HV"
FOLDERS = ("horizontal", "vertical")
RUN = f"{EXPERIMENT}-{DISPLACEMENT}"
TEST = {"horizontal": get_experiment("D3").test, "vertical": get_experiment("D4").test}
TINY_TRAIN_FLIGHTS = 3


@dataclass(frozen=True)
class JointSplit:
    """Flights by folder: the training ones and (the paper's) test ones; a cross-validation fold has held-out
    flights instead of test flights."""

    train: dict[str, tuple[int, ...]]
    test: dict[str, tuple[int, ...]]

    def to_json(self) -> dict[str, Any]:
        return {
            "train": {k: list(v) for k, v in self.train.items()},
            "test": {k: list(v) for k, v in self.test.items()},
        }

    @classmethod
    def from_json(cls, item: dict[str, Any]) -> JointSplit:
        return cls(
            {k: tuple(int(p) for p in v) for k, v in item["train"].items()},
            {k: tuple(int(p) for p in v) for k, v in item["test"].items()},
        )


def joint_split(flights_dir: Path = FLIGHTS_DIR, tiny: bool = False) -> JointSplit:
    """Every flight of both folders but the paper's test flights trains (tiny: the first few)."""
    train = {}
    for folder in FOLDERS:
        rest = [p for p in sorted(flight_paths(flights_dir, folder)) if p != TEST[folder]]
        train[folder] = tuple(rest[:TINY_TRAIN_FLIGHTS] if tiny else rest)
    return JointSplit(train, {k: (v,) for k, v in TEST.items()})


@dataclass(frozen=True)
class DisplacementSummary:
    settings: TrainSettings
    samples: SampleSettings
    model_config: dict[str, Any]
    members: int
    params: int
    split: JointSplit
    test: dict[str, dict[str, Any]]  # flight name -> quadnet.trainer.displacement.evaluate_displacement
    test_60hz: dict[str, dict[str, Any]]  # flight name -> its table, the flight as a 60 Hz stream
    seconds: dict[str, float]
    history: tuple[list[dict[str, Any]], ...]
    command: str = ""
    commit: str = ""

    @property
    def task(self) -> str:
        return DISPLACEMENT

    @property
    def window(self) -> WindowSpec:
        return self.samples.spec

    def to_json(self) -> dict[str, Any]:
        return {
            "experiment": EXPERIMENT,
            "settings": asdict(self.settings),
            **self.samples.to_json(),
            "model_config": self.model_config,
            "members": self.members,
            "params": self.params,
            "split": self.split.to_json(),
            "test": self.test,
            "test_60hz": self.test_60hz,
            "seconds": self.seconds,
            "history": list(self.history),
            "command": self.command,
            "commit": self.commit,
        }

    @classmethod
    def from_json(cls, item: Any, where: str) -> DisplacementSummary:
        try:
            return cls(
                settings=TrainSettings.from_json(item["settings"]),
                samples=SampleSettings.from_json(item["samples"], item["window"]),
                model_config=dict(item["model_config"]),
                members=int(item["members"]),
                params=int(item["params"]),
                split=JointSplit.from_json(item["split"]),
                test=dict(item["test"]),
                test_60hz=dict(item["test_60hz"]),
                seconds=dict(item["seconds"]),
                history=tuple(list(h) for h in item["history"]),
                command=str(item.get("command", "")),
                commit=str(item.get("commit", "")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise QuadnetError(f"{where}: malformed displacement run summary ({exc!r}); {RETRAIN}") from exc

    def manifest_split(self) -> dict[str, Any]:
        return {
            "experiment": EXPERIMENT,
            "folders": list(self.split.train),
            "imus": "all",
            "train": {k: list(v) for k, v in self.split.train.items()},
            "members": self.members,
            "test": {k: v[0] for k, v in self.split.test.items() if v},
        }

    def manifest_metrics(self) -> dict[str, Any]:
        """Per test flight: the all-IMU RDA figures at 120 Hz and 60 Hz."""
        out: dict[str, Any] = {}
        for flight, ev in self.test.items():
            rda = ev["table"]["rda"]
            n = str(max(int(k) for k in rda))
            m, m60 = rda[n], self.test_60hz[flight]["rda"][n]
            out[flight] = {
                "epochs": m["epochs"],
                "rmse_forward_left_up_m": [round(v, 4) for v in m["rmse_axis"]],
                "rmse_vector_m": round(m["rmse_vector"], 4),
                "rmse_planar_norm_m": round(m["rmse_norm"], 4),
                "within_1sigma": [round(v, 3) for v in m["within_1sigma"]],
                "rmse_vector_1imu_m": round(rda["1"]["rmse_vector"], 4),
                "rmse_vector_60hz_m": round(m60["rmse_vector"], 4),
            }
        return out


def _windows(flights_dir: Path, folder: str, path: int, samples: SampleSettings, cache: dict):
    from quadnet.runtime.flightlog import read_flight
    from quadnet.trainer.samples import flight_windows

    key = (DISPLACEMENT, folder, path, samples)
    if key not in cache:
        cache[key] = flight_windows(
            read_flight(flight_file(flights_dir, folder, path)), samples, (DISPLACEMENT,)
        )
    return cache[key]


def train_joint(
    recipe: Recipe,
    split: JointSplit,
    run_dir: Path,
    flights_dir: Path = FLIGHTS_DIR,
    progress: bool = True,
    command: str = "",
    cache: dict | None = None,
) -> Path:
    """Train the ensemble on the split's training flights, score it on its test (or held-out) flights,
    write the run folder; returns it."""
    from quadnet.runtime.flightlog import read_flight
    from quadnet.trainer.displacement import evaluate_displacement, train_ensemble
    from quadnet.trainer.evaluate import as_predictor, decimated
    from quadnet.trainer.model import count_parameters

    cache = {} if cache is None else cache
    t0 = time.perf_counter()
    flights = [
        _windows(flights_dir, f, p, recipe.samples, cache) for f, ps in split.train.items() for p in ps
    ]
    t_windows = time.perf_counter() - t0
    model, history, train_s = train_ensemble(flights, recipe, progress)
    t1 = time.perf_counter()
    predictor = as_predictor(model)
    test, test_60 = {}, {}
    for folder, paths in split.test.items():
        for p in paths:
            log = read_flight(flight_file(flights_dir, folder, p))
            test[log.name] = evaluate_displacement(log, predictor, ("rda", "ara"), recipe.samples.spec)
            test_60[log.name] = evaluate_displacement(decimated(log, 2), predictor, spec=recipe.samples.spec)[
                "table"
            ]
    summary = DisplacementSummary(
        settings=recipe.train,
        samples=recipe.samples,
        model_config=asdict(model.config),
        members=recipe.members,
        params=count_parameters(model),
        split=split,
        test=test,
        test_60hz=test_60,
        seconds={
            "windows": round(t_windows, 1),
            "train": round(train_s, 1),
            "eval": round(time.perf_counter() - t1, 1),
        },
        history=tuple(history),
        command=command,
        commit=source_commit(),
    )
    return write_run(run_dir, model.state_dict(), summary)


def read_displacement_summary(run_dir: Path) -> DisplacementSummary:
    import json

    path = Path(run_dir) / SUMMARY
    try:
        item = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise QuadnetError(f"{Path(run_dir)} is not a finished run (no {SUMMARY}); {RETRAIN}") from exc
    except (OSError, ValueError) as exc:
        raise QuadnetError(f"{path} is not readable JSON ({exc}); {RETRAIN}") from exc
    return DisplacementSummary.from_json(item, str(path))


def load_displacement_run(run_dir: Path):
    """(the DisplacementEnsemble in eval mode, its summary) of a run folder (weights_only)."""
    import torch

    from quadnet.trainer.model import DisplacementEnsemble, ModelConfig

    run_dir = Path(run_dir)
    if not (run_dir / CHECKPOINT).is_file():
        raise QuadnetError(f"{run_dir} is not a finished run (needs {CHECKPOINT} and {SUMMARY}); {RETRAIN}")
    summary = read_displacement_summary(run_dir)
    cfg = ModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in summary.model_config.items()})
    model = DisplacementEnsemble(cfg, summary.members)
    model.load_state_dict(torch.load(run_dir / CHECKPOINT, weights_only=True, map_location="cpu"))
    return model.eval(), summary
