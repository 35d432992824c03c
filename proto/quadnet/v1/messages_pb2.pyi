from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Vector3(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Quaternion(_message.Message):
    __slots__ = ("w", "x", "y", "z")
    W_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    w: float
    x: float
    y: float
    z: float
    def __init__(self, w: _Optional[float] = ..., x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class ImuSample(_message.Message):
    __slots__ = ("drone_id", "imu_id", "timestamp_ns", "sensor_time_us", "packet_counter", "acc", "gyr", "euler_deg", "quat", "mag")
    DRONE_ID_FIELD_NUMBER: _ClassVar[int]
    IMU_ID_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SENSOR_TIME_US_FIELD_NUMBER: _ClassVar[int]
    PACKET_COUNTER_FIELD_NUMBER: _ClassVar[int]
    ACC_FIELD_NUMBER: _ClassVar[int]
    GYR_FIELD_NUMBER: _ClassVar[int]
    EULER_DEG_FIELD_NUMBER: _ClassVar[int]
    QUAT_FIELD_NUMBER: _ClassVar[int]
    MAG_FIELD_NUMBER: _ClassVar[int]
    drone_id: str
    imu_id: int
    timestamp_ns: int
    sensor_time_us: int
    packet_counter: int
    acc: Vector3
    gyr: Vector3
    euler_deg: Vector3
    quat: Quaternion
    mag: Vector3
    def __init__(self, drone_id: _Optional[str] = ..., imu_id: _Optional[int] = ..., timestamp_ns: _Optional[int] = ..., sensor_time_us: _Optional[int] = ..., packet_counter: _Optional[int] = ..., acc: _Optional[_Union[Vector3, _Mapping]] = ..., gyr: _Optional[_Union[Vector3, _Mapping]] = ..., euler_deg: _Optional[_Union[Vector3, _Mapping]] = ..., quat: _Optional[_Union[Quaternion, _Mapping]] = ..., mag: _Optional[_Union[Vector3, _Mapping]] = ...) -> None: ...

class GroundTruth(_message.Message):
    __slots__ = ("timestamp_ns", "north_m", "east_m", "down_m", "height_m", "speed_mps", "heading_deg", "roll_deg", "pitch_deg", "home_distance_m", "latitude_deg", "longitude_deg", "altitude_msl_m", "velocity_ned_mps", "source_time_ms", "sensor_time_us", "horizontal_sigma_m", "vertical_sigma_m")
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    NORTH_M_FIELD_NUMBER: _ClassVar[int]
    EAST_M_FIELD_NUMBER: _ClassVar[int]
    DOWN_M_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_M_FIELD_NUMBER: _ClassVar[int]
    SPEED_MPS_FIELD_NUMBER: _ClassVar[int]
    HEADING_DEG_FIELD_NUMBER: _ClassVar[int]
    ROLL_DEG_FIELD_NUMBER: _ClassVar[int]
    PITCH_DEG_FIELD_NUMBER: _ClassVar[int]
    HOME_DISTANCE_M_FIELD_NUMBER: _ClassVar[int]
    LATITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    LONGITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    ALTITUDE_MSL_M_FIELD_NUMBER: _ClassVar[int]
    VELOCITY_NED_MPS_FIELD_NUMBER: _ClassVar[int]
    SOURCE_TIME_MS_FIELD_NUMBER: _ClassVar[int]
    SENSOR_TIME_US_FIELD_NUMBER: _ClassVar[int]
    HORIZONTAL_SIGMA_M_FIELD_NUMBER: _ClassVar[int]
    VERTICAL_SIGMA_M_FIELD_NUMBER: _ClassVar[int]
    timestamp_ns: int
    north_m: float
    east_m: float
    down_m: float
    height_m: float
    speed_mps: float
    heading_deg: float
    roll_deg: float
    pitch_deg: float
    home_distance_m: float
    latitude_deg: float
    longitude_deg: float
    altitude_msl_m: float
    velocity_ned_mps: Vector3
    source_time_ms: int
    sensor_time_us: int
    horizontal_sigma_m: float
    vertical_sigma_m: float
    def __init__(self, timestamp_ns: _Optional[int] = ..., north_m: _Optional[float] = ..., east_m: _Optional[float] = ..., down_m: _Optional[float] = ..., height_m: _Optional[float] = ..., speed_mps: _Optional[float] = ..., heading_deg: _Optional[float] = ..., roll_deg: _Optional[float] = ..., pitch_deg: _Optional[float] = ..., home_distance_m: _Optional[float] = ..., latitude_deg: _Optional[float] = ..., longitude_deg: _Optional[float] = ..., altitude_msl_m: _Optional[float] = ..., velocity_ned_mps: _Optional[_Union[Vector3, _Mapping]] = ..., source_time_ms: _Optional[int] = ..., sensor_time_us: _Optional[int] = ..., horizontal_sigma_m: _Optional[float] = ..., vertical_sigma_m: _Optional[float] = ...) -> None: ...

class PositionEstimate(_message.Message):
    __slots__ = ("drone_id", "epoch", "window_end_ns", "published_ns", "north_m", "east_m", "down_m", "delta_distance_m", "delta_height_m", "heading_deg", "mode", "imus_used", "degraded", "status", "epoch_start_s", "delta_forward_m", "delta_left_m", "delta_up_m", "delta_sigma_m", "position_sigma_m", "model", "source", "gnss_age_s", "gnss_rejected", "scale", "angle_deg", "reset_counter", "position_cov_ne_m2")
    DRONE_ID_FIELD_NUMBER: _ClassVar[int]
    EPOCH_FIELD_NUMBER: _ClassVar[int]
    WINDOW_END_NS_FIELD_NUMBER: _ClassVar[int]
    PUBLISHED_NS_FIELD_NUMBER: _ClassVar[int]
    NORTH_M_FIELD_NUMBER: _ClassVar[int]
    EAST_M_FIELD_NUMBER: _ClassVar[int]
    DOWN_M_FIELD_NUMBER: _ClassVar[int]
    DELTA_DISTANCE_M_FIELD_NUMBER: _ClassVar[int]
    DELTA_HEIGHT_M_FIELD_NUMBER: _ClassVar[int]
    HEADING_DEG_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    IMUS_USED_FIELD_NUMBER: _ClassVar[int]
    DEGRADED_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    EPOCH_START_S_FIELD_NUMBER: _ClassVar[int]
    DELTA_FORWARD_M_FIELD_NUMBER: _ClassVar[int]
    DELTA_LEFT_M_FIELD_NUMBER: _ClassVar[int]
    DELTA_UP_M_FIELD_NUMBER: _ClassVar[int]
    DELTA_SIGMA_M_FIELD_NUMBER: _ClassVar[int]
    POSITION_SIGMA_M_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    GNSS_AGE_S_FIELD_NUMBER: _ClassVar[int]
    GNSS_REJECTED_FIELD_NUMBER: _ClassVar[int]
    SCALE_FIELD_NUMBER: _ClassVar[int]
    ANGLE_DEG_FIELD_NUMBER: _ClassVar[int]
    RESET_COUNTER_FIELD_NUMBER: _ClassVar[int]
    POSITION_COV_NE_M2_FIELD_NUMBER: _ClassVar[int]
    drone_id: str
    epoch: int
    window_end_ns: int
    published_ns: int
    north_m: float
    east_m: float
    down_m: float
    delta_distance_m: float
    delta_height_m: float
    heading_deg: float
    mode: str
    imus_used: _containers.RepeatedScalarFieldContainer[int]
    degraded: bool
    status: str
    epoch_start_s: float
    delta_forward_m: float
    delta_left_m: float
    delta_up_m: float
    delta_sigma_m: Vector3
    position_sigma_m: Vector3
    model: str
    source: str
    gnss_age_s: float
    gnss_rejected: int
    scale: float
    angle_deg: float
    reset_counter: int
    position_cov_ne_m2: float
    def __init__(self, drone_id: _Optional[str] = ..., epoch: _Optional[int] = ..., window_end_ns: _Optional[int] = ..., published_ns: _Optional[int] = ..., north_m: _Optional[float] = ..., east_m: _Optional[float] = ..., down_m: _Optional[float] = ..., delta_distance_m: _Optional[float] = ..., delta_height_m: _Optional[float] = ..., heading_deg: _Optional[float] = ..., mode: _Optional[str] = ..., imus_used: _Optional[_Iterable[int]] = ..., degraded: _Optional[bool] = ..., status: _Optional[str] = ..., epoch_start_s: _Optional[float] = ..., delta_forward_m: _Optional[float] = ..., delta_left_m: _Optional[float] = ..., delta_up_m: _Optional[float] = ..., delta_sigma_m: _Optional[_Union[Vector3, _Mapping]] = ..., position_sigma_m: _Optional[_Union[Vector3, _Mapping]] = ..., model: _Optional[str] = ..., source: _Optional[str] = ..., gnss_age_s: _Optional[float] = ..., gnss_rejected: _Optional[int] = ..., scale: _Optional[float] = ..., angle_deg: _Optional[float] = ..., reset_counter: _Optional[int] = ..., position_cov_ne_m2: _Optional[float] = ...) -> None: ...

class DroneStatus(_message.Message):
    __slots__ = ("drone_id", "published_ns", "epoch", "status", "silent_s", "imu_samples", "dropped")
    class DroppedEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    DRONE_ID_FIELD_NUMBER: _ClassVar[int]
    PUBLISHED_NS_FIELD_NUMBER: _ClassVar[int]
    EPOCH_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    SILENT_S_FIELD_NUMBER: _ClassVar[int]
    IMU_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    DROPPED_FIELD_NUMBER: _ClassVar[int]
    drone_id: str
    published_ns: int
    epoch: int
    status: str
    silent_s: float
    imu_samples: int
    dropped: _containers.ScalarMap[str, int]
    def __init__(self, drone_id: _Optional[str] = ..., published_ns: _Optional[int] = ..., epoch: _Optional[int] = ..., status: _Optional[str] = ..., silent_s: _Optional[float] = ..., imu_samples: _Optional[int] = ..., dropped: _Optional[_Mapping[str, int]] = ...) -> None: ...

class BridgeStatus(_message.Message):
    __slots__ = ("drone_id", "timestamp_ns", "sensors", "state")
    DRONE_ID_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SENSORS_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    drone_id: str
    timestamp_ns: int
    sensors: _containers.RepeatedCompositeFieldContainer[BridgeSensorStatus]
    state: str
    def __init__(self, drone_id: _Optional[str] = ..., timestamp_ns: _Optional[int] = ..., sensors: _Optional[_Iterable[_Union[BridgeSensorStatus, _Mapping]]] = ..., state: _Optional[str] = ...) -> None: ...

class BridgeSensorStatus(_message.Message):
    __slots__ = ("imu_id", "address", "state", "connected", "rate_hz", "samples", "gaps", "battery_percent", "charging", "low_battery", "payload", "mtu", "synced", "reconnects", "clock_breaks", "duplicates", "truncated", "firmware", "detail")
    class State(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        STATE_UNSPECIFIED: _ClassVar[BridgeSensorStatus.State]
        STATE_CONNECTING: _ClassVar[BridgeSensorStatus.State]
        STATE_STREAMING: _ClassVar[BridgeSensorStatus.State]
        STATE_RECONNECTING: _ClassVar[BridgeSensorStatus.State]
        STATE_POWERED_OFF: _ClassVar[BridgeSensorStatus.State]
        STATE_FAILED: _ClassVar[BridgeSensorStatus.State]
        STATE_STOPPED: _ClassVar[BridgeSensorStatus.State]
    STATE_UNSPECIFIED: BridgeSensorStatus.State
    STATE_CONNECTING: BridgeSensorStatus.State
    STATE_STREAMING: BridgeSensorStatus.State
    STATE_RECONNECTING: BridgeSensorStatus.State
    STATE_POWERED_OFF: BridgeSensorStatus.State
    STATE_FAILED: BridgeSensorStatus.State
    STATE_STOPPED: BridgeSensorStatus.State
    IMU_ID_FIELD_NUMBER: _ClassVar[int]
    ADDRESS_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    CONNECTED_FIELD_NUMBER: _ClassVar[int]
    RATE_HZ_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    GAPS_FIELD_NUMBER: _ClassVar[int]
    BATTERY_PERCENT_FIELD_NUMBER: _ClassVar[int]
    CHARGING_FIELD_NUMBER: _ClassVar[int]
    LOW_BATTERY_FIELD_NUMBER: _ClassVar[int]
    PAYLOAD_FIELD_NUMBER: _ClassVar[int]
    MTU_FIELD_NUMBER: _ClassVar[int]
    SYNCED_FIELD_NUMBER: _ClassVar[int]
    RECONNECTS_FIELD_NUMBER: _ClassVar[int]
    CLOCK_BREAKS_FIELD_NUMBER: _ClassVar[int]
    DUPLICATES_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    FIRMWARE_FIELD_NUMBER: _ClassVar[int]
    DETAIL_FIELD_NUMBER: _ClassVar[int]
    imu_id: int
    address: str
    state: BridgeSensorStatus.State
    connected: bool
    rate_hz: float
    samples: int
    gaps: int
    battery_percent: int
    charging: bool
    low_battery: bool
    payload: str
    mtu: int
    synced: bool
    reconnects: int
    clock_breaks: int
    duplicates: int
    truncated: int
    firmware: str
    detail: str
    def __init__(self, imu_id: _Optional[int] = ..., address: _Optional[str] = ..., state: _Optional[_Union[BridgeSensorStatus.State, str]] = ..., connected: _Optional[bool] = ..., rate_hz: _Optional[float] = ..., samples: _Optional[int] = ..., gaps: _Optional[int] = ..., battery_percent: _Optional[int] = ..., charging: _Optional[bool] = ..., low_battery: _Optional[bool] = ..., payload: _Optional[str] = ..., mtu: _Optional[int] = ..., synced: _Optional[bool] = ..., reconnects: _Optional[int] = ..., clock_breaks: _Optional[int] = ..., duplicates: _Optional[int] = ..., truncated: _Optional[int] = ..., firmware: _Optional[str] = ..., detail: _Optional[str] = ...) -> None: ...

class MavlinkStatus(_message.Message):
    __slots__ = ("drone_id", "timestamp_ns", "state", "connection", "autopilot_system_id", "autopilot_component_id", "autopilot", "heartbeat_age_s", "reconnects", "fixes_received", "fixes_published", "fixes_dropped", "estimates_received", "estimates_sent", "estimates_dropped", "bad_data", "foreign_messages", "home_latitude_deg", "home_longitude_deg", "home_altitude_msl_m", "output", "reset_counter", "detail", "poses_between_sent")
    class FixesDroppedEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    class EstimatesDroppedEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    DRONE_ID_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    CONNECTION_FIELD_NUMBER: _ClassVar[int]
    AUTOPILOT_SYSTEM_ID_FIELD_NUMBER: _ClassVar[int]
    AUTOPILOT_COMPONENT_ID_FIELD_NUMBER: _ClassVar[int]
    AUTOPILOT_FIELD_NUMBER: _ClassVar[int]
    HEARTBEAT_AGE_S_FIELD_NUMBER: _ClassVar[int]
    RECONNECTS_FIELD_NUMBER: _ClassVar[int]
    FIXES_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    FIXES_PUBLISHED_FIELD_NUMBER: _ClassVar[int]
    FIXES_DROPPED_FIELD_NUMBER: _ClassVar[int]
    ESTIMATES_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    ESTIMATES_SENT_FIELD_NUMBER: _ClassVar[int]
    ESTIMATES_DROPPED_FIELD_NUMBER: _ClassVar[int]
    BAD_DATA_FIELD_NUMBER: _ClassVar[int]
    FOREIGN_MESSAGES_FIELD_NUMBER: _ClassVar[int]
    HOME_LATITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    HOME_LONGITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    HOME_ALTITUDE_MSL_M_FIELD_NUMBER: _ClassVar[int]
    OUTPUT_FIELD_NUMBER: _ClassVar[int]
    RESET_COUNTER_FIELD_NUMBER: _ClassVar[int]
    DETAIL_FIELD_NUMBER: _ClassVar[int]
    POSES_BETWEEN_SENT_FIELD_NUMBER: _ClassVar[int]
    drone_id: str
    timestamp_ns: int
    state: str
    connection: str
    autopilot_system_id: int
    autopilot_component_id: int
    autopilot: str
    heartbeat_age_s: float
    reconnects: int
    fixes_received: int
    fixes_published: int
    fixes_dropped: _containers.ScalarMap[str, int]
    estimates_received: int
    estimates_sent: int
    estimates_dropped: _containers.ScalarMap[str, int]
    bad_data: int
    foreign_messages: int
    home_latitude_deg: float
    home_longitude_deg: float
    home_altitude_msl_m: float
    output: str
    reset_counter: int
    detail: str
    poses_between_sent: int
    def __init__(self, drone_id: _Optional[str] = ..., timestamp_ns: _Optional[int] = ..., state: _Optional[str] = ..., connection: _Optional[str] = ..., autopilot_system_id: _Optional[int] = ..., autopilot_component_id: _Optional[int] = ..., autopilot: _Optional[str] = ..., heartbeat_age_s: _Optional[float] = ..., reconnects: _Optional[int] = ..., fixes_received: _Optional[int] = ..., fixes_published: _Optional[int] = ..., fixes_dropped: _Optional[_Mapping[str, int]] = ..., estimates_received: _Optional[int] = ..., estimates_sent: _Optional[int] = ..., estimates_dropped: _Optional[_Mapping[str, int]] = ..., bad_data: _Optional[int] = ..., foreign_messages: _Optional[int] = ..., home_latitude_deg: _Optional[float] = ..., home_longitude_deg: _Optional[float] = ..., home_altitude_msl_m: _Optional[float] = ..., output: _Optional[str] = ..., reset_counter: _Optional[int] = ..., detail: _Optional[str] = ..., poses_between_sent: _Optional[int] = ...) -> None: ...

class ImuBatch(_message.Message):
    __slots__ = ("drone_id", "imu_id", "timestamp_ns", "sensor_time_us", "packet_counter", "acc", "gyr", "euler_deg", "quat", "mag")
    DRONE_ID_FIELD_NUMBER: _ClassVar[int]
    IMU_ID_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SENSOR_TIME_US_FIELD_NUMBER: _ClassVar[int]
    PACKET_COUNTER_FIELD_NUMBER: _ClassVar[int]
    ACC_FIELD_NUMBER: _ClassVar[int]
    GYR_FIELD_NUMBER: _ClassVar[int]
    EULER_DEG_FIELD_NUMBER: _ClassVar[int]
    QUAT_FIELD_NUMBER: _ClassVar[int]
    MAG_FIELD_NUMBER: _ClassVar[int]
    drone_id: str
    imu_id: int
    timestamp_ns: _containers.RepeatedScalarFieldContainer[int]
    sensor_time_us: _containers.RepeatedScalarFieldContainer[int]
    packet_counter: _containers.RepeatedScalarFieldContainer[int]
    acc: _containers.RepeatedScalarFieldContainer[float]
    gyr: _containers.RepeatedScalarFieldContainer[float]
    euler_deg: _containers.RepeatedScalarFieldContainer[float]
    quat: _containers.RepeatedScalarFieldContainer[float]
    mag: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, drone_id: _Optional[str] = ..., imu_id: _Optional[int] = ..., timestamp_ns: _Optional[_Iterable[int]] = ..., sensor_time_us: _Optional[_Iterable[int]] = ..., packet_counter: _Optional[_Iterable[int]] = ..., acc: _Optional[_Iterable[float]] = ..., gyr: _Optional[_Iterable[float]] = ..., euler_deg: _Optional[_Iterable[float]] = ..., quat: _Optional[_Iterable[float]] = ..., mag: _Optional[_Iterable[float]] = ...) -> None: ...
