"""The wire protocol: frames, messages, and a parser that survives any byte stream."""
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rthcp_core.hardware import protocol as proto
from rthcp_core.hardware.protocol import (Command, Config, Fault, Hello, State, StreamParser,
                                          encode, volts_to_mv)
from rthcp_core.validation import InvalidInput

MAX_FRAME = proto.HEADER_SIZE + proto.MAX_PAYLOAD + proto.CRC_SIZE
PROPS = settings(derandomize=True, deadline=None, max_examples=200)

EXAMPLES = [
    Hello(1, "rthcp-emulator", (0, 1, 2)),
    Hello(255, "", (255, 255, 255)),
    Config(2048, 4000, 100),
    Config(2 ** 32 - 1, 65535, 65535),
    State(0, 0, 0, 0, 0, 0),
    State(2 ** 32 - 1, 2 ** 64 - 1, -2 ** 31, 2 ** 31 - 1, -32768, 0xFFFF),
    Command(7, -4000),
    Command(2 ** 32 - 1, 32767),
    Fault(proto.FaultCode.WATCHDOG, "no command for 100 ms"),
    Fault(0xFFFF, "x" * proto.MAX_DETAIL),
    Fault(2, ""),
]

text = st.text(alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E))
u8, u16, u32 = (st.integers(0, 2 ** n - 1) for n in (8, 16, 32))
messages = st.one_of(
    st.builds(Hello, u8, text.filter(lambda s: len(s) <= proto.NAME_SIZE),
              st.tuples(u8, u8, u8)),
    st.builds(Config, u32, u16, u16),
    st.builds(State, u32, st.integers(0, 2 ** 64 - 1), st.integers(-2 ** 31, 2 ** 31 - 1),
              st.integers(-2 ** 31, 2 ** 31 - 1), st.integers(-2 ** 15, 2 ** 15 - 1), u16),
    st.builds(Command, u32, st.integers(-2 ** 15, 2 ** 15 - 1)),
    st.builds(Fault, u16, text.filter(lambda s: len(s) <= proto.MAX_DETAIL)),
)


def parse(data: bytes, chunk: int | None = None) -> tuple[list, StreamParser]:
    parser = StreamParser()
    if chunk is None:
        return parser.feed(data), parser
    out = []
    for i in range(0, len(data), chunk):
        out += parser.feed(data[i:i + chunk])
    return out, parser


def test_crc_is_ccitt_false():
    assert proto.crc16(b"123456789") == 0x29B1    # the catalogued check value


def test_state_frame_layout_is_little_endian_as_documented():
    frame = encode(State(seq=1, device_time_us=2, rotor_counts=-3, pendulum_counts=4,
                         applied_voltage_mv=-5, flags=6))
    assert frame.hex() == ("a5" "03" "18" "01000000" "0200000000000000" "fdffffff"
                           "04000000" "fbff" "0600" "7480")
    assert len(frame) == proto.STATE_FRAME_SIZE == 29
    assert int.from_bytes(frame[-2:], "little") == proto.crc16(frame[:-2])


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_every_message_type(msg):
    out, parser = parse(encode(msg))
    assert out == [msg]
    assert parser.stats.errors == 0 and parser.buffered == 0


def test_byte_by_byte_feeding_gives_the_same_messages():
    data = b"".join(encode(m) for m in EXAMPLES)
    out, parser = parse(data, chunk=1)
    assert out == EXAMPLES
    assert parser.stats.frames == len(EXAMPLES) and parser.stats.skipped_bytes == 0


@pytest.mark.parametrize("bad, field", [
    (lambda: State(seq=-1), "State.seq"),
    (lambda: State(applied_voltage_mv=40000), "State.applied_voltage_mv"),
    (lambda: Command(voltage_mv=1.5), "Command.voltage_mv"),
    (lambda: Command(seq=True), "Command.seq"),
    (lambda: Config(counts_per_rev=2 ** 32), "Config.counts_per_rev"),
    (lambda: Hello(firmware_name="x" * 17), "Hello.firmware_name"),
    (lambda: Hello(firmware_name="caf\u00e9"), "Hello.firmware_name"),
    (lambda: Hello(firmware_version=(1, 2)), "Hello.firmware_version"),
    (lambda: Fault(detail="line\nbreak"), "Fault.detail"),
])
def test_out_of_range_fields_are_refused_with_their_name(bad, field):
    with pytest.raises(InvalidInput, match=field):
        bad()


def test_encode_refuses_what_is_not_a_message():
    with pytest.raises(InvalidInput, match="not a protocol message"):
        encode("hello")


def test_feed_refuses_non_bytes_clearly():
    with pytest.raises(InvalidInput, match="must be bytes"):
        StreamParser().feed("a5")


def test_max_payload_must_hold_every_message():
    with pytest.raises(InvalidInput, match="max_payload"):
        StreamParser(max_payload=20)


def test_volts_to_mv_rounds_and_refuses_what_the_wire_cannot_carry():
    assert volts_to_mv(1.2346) == 1235 and volts_to_mv(-0.0004) == 0
    assert volts_to_mv(-4.0) == -4000
    for bad in (float("nan"), float("inf"), 40.0, "1"):
        with pytest.raises(InvalidInput, match="voltage_v"):
            volts_to_mv(bad)


def test_oversize_length_is_refused_from_the_header_alone():
    good = encode(Command(1, 100))
    out, parser = parse(bytes([proto.START_BYTE, proto.MsgType.STATE, 200]) + good)
    assert out == [Command(1, 100)]
    assert parser.stats.oversize == 1 and parser.stats.resyncs == 1


def test_wrong_length_for_the_type_is_refused():
    good = encode(Command(1, 100))
    wrong = bytearray(encode(State()))
    wrong[2] = 23                                   # a State is 24 bytes
    out, parser = parse(bytes(wrong) + good + bytes(MAX_FRAME))
    assert out == [Command(1, 100)]
    assert parser.stats.bad_length >= 1
    too_long = bytearray(encode(State()))
    too_long[2] = 25                                # refused from the header, not the CRC
    out, parser = parse(bytes(too_long) + good)
    assert out == [Command(1, 100)]
    assert parser.stats.bad_length == 1 and parser.stats.crc_errors == 0


def test_skipped_bytes_and_one_resync_per_recovery_are_counted():
    good = encode(Command(1, 100))
    out, parser = parse(b"\x00\x01\x02" + good + good + b"\x07" + good)
    assert out == [Command(1, 100)] * 3
    assert parser.stats.skipped_bytes == 4
    assert parser.stats.resyncs == 2       # after the 3 leading bytes and after the 1 between


def test_reset_forgets_a_partial_frame():
    parser = StreamParser()
    frame = encode(State(seq=5))
    assert parser.feed(frame[:10]) == [] and parser.buffered == 10
    parser.reset()
    assert parser.buffered == 0
    assert parser.feed(frame) == [State(seq=5)] and parser.stats.errors == 0


def test_crc_good_but_invalid_payload_is_malformed():
    payload = bytes([1, 0, 1, 0]) + b"bad\x01name".ljust(16, b"\0")
    body = bytes([proto.START_BYTE, proto.MsgType.HELLO, len(payload)]) + payload
    frame = body + proto.crc16(body).to_bytes(2, "little")
    out, parser = parse(frame + encode(Command(2, 3)))
    assert out == [Command(2, 3)]
    assert parser.stats.malformed == 1


def test_a_valid_frame_inside_a_crc_good_malformed_frame_is_found():
    """docs/protocol.md: such a frame is refused like a bad CRC, dropping only its start byte; a
    Hello whose name holds a Command frame (0xA5 is not printable) hides that Command."""
    command = encode(Command(9, 300))
    payload = bytes([1, 0, 1, 0]) + command + b"\0" * (proto.NAME_SIZE - len(command))
    body = bytes([proto.START_BYTE, proto.MsgType.HELLO, len(payload)]) + payload
    hello = body + proto.crc16(body).to_bytes(2, "little")
    out, parser = parse(hello + encode(Command(10, 0)))
    assert out == [Command(9, 300), Command(10, 0)]
    assert parser.stats.malformed == 1


# ------------------------------------------------------------------ properties

@PROPS
@given(st.binary(max_size=600), st.integers(1, 64))
def test_random_bytes_never_raise_and_only_real_frames_come_out(data, chunk):
    out, parser = parse(data, chunk)
    for msg in out:                   # an accepted frame must literally be in the input
        assert encode(msg) in data
    assert parser.buffered < MAX_FRAME
    assert parser.stats.bytes_in == len(data)


@PROPS
@given(st.binary(max_size=200), st.lists(messages, min_size=1, max_size=4),
       st.integers(1, 40))
def test_resynchronises_on_the_good_frames_after_garbage(garbage, good, chunk):
    data = garbage + b"".join(encode(m) for m in good)
    # Trailing bytes complete any false candidate that began inside the garbage.
    out, parser = parse(data + bytes(MAX_FRAME), chunk)
    assert out[-len(good):] == good
    for msg in out[:-len(good)]:
        assert encode(msg) in garbage
    assert parser.buffered == 0


@PROPS
@given(messages, messages, st.data())
def test_truncated_frame_is_never_accepted_and_the_next_one_is(lost, good, data):
    frame = encode(lost)
    cut = data.draw(st.integers(1, len(frame) - 1))
    out, parser = parse(frame[:cut] + encode(good) + bytes(MAX_FRAME))
    assert out[-1] == good
    assert out == [good] or all(encode(m) in frame[:cut] + encode(good) for m in out)
    assert parser.stats.errors >= 1


@PROPS
@given(messages, messages, st.data())
def test_any_single_corrupted_byte_is_rejected(victim, good, data):
    frame = bytearray(encode(victim))
    index = data.draw(st.integers(0, len(frame) - 1))
    frame[index] ^= data.draw(st.integers(1, 255))
    out, parser = parse(bytes(frame) + encode(good) + bytes(MAX_FRAME))
    assert out == [good]
    if index > 0:                      # a bad start byte is plain garbage, not an error
        assert parser.stats.errors >= 1


@PROPS
@given(st.integers(proto.MAX_PAYLOAD + 1, 255), st.sampled_from(list(proto.MsgType)),
       messages)
def test_oversize_lengths_are_rejected_and_the_next_frame_follows_at_once(length, kind, good):
    out, parser = parse(bytes([proto.START_BYTE, kind, length]) + encode(good))
    assert out == [good]
    assert parser.stats.oversize == 1


@PROPS
@given(st.lists(messages, min_size=1, max_size=6), st.integers(1, 30))
def test_good_streams_parse_exactly_in_any_chunking(msgs, chunk):
    out, parser = parse(b"".join(encode(m) for m in msgs), chunk)
    assert out == msgs and parser.stats.errors == 0 and parser.stats.resyncs == 0
