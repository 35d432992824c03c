"""Runtime settings: frozen dataclasses with units in the names, one ``DEFAULTS`` constant, validated once.

The model window (rate, samples, channels) is never a constant here: it comes from models/manifest.json
(``quadnet.runtime.core.manifest``) with the models.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.frames import GeodeticOrigin
from quadnet.runtime.core.labels import DISPLACEMENT
from quadnet.runtime.core.manifest import PRECISIONS, TRAJECTORIES
from quadnet.runtime.core.protocols import GnssPlan
from quadnet.runtime.core.windows import MODES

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
    # A fix's own accuracy (GroundTruth.horizontal_sigma_m, vertical_sigma_m) must be positive and at most
    # this: a fix that says it is a kilometre off says nothing.
    max_fix_sigma_m: float = 1000.0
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
            self.max_fix_sigma_m,
            self.max_epoch_m,
        )
        if not all(math.isfinite(v) and v > 0 for v in values) or not 0 < self.quat_norm_tolerance < 1:
            raise QuadnetError("input limits must be positive finite numbers (quaternion tolerance below 1)")


@dataclass(frozen=True)
class NavigationSettings:
    """The navigation filter (``quadnet.runtime.edge.navigation``): GNSS fusion while fixes arrive, dead
    reckoning on the models' epoch displacements when they stop. Noise values and gates were chosen on
    validation flights only (the crossval folds' held-out non-test flights; reports/crossval.md, "GNSS
    protocols")."""

    # A fix without its own accuracy (GroundTruth.horizontal_sigma_m / vertical_sigma_m): this 1-sigma, m.
    default_fix_sigma_m: float = 0.5
    default_fix_vertical_sigma_m: float = 0.5
    # "gnss" while a fix was fused at most this long ago (a 1 Hz receiver's fix may land just after an
    # epoch's close), then "dead_reckoning".
    gnss_timeout_s: float = 1.5
    # A fix is fused at the close of the epoch it falls in, moved to the epoch's end by the displacement
    # the model gives for the rest of the epoch; a fix arriving later than that (a slow link) is moved by the
    # displacement since its time, up to this old (older ones are dropped, counted as stale).
    fix_max_age_s: float = 4.0
    # Fixes waiting for their epoch's close (at most; the oldest goes first, counted as stale).
    fix_buffer: int = 256
    # What moving a fix along the model's displacement adds to its noise, beyond that displacement's own
    # variance (the path within an epoch is not straight): 1-sigma per second moved, m/s.
    fix_shift_sigma_mps: float = 3.0
    # The innovation gate: a fix whose innovation (north, east, down) has a chi-square (3 dof) over this
    # against its covariance is rejected and counted (25: beyond about 4.4 sigma).
    gate_chi2: float = 25.0
    # Fixes rejected in this many epochs in a row that agree among themselves (they move as the model
    # says the drone moves) re-anchor the position on them (a reset; reset_counter is bumped).
    reset_after_epochs: int = 3
    # The model's calibration: angle (from the model's frame to the true course) and log speed scale, with
    # a random walk each (per square root of a second), the scale's prior (log, 1-sigma) and limits; before
    # any fix the angle is the sensors' own heading at start, this uncertain.
    angle_walk_deg: float = 2.0
    scale_walk: float = 0.04
    scale_prior_sigma: float = 0.15
    # > 0: the log scale reverts to 0 (the model's own speed) with this time constant, its prior the
    # stationary spread (an Ornstein-Uhlenbeck process; 0: a random walk only).
    scale_time_constant_s: float = 40.0
    scale_min: float = 0.5
    scale_max: float = 2.0
    no_fix_angle_sigma_deg: float = 45.0
    # The up-rate bias (m/s, added to the model's up): prior 1-sigma on vertical flights (a steady climb is
    # hardly visible in 1 s of IMU data) and on the others, and its random walk.
    up_rate_prior_sigma_mps: float = 0.2
    level_up_rate_prior_sigma_mps: float = 0.05
    up_rate_walk_mps: float = 0.01
    # The model's epoch variances (its log-variances) are scaled by these before they propagate: planar,
    # and up.
    model_variance_scale: float = 1.0
    up_variance_scale: float = 0.5
    # The closed-form start of the calibration (complex least squares of the fixes' displacements on the
    # model's, epoch by epoch): once this many epochs and this much aligned displacement are in (or the
    # fixes stop), the filter takes over; the least squares' variance is scaled by these: for the scale and
    # the up rate (the epochs' speed errors are correlated), and for the angle.
    init_min_epochs: int = 3
    init_min_m: float = 5.0
    init_variance_scale: float = 3.0
    init_angle_variance_scale: float = 1.0
    # The scalar path (--model distance): the distance's 1-sigma along the heading, across it as a share of
    # the distance (the nose is not the course), and the height change's.
    distance_sigma_m: float = 0.4
    distance_across_share: float = 0.5
    height_sigma_m: float = 0.5

    def __post_init__(self) -> None:
        positive = (
            self.default_fix_sigma_m,
            self.default_fix_vertical_sigma_m,
            self.gnss_timeout_s,
            self.fix_max_age_s,
            self.gate_chi2,
            self.model_variance_scale,
            self.up_variance_scale,
            self.init_variance_scale,
            self.init_angle_variance_scale,
            self.distance_sigma_m,
            self.height_sigma_m,
        )
        if not all(math.isfinite(v) and v > 0 for v in positive):
            raise QuadnetError(
                "navigation settings: fix sigmas, timeouts, gate and variance scales must be > 0"
            )
        at_least_zero = (
            self.fix_shift_sigma_mps,
            self.angle_walk_deg,
            self.scale_walk,
            self.scale_prior_sigma,
            self.no_fix_angle_sigma_deg,
            self.up_rate_prior_sigma_mps,
            self.level_up_rate_prior_sigma_mps,
            self.up_rate_walk_mps,
            self.init_min_m,
            self.distance_across_share,
            self.scale_time_constant_s,
        )
        if not all(math.isfinite(v) and v >= 0 for v in at_least_zero):
            raise QuadnetError("navigation settings: noise values must be finite numbers >= 0")
        if not 0 < self.scale_min <= 1 <= self.scale_max:
            raise QuadnetError("navigation settings: scale_min <= 1 <= scale_max, both positive")
        if not (
            16 <= self.fix_buffer <= 65536 and self.reset_after_epochs >= 1 and self.init_min_epochs >= 1
        ):
            raise QuadnetError(
                "navigation settings: fix_buffer within 16..65536, reset_after_epochs and init_min_epochs "
                ">= 1"
            )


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
    navigation: NavigationSettings = field(default_factory=NavigationSettings)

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
        if not (math.isfinite(self.silence_timeout_s) and self.silence_timeout_s >= 0):
            raise QuadnetError(
                f"silence_timeout_s must be a finite number >= 0, got {self.silence_timeout_s}"
            )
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
    """The Zenoh session (``quadnet.runtime.edge.zenoh_config``). ``mode`` None: the config file's, else
    peer."""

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
    # Which of the log's GNSS fixes (truth) it publishes (--gnss-window, --gnss-outage); None: a dataset
    # log's first 5 s, a recording's every fix (``quadnet.runtime.core.protocols.plan_for_log``).
    gnss: GnssPlan | None = None
    # IMU samples go out in ImuBatch messages (quadnet.runtime.core.batches: a batch ends at this age on the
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

    # Zenoh FIFO in front of the worker thread (samples); when full, Zenoh holds the publishers back. A queued
    # sample keeps its receive buffer (a 16 KiB batch shared with its neighbours, or a message up to the
    # session's limit) alive: at most this many, and fewer where that would pin more than 128 MiB
    # (quadnet.runtime.edge.zenoh_config.queue_capacity: 8192 with the default payload limit). 8192 is 0.17 s
    # of 100 drones, 17 s of one (measured before the budget: 65536 queued samples of 100 overloaded drones
    # held 700 MB; 60 KB samples with --max-payload-bytes 65536 peaked at 734 MB).
    queue_capacity_messages: int = 16384
    # The worker handles at most this many samples before it runs the models of the epochs they closed ...
    max_batch_messages: int = 1024
    # ... and at most this long after the first of them closed (what batching may add to a latency).
    batch_budget_s: float = 0.002
    # A batch longer than this means the worker is behind: it stops building windows ahead of their close
    # (quadnet.runtime.edge.tracker.LookAhead) until a batch is this short again.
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
    """``--foxglove``: the live view's WebSocket server (``quadnet.runtime.edge.live_view``)."""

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
