"""The committed protobuf gencode is what grpcio-tools' protoc makes of the committed .proto sources."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from quadnet.contract.messages_pb2 import GroundTruth, ImuSample, PositionEstimate
from quadnet.runtime.core import topics as contract

ROOT = Path(__file__).resolve().parents[1]
PROTO_DIR = ROOT / "proto"
SOURCES = sorted(PROTO_DIR.glob("quadnet/v1/*.proto"))


def test_gencode_is_reproducible(tmp_path: Path) -> None:
    pytest.importorskip("grpc_tools")
    assert SOURCES, "no .proto sources under proto/quadnet/v1"
    cmd = [
        sys.executable,
        "-m",
        "grpc_tools.protoc",
        f"-I{PROTO_DIR}",
        f"--python_out={tmp_path}",
        f"--pyi_out={tmp_path}",
        *[str(s.relative_to(PROTO_DIR)) for s in SOURCES],
    ]
    subprocess.run(cmd, check=True, cwd=PROTO_DIR)
    generated = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*_pb2.py*"))
    assert generated, "protoc generated nothing"
    for rel in generated:
        committed = PROTO_DIR / rel
        assert committed.exists(), f"{rel} is generated but not committed"
        assert committed.read_bytes() == (tmp_path / rel).read_bytes(), (
            f"{rel} differs from protoc's output: regenerate with "
            "python -m grpc_tools.protoc -Iproto --python_out=proto --pyi_out=proto proto/quadnet/v1/*.proto"
        )


def test_binding_field_names() -> None:
    imu = {f.name for f in ImuSample.DESCRIPTOR.fields}
    assert {
        "drone_id",
        "imu_id",
        "timestamp_ns",
        "sensor_time_us",
        "packet_counter",
        "acc",
        "gyr",
        "euler_deg",
        "quat",
        "mag",
    } <= imu
    truth = {f.name for f in GroundTruth.DESCRIPTOR.fields}
    assert {
        "timestamp_ns",
        "north_m",
        "east_m",
        "down_m",
        "height_m",
        "speed_mps",
        "heading_deg",
        "roll_deg",
        "pitch_deg",
    } <= truth
    est = {f.name for f in PositionEstimate.DESCRIPTOR.fields}
    assert {
        "drone_id",
        "epoch",
        "window_end_ns",
        "published_ns",
        "north_m",
        "east_m",
        "down_m",
        "delta_distance_m",
        "delta_height_m",
        "heading_deg",
        "mode",
        "imus_used",
        "degraded",
        "status",
    } <= est
    for optional in ("euler_deg", "quat", "mag"):
        assert ImuSample.DESCRIPTOR.fields_by_name[optional].has_presence


def test_keys_and_topics() -> None:
    assert contract.key("drone7", contract.imu_topic(3)) == "quadnet/drone7/imu/3"
    assert contract.imu_id_from_topic("imu/4") == 4
    assert contract.imu_id_from_topic("imu/0") is None
    assert contract.imu_id_from_topic("imu/x") is None
    assert contract.imu_id_from_topic("truth") is None
    assert contract.schema_name(PositionEstimate) == "quadnet.v1.PositionEstimate"
    assert contract.ENCODING == "application/protobuf"
