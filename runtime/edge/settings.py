"""Runtime settings: frozen dataclasses with units in the names, one ``DEFAULTS`` constant, validated once.

The model window (rate, samples, channels) is never a constant here: it comes from models/manifest.json
(``runtime.core.manifest``) with the models.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from runtime.core.errors import QuadnetError
from runtime.core.frames import GeodeticOrigin
from runtime.core.labels import DISPLACEMENT
from runtime.core.manifest import PRECISIONS, TRAJECTORIES
from runtime.core.windows import MODES

HEADINGS = ("sensor", "ahrs")
MODELS = (DISPLACEMENT, "distance")  # --model: the displacement path, the paper's scalar path
ZENOH_MODES = ("peer", "client")
GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True)
class InputLimits:
    """What an input message may hold; anything else is dropped at the boundary and counted by reason.

    The limits are magnitudes: the Xsens DOT's full scale (16 g, 2000 deg/s) with a 10% margin, past which a
    value is not a measurement (a quadrotor's specific force stays under a few g). A payload past
    ``max_payload_bytes`` is not parsed at all (an ImuSample is about
    120 bytes)."""

    max_payload_bytes: int = 1024
    max_acc_mps2: float = 16 * GRAVITY_MPS2 * 1.1
    max_gyr_dps: float = 2000 * 1.1
    max_angle_deg: float = 360.0
    # A quaternion whose norm is off by more than this is not an orientation.
    quat_norm_tolerance: float = 0.1
    # Truth positions further than this from the flight start are not a fix of this flight.
    max_position_m: float = 100_000.0
    # A model output past this per epoch (50 m/s) is not a quadrotor's: the epoch gets no estimate.
    max_epoch_m: float = 50.0

    def __post_init__(self) -> None:
        if not 64 <= self.max_payload_bytes <= 1 << 20:
            raise QuadnetError(f"max_payload_bytes must be within 64..1048576, got {self.max_payload_bytes}")
        values = (
            self.max_acc_mps2,
            self.max_gyr_dps,
            self.max_angle_deg,
            self.max_position_m,
            self.max_epoch_m,
        )
        if not all(math.isfinite(v) and v > 0 for v in values) or not 0 < self.quat_norm_tolerance < 1:
            raise QuadnetError("input limits must be positive finite numbers (quaternion tolerance below 1)")


@dataclass(frozen=True)
class VectorSettings:
    """The displacement path's dead reckoning (``runtime.edge.vector_position``), chosen on validation
    flights (what was tried: reports/crossval.md, "Displacement path vs scalar path"; the up-rate offset
    did not help in that cross-validation, which says by how much)."""

    # The first seconds of truth give a complex gain (angle and scale) between the predicted and the true
    # displacements; its angle is used whole, its scale correction only in part (5 s of truth is too short
    # to estimate a flight's speed bias), and never past these limits.
    scale_share: float = 0.5
    scale_min: float = 0.5
    scale_max: float = 2.0
    # On vertical flights: this share of the mean (truth up - predicted up) of the alignment epochs is added
    # to every later epoch's up (a steady climb is hardly visible in 1 s of IMU data).
    up_offset_share: float = 0.75
    # The position's uncertainty: the epochs' own variances, plus what they do not cover, a bias per flight
    # (fitted on validation flights): the speed scale and the heading left after the alignment (1-sigma,
    # along and across the displacement since the alignment), the heading without any truth (the sensors'
    # own yaws differ by 30-60 deg), and on vertical flights an up-rate bias (m/s, times the time since
    # the alignment).
    scale_sigma: float = 0.14
    angle_sigma_rad: float = 0.14
    no_truth_angle_sigma_rad: float = math.radians(45.0)
    up_rate_sigma_mps: float = 0.1

    def __post_init__(self) -> None:
        values = (self.scale_share, self.up_offset_share, self.scale_sigma, self.angle_sigma_rad)
        if not all(0 <= v <= 1 for v in values) or not 0 < self.scale_min <= 1 <= self.scale_max:
            raise QuadnetError(
                "vector settings: shares and bias sigmas within 0..1, scale_min <= 1 <= scale_max"
            )
        if not (self.no_truth_angle_sigma_rad >= 0 and self.up_rate_sigma_mps >= 0):
            raise QuadnetError("vector settings: the no-truth angle and up-rate sigmas must be >= 0")


@dataclass(frozen=True)
class TrackerSettings:
    """What the online tracker needs besides the model window."""

    drone_id: str = "drone1"
    mode: str = "rda"
    heading: str = "sensor"
    # IMU ids 1..max_imus are accepted (the drone's configured sensors); any other id is dropped as unknown.
    max_imus: int = 4
    # An IMU that has delivered nothing up to an epoch's last grid time is left out of that epoch once the
    # majority of the IMUs' clocks are this far past it, and then not waited for until it catches up (so a
    # dead or lagging sensor costs at most this much latency, once).
    silence_timeout_s: float = 0.5
    # A sample whose clock lands further than this from the other IMUs' (or, alone, from its own previous
    # sample) is held until ``clock_confirm_samples`` more of that IMU confirm the new clock: a stray one is
    # dropped (``clock_jump``), a confirmed one re-bases the IMU onto the others' clock (a reboot, a jump).
    clock_jump_s: float = 2.0
    clock_confirm_samples: int = 3
    # Epochs a confirmed forward jump may close at once; past that the tracker skips ahead, in one status.
    max_gap_epochs: int = 10
    # An IMU whose window disagrees with the other IMUs' this much (gyro, means removed, RMS over the
    # others' spread; three IMUs at least) is left out of the epoch: misaligned clock, aliased stream.
    disagreement_ratio: float = 3.0
    # An IMU whose clock runs this fast or slow against the others' (parts per million, from the arrival
    # stamps of its windows against the other IMUs', over at least ``drift_baseline_s``) is flagged: its
    # windows slide off the others' by that much per second (a DOT's crystal is within ~50 ppm).
    max_drift_ppm: float = 1000.0
    drift_baseline_s: float = 10.0
    # GNSS (truth) is trusted for this long from the start: initial position and heading offset.
    truth_alignment_s: float = 5.0
    # No GNSS gives fixes faster than 100 Hz: a fix this close to the previous one on the IMU clock is
    # dropped (``truth_excess``), and so is the oldest of the fixes held for the first IMU sample past
    # this many (what bounds the memory a flood of valid fixes can take).
    min_truth_interval_s: float = 0.01
    max_pending_truth: int = 256
    # Positive: an event at truth time tau appears at IMU time tau + offset (the flight log's metadata).
    imu_to_truth_offset_s: float = 0.0
    # Per-IMU ring buffer size; 512 samples hold 4.3 s at 120 Hz (a window, its neighbours and the silence
    # timeout), 8.5 s at 60 Hz.
    ring_capacity_samples: int = 512
    limits: InputLimits = field(default_factory=InputLimits)
    vector: VectorSettings = field(default_factory=VectorSettings)

    def __post_init__(self) -> None:
        if not self.drone_id or "/" in self.drone_id or any(c in self.drone_id for c in "*$?#"):
            raise QuadnetError(
                f"drone id {self.drone_id!r} must be a non-empty key-expression chunk (no / * $ ? #)"
            )
        if self.mode not in MODES:
            raise QuadnetError(f"unknown mode {self.mode!r}; choose one of {', '.join(MODES)}")
        if self.heading not in HEADINGS:
            raise QuadnetError(
                f"unknown heading source {self.heading!r}; choose one of {', '.join(HEADINGS)}"
            )
        if not 1 <= self.max_imus <= 64:
            raise QuadnetError(f"max_imus must be in 1..64, got {self.max_imus}")
        for name in ("silence_timeout_s", "truth_alignment_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise QuadnetError(f"{name} must be a finite number >= 0, got {value}")
        if not math.isfinite(self.imu_to_truth_offset_s) or abs(self.imu_to_truth_offset_s) > 10:
            raise QuadnetError(
                f"imu_to_truth_offset_s must be within +-10 s, got {self.imu_to_truth_offset_s}"
            )
        if not (0 <= self.min_truth_interval_s <= 1 and 1 <= self.max_pending_truth <= 100_000):
            raise QuadnetError("min_truth_interval_s must be within 0..1 s and max_pending_truth 1..100000")
        if self.ring_capacity_samples < 256:
            raise QuadnetError(f"ring_capacity_samples must be >= 256, got {self.ring_capacity_samples}")
        if not (
            self.clock_jump_s > 0 and 1 <= self.clock_confirm_samples <= 100 and self.max_gap_epochs >= 1
        ):
            raise QuadnetError("clock_jump_s must be > 0, clock_confirm_samples 1..100, max_gap_epochs >= 1")
        if not (self.max_drift_ppm > 0 and self.drift_baseline_s > 0):
            raise QuadnetError("max_drift_ppm and drift_baseline_s must be positive")
        if not self.disagreement_ratio > 1:
            raise QuadnetError(f"disagreement_ratio must be > 1, got {self.disagreement_ratio}")


@dataclass(frozen=True)
class ZenohSettings:
    """The Zenoh session (``runtime.edge.zenoh_config``). ``mode`` None: the config file's, else peer."""

    mode: str | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    # With no endpoint given at all, listen on a free loopback port (printed), so that peers can connect.
    listen_when_alone: bool = True
    # Zenoh drops a received message larger than this before Python sees it (the runtime's follows its
    # --max-payload-bytes); None: 64 KiB. A config file that sets transport/link/rx/max_message_size wins.
    max_message_bytes: int | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in (*ZENOH_MODES, "router"):
            raise QuadnetError(f"unknown zenoh mode {self.mode!r}; choose one of {', '.join(ZENOH_MODES)}")
        for endpoint in (*self.listen, *self.connect):
            if "/" not in endpoint:
                raise QuadnetError(f"zenoh endpoint {endpoint!r} must look like tcp/127.0.0.1:7447")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise QuadnetError(f"zenoh config file {self.config_file} not found")


@dataclass(frozen=True)
class ReplaySettings:
    drone_id: str = "drone1"
    speed: float = 1.0
    # As fast as the subscriber keeps up: flow control on the runtime's position estimates.
    max_speed: bool = False
    # --max: at most this many published messages not yet covered by an estimate of the runtime ...
    max_backlog_messages: int = 2000
    # ... unless no estimate has made progress for this long (nobody computes positions): then full speed.
    backlog_stall_s: float = 1.0
    # Wait this long for a subscriber of the IMU keys before publishing.
    wait_subscriber_s: float = 10.0
    # Several drones from one replay: the k-th (0-based) starts k * stagger_s after the first.
    stagger_s: float = 0.0
    # Wall-clock time (time.time(), s) of the first drone's flight start, so that several replay
    # processes play in step; None: as soon as a subscriber is there.
    start_at_unix_s: float | None = None
    # Play the log in a loop (clocks continued, not restarted) until this much flight time per drone;
    # None: once.
    duration_s: float | None = None
    # A timed replay this far behind its schedule gives up (a benchmark's publisher that cannot offer
    # the load, or a subscriber holding it back); None: never.
    give_up_late_s: float | None = None
    # IMU samples go out in ImuBatch messages (runtime.core.batches: a batch ends at this age on the
    # replay's schedule, at 8 samples, and right after an epoch's last two grid times); True: one
    # ImuSample per message, the contract's worst case for a subscriber.
    single_samples: bool = False
    batch_max_age_s: float = 0.05

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise QuadnetError(f"--speed must be a positive number, got {self.speed}")
        if self.max_backlog_messages < 1 or self.backlog_stall_s <= 0 or self.wait_subscriber_s < 0:
            raise QuadnetError("replay backlog, stall and wait settings must be positive")
        if not (math.isfinite(self.stagger_s) and 0 <= self.stagger_s <= 3600):
            raise QuadnetError(f"--stagger-s must be within 0..3600 s, got {self.stagger_s}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise QuadnetError(f"--duration-s must be a positive number, got {self.duration_s}")
        if self.give_up_late_s is not None and not self.give_up_late_s > 0:
            raise QuadnetError(f"--give-up-late-s must be positive, got {self.give_up_late_s}")
        if self.start_at_unix_s is not None and not math.isfinite(self.start_at_unix_s):
            raise QuadnetError(f"--start-at must be a finite time, got {self.start_at_unix_s}")
        if not (math.isfinite(self.batch_max_age_s) and 0 < self.batch_max_age_s <= 1):
            raise QuadnetError(f"--batch-ms must be within 0..1000 ms, got {self.batch_max_age_s * 1e3:g}")
        TrackerSettings(drone_id=self.drone_id)  # same rules for the drone id


@dataclass(frozen=True)
class ServiceSettings:
    """The live pipeline around the tracker."""

    # Zenoh FIFO in front of the worker thread (samples); when full, Zenoh holds the publishers back. A
    # queued sample keeps its receive buffer (a 16 KiB batch shared with its neighbours, or a message up to
    # the session's limit) alive: at most this many, and fewer where that would pin more than 128 MiB
    # (runtime.edge.zenoh_config.queue_capacity: 8192 with the default payload limit). 8192 is 0.17 s of
    # 100 drones, 17 s of one (measured before the budget: 65536 queued samples of 100 overloaded drones
    # held 700 MB; 60 KB samples with --max-payload-bytes 65536 peaked at 734 MB).
    queue_capacity_messages: int = 16384
    # The worker handles at most this many samples before it runs the models of the epochs they closed ...
    max_batch_messages: int = 1024
    # ... and at most this long after the first of them closed (what batching may add to a latency).
    batch_budget_s: float = 0.002
    # A batch longer than this means the worker is behind: it stops building windows ahead of their close
    # (runtime.edge.tracker.LookAhead) until a batch is this short again.
    look_ahead_max_batch_messages: int = 8
    # onnxruntime intra-op threads: 1 is fastest for one small window a second and leaves a core free.
    onnx_threads: int = 1
    # After SIGINT/SIGTERM: stop within this long, whatever is left in the queue.
    shutdown_budget_s: float = 1.5
    # --replay: after the last publish, wait this long without progress for the last samples to arrive.
    drain_idle_s: float = 2.0
    # A drone with no input for this long gets a status message this often (a subscriber can tell "silent
    # sensors" from "dead runtime").
    silent_status_s: float = 1.0
    # A fleet runtime serves at most this many drones (memory is bounded by it: about 0.2 MB each) ...
    max_drones: int = 128
    # ... and drops a drone's state once it has sent nothing for this long.
    drone_idle_s: float = 30.0

    def __post_init__(self) -> None:
        if (
            self.queue_capacity_messages < 16
            or self.onnx_threads < 1
            or self.max_batch_messages < 1
            or self.look_ahead_max_batch_messages < 1
        ):
            raise QuadnetError("queue capacity must be >= 16, onnx threads and batch sizes >= 1")
        if not 0 <= self.batch_budget_s <= 1:
            raise QuadnetError(f"batch_budget_s must be within 0..1 s, got {self.batch_budget_s}")
        if self.shutdown_budget_s <= 0 or self.drain_idle_s <= 0 or self.silent_status_s <= 0:
            raise QuadnetError("shutdown, drain and status intervals must be positive")
        if not 1 <= self.max_drones <= 10_000 or not self.drone_idle_s > 0:
            raise QuadnetError(
                f"max_drones must be in 1..10000 and drone_idle_s positive, got {self.max_drones}"
            )


@dataclass(frozen=True)
class ViewSettings:
    """``--foxglove``: the live view's WebSocket server (``runtime.edge.live_view``)."""

    host: str = "127.0.0.1"
    # 0: a free port, which the ready line prints.
    port: int = 8765
    # Messages waiting for the sender thread; past this the worker drops them (counted) rather than wait:
    # 8192 is 17 s of one drone's inputs.
    queue_capacity_messages: int = 8192
    # How often the sender thread hands the queue to the server (what the view adds to its latency).
    send_period_s: float = 0.02
    # Per connected client, in the SDK: its oldest messages are dropped beyond this.
    client_backlog_messages: int = 4096

    def __post_init__(self) -> None:
        if not self.host or not 0 <= self.port <= 65535:
            raise QuadnetError(
                f"--foxglove needs HOST:PORT with a port in 0..65535, got {self.host}:{self.port}"
            )
        if self.queue_capacity_messages < 1 or self.client_backlog_messages < 1:
            raise QuadnetError("the live view's queue and backlog must hold at least one message")
        if not 0 < self.send_period_s <= 1:
            raise QuadnetError(f"send_period_s must be within 0..1 s, got {self.send_period_s}")

    @classmethod
    def parse(cls, text: str) -> ViewSettings:
        """``HOST:PORT``, ``:PORT`` or ``HOST`` (IPv6 as ``[::1]:PORT``)."""
        host, sep, port = text.rpartition(":")
        if not sep:
            host, port = text, str(cls.port)
        host = host.strip("[]") or cls.host
        if not port.isdigit():
            raise QuadnetError(f"--foxglove {text!r}: give HOST:PORT, e.g. 127.0.0.1:8765")
        return cls(host=host, port=int(port))


@dataclass(frozen=True)
class RunSettings:
    """One ``runtime`` run: what the command line chose."""

    models_dir: Path
    mode: str = "rda"
    drone_id: str = "drone1"
    trajectory: str | None = None  # None: with --replay the log's, else unknown (the scalar path needs it)
    model: str | None = None  # displacement | distance; None: displacement when the manifest has one
    heading: str = "sensor"
    imu_to_truth_offset_s: float = 0.0  # with --replay: the log's
    precision: str = "float32"
    streaming: bool = True  # the models' streaming pairs where the manifest has them
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    record: Path | None = None
    replay: Path | None = None
    replay_settings: ReplaySettings = field(default_factory=ReplaySettings)
    service: ServiceSettings = field(default_factory=ServiceSettings)
    quiet: bool = False  # no line per epoch
    diagnostics: Path | None = None  # where the diagnostics record goes at exit
    imus: int = 4  # the drone's IMU ids are 1..imus
    limits: InputLimits = field(default_factory=InputLimits)
    view: ViewSettings | None = None  # --foxglove
    origin: GeodeticOrigin | None = None  # --origin (else, with --replay, the log's geodetic_origin)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise QuadnetError(f"unknown mode {self.mode!r}; choose one of {', '.join(MODES)}")
        if self.trajectory is not None and self.trajectory not in TRAJECTORIES:
            raise QuadnetError(
                f"unknown trajectory {self.trajectory!r}; choose one of {', '.join(TRAJECTORIES)}"
            )
        if self.model is not None and self.model not in MODELS:
            raise QuadnetError(f"unknown model {self.model!r}; choose one of {', '.join(MODELS)}")
        if self.precision not in PRECISIONS:
            raise QuadnetError(f"unknown precision {self.precision!r}; choose one of {', '.join(PRECISIONS)}")


@dataclass(frozen=True)
class Defaults:
    tracker: TrackerSettings = field(default_factory=TrackerSettings)
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    replay: ReplaySettings = field(default_factory=ReplaySettings)
    service: ServiceSettings = field(default_factory=ServiceSettings)
    view: ViewSettings = field(default_factory=ViewSettings)
    precision: str = "float32"


DEFAULTS = Defaults()
