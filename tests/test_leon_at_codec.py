import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from gyrogate.drivers.leon_g100 import at
from gyrogate.drivers.leon_g100.at import (
    LineKind,
    ResponseFramer,
    UnsafeParameter,
    classify,
    cmd_dns,
    cmd_set_apn,
    cmd_set_password,
    cmd_socket_connect,
    cmd_socket_write,
    parse_creg,
    parse_csq,
    parse_dns,
    parse_usord,
)


def feed_all(framer, stream: bytes, cuts: list[int]):
    lines, last = [], 0
    for cut in [*sorted(set(c % (len(stream) + 1) for c in cuts)), len(stream)]:
        lines += framer.feed(stream[last:cut])
        last = cut
    return lines


STREAM = (
    b'\r\n+CSQ: 17,0\r\n\r\nOK\r\n\r\n+UUSORD: 0,6\r\n\r\n+USORD: 0,6,"a"\r\n\x00b"\r\nOK\r\n'
    b"\r\n+UUPSDD: 0\r\n\r\n+CME ERROR: operation not allowed\r\n"
)


@given(st.lists(st.integers(min_value=0, max_value=200), max_size=12))
def test_any_chunking_gives_the_same_lines(cuts):
    framer = ResponseFramer()
    framer.command_in_flight = "AT+CSQ"
    lines = feed_all(framer, STREAM, cuts)
    assert [(ln.kind, ln.text) for ln in lines] == [
        (LineKind.INFO, "+CSQ: 17,0"),
        (LineKind.FINAL_OK, "OK"),
        (LineKind.URC, "+UUSORD: 0,6"),
        (LineKind.DATA, "+USORD: 0,6,"),
        (LineKind.FINAL_OK, "OK"),
        (LineKind.URC, "+UUPSDD: 0"),
        (LineKind.FINAL_ERROR, "+CME ERROR: operation not allowed"),
    ]
    assert lines[3].data == b'a"\r\n\x00b'  # quotes, CR LF and NUL kept, sliced by length
    assert parse_usord(lines[3]) == (0, b'a"\r\n\x00b')


@given(st.binary(max_size=1024))
def test_payload_bytes_arrive_exactly(payload):
    framer = ResponseFramer()
    head = f'\r\n+USORD: 3,{len(payload)},"'.encode()
    lines = framer.feed(head + payload + b'"\r\nOK\r\n')
    assert lines[0].kind is LineKind.DATA and lines[0].data == payload
    assert lines[1].kind is LineKind.FINAL_OK


@given(st.binary(max_size=5000))
def test_garbage_never_raises_and_the_buffer_stays_bounded(noise):
    framer = ResponseFramer()
    framer.feed(noise)
    after = framer.feed(b"\r\nOK\r\n")
    assert len(framer._buf) <= 2048
    assert after == [] or after[-1].kind in set(LineKind)


def test_write_prompt_only_when_expected():
    framer = ResponseFramer()
    framer.expect_prompt = True
    assert [ln.kind for ln in framer.feed(b"\r\n@")] == [LineKind.PROMPT]
    framer.command_in_flight = "AT+USOWR=0,5"
    assert [ln.text for ln in framer.feed(b"\r\n+USOWR: 0,5\r\n\r\nOK\r\n")] == [
        "+USOWR: 0,5",
        "OK",
    ]


def test_echo_of_the_command_is_skipped():
    framer = ResponseFramer()
    framer.command_in_flight = "ATE0"
    assert [ln.text for ln in framer.feed(b"ATE0\r\r\nOK\r\n")] == ["OK"]


def test_creg_is_an_answer_while_asked_and_a_urc_otherwise():
    assert classify("+CREG: 0,1", "AT+CREG?") is LineKind.INFO
    assert classify("+CREG: 5", None) is LineKind.URC
    assert classify("+CREG: 5", "AT+CSQ") is LineKind.URC
    assert parse_creg('+CREG: 2,5,"1A2B","00C3"').registered
    assert parse_creg("+CREG: 0,3").stat == 3 and not parse_creg("+CREG: 0,3").registered
    assert parse_creg("+CREG: 1").stat == 1


def test_csq_and_dns():
    assert parse_csq("+CSQ: 17,0") == (-79, 0)
    assert parse_csq("+CSQ: 99,99") == (None, None)
    assert parse_dns('+UDNSRN: "93.184.216.34"') == "93.184.216.34"
    with pytest.raises(ValueError):
        parse_dns('+UDNSRN: "not-an-ip"')


@pytest.mark.parametrize(
    "bad",
    ['internet"\r\nAT+CFUN=16', "apn\x00", "x" * 65, "ümlaut", 'a"b'],
)
def test_untrusted_strings_are_never_spliced(bad):
    with pytest.raises(UnsafeParameter):
        cmd_set_apn(bad)
    with pytest.raises(UnsafeParameter):
        cmd_set_password(bad)


def test_builders_produce_the_documented_commands():
    assert cmd_set_apn("internet.vivacom.bg") == 'AT+UPSD=0,1,"internet.vivacom.bg"'
    assert cmd_dns("broker.example.com") == 'AT+UDNSRN=0,"broker.example.com"'
    assert cmd_socket_connect(0, "1.2.3.4", 1883) == 'AT+USOCO=0,"1.2.3.4",1883'
    assert cmd_socket_write(2, 1024) == "AT+USOWR=2,1024"
    for call in (
        lambda: cmd_dns('evil";AT+CFUN=16'),
        lambda: cmd_socket_connect(0, "999.1.1.1", 1883),
        lambda: cmd_socket_connect(0, "1.2.3.4", 70000),
        lambda: cmd_socket_write(0, 1025),
        lambda: cmd_socket_write(16, 10),
    ):
        with pytest.raises(UnsafeParameter):
            call()


# --- malformed replies: bounded, iterative, resynchronised --------------------------------

BAD_HEADER = b'\r\n+USORD: 0,99999999,"'


def test_a_payload_length_beyond_the_socket_api_is_malformed_not_awaited():
    framer = ResponseFramer()
    framer.command_in_flight = "AT+USORD=0,64"
    lines = framer.feed(BAD_HEADER + b"\r\n" + b"\r\nOK\r\n" * 9)
    assert [ln.kind for ln in lines] == [LineKind.FINAL_OK] * 9
    assert framer.malformed == 1
    assert framer.last_malformed.startswith(b'+USORD: 0,99999999,"')


def test_the_largest_read_the_modem_can_answer_is_still_sliced():
    payload = b"\r\n" * (at.MAX_READ_BYTES // 2)
    framer = ResponseFramer()
    lines = framer.feed(f'\r\n+USORD: 0,{at.MAX_READ_BYTES},"'.encode() + payload + b'"\r\nOK\r\n')
    assert [(ln.kind, ln.data) for ln in lines] == [
        (LineKind.DATA, payload),
        (LineKind.FINAL_OK, b""),
    ]
    assert framer.malformed == 0


def test_thousands_of_blank_lines_in_one_read_do_not_recurse():
    framer = ResponseFramer()
    lines = framer.feed(b"\t\r\n" * 1000 + b"OK\r\n")
    assert [ln.text for ln in lines] == ["OK"]


def test_thousands_of_echoes_in_one_read_do_not_recurse():
    framer = ResponseFramer()
    framer.command_in_flight = "AT"
    assert [ln.text for ln in framer.feed(b"AT\r\n" * 1000 + b"OK\r\n")] == ["OK"]


def test_a_payload_without_its_closing_quote_is_counted():
    framer = ResponseFramer()
    lines = framer.feed(b'\r\n+USORD: 0,3,"abcX\r\nOK\r\n')
    assert lines[0].data == b"abc" and lines[-1].kind is LineKind.FINAL_OK
    assert framer.malformed == 1


def test_a_stale_payload_header_does_not_swallow_the_next_command():
    framer = ResponseFramer()
    framer.command_in_flight = "AT+USORD=0,500"
    framer.feed(b'\r\n+USORD: 0,500,"only a little')  # then the modem stopped
    framer.begin("AT+CSQ")
    lines = framer.feed(b"\r\n+CSQ: 17,0\r\n\r\nOK\r\n")
    assert [ln.text for ln in lines] == ["+CSQ: 17,0", "OK"]
    assert framer.malformed == 1


def test_resync_drops_a_half_reply():
    framer = ResponseFramer()
    framer.feed(b'\r\n+USORD: 0,500,"partial')
    assert framer.resync() == len(b'+USORD: 0,500,"partial')
    assert [ln.text for ln in framer.feed(b"\r\nOK\r\n")] == ["OK"]


def test_a_creg_after_the_final_in_the_same_read_is_a_urc():
    framer = ResponseFramer()
    framer.command_in_flight = "AT+CREG?"
    lines = framer.feed(b"\r\n+CREG: 0,1\r\n\r\nOK\r\n\r\n+CREG: 5\r\n")
    assert [ln.kind for ln in lines] == [LineKind.INFO, LineKind.FINAL_OK, LineKind.URC]


REPLY_PIECES = st.sampled_from(
    [
        b"\r\n",
        b"\r",
        b"\n",
        b"\t\r\n",
        b"OK\r\n",
        b"ERROR\r\n",
        b"+CME ERROR: 4\r\n",
        b"+UUSORD: 0,12\r\n",
        b'+USORD: 0,99999999,"',
        b'+USORD: 0,5,"',
        b'+USORF: 0,"1.2.3.4",7,4,"',
        b'"',
        b"@",
        b"\x00",
        b"\xff",
    ]
)


@settings(deadline=None)  # the 1000-line example must not depend on the machine's load
@given(st.lists(st.one_of(REPLY_PIECES, st.binary(max_size=64)), max_size=60), st.booleans())
@example([b"\t\r\n"] * 1000, False)
@example([BAD_HEADER] + [b"\r\nOK\r\n"] * 9, False)
@example([b'+USORD: 0,1024,"'], True)
def test_fuzz_any_reply_then_resync_frames_the_next_ok(pieces, resync):
    framer = ResponseFramer()
    framer.command_in_flight = "AT+USORD=0,1024"
    for piece in pieces:
        framer.feed(piece)
        assert len(framer._buf) <= at.MAX_LINE_BYTES
    if resync:
        framer.resync()
    framer.begin("AT")
    lines = framer.feed(b"\r\nOK\r\n")
    assert lines and lines[-1].kind is LineKind.FINAL_OK
