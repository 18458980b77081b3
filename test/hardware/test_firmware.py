"""The C reference firmware (firmware/) against the Python side of the protocol.

Conformance through ctypes on the core built as a shared library: CRC, the encoder byte for
byte against protocol.encode, the streaming parser frame for frame against
protocol.StreamParser on random and damaged streams, and the device's state machine
against the emulator's rules. End to end: the host build on a pseudo-terminal, driven by
the real SerialBackend. Everything is compiled into a temporary folder with ``cc``; without
a C compiler the module is skipped.
"""
import ctypes
import shutil
import subprocess
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rthcp_core.config import SerialConfig
from rthcp_core.hardware import protocol as proto
from rthcp_core.hardware.backend import ProtocolVersionError
from rthcp_core.hardware.emulator import HARDWARE_MAX_MV, _config_problem
from rthcp_core.hardware.protocol import (Command, Config, Fault, FaultCode, Hello, State,
                                          StatusFlag, StreamParser, encode)
from rthcp_core.hardware.serial_backend import SerialBackend

from serial_helpers import stream

CC = shutil.which("cc")
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler ('cc' not on PATH): "
                                "the C firmware in firmware/ cannot be built and tested")

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"
CFLAGS = ["-std=c99", "-O1", "-Wall", "-Wextra", "-pedantic", "-Werror"]
PROPS = settings(derandomize=True, deadline=None, max_examples=150)
# Real 50 Hz clocks over a pty on a loaded 2-core machine can miss a deadline once; a real
# defect fails all three tries (as test_emulator.py).
REALTIME = pytest.mark.flaky(reruns=2)


# --------------------------------------------------------------------------- the build

@pytest.fixture(scope="module")
def build(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("firmware")
    core = str(FIRMWARE / "rthcp_device.c")
    for cmd in ([CC, *CFLAGS, "-shared", "-fPIC", "-o", str(out / "librthcp_device.so"), core],
                [CC, *CFLAGS, "-o", str(out / "rthcp_pty_device"),
                 str(FIRMWARE / "host" / "rthcp_pty_device.c"), core]):
        done = subprocess.run(cmd, capture_output=True, text=True)
        assert done.returncode == 0, f"{' '.join(cmd)}\n{done.stderr}"
    return out


class CHello(ctypes.Structure):
    _fields_ = [("protocol_version", ctypes.c_uint8), ("firmware_version", ctypes.c_uint8 * 3),
                ("firmware_name", ctypes.c_char * 17)]


class CConfig(ctypes.Structure):
    _fields_ = [("counts_per_rev", ctypes.c_uint32), ("max_voltage_mv", ctypes.c_uint16),
                ("watchdog_ms", ctypes.c_uint16)]


class CState(ctypes.Structure):
    _fields_ = [("seq", ctypes.c_uint32), ("device_time_us", ctypes.c_uint64),
                ("rotor_counts", ctypes.c_int32), ("pendulum_counts", ctypes.c_int32),
                ("applied_voltage_mv", ctypes.c_int16), ("flags", ctypes.c_uint16)]


class CCommand(ctypes.Structure):
    _fields_ = [("seq", ctypes.c_uint32), ("voltage_mv", ctypes.c_int16)]


class CFault(ctypes.Structure):
    _fields_ = [("code", ctypes.c_uint16), ("detail", ctypes.c_char * 49)]


class CAs(ctypes.Union):
    _fields_ = [("hello", CHello), ("config", CConfig), ("state", CState),
                ("command", CCommand), ("fault", CFault)]


class CMsg(ctypes.Structure):
    _fields_ = [("type", ctypes.c_uint8), ("as_", CAs)]


class CInfo(ctypes.Structure):
    _fields_ = [("protocol_version", ctypes.c_uint8), ("firmware_version", ctypes.c_uint8 * 3),
                ("firmware_name", ctypes.c_char_p), ("hardware_max_mv", ctypes.c_uint16)]


ON_MESSAGE = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.POINTER(CMsg))
WRITE = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint8), ctypes.c_size_t)
MAX_FRAME = 55   # RTHCP_MAX_FRAME


@pytest.fixture(scope="module")
def lib(build):
    lib = ctypes.CDLL(str(build / "librthcp_device.so"))
    lib.rthcp_crc16.restype = ctypes.c_uint16
    lib.rthcp_crc16.argtypes = [ctypes.c_char_p, ctypes.c_size_t]
    lib.rthcp_encode.restype = ctypes.c_size_t
    lib.rthcp_encode.argtypes = [ctypes.POINTER(CMsg), ctypes.c_char_p]
    lib.rthcp_parser_feed.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t,
                                      ON_MESSAGE, ctypes.c_void_p]
    lib.rthcp_parser_init.argtypes = [ctypes.c_void_p]
    lib.rthcp_device_size.restype = ctypes.c_size_t
    lib.rthcp_device_init.argtypes = [ctypes.c_void_p, ctypes.POINTER(CInfo), WRITE,
                                      ctypes.c_void_p]
    lib.rthcp_device_receive.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t,
                                         ctypes.c_uint64]
    lib.rthcp_device_tick.restype = ctypes.c_int16
    lib.rthcp_device_tick.argtypes = [ctypes.c_void_p, ctypes.c_uint64, ctypes.c_int32,
                                      ctypes.c_int32, ctypes.POINTER(CState)]
    return lib


def to_c(msg: proto.Message) -> CMsg:
    c = CMsg()
    if isinstance(msg, Hello):
        c.type = proto.MsgType.HELLO
        c.as_.hello.protocol_version = msg.protocol_version
        c.as_.hello.firmware_version[:] = msg.firmware_version
        c.as_.hello.firmware_name = msg.firmware_name.encode("ascii")
    elif isinstance(msg, Config):
        c.type = proto.MsgType.CONFIG
        c.as_.config = CConfig(msg.counts_per_rev, msg.max_voltage_mv, msg.watchdog_ms)
    elif isinstance(msg, State):
        c.type = proto.MsgType.STATE
        c.as_.state = CState(msg.seq, msg.device_time_us, msg.rotor_counts,
                             msg.pendulum_counts, msg.applied_voltage_mv, msg.flags)
    elif isinstance(msg, Command):
        c.type = proto.MsgType.COMMAND
        c.as_.command = CCommand(msg.seq, msg.voltage_mv)
    else:
        c.type = proto.MsgType.FAULT
        c.as_.fault.code = msg.code
        c.as_.fault.detail = msg.detail.encode("ascii")
    return c


def from_c(c: CMsg) -> proto.Message:
    a = c.as_
    if c.type == proto.MsgType.HELLO:
        return Hello(a.hello.protocol_version, a.hello.firmware_name.decode("ascii"),
                     tuple(a.hello.firmware_version))
    if c.type == proto.MsgType.CONFIG:
        return Config(a.config.counts_per_rev, a.config.max_voltage_mv, a.config.watchdog_ms)
    if c.type == proto.MsgType.STATE:
        s = a.state
        return State(s.seq, s.device_time_us, s.rotor_counts, s.pendulum_counts,
                     s.applied_voltage_mv, s.flags)
    if c.type == proto.MsgType.COMMAND:
        return Command(a.command.seq, a.command.voltage_mv)
    assert c.type == proto.MsgType.FAULT, c.type
    return Fault(a.fault.code, a.fault.detail.decode("ascii"))


def c_encode(lib, msg: proto.Message) -> bytes:
    out = ctypes.create_string_buffer(MAX_FRAME)
    n = lib.rthcp_encode(ctypes.byref(to_c(msg)), out)
    return out.raw[:n]


class CParser:
    """The C streaming parser; feed() returns the messages it handed out, as Python ones."""

    def __init__(self, lib):
        self.lib = lib
        self.mem = ctypes.create_string_buffer(128)    # rthcp_parser_t is 55 + 1 + 12 bytes
        lib.rthcp_parser_init(self.mem)
        self.out: list = []
        self.callback = ON_MESSAGE(lambda ctx, msg: self.out.append(from_c(msg.contents)))

    def feed(self, data: bytes) -> list:
        self.lib.rthcp_parser_feed(self.mem, data, len(data), self.callback, None)
        out, self.out = self.out, []
        return out


# --------------------------------------------------------------------------- frames

text = st.text(alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E))
u8, u16, u32 = (st.integers(0, 2 ** n - 1) for n in (8, 16, 32))
i16, i32 = st.integers(-2 ** 15, 2 ** 15 - 1), st.integers(-2 ** 31, 2 ** 31 - 1)
MESSAGES = {
    "hello": st.builds(Hello, u8, text.filter(lambda s: len(s) <= proto.NAME_SIZE),
                       st.tuples(u8, u8, u8)),
    "config": st.builds(Config, u32, u16, u16),
    "state": st.builds(State, u32, st.integers(0, 2 ** 64 - 1), i32, i32, i16, u16),
    "command": st.builds(Command, u32, i16),
    "fault": st.builds(Fault, u16, text.filter(lambda s: len(s) <= proto.MAX_DETAIL)),
}
messages = st.one_of(*MESSAGES.values())


def test_crc_check_value(lib):
    assert lib.rthcp_crc16(b"123456789", 9) == 0x29B1


@PROPS
@given(st.binary(max_size=80))
def test_crc_equals_pythons_on_any_bytes(lib, data):
    assert lib.rthcp_crc16(data, len(data)) == proto.crc16(data)


def test_the_readme_example_state_frame(lib):
    readme = bytes.fromhex("a5 03 18 01000000 0200000000000000 fdffffff 04000000 fbff 0600 7480")
    state = State(seq=1, device_time_us=2, rotor_counts=-3, pendulum_counts=4,
                  applied_voltage_mv=-5, flags=6)
    assert c_encode(lib, state) == encode(state) == readme


@pytest.mark.parametrize("kind", sorted(MESSAGES))
def test_encoder_matches_protocol_encode(lib, kind):
    @PROPS
    @given(MESSAGES[kind])
    def check(msg):
        assert c_encode(lib, msg) == encode(msg)
    check()


def test_encoder_never_emits_a_frame_a_receiver_refuses(lib):
    """Text too long is cut to its field, characters that are not printable become '?'."""
    hello = to_c(Hello(1, "", (1, 2, 3)))
    hello.as_.hello.firmware_name = b"tab\there-and-much-too-long"[:16]
    fault = to_c(Fault(2, ""))
    fault.as_.fault.detail = b"\x7f" + b"d" * 48
    frames = []
    for msg in (hello, fault):
        out = ctypes.create_string_buffer(MAX_FRAME)
        n = lib.rthcp_encode(ctypes.byref(msg), out)
        frames.append(out.raw[:n])
    assert StreamParser().feed(b"".join(frames)) == [
        Hello(1, "tab?here-and-muc", (1, 2, 3)), Fault(2, "?" + "d" * 47)]
    assert lib.rthcp_encode(ctypes.byref(CMsg(type=9)), ctypes.create_string_buffer(64)) == 0


# --------------------------------------------------------------------------- parser

@st.composite
def damaged_streams(draw) -> tuple[bytes, list[int]]:
    """Valid frames mixed with garbage, truncated frames, bad CRCs, flipped bytes and
    false start bytes, cut into random chunks."""
    parts = []
    for _ in range(draw(st.integers(1, 12))):
        frame = encode(draw(messages))
        damage = draw(st.sampled_from(["none", "none", "garbage", "truncate", "crc", "flip",
                                       "false_start"]))
        if damage == "garbage":
            parts.append(draw(st.binary(max_size=40)))
        elif damage == "truncate":
            frame = frame[:draw(st.integers(1, len(frame) - 1))]
        elif damage == "crc":
            frame = frame[:-2] + bytes((frame[-2] ^ 0x01, frame[-1]))
        elif damage == "flip":
            at = draw(st.integers(0, len(frame) - 1))
            frame = frame[:at] + bytes((frame[at] ^ draw(st.integers(1, 255)),)) + frame[at + 1:]
        elif damage == "false_start":   # a plausible header claiming the bytes that follow
            parts.append(bytes((0xA5, draw(st.integers(1, 5)), draw(st.integers(0, 70)))))
        parts.append(frame)
    data = b"".join(parts)
    cuts = sorted(draw(st.lists(st.integers(0, len(data)), max_size=8)))
    return data, cuts


@settings(derandomize=True, deadline=None, max_examples=400)
@given(damaged_streams())
def test_parser_accepts_exactly_what_the_python_parser_accepts(lib, stream):
    data, cuts = stream
    parser, got = CParser(lib), []
    for a, b in zip([0, *cuts], [*cuts, len(data)]):
        got += parser.feed(data[a:b])
    assert got == StreamParser().feed(data)


@PROPS
@given(st.binary(max_size=300))
def test_parser_on_random_bytes_agrees_with_python(lib, data):
    assert CParser(lib).feed(data) == StreamParser().feed(data)


def test_a_frame_inside_the_bytes_a_false_start_claimed_is_found(lib):
    """docs/protocol.md: a valid frame is never lost to an earlier false start byte; it is found
    once the bytes that false start claimed (here 3 + 50 + 2) have arrived."""
    command = encode(Command(5, -1200))
    data = bytes((0xA5, proto.MsgType.FAULT, 50)) + command + b"\0" * 41
    parser = CParser(lib)
    assert parser.feed(data[:-1]) == []
    assert parser.feed(data[-1:]) == [Command(5, -1200)]
    assert len(data) == 3 + 50 + 2 and StreamParser().feed(data) == [Command(5, -1200)]


def test_a_valid_frame_inside_a_crc_valid_malformed_frame_is_found(lib):
    """docs/protocol.md: a payload that is not a valid message is refused like a bad CRC, dropping
    only its start byte. Here a Hello whose name holds a Command frame (0xA5 is not
    printable) passes its CRC; the C parser then finds the Command inside it, as
    StreamParser does."""
    command = encode(Command(9, 300))
    payload = bytes((1, 0, 1, 0)) + command + b"\0" * (proto.NAME_SIZE - len(command))
    body = bytes((0xA5, proto.MsgType.HELLO, len(payload))) + payload
    hello = body + proto.crc16(body).to_bytes(2, "little")
    assert CParser(lib).feed(hello + encode(Config())) == [Command(9, 300), Config()]
    assert StreamParser().feed(hello + encode(Config())) == [Command(9, 300), Config()]


# --------------------------------------------------------------------------- device

class CDevice:
    """The C device state machine; everything it writes is parsed by protocol.StreamParser."""

    def __init__(self, lib, protocol_version=1, hardware_max_mv=HARDWARE_MAX_MV):
        self.lib = lib
        self.mem = ctypes.create_string_buffer(lib.rthcp_device_size())
        self.parser = StreamParser()
        self.sent: list = []
        self.write = WRITE(lambda ctx, data, n: self.sent.extend(
            self.parser.feed(ctypes.string_at(data, n))))
        info = CInfo(protocol_version, (ctypes.c_uint8 * 3)(1, 2, 3), b"rthcp-c-test",
                     hardware_max_mv)
        lib.rthcp_device_init(self.mem, ctypes.byref(info), self.write, None)

    def receive(self, *msgs, now_us=0) -> list:
        data = b"".join(encode(m) for m in msgs)
        self.lib.rthcp_device_receive(self.mem, data, len(data), now_us)
        return self.take()

    def tick(self, now_us, rotor=0, pendulum=0) -> tuple[int, State, list]:
        """(output mV, the State sent, the other messages sent)."""
        state = CState()
        mv = self.lib.rthcp_device_tick(self.mem, now_us, rotor, pendulum, ctypes.byref(state))
        *others, sent = self.take()
        assert isinstance(sent, State) and sent == from_c(CMsg(type=3, as_=CAs(state=state)))
        assert sent.applied_voltage_mv == mv
        return mv, sent, others

    def take(self) -> list:
        out, self.sent = self.sent, []
        return out

    def configure(self, config=Config(2048, 4000, 100), now_us=0) -> None:
        assert self.receive(Hello(1, "rthcp-host"), config, now_us=now_us) == [
            Hello(1, "rthcp-c-test", (1, 2, 3)), config]


def test_a_session_streams_states_carrying_the_command(lib):
    dev = CDevice(lib)
    mv, state, _ = dev.tick(0, 11, -12)
    assert (mv, state) == (0, State(0, 0, 11, -12, 0, 0))       # power-up: 0 V, no flags
    dev.configure()
    assert dev.receive(Command(0, 1500), now_us=10_000) == []
    mv, state, others = dev.tick(20_000, -2 ** 31, 2 ** 31 - 1)
    assert (mv, state, others) == (
        1500, State(1, 20_000, -2 ** 31, 2 ** 31 - 1, 1500, StatusFlag.CONFIGURED), [])
    # a Hello at any time is answered and changes nothing (a host reconnecting)
    assert dev.receive(Hello(1, "rthcp-host"), now_us=30_000) == [
        Hello(1, "rthcp-c-test", (1, 2, 3))]
    assert dev.tick(40_000)[1] == State(2, 40_000, 0, 0, 1500, StatusFlag.CONFIGURED)


def test_commands_are_clamped_to_max_voltage(lib):
    dev = CDevice(lib)
    dev.configure(Config(2048, 4000, 1000))
    for command, applied, clamped in ((6000, 4000, True), (-32768, -4000, True),
                                      (4000, 4000, False), (-3999, -3999, False)):
        dev.receive(Command(0, command))
        mv, state, _ = dev.tick(1000)
        assert mv == applied and bool(state.flags & StatusFlag.CLAMPED) == clamped, command


CONFIG_EDGES = [Config(c, m, w) for c in (0, 1, 2 ** 32 - 1) for m in (0, 1, 10000, 10001, 65535)
                for w in (0, 9, 10, 10000, 10001)]


@pytest.mark.parametrize("config", CONFIG_EDGES, ids=str)
def test_config_is_validated_as_the_emulator_does(lib, config):
    dev = CDevice(lib)
    problem = _config_problem(config)
    answer = dev.receive(Hello(1, "rthcp-host"), config)[1:]
    if problem:
        assert answer == [Fault(FaultCode.BAD_CONFIG, problem)]
        assert dev.tick(0)[1].flags == StatusFlag.FAULT
    else:
        assert answer == [config]
        assert dev.tick(0)[1].flags == StatusFlag.CONFIGURED


def test_a_refused_config_leaves_the_device_unconfigured_at_0_v(lib):
    dev = CDevice(lib)
    dev.configure()
    dev.receive(Command(0, 2000))
    assert dev.tick(0)[0] == 2000
    assert dev.receive(Config(2048, 24000, 100)) == [
        Fault(FaultCode.BAD_CONFIG, "max_voltage_mv=24000 not in (0, 10000]")]
    mv, state, _ = dev.tick(20_000)
    assert mv == 0 and state.flags == StatusFlag.FAULT


def test_no_config_means_0_v_and_one_not_configured_fault(lib):
    dev = CDevice(lib)
    assert dev.receive(Command(0, 1000), Command(1, 1000)) == [
        Fault(FaultCode.NOT_CONFIGURED, "Command before Config")]      # once, not per Command
    assert dev.tick(0)[:2] == (0, State(0, 0, 0, 0, 0, StatusFlag.FAULT))
    assert dev.tick(20_000)[1].flags == 0                            # FAULT only once


def test_a_new_config_starts_from_0_v(lib):
    """An old Command must not resume under a new Config, whose watchdog is not armed
    until its first Command (the emulator keeps the old Command here)."""
    dev = CDevice(lib)
    dev.configure()
    dev.receive(Command(0, 5000))
    assert dev.tick(0)[1].flags == StatusFlag.CONFIGURED | StatusFlag.CLAMPED
    dev.configure(Config(2048, 3000, 100))
    assert dev.tick(20_000)[:2] == (0, State(1, 20_000, 0, 0, 0, StatusFlag.CONFIGURED))


def test_the_watchdog_trips_once_after_watchdog_ms_and_a_command_clears_it(lib):
    dev = CDevice(lib)
    dev.configure(Config(2048, 4000, 100))
    for t_us in range(0, 1_000_000, 20_000):     # no Command yet: the watchdog is not armed
        assert dev.tick(t_us)[1].flags == StatusFlag.CONFIGURED
    dev.receive(Command(0, 1000), now_us=1_000_000)
    assert dev.tick(1_100_000)[:3] == (                                      # 100 ms: not yet
        1000, State(50, 1_100_000, 0, 0, 1000, StatusFlag.CONFIGURED), [])
    mv, state, others = dev.tick(1_100_001)                                        # > 100 ms
    assert (mv, others) == (0, [Fault(FaultCode.WATCHDOG, "no command for 100 ms")])
    assert state.flags == StatusFlag.CONFIGURED | StatusFlag.WATCHDOG | StatusFlag.FAULT
    mv, state, others = dev.tick(1_120_000)
    assert (mv, others, state.flags) == (0, [], StatusFlag.CONFIGURED | StatusFlag.WATCHDOG)
    dev.receive(Command(1, -700), now_us=1_130_000)
    mv, state, _ = dev.tick(1_140_000)
    assert (mv, state.flags) == (-700, StatusFlag.CONFIGURED)
    assert dev.tick(1_240_001)[2] == [Fault(FaultCode.WATCHDOG, "no command for 100 ms")]


def test_a_host_of_another_version_is_refused_and_cannot_drive_the_motor(lib):
    dev = CDevice(lib)
    assert dev.receive(Config()) == [
        Fault(FaultCode.VERSION_MISMATCH, "Config before a matching Hello")]
    assert dev.receive(Hello(2, "new-host"), Config(), Command(0, 3000)) == [
        Hello(1, "rthcp-c-test", (1, 2, 3)),
        Fault(FaultCode.VERSION_MISMATCH, "host v2, firmware v1"),
        Fault(FaultCode.VERSION_MISMATCH, "Config before a matching Hello"),
        Fault(FaultCode.NOT_CONFIGURED, "Command before Config")]
    mv, state, _ = dev.tick(0)
    assert (mv, state.flags) == (0, StatusFlag.VERSION_MISMATCH | StatusFlag.FAULT)
    dev.configure()                                   # a host of our version may, at once
    assert dev.tick(20_000)[1].flags == StatusFlag.CONFIGURED


def test_a_device_of_another_version_refuses_a_version_1_host(lib):
    dev = CDevice(lib, protocol_version=2)
    assert dev.receive(Hello(1, "rthcp-host"), Config()) == [
        Hello(2, "rthcp-c-test", (1, 2, 3)),
        Fault(FaultCode.VERSION_MISMATCH, "host v1, firmware v2"),
        Fault(FaultCode.VERSION_MISMATCH, "Config before a matching Hello")]


# --------------------------------------------------------------------------- end to end

@pytest.fixture(scope="module")
def pty_device(build):
    """One host-built device for the module; each test opens its own session on it (the
    device answers Hello at any time), and it exits on its own after 3000 ticks (60 s)."""
    proc = subprocess.Popen([str(build / "rthcp_pty_device"), "--ticks", "3000"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    port = proc.stdout.readline().strip()
    assert port.startswith("/dev/"), port
    yield port
    proc.terminate()
    proc.wait(5)


def backend_on(port, **overrides) -> SerialBackend:
    overrides.setdefault("watchdog_ms", 2000)   # a starved host must not trip it by accident
    return SerialBackend(SerialConfig(port=port, **overrides), max_voltage_v=4.0)


@REALTIME
def test_end_to_end_handshake_and_consecutive_states(pty_device):
    with backend_on(pty_device) as backend:
        assert backend.diagnostics()["firmware"] == "rthcp-c-pty 0.1.0 (protocol 1)"
        samples = stream(backend, 20, voltage_v=0.0)
        diag = backend.diagnostics()
    seqs = [s.seq for s in samples]
    assert seqs == list(range(seqs[0], seqs[0] + 20))
    assert all(s.flags & StatusFlag.CONFIGURED for s in samples)
    assert diag["parser"]["errors"] == 0 and diag["missed_ticks"] == 0


@REALTIME
def test_end_to_end_commands_take_effect_and_are_clamped(pty_device):
    with backend_on(pty_device) as backend:
        samples = stream(backend, 15, voltage_v=-1.5)
        assert [s.applied_voltage_v for s in samples[5:]] == [-1.5] * 10
        assert not any(s.flags & StatusFlag.CLAMPED for s in samples)
        assert samples[-1].angles_rad[0] > samples[4].angles_rad[0]   # the plant: -V, theta up
        clamped = stream(backend, 8, voltage_v=6.0)       # past the 4 V the Config allows
    assert clamped[-1].applied_voltage_v == 4.0
    assert clamped[-1].flags & StatusFlag.CLAMPED


@REALTIME
def test_end_to_end_the_watchdog_zeroes_the_motor_when_commands_stop(pty_device):
    with backend_on(pty_device, watchdog_ms=200) as backend:
        assert stream(backend, 8, voltage_v=1.0)[-1].applied_voltage_v == 1.0
        quiet = stream(backend, 25)                       # no Command for 0.5 s
        assert quiet[-1].applied_voltage_v == 0.0
        assert quiet[-1].flags & StatusFlag.WATCHDOG
        assert backend.faults["watchdog"] == 1
        assert stream(backend, 3, voltage_v=0.5)[-1].applied_voltage_v == 0.5


def test_end_to_end_a_device_of_another_protocol_version_is_refused(build):
    proc = subprocess.Popen([str(build / "rthcp_pty_device"), "--protocol-version", "2",
                             "--ticks", "500"], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        port = proc.stdout.readline().strip()
        backend = backend_on(port)
        with pytest.raises(ProtocolVersionError,
                           match="rthcp-c-pty.* protocol version 2, this host speaks 1"):
            backend.open()
        assert backend.phase == "closed"
    finally:
        proc.terminate()
        proc.wait(5)
