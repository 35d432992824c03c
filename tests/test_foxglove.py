"""Foxglove: message indexes in every shipped log, Foxglove's own TypeScript reader (@mcap/core's
McapIndexedReader, the path the Foxglove app takes) on a flight log and a recording, the ``foxglove/...``
topics of a real recording (Foxglove's well-known schemas, frames, times), the layout file, and a runtime
that imports no foxglove package unless asked."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _runtime_support import HORIZONTAL_04, need_flight, need_models
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

import quadnet.runtime.cli
from quadnet.contract.messages_pb2 import GroundTruth, ImuSample, PositionEstimate
from quadnet.runtime.core.frames import GeodeticOrigin, enu_quaternion_to_heading, ned_to_enu
from quadnet.runtime.edge.replay import replay_topics
from quadnet.runtime.flightlog import read_flight, read_flight_meta, topic_summary

ROOT = Path(__file__).resolve().parents[1]
JS = ROOT / "tests" / "js"
LAYOUT = ROOT / "runtime" / "deploy" / "foxglove" / "quadnet-foxglove.json"
SHIPPED = sorted((ROOT / "data" / "flights").glob("*/*.mcap")) + sorted(
    (ROOT / "data" / "xsens").glob("*.mcap")
)
ORIGIN = "32.8256,34.9559,10.2"  # near the straight-line flights' field; the horizontal ones carry no lat/lon
CONTRACT = {"quadnet.v1.ImuSample": ImuSample, "quadnet.v1.GroundTruth": GroundTruth}
CONTRACT["quadnet.v1.PositionEstimate"] = PositionEstimate


def records(path: Path) -> dict[str, list]:
    """topic -> [(log time, publish time, data)] in file order."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((message.log_time, message.publish_time, message.data))
    return out


def chunks_without_message_indexes(path: Path) -> list[int]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.chunk_indexes, f"{path}: no summary or no chunk index"
    return [ci.chunk_start_offset for ci in summary.chunk_indexes if not ci.message_index_offsets]


def test_every_chunk_of_every_shipped_log_has_message_indexes() -> None:
    assert len(SHIPPED) == 59
    missing = {str(p.relative_to(ROOT)): bad for p in SHIPPED if (bad := chunks_without_message_indexes(p))}
    assert not missing, f"chunks without message indexes (re-import with the current writer): {missing}"


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real run through the entry point: flight 4 replayed at --max with every fix (a recording holds the
    fixes the runtime got), recorded, with a geodetic origin."""
    out = tmp_path_factory.mktemp("foxglove") / "run.mcap"
    args = ["--models", str(need_models()), "--mode", "rda", "--replay", str(need_flight(HORIZONTAL_04))]
    args += ["--gnss-window", "all"]
    assert (
        quadnet.runtime.cli.main([*args, "--max", "--quiet", "--record", str(out), "--origin", ORIGIN]) == 0
    )
    return out


def test_a_recording_carries_the_trajectories_in_foxglove_schemas(recording: Path) -> None:
    summary = topic_summary(recording)
    schemas = {t: s for t, (s, _) in summary.items()}
    counts = {t: n for t, (_, n) in summary.items()}
    assert {t: schemas[t] for t in schemas if t.startswith("foxglove/")} == {
        "foxglove/frames": "foxglove.FrameTransform",
        "foxglove/truth_pose": "foxglove.PoseInFrame",
        "foxglove/truth_path": "foxglove.PosesInFrame",
        "foxglove/truth_location": "foxglove.LocationFix",
        "foxglove/estimate_pose": "foxglove.PoseInFrame",
        "foxglove/estimate_path": "foxglove.PosesInFrame",
        "foxglove/estimate_location": "foxglove.LocationFix",
        "foxglove/estimate_uncertainty": "foxglove.SceneUpdate",
        "foxglove/log": "foxglove.Log",
    }
    n_pos, n_truth = counts["position"], counts["truth"]
    assert n_pos == 40 and n_truth == 401
    assert counts["foxglove/estimate_pose"] == counts["foxglove/estimate_path"] == n_pos
    assert counts["foxglove/estimate_location"] == n_pos and counts["foxglove/truth_location"] == n_truth
    assert counts["foxglove/truth_pose"] == n_truth and 38 <= counts["foxglove/truth_path"] <= 42  # 1 Hz
    # a transform per fix and per epoch, and enu -> ned once a second of flight time
    assert n_truth + n_pos + 38 <= counts["foxglove/frames"] <= n_truth + n_pos + 42

    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame

    rec = records(recording)
    positions = [PositionEstimate.FromString(d) for _, _, d in rec["position"]]
    poses = [PoseInFrame.FromString(d) for _, _, d in rec["foxglove/estimate_pose"]]
    fixes = [LocationFix.FromString(d) for _, _, d in rec["foxglove/estimate_location"]]
    origin = GeodeticOrigin.parse(ORIGIN)
    for p, (log_ns, _, _), pose, fix in zip(positions, rec["position"], poses, fixes, strict=True):
        assert pose.frame_id == "enu" and pose.timestamp.ToNanoseconds() == log_ns
        got = (pose.pose.position.x, pose.pose.position.y, pose.pose.position.z)
        assert got == pytest.approx(ned_to_enu(p.north_m, p.east_m, p.down_m), abs=1e-9)
        o = pose.pose.orientation
        assert enu_quaternion_to_heading(o.x, o.y, o.z, o.w) == pytest.approx(p.heading_deg % 360, abs=1e-6)
        assert (fix.latitude, fix.longitude, fix.altitude) == pytest.approx(
            origin.to_geodetic(p.north_m, p.east_m, p.down_m), abs=1e-9
        )
    last_path = PosesInFrame.FromString(rec["foxglove/estimate_path"][-1][2])
    assert len(last_path.poses) == n_pos and last_path.poses[-1] == poses[-1].pose
    frames = [FrameTransform.FromString(d) for _, _, d in rec["foxglove/frames"]]
    pairs = {(f.parent_frame_id, f.child_frame_id) for f in frames}
    assert pairs == {("enu", "ned"), ("enu", "truth"), ("enu", "estimate")}
    static = next(f for f in frames if f.child_frame_id == "ned").rotation
    assert (static.x, static.y, static.z, static.w) == pytest.approx((math.sqrt(0.5), math.sqrt(0.5), 0, 0))


def test_a_recording_shows_the_estimates_uncertainty_and_logs_its_status(recording: Path) -> None:
    """Every estimate's LocationFix has the position's covariance (east, north, up; m^2) and its type; the
    3D view gets its 1-sigma as a SceneUpdate (the east-north ellipse and the ellipsoid); the status and
    warnings are foxglove.Log messages."""
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
    from foxglove_schemas_protobuf.Log_pb2 import Log
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    rec = records(recording)
    positions = [PositionEstimate.FromString(d) for _, _, d in rec["position"]]
    fixes = [LocationFix.FromString(d) for _, _, d in rec["foxglove/estimate_location"]]
    scenes = [SceneUpdate.FromString(d) for _, _, d in rec["foxglove/estimate_uncertainty"]]
    assert len(positions) == len(fixes) == len(scenes) == 40
    for p, fix, scene in zip(positions, fixes, scenes, strict=True):
        s = p.position_sigma_m
        assert s.x > 0 and s.y > 0 and s.z > 0  # the displacement path: a 1-sigma per epoch
        assert fix.position_covariance_type in (LocationFix.DIAGONAL_KNOWN, LocationFix.KNOWN)
        cov = list(fix.position_covariance)
        assert len(cov) == 9 and cov[1] == cov[3] and cov[2] == cov[5] == cov[6] == cov[7] == 0
        assert cov[0] == pytest.approx(s.y**2) and cov[4] == pytest.approx(s.x**2)  # east, north
        assert cov[8] == pytest.approx(s.z**2)
        (entity,) = scene.entities
        assert entity.id == "estimate_1sigma" and entity.frame_id == "enu"
        (sphere,), (loop,) = entity.spheres, entity.lines
        assert sphere.pose.position == loop.pose.position
        got = (sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z)
        assert got == pytest.approx(ned_to_enu(p.north_m, p.east_m, p.down_m), abs=1e-9)
        # the ellipse's axes are the planar covariance's eigen-axes (the filter's north-east term included):
        # 2 sigma across each, whichever is larger first
        ne = p.position_cov_ne_m2 if p.HasField("position_cov_ne_m2") else 0.0
        assert cov[1] == pytest.approx(ne)
        eig = np.linalg.eigvalsh(np.array([[s.x**2, ne], [ne, s.y**2]]))
        axes = sorted((sphere.size.x, sphere.size.y))
        assert axes == pytest.approx(sorted(2 * np.sqrt(eig))) and sphere.size.z == pytest.approx(2 * s.z)
        assert len(loop.points) >= 24 and loop.type == loop.LINE_LOOP
    logs = [Log.FromString(d) for _, _, d in rec["foxglove/log"]]
    assert logs and all(log.name == "quadnet-runtime" and log.message for log in logs)
    assert logs[0].message.startswith("epoch ") and {log.level for log in logs} <= {Log.INFO, Log.WARNING}
    # A status without an estimate, and drops as they grow, are warnings (what a run under attack shows).
    from quadnet.contract.messages_pb2 import DroneStatus
    from quadnet.runtime.flightlog.foxglove import LOG_TOPIC, FoxgloveTopics

    topics = FoxgloveTopics()
    status = DroneStatus(epoch=7, status="no estimate: no input for 1.0 s", dropped={"malformed": 3})
    out = [m for t, m in topics.derive("status", status, 1) if t == LOG_TOPIC]
    assert [(log.level, log.message) for log in out] == [
        (Log.WARNING, "epoch 7: no estimate: no input for 1.0 s"),
        (Log.WARNING, "inputs dropped: malformed +3"),
    ]
    status.dropped["malformed"] = 3  # no more since: no drop line
    assert len(topics.derive("status", status, 2)) == 1


def test_a_recording_stores_each_messages_own_time_as_publish_time(recording: Path) -> None:
    """Log time is the wall clock at handling (a --max run of the 40 s flight takes a few seconds);
    publish time is the sample's own sensor clock, which in an imported flight is its log time, and an
    estimate's is its window's end on that clock."""
    rec, source = records(recording), records(HORIZONTAL_04)
    for k in range(1, 5):
        got = [pub for _, pub, _ in rec[f"imu/{k}"]]
        assert got == [log for log, _, _ in source[f"imu/{k}"]], k
    log_span_s = (rec["imu/1"][-1][0] - rec["imu/1"][0][0]) / 1e9
    pub_span_s = (rec["imu/1"][-1][1] - rec["imu/1"][0][1]) / 1e9
    assert pub_span_s == pytest.approx(39.99, abs=0.02) and log_span_s < pub_span_s / 2, (
        log_span_s,
        pub_span_s,
    )
    epoch_ends = np.array([pub for _, pub, _ in rec["position"]])
    first_sample_ns = min(source[f"imu/{k}"][0][0] for k in range(1, 5))
    assert abs(epoch_ends[0] - first_sample_ns - 1e9) < 1e7  # epoch 0's window ends 1 s in
    np.testing.assert_allclose(np.diff(epoch_ends), 1e9, atol=1e6)


def test_the_own_clock_unwraps_the_sensor_clock() -> None:
    """Publish times stay monotonic across the uint32 microsecond wrap (every 71.6 min)."""
    from quadnet.runtime.edge.taps import OwnClock

    clock = OwnClock(window_s=1.0)
    raw = [(1 << 32) - 20_000, (1 << 32) - 10_000, 0, 10_000]
    got = [clock.own_time_ns("imu/1", ImuSample(sensor_time_us=r), 0) for r in raw]
    assert got == [((1 << 32) - 20_000) * 1000 + k * 10_000_000 for k in range(4)]
    fix = GroundTruth(timestamp_ns=5, sensor_time_us=5_000)  # on the IMUs' clock, past the wrap
    assert clock.own_time_ns("truth", fix, 0) == ((1 << 32) + 5_000) * 1000
    assert clock.own_time_ns("truth", GroundTruth(timestamp_ns=7), 0) == 7
    epoch = PositionEstimate(epoch_start_s=2.0)
    assert clock.own_time_ns("position", epoch, 0) == ((1 << 32) - 20_000 + 3_000_000) * 1000


def test_a_replayed_straight_flight_is_placed_on_the_map_from_its_metadata(tmp_path: Path) -> None:
    """The straight-line flights carry their geodetic origin (imported from GTExtended): a recording of
    one has the estimate's LocationFix without --origin, and carries the origin on."""
    flight = need_flight(ROOT / "data" / "flights" / "straight" / "path_01.mcap")
    out = tmp_path / "straight.mcap"
    args = ["--models", str(need_models()), "--mode", "rda", "--replay", str(flight), "--max", "--quiet"]
    assert quadnet.runtime.cli.main([*args, "--record", str(out)]) == 0
    counts = {t: n for t, (_, n) in topic_summary(out).items()}
    assert counts["foxglove/estimate_location"] == counts["position"] > 10
    assert read_flight_meta(out)["geodetic_origin"] == read_flight_meta(flight)["geodetic_origin"]


def test_the_project_readers_ignore_the_foxglove_topics(recording: Path) -> None:
    assert sorted(replay_topics(recording)) == ["imu/1", "imu/2", "imu/3", "imu/4", "truth"]
    recorded, source = read_flight(recording), read_flight(HORIZONTAL_04)
    assert {k: len(v) for k, v in recorded.imus.items()} == {k: len(v) for k, v in source.imus.items()}
    assert recorded.truth is not None and source.truth is not None
    np.testing.assert_array_equal(recorded.truth.north_m, source.truth.north_m)
    assert sorted(replay_topics(HORIZONTAL_04)) == ["imu/1", "imu/2", "imu/3", "imu/4", "truth"]


# ------------------------------------------------------------------ Foxglove's TypeScript reader (node)


@pytest.fixture(scope="session")
def node_reader():
    """``node tests/js/read_mcap.cjs FILE`` (@mcap/core 2.2.2 from package-lock.json, installed once into
    the git-ignored tests/js/node_modules)."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node/npm not installed: Foxglove's TypeScript reader cannot be run")
    if not (JS / "node_modules" / "@mcap" / "core").is_dir():
        try:
            done = subprocess.run(
                ["npm", "ci", "--no-audit", "--no-fund", "--prefer-offline"],
                cwd=JS,
                capture_output=True,
                text=True,
                timeout=180,
            )
        except subprocess.TimeoutExpired:
            pytest.skip("npm ci of @mcap/core timed out (no network?)")
        if done.returncode != 0:
            pytest.skip(f"npm ci of @mcap/core failed (no network?): {done.stderr.strip()[-300:]}")

    def read(path: Path) -> dict:
        out = subprocess.run(
            ["node", str(JS / "read_mcap.cjs"), str(path)], capture_output=True, text=True, timeout=120
        )
        return json.loads(out.stdout.strip().splitlines()[-1])

    return read


def rewrite_without_message_indexes(src: Path, dst: Path) -> None:
    """The same records with the writer settings the logs had before (chunk, metadata and attachment
    indexes only): what Foxglove's reader refused."""
    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        writer = Writer(
            f_out,
            chunk_size=4 << 20,
            compression=CompressionType.ZSTD,
            index_types=IndexType.CHUNK | IndexType.METADATA | IndexType.ATTACHMENT,
        )
        writer.start()
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schema_ids:
                schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channel_ids:
                channel_ids[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schema_ids.get(channel.schema_id, 0)
                )
            writer.add_message(channel_ids[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()


def test_foxglove_reads_a_flight_log_and_a_recording(node_reader, recording: Path, tmp_path: Path) -> None:
    for path, metadata in ((HORIZONTAL_04, ["flight"]), (recording, ["flight", "runtime"])):
        res = node_reader(path)
        assert res["ok"] is True, (path, res)
        expected = {t: n for t, (_, n) in topic_summary(path).items()}
        assert {t: v["count"] for t, v in res["topics"].items()} == expected
        assert res["messages"] == sum(expected.values()) and res["ordered"] and res["metadata"] == metadata
        assert res["topics"]["foxglove/truth_pose"]["schema"] == "foxglove.PoseInFrame"
    # The same flight without message indexes is what every shipped log was: Foxglove refuses it.
    old = tmp_path / "chunk_indexes_only.mcap"
    rewrite_without_message_indexes(HORIZONTAL_04, old)
    assert chunks_without_message_indexes(old)
    res = node_reader(old)
    assert res["ok"] is False and "chunk index without message indexes" in res["error"]


# ------------------------------------------------------------------------------------- the layout file


def layout_leaves(node: object) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert isinstance(node, dict)
    return layout_leaves(node["first"]) + layout_leaves(node["second"])


def test_the_layout_opens_a_recording_with_the_3d_view_the_map_and_plots(recording: Path) -> None:
    """Every panel of the layout exists, and every topic and message path it names is in a real
    recording (3D: the paths and poses; map: the location fixes; plots: per-epoch distance vs truth,
    position vs truth, the IMU channels)."""
    layout = json.loads(LAYOUT.read_text())
    panels = layout["configById"]
    leaves = layout_leaves(layout["layout"])
    assert sorted(leaves) == sorted(panels)
    assert {p.split("!")[0] for p in leaves} == {"3D", "map", "Plot", "RosOut"}
    summary = topic_summary(recording)
    three_d = panels["3D!quadnet"]
    assert three_d["followTf"] == "enu"
    for topic in three_d["topics"]:
        assert topic in summary, topic
    assert {"foxglove/estimate_uncertainty", "foxglove/estimate_pose"} <= set(three_d["topics"])
    assert summary[panels["RosOut!quadnet"]["topicToRender"]][0] == "foxglove.Log"  # the Log panel
    map_panel = panels["map!quadnet"]
    assert map_panel["followTopic"] in summary and all(t in summary for t in map_panel["topicColors"])
    plotted = []
    for name, panel in panels.items():
        if not name.startswith("Plot!"):
            continue
        for path in panel["paths"]:
            topic, _, fields = path["value"].partition(".")
            message = CONTRACT[summary[topic][0]]()
            for field in fields.split("."):
                message = getattr(message, field)  # AttributeError: the path names no such field
            assert isinstance(message, float), path
            plotted.append(path["value"])
    assert {"position.delta_distance_m", "truth.speed_mps", "imu/1.acc.x", "imu/1.gyr.z"} <= set(plotted)


# ------------------------------------------------------------------- foxglove only when asked for


def test_the_runtime_imports_no_foxglove_package_unless_asked() -> None:
    """A replayed run without --record or --foxglove, and reading the flight logs (which carry
    foxglove/... topics), load neither foxglove-sdk nor foxglove-schemas-protobuf."""
    code = (
        "import sys, io, contextlib\n"
        "import quadnet.runtime.cli\n"
        "from quadnet.runtime.flightlog import read_flight, iter_messages\n"
        f"read_flight({str(HORIZONTAL_04)!r}); list(iter_messages({str(HORIZONTAL_04)!r}))\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        f"    rc = quadnet.runtime.cli.main(['--models', {str(need_models())!r}, '--mode', 'rda', "
        "'--replay', "
        f"{str(ROOT / 'data/flights/straight/path_01.mcap')!r}, '--max', '--quiet'])\n"
        "fox = ('foxglove', 'foxglove_schemas_protobuf')\n"
        "print(rc, sorted(m for m in sys.modules if m.split('.')[0] in fox))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "0 []", out.stdout
