"""The inference stage: which models run (``load_models``) and running them on the trackers' output.

``load_models`` picks one path's models from ``models/manifest.json`` (``quadnet.runtime.core.manifest``:
every file sha256-checked, its bytes kept; sessions built and checked by ``quadnet.runtime.edge.sessions``):

- displacement (the default when the manifest has one): the displacement model, one for every trajectory
  ("any") unless the manifest has one for the flight's own trajectory; on a vertical flight also the
  vertical height model, whose height change is the up axis (better on climbs than the vector's own);
- distance (``--model distance``): the paper's scalar models of the flight's trajectory, the distance model
  and, for vertical flights, the height model.

``Inference.run`` takes the trackers' output of a batch (``quadnet.runtime.edge.tracker``), all drones
together: the prefix graphs on the epochs' heads, then one call per model and kind for every closed epoch (the
close graphs for the epochs whose head ran, the whole graphs for the others), and returns each epoch's
outputs: a float per scalar task and, on the displacement path, the displacement model's 6 values (forward,
left, up, their log-variances; under ARA the mixture of the IMUs' outputs).

onnxruntime gives each row the same output whatever the batch (checked in the tests), so batching drones
changes no number.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.labels import DISPLACEMENT
from quadnet.runtime.core.manifest import (
    ANY_TRAJECTORY,
    FIX,
    MANIFEST,
    PRECISIONS,
    SCALAR_TASKS,
    TRAJECTORIES,
    ModelEntry,
    read_manifest,
)
from quadnet.runtime.core.windows import WindowSpec, epoch_mixtures, epoch_outputs
from quadnet.runtime.edge.sessions import MAX_IR, ORT_MAX_IR, ORT_MINIMUM, OnnxModel, onnx_session
from quadnet.runtime.edge.settings import MODELS as MODEL_CHOICES
from quadnet.runtime.edge.tracker import ClosedEpoch, EpochHead

__all__ = [
    "MAX_IR",
    "MODEL_CHOICES",
    "ORT_MAX_IR",
    "ORT_MINIMUM",
    "EpochOutput",
    "Inference",
    "ModelSet",
    "OnnxModel",
    "load_models",
    "onnx_session",
]


@dataclass(frozen=True)
class ModelSet:
    """The models the runtime runs for one path, trajectory and precision, by task."""

    trajectory: str  # horizontal | vertical, or "any" (the displacement path on a flight of unknown type)
    precision: str
    spec: WindowSpec
    # scalar path: "distance", "height" on vertical flights; displacement path: "displacement", and
    # "height" (the up axis) on vertical flights
    models: dict[str, OnnxModel]
    names: tuple[str, ...] = field(default=())

    @property
    def vector(self) -> bool:
        """The displacement path (else the scalar one)."""
        return DISPLACEMENT in self.models

    @property
    def streaming(self) -> bool:
        """Every model has its streaming pair (else the whole graphs always run)."""
        return all(m.stream is not None for m in self.models.values())

    @property
    def has_height(self) -> bool:
        """An up axis is estimated: a height model, or the displacement model's own."""
        return "height" in self.models or self.vector

    @property
    def up_offset(self) -> bool:
        """The displacement path on a vertical flight: its up rate is calibrated on the first seconds of
        truth (a steady climb is hardly visible in 1 s of IMU data)."""
        return self.vector and self.trajectory == "vertical"

    @property
    def label(self) -> str:
        """The manifest names used, as the estimates carry them."""
        return ",".join(self.names)


def _single(found: list[ModelEntry], where: Path, what: str) -> ModelEntry | None:
    if len(found) > 1:
        raise QuadnetError(
            f"{where}: {len(found)} {what} models ({', '.join(e.name for e in found)}); keep one"
        )
    return found[0] if found else None


def _scalar(entries: list[ModelEntry], task: str, trajectory: str, precision: str, where: Path):
    found = [e for e in entries if e.task == task and e.trajectory == trajectory and e.precision == precision]
    return _single(found, where, f"{precision} {trajectory} {task}")


def _displacement(
    entries: list[ModelEntry], trajectory: str | None, precision: str, where: Path
) -> ModelEntry | None:
    """The flight's own trajectory's displacement model where the manifest has one, else the "any" one."""
    for traj in (trajectory, ANY_TRAJECTORY):
        found = [
            e for e in entries if e.task == DISPLACEMENT and e.trajectory == traj and e.precision == precision
        ]
        entry = _single(found, where, f"{precision} {traj} {DISPLACEMENT}")
        if entry is not None:
            return entry
    return None


def load_models(
    models_dir: str | Path,
    trajectory: str | None = None,
    precision: str = "float32",
    threads: int = 1,
    streaming: bool = True,
    model: str | None = None,
) -> ModelSet:
    """The models of one path (``model``: displacement or distance; None: displacement when the manifest
    has one) at ``precision``, for a flight of ``trajectory`` (None: unknown; the scalar path needs it),
    with the window spec from the manifest."""
    if trajectory is not None and trajectory not in TRAJECTORIES:
        raise QuadnetError(f"unknown trajectory {trajectory!r}; choose one of {', '.join(TRAJECTORIES)}")
    if precision not in PRECISIONS:
        raise QuadnetError(f"unknown precision {precision!r}; choose one of {', '.join(PRECISIONS)}")
    if model is not None and model not in MODEL_CHOICES:
        raise QuadnetError(f"unknown model {model!r}; choose one of {', '.join(MODEL_CHOICES)}")
    entries = read_manifest(models_dir)
    where = Path(models_dir) / MANIFEST
    hint = " (int8 copies are made by `trainer export --int8`)" if precision == "int8" else ""
    vector = _displacement(entries, trajectory, precision, where)
    chosen: dict[str, ModelEntry] = {}
    if model == DISPLACEMENT or (model is None and vector is not None):
        if vector is None:
            raise QuadnetError(
                f"{where} has no {precision} displacement model{hint}; {FIX}, or run the scalar models "
                "with --model distance"
            )
        chosen[DISPLACEMENT] = vector
        height = (
            _scalar(entries, "height", "vertical", precision, where) if trajectory == "vertical" else None
        )
        if height is not None:
            chosen["height"] = height
    else:
        if trajectory is None:
            raise QuadnetError(
                "the scalar distance models are trained per trajectory: pass --trajectory "
                "horizontal|vertical (a replayed log says it in its metadata)"
            )
        for task in SCALAR_TASKS:
            entry = _scalar(entries, task, trajectory, precision, where)
            if entry is not None:
                chosen[task] = entry
        if "distance" not in chosen:
            raise QuadnetError(
                f"{where} has no {precision} distance model for {trajectory} flights{hint}; {FIX}"
            )
        if trajectory == "vertical" and "height" not in chosen:
            raise QuadnetError(f"{where} has no {precision} height model for vertical flights; {FIX}")
    specs = {(e.sample_rate_hz, e.window_samples) for e in chosen.values()}
    if len(specs) != 1:
        raise QuadnetError(
            f"{where}: the models {', '.join(e.name for e in chosen.values())} disagree on "
            f"rate/window {specs}"
        )
    return ModelSet(
        trajectory=trajectory or ANY_TRAJECTORY,
        precision=precision,
        spec=next(iter(chosen.values())).spec,
        models={task: OnnxModel(entry, threads, streaming) for task, entry in chosen.items()},
        names=tuple(e.name for e in chosen.values()),
    )


@dataclass(frozen=True)
class EpochOutput:
    """One closed epoch's model outputs (0.0 where it had no input)."""

    epoch: ClosedEpoch
    outputs: dict[str, float]  # per scalar task, metres
    streamed: bool  # finished by the close graphs (its head ran ahead)
    # The displacement model's [6] float64: forward, left, up (m), their log-variances (ln m^2); None on
    # the scalar path.
    vector: np.ndarray | None = None


class Inference:
    """Runs the models of a batch of tracker output (any number of drones sharing one ``ModelSet``)."""

    def __init__(self, models: ModelSet) -> None:
        self.models = models
        self.streaming = models.streaming

    def run(self, items: Sequence[EpochHead | ClosedEpoch]) -> list[EpochOutput]:
        """Heads first, then every closed epoch; returns the closed epochs' outputs in order."""
        closed = [c for c in items if isinstance(c, ClosedEpoch)]
        if self.streaming:
            heads = [h for h in items if isinstance(h, EpochHead)]
            if heads:
                self._heads(heads)
        if not closed:
            return []
        with_input = [c for c in closed if c.x is not None]
        streamed = [c for c in with_input if c.head is not None and c.head.states is not None]
        whole = [c for c in with_input if c.head is None or c.head.states is None]
        values: dict[int, dict[str, float]] = {}
        vectors: dict[int, np.ndarray] = {}
        for group, run in ((streamed, self._close), (whole, self._whole)):
            if group:
                per_task = run(group)
                vector = per_task.pop(DISPLACEMENT, None)
                for j, c in enumerate(group):
                    values[id(c)] = {task: float(v[j]) for task, v in per_task.items()}
                    if vector is not None:
                        vectors[id(c)] = vector[j]
        zeros = {task: 0.0 for task in self.models.models if task != DISPLACEMENT}
        no_vector = np.zeros(6) if self.models.vector else None
        streamed_ids = {id(c) for c in streamed}
        return [
            EpochOutput(c, values.get(id(c), zeros), id(c) in streamed_ids, vectors.get(id(c), no_vector))
            for c in closed
        ]

    def _heads(self, heads: list[EpochHead]) -> None:
        x = _cat([h.x_head for h in heads])
        rows = [len(h.x_head) for h in heads]
        bounds = np.cumsum([0, *rows])
        per_task = {}
        for task, model in self.models.models.items():
            assert model.stream is not None
            per_task[task] = model.stream.prefix(x)
        for j, h in enumerate(heads):
            a, b = bounds[j], bounds[j + 1]
            h.states = {task: [s[a:b] for s in states] for task, states in per_task.items()}

    def _whole(self, group: list[ClosedEpoch]) -> dict[str, np.ndarray]:
        x = _cat([c.x for c in group if c.x is not None])
        rows = [len(c.x) for c in group if c.x is not None]
        return {task: _per_epoch(task, model(x), rows) for task, model in self.models.models.items()}

    def _close(self, group: list[ClosedEpoch]) -> dict[str, np.ndarray]:
        last = np.ascontiguousarray(_cat([c.x[:, :, -1:] for c in group if c.x is not None]))
        rows = [len(c.x) for c in group if c.x is not None]
        out = {}
        for task, model in self.models.models.items():
            assert model.stream is not None
            per_epoch = [
                c.head.states[task] for c in group if c.head is not None and c.head.states is not None
            ]
            states = (
                per_epoch[0]
                if len(per_epoch) == 1
                else [np.concatenate(s) for s in zip(*per_epoch, strict=True)]
            )
            out[task] = _per_epoch(task, model.stream.close(last, states), rows)
        return out


def _per_epoch(task: str, outputs: np.ndarray, rows: list[int]) -> np.ndarray:
    """A batch's outputs per epoch (ARA: the IMUs' mean; for displacement their mixture)."""
    return epoch_mixtures(outputs, rows) if task == DISPLACEMENT else epoch_outputs(outputs, rows)


def _cat(arrays: list[np.ndarray]) -> np.ndarray:
    return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)
