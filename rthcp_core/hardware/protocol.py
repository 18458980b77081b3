"""The host <-> firmware wire protocol (docs/protocol.md is its specification).

Pure: bytes in, messages out, no I/O. A frame is

    0xA5 | type u8 | length u8 | payload (length bytes) | CRC-16/CCITT-FALSE u16 LE

with every multi-byte field little-endian and the CRC computed over the start byte,
type, length and payload. Each message type has a fixed payload size (Fault: a range),
so a corrupted length is caught before the CRC is even needed. ``StreamParser`` turns an
arbitrary byte stream into messages: it never raises on line data, never hands out a frame
whose CRC, type or length is wrong, and finds the next good frame after any garbage.
"""
from __future__ import annotations

import binascii
import enum
import math
import struct
from dataclasses import dataclass, field, fields
from typing import Union

from rthcp_core.validation import InvalidInput

PROTOCOL_VERSION = 1
START_BYTE = 0xA5
HEADER_SIZE = 3          # start, type, length
CRC_SIZE = 2
MAX_PAYLOAD = 64         # longest payload a parser accepts by default (the largest is 50)
NAME_SIZE = 16           # Hello.firmware_name, NUL-padded printable ASCII
MAX_DETAIL = 48          # Fault.detail, printable ASCII


class MsgType(enum.IntEnum):
    HELLO = 0x01
    CONFIG = 0x02
    STATE = 0x03
    COMMAND = 0x04
    FAULT = 0x05


class StatusFlag(enum.IntFlag):
    """State.flags bits, set by the firmware."""
    CONFIGURED = 1 << 0     # a valid Config has been applied
    WATCHDOG = 1 << 1       # commands stopped for watchdog_ms: output forced to 0 V
    CLAMPED = 1 << 2        # the last command exceeded max_voltage_mv and was clamped
    FAULT = 1 << 3          # a Fault was raised since the last State
    VERSION_MISMATCH = 1 << 4  # the host's Hello spoke another version; commands ignored


class FaultCode(enum.IntEnum):
    WATCHDOG = 1            # no command for watchdog_ms
    BAD_CONFIG = 2          # a Config value the firmware refuses (detail says which)
    VERSION_MISMATCH = 3    # the host's Hello has another protocol_version
    NOT_CONFIGURED = 4      # a Command arrived before a valid Config
    UNKNOWN = 0xFFFF


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor."""
    return binascii.crc_hqx(data, 0xFFFF)


# --------------------------------------------------------------------------- messages

def _check_int(cls: str, name: str, value, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise InvalidInput(f"{cls}.{name} = {value!r}: must be an integer in [{lo}, {hi}]")


def _check_text(cls: str, name: str, value, size: int) -> None:
    if not isinstance(value, str) or len(value) > size or \
            not all(" " <= ch <= "~" for ch in value):
        raise InvalidInput(f"{cls}.{name} = {value!r}: must be printable ASCII, "
                           f"at most {size} characters")


_U8, _U16, _U32, _U64 = (0, 2 ** 8 - 1), (0, 2 ** 16 - 1), (0, 2 ** 32 - 1), (0, 2 ** 64 - 1)
_I16, _I32 = (-2 ** 15, 2 ** 15 - 1), (-2 ** 31, 2 ** 31 - 1)


class _Message:
    """Validates every field against its wire range, so encode() can never emit garbage."""
    _ranges: dict[str, tuple[int, int]] = {}

    def __post_init__(self) -> None:
        for name, (lo, hi) in self._ranges.items():
            _check_int(type(self).__name__, name, getattr(self, name), lo, hi)


@dataclass(frozen=True)
class Hello(_Message):
    """Handshake, both directions. Its layout is frozen across protocol versions."""
    protocol_version: int = PROTOCOL_VERSION
    firmware_name: str = ""
    firmware_version: tuple[int, int, int] = (0, 0, 0)
    _ranges = {"protocol_version": _U8}

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_text("Hello", "firmware_name", self.firmware_name, NAME_SIZE)
        version = self.firmware_version
        if not isinstance(version, tuple) or len(version) != 3:
            raise InvalidInput(f"Hello.firmware_version = {version!r}: must be "
                               "(major, minor, patch)")
        for part in version:
            _check_int("Hello", "firmware_version", part, *_U8)


@dataclass(frozen=True)
class Config(_Message):
    """Host -> device settings; the device echoes the Config it applied."""
    counts_per_rev: int = 2048
    max_voltage_mv: int = 4000
    watchdog_ms: int = 100
    _ranges = {"counts_per_rev": _U32, "max_voltage_mv": _U16, "watchdog_ms": _U16}


@dataclass(frozen=True)
class State(_Message):
    """Device -> host, once per device tick."""
    seq: int = 0
    device_time_us: int = 0
    rotor_counts: int = 0
    pendulum_counts: int = 0
    applied_voltage_mv: int = 0
    flags: int = 0
    _ranges = {"seq": _U32, "device_time_us": _U64, "rotor_counts": _I32,
               "pendulum_counts": _I32, "applied_voltage_mv": _I16, "flags": _U16}


@dataclass(frozen=True)
class Command(_Message):
    """Host -> device: the motor voltage to hold until the next command."""
    seq: int = 0
    voltage_mv: int = 0
    _ranges = {"seq": _U32, "voltage_mv": _I16}


@dataclass(frozen=True)
class Fault(_Message):
    """Device -> host: something the firmware refused or did on its own (FaultCode)."""
    code: int = FaultCode.UNKNOWN
    detail: str = ""
    _ranges = {"code": _U16}

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_text("Fault", "detail", self.detail, MAX_DETAIL)


Message = Union[Hello, Config, State, Command, Fault]

_HELLO = struct.Struct("<BBBB16s")
_CONFIG = struct.Struct("<IHH")
_STATE = struct.Struct("<IQiihH")
_COMMAND = struct.Struct("<Ih")
_FAULT = struct.Struct("<H")

#: (min, max) payload bytes per type: anything else is refused before the CRC is checked
PAYLOAD_SIZES: dict[int, tuple[int, int]] = {
    MsgType.HELLO: (_HELLO.size, _HELLO.size),
    MsgType.CONFIG: (_CONFIG.size, _CONFIG.size),
    MsgType.STATE: (_STATE.size, _STATE.size),
    MsgType.COMMAND: (_COMMAND.size, _COMMAND.size),
    MsgType.FAULT: (_FAULT.size, _FAULT.size + MAX_DETAIL),
}
STATE_FRAME_SIZE = HEADER_SIZE + _STATE.size + CRC_SIZE
_FIELD_NAMES = {cls: tuple(f.name for f in fields(cls)) for cls in (State, Command, Config)}


def _payload(msg: Message) -> tuple[int, bytes]:
    if isinstance(msg, State):
        return MsgType.STATE, _STATE.pack(msg.seq, msg.device_time_us, msg.rotor_counts,
                                          msg.pendulum_counts, msg.applied_voltage_mv,
                                          msg.flags)
    if isinstance(msg, Command):
        return MsgType.COMMAND, _COMMAND.pack(msg.seq, msg.voltage_mv)
    if isinstance(msg, Hello):
        return MsgType.HELLO, _HELLO.pack(msg.protocol_version, *msg.firmware_version,
                                          msg.firmware_name.encode("ascii"))
    if isinstance(msg, Config):
        return MsgType.CONFIG, _CONFIG.pack(msg.counts_per_rev, msg.max_voltage_mv,
                                            msg.watchdog_ms)
    if isinstance(msg, Fault):
        return MsgType.FAULT, _FAULT.pack(msg.code) + msg.detail.encode("ascii")
    raise InvalidInput(f"encode({msg!r}): not a protocol message "
                       "(Hello, Config, State, Command or Fault)")


def encode(msg: Message) -> bytes:
    """The complete frame for ``msg``."""
    kind, payload = _payload(msg)
    body = bytes((START_BYTE, kind, len(payload))) + payload
    return body + crc16(body).to_bytes(2, "little")


def _text(raw: bytes, padded: bool) -> str:
    """Strict ASCII decode: anything encode() could not have produced is refused."""
    if padded:
        stripped = raw.rstrip(b"\0")
        if b"\0" in stripped:
            raise ValueError("NUL inside the name")
        raw = stripped
    if not all(0x20 <= b <= 0x7E for b in raw):
        raise ValueError("non-printable byte in text")
    return raw.decode("ascii")


def _unpacked(cls: type, values: tuple) -> Message:
    """A fixed-layout message straight from struct.unpack, whose formats are exactly the
    fields' wire ranges: nothing left to validate, so the per-field checks (most of the
    cost of decoding a State on the host's hot path) are skipped."""
    msg = object.__new__(cls)
    msg.__dict__.update(zip(_FIELD_NAMES[cls], values))
    return msg


def decode_payload(kind: int, payload: bytes) -> Message:
    """The message of a CRC-checked frame; ValueError/InvalidInput if it cannot be one."""
    if kind == MsgType.STATE:
        return _unpacked(State, _STATE.unpack(payload))
    if kind == MsgType.COMMAND:
        return _unpacked(Command, _COMMAND.unpack(payload))
    if kind == MsgType.HELLO:
        version, major, minor, patch, name = _HELLO.unpack(payload)
        return Hello(version, _text(name, padded=True), (major, minor, patch))
    if kind == MsgType.CONFIG:
        return _unpacked(Config, _CONFIG.unpack(payload))
    if kind == MsgType.FAULT:
        (code,) = _FAULT.unpack(payload[:_FAULT.size])
        return Fault(code, _text(payload[_FAULT.size:], padded=False))
    raise ValueError(f"unknown message type {kind}")


# --------------------------------------------------------------------------- scaling

def volts_to_mv(voltage_v: float) -> int:
    """Round to the wire's millivolts; InvalidInput if not finite or outside int16."""
    if not isinstance(voltage_v, (int, float)) or not math.isfinite(voltage_v):
        raise InvalidInput(f"voltage_v = {voltage_v!r}: must be a finite number")
    mv = int(round(voltage_v * 1000.0))
    if not _I16[0] <= mv <= _I16[1]:
        raise InvalidInput(f"voltage_v = {voltage_v!r}: outside the wire's +-32.767 V")
    return mv


def mv_to_volts(voltage_mv: int) -> float:
    return voltage_mv / 1000.0


# --------------------------------------------------------------------------- parser

@dataclass
class ParserStats:
    """What the parser saw; every rejected candidate frame increments exactly one error."""
    frames: int = 0          # good frames handed out
    bytes_in: int = 0
    skipped_bytes: int = 0   # bytes discarded while looking for the next good frame
    resyncs: int = 0         # times a good frame was found after discarded bytes
    unknown_type: int = 0
    oversize: int = 0        # declared length above max_payload
    bad_length: int = 0      # length not allowed for that type
    crc_errors: int = 0
    malformed: int = 0       # CRC good but the payload is not a valid message

    @property
    def errors(self) -> int:
        return (self.unknown_type + self.oversize + self.bad_length + self.crc_errors
                + self.malformed)

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)} | {"errors": self.errors}


@dataclass
class StreamParser:
    """Bytes from the line, in any chunking, to whole messages.

    A candidate frame is refused as soon as its header shows it cannot be valid (unknown
    type, oversize or wrong length), otherwise once its CRC fails or its payload is not a
    valid message; the parser then steps one byte past that start byte and searches again,
    so a good frame that follows garbage is found (at the latest once the bytes a false
    candidate claimed have arrived).
    """
    max_payload: int = MAX_PAYLOAD
    stats: ParserStats = field(default_factory=ParserStats)

    def __post_init__(self) -> None:
        largest = max(hi for _, hi in PAYLOAD_SIZES.values())
        _check_int("StreamParser", "max_payload", self.max_payload, largest, 255)
        self._buf = bytearray()
        self._lost = False

    def reset(self) -> None:
        """Forget buffered bytes (after a reconnect); the counters stay."""
        self._buf.clear()
        self._lost = False

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list[Message]:
        """Append ``data`` and return every message completed by it, in order.

        Never raises on any byte content; a non-bytes argument is a programming error
        and raises InvalidInput.
        """
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise InvalidInput(f"StreamParser.feed(data={type(data).__name__}): "
                               "data must be bytes")
        buf = self._buf
        buf += data
        self.stats.bytes_in += len(data)
        out: list[Message] = []
        stats = self.stats
        pos = 0
        end = len(buf)
        while True:
            start = buf.find(START_BYTE, pos)
            if start < 0:
                self._skip(end - pos)
                pos = end
                break
            if start > pos:
                self._skip(start - pos)
                pos = start
            if end - pos < 2:
                break
            kind = buf[pos + 1]
            sizes = PAYLOAD_SIZES.get(kind)
            if sizes is None:
                stats.unknown_type += 1
                self._skip(1)
                pos += 1
                continue
            if end - pos < HEADER_SIZE:
                break
            length = buf[pos + 2]
            if length > self.max_payload:
                stats.oversize += 1
                self._skip(1)
                pos += 1
                continue
            if not sizes[0] <= length <= sizes[1]:
                stats.bad_length += 1
                self._skip(1)
                pos += 1
                continue
            frame_end = pos + HEADER_SIZE + length + CRC_SIZE
            if frame_end > end:
                break
            body_end = frame_end - CRC_SIZE
            if crc16(bytes(buf[pos:body_end])) != buf[body_end] | (buf[body_end + 1] << 8):
                stats.crc_errors += 1
                self._skip(1)
                pos += 1
                continue
            try:
                msg = decode_payload(kind, bytes(buf[pos + HEADER_SIZE:body_end]))
            except (ValueError, struct.error):   # InvalidInput is a ValueError
                stats.malformed += 1              # refused like a bad CRC: a frame may hide
                self._skip(1)                     # inside it (docs/protocol.md)
                pos += 1
                continue
            out.append(msg)
            stats.frames += 1
            if self._lost:
                stats.resyncs += 1
                self._lost = False
            pos = frame_end
        del buf[:pos]
        return out

    def _skip(self, n: int) -> None:
        if n > 0:
            self.stats.skipped_bytes += n
            self._lost = True
