"""``runtime mavlink``: the companion process between the runtime and the drone's flight controller.

In: the autopilot's GNSS (``GPS_RAW_INT``, ``GPS2_RAW``) as fixes on ``quadnet/{drone}/truth``; out: each
``PositionEstimate`` as MAVLink ``ODOMETRY`` (or ``VISION_POSITION_ESTIMATE``) to the autopilot, whose EKF
fuses it when GNSS is gone. One module a concern: ``settings``, ``geodesy`` (home and NED), ``fixes`` (the
GNSS boundary), ``odometry`` (estimate -> message fields), ``transport`` (the connection strings' sockets and
serial ports), ``link`` (MAVLink framing, heartbeats, liveness), ``service`` (the loop and Zenoh),
``command`` (the command line); ``emulation`` an autopilot made with pymavlink for the tests and the round
trip measurement. Needs the ``mavlink`` extra (pymavlink, pymap3d, pyserial).
"""
