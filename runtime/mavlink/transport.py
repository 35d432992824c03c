"""The connection strings pymavlink users know, as sockets and serial ports: bytes in and out, nothing more.

``udpin:HOST:PORT`` (also ``udp:`` and a bare ``HOST:PORT``, as pymavlink reads them) binds and answers
the autopilot's address (the link names it once the autopilot's heartbeat came from it, so a stranger
sending garbage to the port never gets the estimates); ``udpout:HOST:PORT`` sends there and reads the
answers; ``tcp:HOST:PORT`` connects; ``tcpin:HOST:PORT`` listens for one autopilot (a new connection
replaces the old: the autopilot reconnecting after a drop wins); anything else is a serial device,
``DEVICE[,BAUD]``. A UDP datagram is parsed on its own (MAVLink sends whole frames per datagram), so a
garbage datagram can never swallow the next valid frame, as it would in one byte stream. Reads never block;
a stream that closes raises ``LinkClosed`` and the link reopens it.
"""

from __future__ import annotations

import errno
import socket
from collections.abc import Callable
from dataclasses import dataclass

from quadnet.runtime.core.errors import QuadnetError

UDP_MAX_BYTES = 65_535
STREAM_READ_BYTES = 16_384
# A stream write that cannot go out within this long is dropped (counted): the loop never waits longer.
WRITE_TIMEOUT_S = 0.05


class LinkClosed(Exception):
    """The transport is gone (a stream's peer closed it, a serial device vanished): reopen it."""


@dataclass(frozen=True)
class Endpoint:
    kind: str  # udpin, udpout, tcp, tcpin, serial
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    @property
    def datagrams(self) -> bool:
        return self.kind in ("udpin", "udpout")

    @property
    def binds(self) -> bool:
        """Failing to open it is the user's error (a port in use), not an autopilot not there yet."""
        return self.kind in ("udpin", "tcpin")


def parse_connection(text: str, baud: int) -> Endpoint:
    text = text.strip()
    for prefix, kind in (
        ("udpin:", "udpin"),
        ("udpout:", "udpout"),
        ("udp:", "udpin"),
        ("tcpin:", "tcpin"),
        ("tcp:", "tcp"),
    ):
        if text.startswith(prefix):
            return _host_port(kind, text[len(prefix) :], text)
    if text.startswith(("udpbcast:", "mcast:", "ws:", "wss:", "wsserver:", "uds:", "unix:")):
        raise QuadnetError(
            f"connection {text!r}: use udpin:, udpout:, tcp:, tcpin: or a serial DEVICE[,BAUD]"
        )
    device, _, rate = text.partition(",")
    if ":" in device and not device.startswith("/"):
        return _host_port("udpin", device, text)  # pymavlink: HOST:PORT is a UDP input
    if rate:
        if not rate.isdigit():
            raise QuadnetError(f"connection {text!r}: the baud rate after the comma must be a number")
        baud = int(rate)
    if not 50 <= baud <= 10_000_000:
        raise QuadnetError(f"connection {text!r}: baud {baud} is no serial rate")
    return Endpoint("serial", device=device, baud=baud)


def _host_port(kind: str, rest: str, text: str) -> Endpoint:
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65_536:
        raise QuadnetError(f"connection {text!r}: expected {kind}:HOST:PORT, e.g. {kind}:127.0.0.1:14540")
    return Endpoint(kind, host=host, port=int(port))


class Transport:
    """Bytes in and out of one endpoint; subclasses for each kind."""

    def filenos(self) -> list[int]:
        raise NotImplementedError

    def read(self) -> list[tuple[bytes, object]]:
        """What arrived, never blocking: (datagram, sender address) or (stream chunk, None)."""
        raise NotImplementedError

    def write(self, data: bytes) -> bool:
        """False: not sent (no destination yet, a full buffer)."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def answer(self, address: object) -> None:
        """UDP in: send to this address from now on."""


class _Udp(Transport):
    def __init__(self, endpoint: Endpoint) -> None:
        family_info = socket.getaddrinfo(endpoint.host, endpoint.port, type=socket.SOCK_DGRAM)
        family, _, _, _, address = family_info[0]
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.destination: object = None
        if endpoint.kind == "udpin":
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind(address)
        else:
            self.destination = address

    def filenos(self) -> list[int]:
        return [self.sock.fileno()]

    def read(self) -> list[tuple[bytes, object]]:
        out = []
        for _ in range(256):  # bounded per call: the loop also has estimates to send
            try:
                data, sender = self.sock.recvfrom(UDP_MAX_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:  # an ICMP answer to an earlier send: nobody there yet
                continue
            out.append((data, sender))
        return out

    def answer(self, address: object) -> None:
        self.destination = address

    def write(self, data: bytes) -> bool:
        if self.destination is None:
            return False
        try:
            self.sock.sendto(data, self.destination)
        except (BlockingIOError, ConnectionRefusedError, InterruptedError):
            return False
        except OSError as exc:  # unreachable network, a vanished interface: the datagram is lost
            if exc.errno in (errno.ENETUNREACH, errno.EHOSTUNREACH, errno.EADDRNOTAVAIL, errno.ENETDOWN):
                return False
            raise
        return True

    def close(self) -> None:
        self.sock.close()


class _TcpClient(Transport):
    def __init__(self, endpoint: Endpoint) -> None:
        self.sock = socket.create_connection((endpoint.host, endpoint.port), timeout=1.0)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.setblocking(False)

    def filenos(self) -> list[int]:
        return [self.sock.fileno()]

    def read(self) -> list[tuple[bytes, object]]:
        return _read_stream(self.sock)

    def write(self, data: bytes) -> bool:
        return _write_stream(self.sock, data)

    def close(self) -> None:
        self.sock.close()


class _TcpServer(Transport):
    def __init__(self, endpoint: Endpoint) -> None:
        self.listener = socket.create_server((endpoint.host, endpoint.port), reuse_port=False)
        self.listener.setblocking(False)
        self.sock: socket.socket | None = None

    def filenos(self) -> list[int]:
        return [self.listener.fileno()] + ([self.sock.fileno()] if self.sock is not None else [])

    def read(self) -> list[tuple[bytes, object]]:
        try:
            sock, _ = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            pass
        else:
            if self.sock is not None:
                self.sock.close()
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.setblocking(False)
            self.sock = sock
        if self.sock is None:
            return []
        try:
            return _read_stream(self.sock)
        except LinkClosed:
            self.sock.close()
            self.sock = None  # listening on: the autopilot connects again
            return []

    def write(self, data: bytes) -> bool:
        if self.sock is None:
            return False
        try:
            return _write_stream(self.sock, data)
        except LinkClosed:
            self.sock.close()
            self.sock = None
            return False

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        self.listener.close()


class _Serial(Transport):
    def __init__(self, endpoint: Endpoint) -> None:
        import serial  # pyserial, the mavlink extra

        self._errors: tuple[type[BaseException], ...] = (serial.SerialException, OSError)
        self.port = serial.Serial(endpoint.device, endpoint.baud, timeout=0, write_timeout=WRITE_TIMEOUT_S)

    def filenos(self) -> list[int]:
        return [self.port.fileno()]

    def read(self) -> list[tuple[bytes, object]]:
        try:
            waiting = self.port.in_waiting
            data = self.port.read(min(max(waiting, 1), STREAM_READ_BYTES))
        except self._errors as exc:
            raise LinkClosed(f"serial port: {exc}") from exc
        return [(data, None)] if data else []

    def write(self, data: bytes) -> bool:
        try:
            return self.port.write(data) == len(data)
        except self._errors as exc:
            if type(exc).__name__ == "SerialTimeoutException":
                return False
            raise LinkClosed(f"serial port: {exc}") from exc

    def close(self) -> None:
        self.port.close()


def _read_stream(sock: socket.socket) -> list[tuple[bytes, object]]:
    try:
        data = sock.recv(STREAM_READ_BYTES)
    except (BlockingIOError, InterruptedError):
        return []
    except OSError as exc:
        raise LinkClosed(f"{exc.strerror or exc}") from exc
    if not data:
        raise LinkClosed("closed by the autopilot")
    return [(data, None)]


def _write_stream(sock: socket.socket, data: bytes) -> bool:
    try:
        sent = sock.send(data)
    except (BlockingIOError, InterruptedError):
        return False
    except OSError as exc:
        raise LinkClosed(f"{exc.strerror or exc}") from exc
    if sent == len(data):
        return True
    # A partial frame: finish it (a frame cut short would cost the autopilot the next one too).
    sock.settimeout(WRITE_TIMEOUT_S)
    try:
        sock.sendall(data[sent:])
    except TimeoutError:
        return False
    except OSError as exc:
        raise LinkClosed(f"{exc.strerror or exc}") from exc
    finally:
        sock.setblocking(False)
    return True


OPENERS: dict[str, Callable[[Endpoint], Transport]] = {
    "udpin": _Udp,
    "udpout": _Udp,
    "tcp": _TcpClient,
    "tcpin": _TcpServer,
    "serial": _Serial,
}


def open_transport(endpoint: Endpoint) -> Transport:
    """Raises OSError (and pyserial's SerialException, an OSError) when it cannot open."""
    return OPENERS[endpoint.kind](endpoint)
