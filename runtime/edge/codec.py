"""The input boundary: payload bytes (or a log's decoded messages) checked and turned into ``Tracker`` calls,
and ``Estimate`` -> ``quadnet.v1.PositionEstimate``.

Every input message is checked once, here and in the tracker, and either used or dropped and counted by
one reason (``quadnet.runtime.edge.diagnostics.DROP_REASONS``):

- payload: larger than ``max_payload_bytes`` (not parsed: ``oversize``); does not parse, lacks acc or gyr,
  names another IMU or drone than its key (``malformed``); ``timestamp_ns`` past 2^63 (``out_of_range``);
- values: NaN or inf anywhere (``non_finite``); a specific force or an angular rate whose magnitude is past
  what an Xsens DOT measures (16 g, 2000 deg/s, with a margin), Euler angles past a turn, a quaternion not of
  unit norm (``out_of_range``), so one packet cannot blow an epoch's window up;
- truth: an empty or foreign payload (fields a GroundTruth does not have) is ``malformed``, a fix outside
  ``max_position_m`` is ``out_of_range``; its own accuracy (``horizontal_sigma_m``, ``vertical_sigma_m``,
  optional) must be finite (else ``non_finite``), positive and at most ``max_fix_sigma_m`` (else
  ``out_of_range``): the whole fix is dropped.

An ``ImuBatch`` (several samples of one IMU, as columns) is checked sample by sample with the same rules,
vectorized: a bad sample is dropped and counted by its reason, not its batch. Only what belongs to the
batch as a whole drops it whole, counted once: its size, a payload that does not parse, another drone or IMU
than its key, columns whose lengths disagree (``malformed``). With ``on_input`` (a recording or a live view,
which take samples) a batch's samples go through the per-sample path one by one, with the same outcome.

Message objects are reused between parses and renewed every ``_RENEW_BYTES`` parsed bytes: upb keeps every
earlier parse's submessages in a reused message's arena, so a byte bound (with the payload bound) is what
bounds the arena, whatever the message sizes.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from google.protobuf.message import DecodeError, Message
from google.protobuf.unknown_fields import UnknownFieldSet

from quadnet.contract.messages_pb2 import GroundTruth, ImuBatch, ImuSample, PositionEstimate
from quadnet.runtime.core.batches import samples_of, well_formed
from quadnet.runtime.core.heading import yaw_from_quat_deg
from quadnet.runtime.core.topics import TRUTH_TOPIC, imu_topic
from quadnet.runtime.edge.navigation.navigator import Estimate
from quadnet.runtime.edge.tracker import Tracker

_RENEW_BYTES = 256 * 1024
_MAX_TIMESTAMP_NS = (1 << 63) - 1


class Decoder:
    """Feeds one tracker. ``stamp_ns`` overrides a message's own timestamp_ns (a flight log read offline
    is fed at its log times, as a replay would stamp it)."""

    def __init__(self, tracker: Tracker, on_input: Callable[[str, Message], None] | None = None) -> None:
        self.tracker = tracker
        self.add_imu = tracker.add_imu
        self.counters = tracker.counters
        self.drone_id = tracker.settings.drone_id
        limits = tracker.settings.limits
        self.max_payload = limits.max_payload_bytes
        self.max_acc2 = limits.max_acc_mps2**2
        self.max_gyr2 = limits.max_gyr_dps**2
        self.max_angle2 = 3 * limits.max_angle_deg**2
        self.min_quat2 = (1.0 - limits.quat_norm_tolerance) ** 2
        self.max_quat2 = (1.0 + limits.quat_norm_tolerance) ** 2
        self.max_position = limits.max_position_m
        self.max_fix_sigma = limits.max_fix_sigma_m
        # Called with (topic, message) for every input the tracker used (recording).
        self.on_input = on_input
        self._imu = ImuSample()
        self._batch = ImuBatch()
        self._truth = GroundTruth()
        self._parsed_bytes = 0
        # With on_input: copies of the samples the tracker holds for a clock jump's confirmation, per IMU
        # (at most clock_confirm_samples + 1 each), handed on if the jump is confirmed.
        self._held: dict[int, list[ImuSample]] = {}

    def _parse(self, msg: Message, payload: bytes) -> bool:
        n = len(payload)
        if n > self.max_payload:
            self.counters.oversize += 1
            return False
        self._parsed_bytes += n
        try:
            msg.ParseFromString(payload)
        except DecodeError:
            self.counters.malformed += 1
            return False
        return True

    def _renew(self) -> None:
        self._parsed_bytes = 0
        self._imu = ImuSample()
        self._batch = ImuBatch()
        self._truth = GroundTruth()

    def imu_payload(self, topic_imu_id: int | None, payload: bytes) -> None:
        # The live hot path, one call per sample of every drone: written out, no helper calls.
        n = len(payload)
        if n > self.max_payload:
            self.counters.oversize += 1
            return self._refused(topic_imu_id)
        self._parsed_bytes += n
        if self._parsed_bytes >= _RENEW_BYTES:
            self._renew()
        msg = self._imu
        try:
            msg.ParseFromString(payload)
        except DecodeError:
            self.counters.malformed += 1
            return self._refused(topic_imu_id)
        if msg.drone_id != self.drone_id:
            self.counters.malformed += 1
            return self._refused(topic_imu_id)
        self._sample(topic_imu_id, msg)

    def _sample(self, topic_imu_id: int | None, msg: ImuSample) -> None:
        """A parsed sample of this drone: its time stamp, its values, the tracker, the recording."""
        stamp_ns = msg.timestamp_ns
        if stamp_ns > _MAX_TIMESTAMP_NS:
            self.counters.out_of_range += 1
            return self._refused(topic_imu_id)
        used = self.imu_message(topic_imu_id, msg, stamp_ns)
        if not used:
            self._refused(topic_imu_id)
        if self.on_input is not None and topic_imu_id is not None:
            if used and not self._held:
                self.on_input(imu_topic(topic_imu_id), msg)
            else:
                self._hand_on(topic_imu_id, msg, used)

    def imu_batch_payload(self, topic_imu_id: int | None, payload: bytes) -> None:
        """An ImuBatch's payload on an IMU's key (the live hot path of batched input)."""
        n = len(payload)
        if n > self.max_payload:
            self.counters.oversize += 1
            return self._refused(topic_imu_id)
        self._parsed_bytes += n
        if self._parsed_bytes >= _RENEW_BYTES:
            self._renew()
        msg = self._batch
        try:
            msg.ParseFromString(payload)
        except DecodeError:
            self.counters.malformed += 1
            return self._refused(topic_imu_id)
        self.imu_batch(topic_imu_id, msg)

    def imu_batch(self, topic_imu_id: int | None, msg: ImuBatch) -> int:
        """A parsed batch: every sample checked as ``imu_message`` checks an ImuSample (the same rules in the
        same order: time stamp, orientation, acc and gyr; a bad one counted by its reason), the good ones to
        the tracker in one call. Returns how many samples the tracker used.

        The columns are read once each into lists and checked in one loop: for a publisher's 3-8 samples a
        numpy array per column costs more than the checks (measured: 3.7 vs 7.5 us per sample at 3, 1.4
        vs 2.3 at 12; numpy is ahead only past about 40 samples)."""
        counters = self.counters
        if (
            topic_imu_id is None
            or msg.drone_id != self.drone_id
            or msg.imu_id != topic_imu_id
            or not well_formed(msg)
        ):
            counters.malformed += 1
            self._refused(topic_imu_id)
            return 0
        if self.on_input is not None:  # a recording takes samples: the per-sample path, one by one
            before = counters.imu_samples
            for sample in samples_of(msg):
                self._sample(topic_imu_id, sample)
            return counters.imu_samples - before
        raw, stamps = list(msg.sensor_time_us), list(msg.timestamp_ns)
        acc, gyr = list(msg.acc), list(msg.gyr)
        euler = list(msg.euler_deg)
        quat = None if euler else list(msg.quat)
        max_acc2, max_gyr2, max_angle2 = self.max_acc2, self.max_gyr2, self.max_angle2
        min_quat2, max_quat2 = self.min_quat2, self.max_quat2
        rows: list[list[float]] = []
        kept: list[int] | None = None  # the indices of the good samples, once one is bad
        yaw = math.nan
        for i, stamp in enumerate(stamps):
            j = 3 * i
            ax, ay, az = acc[j], acc[j + 1], acc[j + 2]
            gx, gy, gz = gyr[j], gyr[j + 1], gyr[j + 2]
            ok = stamp <= _MAX_TIMESTAMP_NS
            if euler:
                ex, ey, yaw = euler[j], euler[j + 1], euler[j + 2]
                orientation_ok = ex * ex + ey * ey + yaw * yaw <= max_angle2
            elif quat:
                k = 4 * i
                qw, qx, qy, qz = quat[k], quat[k + 1], quat[k + 2], quat[k + 3]
                orientation_ok = min_quat2 <= qw * qw + qx * qx + qy * qy + qz * qz <= max_quat2
                if orientation_ok:
                    yaw = yaw_from_quat_deg(qw, qx, qy, qz)
            else:
                orientation_ok = True
            if (
                ok
                and orientation_ok
                and ax * ax + ay * ay + az * az <= max_acc2
                and gx * gx + gy * gy + gz * gz <= max_gyr2
            ):
                rows.append([ax, ay, az, gx, gy, gz, yaw])
                if kept is not None:
                    kept.append(i)
                continue
            if kept is None:
                kept = list(range(i))
            if not ok:  # the single-sample path's order of reasons
                counters.out_of_range += 1
            elif not orientation_ok:
                self._bad(*(euler[j : j + 3] if euler else quat[4 * i : 4 * i + 4]))  # type: ignore[index]
            else:
                self._bad(ax, ay, az, gx, gy, gz)
        if kept is not None:
            raw = [raw[k] for k in kept]
            stamps = [stamps[k] for k in kept]
        used = self.tracker.add_imu_batch(topic_imu_id, raw, stamps, rows) if rows else 0
        if not used:
            self._refused(topic_imu_id)
        return used

    def _refused(self, topic_imu_id: int | None) -> None:
        """A sample on an IMU's key that the tracker did not take: the tracker flags an IMU whose every
        sample is dropped (e.g. one that sends another drone's id), which would else look merely absent."""
        if topic_imu_id is not None:
            self.tracker.refused(topic_imu_id)

    def _hand_on(self, imu_id: int, msg: ImuSample, used: bool) -> None:
        """``on_input`` around a clock jump: a held sample is kept (a copy); a confirmed jump hands on the
        held samples the tracker used, then this one; a stray's held samples are forgotten."""
        topic = imu_topic(imu_id)
        tracker = self.tracker
        if not used:
            held = tracker.held_of(imu_id)
            if held:  # this sample is held (the first of a new hold forgets an older one's)
                copies = self._held.setdefault(imu_id, []) if held > 1 else []
                copy = ImuSample()
                copy.CopyFrom(msg)
                copies.append(copy)
                self._held[imu_id] = copies[-held:]
            return
        copies = self._held.pop(imu_id, [])
        confirmed, tracker.confirmed_raw_us = tracker.confirmed_raw_us, None
        if confirmed is None:  # the IMU's next sample (a stray's held ones dropped)
            self.on_input(topic, msg)
            return
        # The held ones, this one the last, less any the confirmation found out of order.
        used_raw = set(confirmed)
        for copy in [*copies, msg]:
            if copy.sensor_time_us in used_raw:
                self.on_input(topic, copy)

    def imu_message(self, topic_imu_id: int | None, msg: ImuSample, stamp_ns: int | None = None) -> bool:
        """One sample; True when the tracker used it. The live hot path (one call per sample of every
        drone): each upb field access costs about as much as a Python call, so every field is read once."""
        counters = self.counters
        has = msg.HasField
        if topic_imu_id is None or msg.imu_id != topic_imu_id or not (has("acc") and has("gyr")):
            counters.malformed += 1
            return False
        # The limits are on squared magnitudes: one comparison each, and NaN or inf anywhere fails it too
        # (the reason is sorted out only then, off the common path).
        if has("euler_deg"):
            e = msg.euler_deg
            ex, ey, yaw = e.x, e.y, e.z
            e2 = ex * ex + ey * ey + yaw * yaw
            if not e2 <= self.max_angle2:
                return self._bad(ex, ey, yaw)
        elif has("quat"):
            q = msg.quat
            qw, qx, qy, qz = q.w, q.x, q.y, q.z
            q2 = qw * qw + qx * qx + qy * qy + qz * qz
            if not self.min_quat2 <= q2 <= self.max_quat2:
                return self._bad(qw, qx, qy, qz)
            yaw = yaw_from_quat_deg(qw, qx, qy, qz)
        else:
            yaw = math.nan
        a, g = msg.acc, msg.gyr
        ax, ay, az, gx, gy, gz = a.x, a.y, a.z, g.x, g.y, g.z
        a2 = ax * ax + ay * ay + az * az
        g2 = gx * gx + gy * gy + gz * gz
        if not (a2 <= self.max_acc2 and g2 <= self.max_gyr2):
            return self._bad(ax, ay, az, gx, gy, gz)
        stamp = msg.timestamp_ns if stamp_ns is None else stamp_ns
        return self.add_imu(topic_imu_id, msg.sensor_time_us, stamp, ax, ay, az, gx, gy, gz, yaw)

    def _bad(self, *values: float) -> bool:
        """Values past their limit: NaN or inf among them (non-finite), else a value no sensor gives."""
        if not all(math.isfinite(v) for v in values):
            self.counters.non_finite += 1
        else:
            self.counters.out_of_range += 1
        return False

    def truth_payload(self, payload: bytes) -> None:
        if self._parsed_bytes >= _RENEW_BYTES:
            self._renew()
        msg = self._truth
        if not self._parse(msg, payload):
            return
        # Proto3 reads an empty payload, or another message's fields (unknown here), as a fix at the origin.
        if not payload or len(UnknownFieldSet(msg)):
            self.counters.malformed += 1
            return
        if msg.timestamp_ns > _MAX_TIMESTAMP_NS:
            self.counters.out_of_range += 1
            return
        if self.truth_message(msg) and self.on_input is not None:
            self.on_input(TRUTH_TOPIC, msg)

    def truth_message(self, msg: GroundTruth, sensor_time_us: int | None = None) -> bool:
        """One fix; True when the tracker used it. ``sensor_time_us`` overrides the message's own (a flight
        log read offline is fed as a replay would stamp it)."""
        n, e, d = msg.north_m, msg.east_m, msg.down_m
        if (n - n) + (e - e) + (d - d) != 0.0:
            self.counters.non_finite += 1
            return False
        lim = self.max_position
        if not (-lim <= n <= lim and -lim <= e <= lim and -lim <= d <= lim):
            self.counters.out_of_range += 1
            return False
        sigma_h = sigma_v = math.nan
        # A log written before the fields existed decodes with its own, older schema.
        if "horizontal_sigma_m" in msg.DESCRIPTOR.fields_by_name:
            has = msg.HasField
            if has("horizontal_sigma_m"):
                sigma_h = msg.horizontal_sigma_m
                if not self._sigma_ok(sigma_h):
                    return False
            if has("vertical_sigma_m"):
                sigma_v = msg.vertical_sigma_m
                if not self._sigma_ok(sigma_v):
                    return False
        if sensor_time_us is None:
            has_time = "sensor_time_us" in msg.DESCRIPTOR.fields_by_name and msg.HasField("sensor_time_us")
            sensor_time_us = msg.sensor_time_us if has_time else None
        return self.tracker.add_truth(n, e, d, sensor_time_us, sigma_h, sigma_v)

    def _sigma_ok(self, sigma_m: float) -> bool:
        """A fix's own 1-sigma: finite, positive, at most the limit (else counted, and the fix dropped)."""
        if 0.0 < sigma_m <= self.max_fix_sigma:
            return True
        if math.isfinite(sigma_m):
            self.counters.out_of_range += 1
        else:
            self.counters.non_finite += 1
        return False


def to_message(estimate: Estimate, published_ns: int) -> PositionEstimate:
    msg = PositionEstimate(
        drone_id=estimate.drone_id,
        epoch=estimate.epoch,
        window_end_ns=estimate.window_end_ns,
        published_ns=published_ns,
        north_m=estimate.north_m,
        east_m=estimate.east_m,
        down_m=estimate.down_m,
        delta_distance_m=estimate.delta_distance_m,
        delta_height_m=estimate.delta_height_m,
        heading_deg=estimate.heading_deg,
        mode=estimate.mode,
        imus_used=list(estimate.imus_used),
        degraded=estimate.degraded,
        status=estimate.status,
        epoch_start_s=estimate.epoch_start_s,
        model=estimate.model,
    )
    if math.isfinite(estimate.delta_forward_m):  # the displacement path
        msg.delta_forward_m = estimate.delta_forward_m
        msg.delta_left_m = estimate.delta_left_m
        msg.delta_up_m = estimate.delta_up_m
        sx, sy, sz = estimate.delta_sigma_m
        msg.delta_sigma_m.x, msg.delta_sigma_m.y, msg.delta_sigma_m.z = sx, sy, sz
    px, py, pz = estimate.position_sigma_m
    if math.isfinite(px):  # the navigation filter's (both paths)
        msg.position_sigma_m.x, msg.position_sigma_m.y, msg.position_sigma_m.z = px, py, pz
        msg.position_cov_ne_m2 = estimate.position_cov_ne_m2[1]
        msg.scale = estimate.scale
        msg.angle_deg = estimate.angle_deg
    msg.source = estimate.source
    if math.isfinite(estimate.gnss_age_s):
        msg.gnss_age_s = estimate.gnss_age_s
    msg.gnss_rejected = estimate.gnss_rejected
    msg.reset_counter = estimate.reset_counter
    return msg
