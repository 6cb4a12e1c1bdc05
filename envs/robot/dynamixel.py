"""Dynamixel Protocol 2.0 on a serial port: packets, their CRC, and a bus that pings, writes,
sync-writes and sync-reads.

A packet is the header FF FF FD 00, the servo id, a 2-byte little-endian length (the bytes after
it: instruction, parameters and CRC), the instruction, its parameters and a CRC-16 (polynomial
0x8005, initial value 0, no reflection) over everything before it. Wherever FF FF FD appears after
the header, an FD is stuffed after it, and the length counts the stuffed bytes.

The SDK's `PortHandler` opens its own `serial.Serial` and takes no other port, so the packets are
built here, on any object with the `PortHandler` methods `writePort`, `readPort`, `clearPort` and
`closePort`: the SDK's `PortHandler` on a robot, a fake in the tests.
"""

from __future__ import annotations

import struct
import time
from typing import NamedTuple, Protocol

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
PING, READ, WRITE, STATUS, SYNC_READ, SYNC_WRITE = 0x01, 0x02, 0x03, 0x55, 0x82, 0x83

# The error numbers of a status packet's error byte (bit 7 is the hardware alert flag).
ERRORS = {
    1: "result fail",
    2: "instruction error",
    3: "CRC error",
    4: "data range error",
    5: "data length error",
    6: "data limit error",
    7: "access error",
}
HARDWARE_ALERT = 0x80


class DynamixelError(RuntimeError):
    """A packet that is malformed, missing, or reports an error."""


class Port(Protocol):
    """What the bus needs of a serial port: the SDK `PortHandler` methods it uses."""

    def writePort(self, packet: bytes) -> int: ...  # noqa: N802 - the SDK's names

    def readPort(self, length: int) -> bytes: ...  # noqa: N802

    def clearPort(self) -> None: ...  # noqa: N802

    def closePort(self) -> None: ...  # noqa: N802


class Status(NamedTuple):
    id: int
    error: int
    params: bytes


def crc16(data: bytes) -> int:
    """CRC-16 of Protocol 2.0: polynomial 0x8005, initial value 0, MSB first."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """`body` with an FD inserted after every FF FF FD, so that no header appears inside a packet."""
    out = bytearray()
    for byte in body:
        out.append(byte)
        if out[-3:] == b"\xff\xff\xfd":
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """The inverse of `stuff`: drop the FD that follows every FF FF FD."""
    out, i = bytearray(), 0
    while i < len(body):
        out.append(body[i])
        if out[-3:] == b"\xff\xff\xfd" and i + 1 < len(body) and body[i + 1] == 0xFD:
            i += 1
        i += 1
    return bytes(out)


def packet(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    """An instruction (or status) packet: header, id, length, stuffed instruction and params, CRC."""
    body = stuff(bytes([instruction]) + params)
    head = HEADER + bytes([servo_id]) + struct.pack("<H", len(body) + 2)
    return head + body + struct.pack("<H", crc16(head + body))


def parse_status(raw: bytes) -> Status:
    """The id, error byte and parameters of one whole status packet; a bad frame or CRC raises."""
    if len(raw) < 11 or raw[:4] != HEADER:
        raise DynamixelError(f"not a status packet: {raw.hex(' ')}")
    (length,) = struct.unpack_from("<H", raw, 5)
    if len(raw) != 7 + length:
        raise DynamixelError(f"status packet of {len(raw)} bytes declares length {length}: {raw.hex(' ')}")
    (crc,) = struct.unpack_from("<H", raw, len(raw) - 2)
    if crc != crc16(raw[:-2]):
        raise DynamixelError(f"status packet with a bad CRC: {raw.hex(' ')}")
    body = unstuff(raw[7:-2])
    if body[0] != STATUS:
        raise DynamixelError(f"expected a status packet (0x55), got instruction {body[0]:#04x}")
    return Status(raw[4], body[1], body[2:])


def sync_write_params(address: int, size: int, values: dict[int, int]) -> bytes:
    """Sync Write parameters: start address, data size, then each id and its value (little-endian)."""
    head = struct.pack("<HH", address, size)
    return head + b"".join(bytes([i]) + value.to_bytes(size, "little", signed=value < 0) for i, value in values.items())


def sync_read_params(address: int, size: int, ids: tuple[int, ...]) -> bytes:
    return struct.pack("<HH", address, size) + bytes(ids)


def check_status(status: Status, servo_id: int) -> Status:
    """`status`, if it is servo `servo_id`'s and reports no error."""
    if status.id != servo_id:
        raise DynamixelError(f"expected a status packet from servo {servo_id}, got one from servo {status.id}")
    number = status.error & ~HARDWARE_ALERT
    if number:
        raise DynamixelError(f"servo {servo_id} reports {ERRORS.get(number, f'error {number}')}")
    if status.error & HARDWARE_ALERT:
        # Overload, overheating or a voltage fault: the servo has switched its torque off.
        raise DynamixelError(f"servo {servo_id} raises its hardware alert (read its Hardware Error Status)")
    return status


class Bus:
    """Servos on one port. `timeout` is how long a status packet may take to arrive (seconds)."""

    def __init__(self, port: Port, timeout: float = 0.05):
        self.port, self.timeout = port, timeout

    def _send(self, servo_id: int, instruction: int, params: bytes = b"") -> None:
        self.port.clearPort()  # a late answer to an earlier packet must not pass for this one's
        self.port.writePort(packet(servo_id, instruction, params))

    def _read_exactly(self, size: int, deadline: float, servo_id: int) -> bytes:
        data = b""
        while len(data) < size:
            data += bytes(self.port.readPort(size - len(data)))
            if len(data) < size and time.monotonic() > deadline:
                raise DynamixelError(f"no answer from servo {servo_id} within {self.timeout * 1000:.0f} ms")
        return data

    def _receive(self, servo_id: int) -> Status:
        deadline = time.monotonic() + self.timeout
        head = self._read_exactly(7, deadline, servo_id)
        # A byte lost on the line shifts the frame: slide to the next header.
        while head[:4] != HEADER:
            head = head[1:] + self._read_exactly(1, deadline, servo_id)
        (length,) = struct.unpack_from("<H", head, 5)
        return check_status(parse_status(head + self._read_exactly(length, deadline, servo_id)), servo_id)

    def ping(self, servo_id: int) -> bool:
        """Whether servo `servo_id` answers."""
        self._send(servo_id, PING)
        try:
            self._receive(servo_id)
        except DynamixelError:
            return False
        return True

    def write(self, servo_id: int, address: int, data: bytes) -> None:
        self._send(servo_id, WRITE, struct.pack("<H", address) + data)
        self._receive(servo_id)

    def sync_write(self, address: int, size: int, values: dict[int, int]) -> None:
        """One broadcast packet that writes `size` bytes at `address` of every servo in `values`;
        servos do not answer it."""
        self._send(BROADCAST_ID, SYNC_WRITE, sync_write_params(address, size, values))

    def sync_read(self, address: int, size: int, ids: tuple[int, ...]) -> dict[int, int]:
        """`size` bytes at `address` of each servo of `ids`, which answer in that order, as signed
        integers (the present position of a servo past its zero, in multi-turn modes, is negative)."""
        self._send(BROADCAST_ID, SYNC_READ, sync_read_params(address, size, ids))
        values = {}
        for servo_id in ids:
            params = self._receive(servo_id).params
            if len(params) != size:
                raise DynamixelError(f"servo {servo_id} answered {len(params)} bytes, expected {size}")
            values[servo_id] = int.from_bytes(params, "little", signed=True)
        return values
