"""``runtime bridge``: four Movella/Xsens DOT sensors over Bluetooth Low Energy into Zenoh.

One module per stage, each importable without bleak except ``sensor``, ``bridge`` and ``command.run``:

- ``protocol``: the DOT's GATT layout, payload decoders and message-service framing (pure bytes);
- ``timebase``: one common time base for all sensors (unwrap, reboot re-base, packet counter; pure);
- ``settings``: what the command line chose, validated once;
- ``sensor``: one sensor's BLE session (bleak + bleak-retry-connector);
- ``output``: Zenoh publishers, the status message and the ``--record`` flight log;
- ``bridge``: the sensors' lifecycle (connect, sync, stream, reconnect, stop);
- ``command``: the ``runtime bridge`` subcommand.

``quadnet.runtime.bridge.emulation`` is the test and benchmark harness (fake DOTs on an emulated radio,
bumble): nothing above imports it unless ``--emulate`` asks for it.
"""
