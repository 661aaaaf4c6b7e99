"""The codec additions: PDP, keep-alive and socket builders, their parsers, timeouts."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from gyrogate.drivers.leon_g100 import at


@given(st.text(max_size=80))
def test_no_value_can_break_out_of_its_quotes(value):
    try:
        line = at.cmd_set_apn(value)
    except at.UnsafeParameter:
        return
    assert line == f'AT+UPSD=0,1,"{value}"'
    assert '"' not in value and "\r" not in value and "\n" not in value
    assert line.isascii()


@given(st.integers(0, 15), st.integers(0, 5000))
def test_socket_urcs_parse_back(sid, length):
    assert at.parse_urc_socket(f"+UUSORD: {sid},{length}") == (sid, length)
    assert at.parse_urc_socket(f"+UUSOCL: {sid}") == (sid, None)
    assert at.parse_usowr(f"+USOWR: {sid},{length}") == (sid, length)


def test_builders():
    assert at.cmd_pdp_activate() == "AT+UPSDA=0,3"
    assert at.cmd_pdp_deactivate() == "AT+UPSDA=0,4"
    assert at.cmd_pdp_query(8) == "AT+UPSND=0,8"
    assert at.cmd_pdp_auth(3) == "AT+UPSD=0,6,3"
    assert at.cmd_pdp_dynamic_ip() == 'AT+UPSD=0,7,"0.0.0.0"'
    assert at.cmd_socket_keepalive(2, 60_000) == "AT+USOSO=2,6,2,60000"
    assert at.cmd_socket_keepalive_enable(2) == "AT+USOSO=2,65535,8,1"
    assert at.parse_usocr("+USOCR: 3") == 3
    assert at.parse_usoer("+USOER: 111") == 111
    assert at.socket_error_text(111) == "connection refused"
    assert at.socket_error_text(5) == "socket error 5"


@pytest.mark.parametrize(
    "call",
    [
        lambda: at.cmd_pdp_query(3),
        lambda: at.cmd_pdp_auth(7),
        lambda: at.cmd_socket_keepalive(0, 10),
        lambda: at.cmd_socket_keepalive(16, 60_000),
        lambda: at.parse_usocr("+USOCR: 99"),
    ],
)
def test_out_of_range_values_are_refused(call):
    with pytest.raises(at.UnsafeParameter):
        call()
