"""The AT engine against a scripted modem on a real pty: URCs while commands run, payloads,
timeouts, stray and garbage input, the @ write mode."""

from __future__ import annotations

import asyncio
import contextlib
import os
import tty

import pytest
import serial
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from gyrogate.drivers.leon_g100 import at
from gyrogate.drivers.leon_g100.engine import AtCommandError, AtEngine, AtTimeout


class ScriptedModem:
    """The master side of a pty; answers each command line with canned bytes."""

    def __init__(self, answers: dict[str, bytes]) -> None:
        self.answers = answers
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tty.setraw(self.master)
        os.set_blocking(self.master, False)
        self.port = os.ttyname(self.slave)
        self.received = bytearray()
        self.binary_wanted = 0
        self.binary = bytearray()

    def attach(self, loop: asyncio.AbstractEventLoop) -> None:
        loop.add_reader(self.master, self._on_read)

    def detach(self, loop: asyncio.AbstractEventLoop) -> None:
        loop.remove_reader(self.master)
        os.close(self.master)
        os.close(self.slave)

    def send(self, data: bytes) -> None:
        os.write(self.master, data)

    def _on_read(self) -> None:
        self.received += os.read(self.master, 4096)
        while True:
            if self.binary_wanted:
                take = self.received[: self.binary_wanted]
                self.binary += take
                del self.received[: len(take)]
                self.binary_wanted -= len(take)
                if self.binary_wanted:
                    return
                self.send(f"\r\n+USOWR: 0,{len(self.binary)}\r\n\r\nOK\r\n".encode())
                continue
            cr = self.received.find(b"\r")
            if cr < 0:
                return
            line = bytes(self.received[:cr]).decode()
            del self.received[: cr + 1]
            if line.startswith("AT+USOWR="):
                self.binary_wanted = int(line.rsplit(",", 1)[1])
                self.send(b"\r\n@")
                continue
            answer = self.answers.get(line)
            if answer is not None:
                self.send(answer)


def run_with(answers: dict[str, bytes], body):
    async def main():
        modem = ScriptedModem(answers)
        loop = asyncio.get_running_loop()
        modem.attach(loop)
        port = serial.Serial(modem.port, 115200, timeout=0)
        engine = AtEngine(port, quiet_after_timeout_s=0.05)
        await engine.start()
        try:
            return await body(engine, modem)
        finally:
            await engine.close()
            port.close()
            modem.detach(loop)

    return asyncio.run(main())


def test_urcs_between_intermediate_and_final_are_dispatched_not_answered():
    answers = {
        "AT+CSQ": b"\r\n+UUSORD: 2,17\r\n\r\n+CSQ: 21,0\r\n\r\n+UUPSDD: 0\r\n\r\nOK\r\n",
    }

    async def body(engine, modem):
        urcs: list[str] = []
        engine.on_urc(urcs.append)
        response = await engine.command("AT+CSQ")
        return response, urcs

    response, urcs = run_with(answers, body)
    assert at.parse_csq(response.info("+CSQ:")) == (-113 + 42, 0)
    assert urcs == ["+UUSORD: 2,17", "+UUPSDD: 0"]


def test_cme_error_raises_with_its_text():
    async def body(engine, modem):
        with pytest.raises(AtCommandError) as info:
            await engine.command("AT+CPIN?")
        return info.value.reason

    assert run_with({"AT+CPIN?": b"\r\n+CME ERROR: SIM not inserted\r\n"}, body) == (
        "SIM not inserted"
    )


def test_timeout_then_late_reply_is_not_taken_for_the_next_answer():
    async def body(engine, modem):
        with pytest.raises(AtTimeout):
            await engine.command("AT+CGATT=1", timeout_s=0.2)
        modem.send(b"\r\nOK\r\n")  # the late final of the timed-out command
        await asyncio.sleep(0.1)
        modem.answers["AT+CSQ"] = b"\r\n+CSQ: 5,0\r\n\r\nOK\r\n"
        response = await engine.command("AT+CSQ")
        return response, engine.status()

    response, status = run_with({}, body)
    assert response.info("+CSQ:") == "+CSQ: 5,0"
    assert status["timeouts"] == 1
    assert status["garbage_bytes"] + status["stray_lines"] >= 1  # the late OK was counted


def test_stray_final_without_command_is_counted_and_garbage_survived():
    async def body(engine, modem):
        noise = bytes(b for b in range(1, 256) if b not in (10, 13)) * 12  # no line end
        modem.send(b"\r\nOK\r\n" + noise)
        await asyncio.sleep(0.1)
        modem.send(b"\r\n")
        modem.answers["AT"] = b"\r\nOK\r\n"
        await engine.command("AT")
        return engine.status()

    status = run_with({}, body)
    assert status["stray_lines"] >= 1  # the OK with no command in flight
    assert status["garbage_bytes"] >= 2048  # the over-long line, dropped


def test_binary_write_sends_exact_bytes_after_the_prompt():
    payload = b'"\r\nOK\r\n\x00@' * 100

    async def body(engine, modem):
        response = await engine.write_binary(at.cmd_socket_write(0, len(payload)), payload)
        return at.parse_usowr(response.info("+USOWR:")), bytes(modem.binary)

    (sid, taken), written = run_with({}, body)
    assert (sid, taken) == (0, len(payload))
    assert written == payload


def test_usord_payload_sliced_by_length_during_urc_traffic():
    data = b'x"\r\nOK\r\n\x00y'
    answer = (
        b"\r\n+UUSOCL: 3\r\n" + f'\r\n+USORD: 1,{len(data)},"'.encode() + data + b'"\r\n\r\nOK\r\n'
    )

    async def body(engine, modem):
        urcs: list[str] = []
        engine.on_urc(urcs.append)
        response = await engine.command("AT+USORD=1,64")
        return at.parse_usord(response.data()), urcs

    (sid, got), urcs = run_with({"AT+USORD=1,64": answer}, body)
    assert (sid, got) == (1, data)
    assert urcs == ["+UUSOCL: 3"]


def test_timeouts_follow_the_reference_by_prefix():
    assert at.timeout_for("AT+CGATT=1") == 180.0
    assert at.timeout_for("AT+UPSDA=0,3") == 150.0
    assert at.timeout_for("AT+CSQ") == 5.0
    assert at.timeout_for('AT+USOCO=0,"1.2.3.4",1', {"AT": 1.0, "AT+USOCO": 9.0}) == 9.0


def test_one_corrupt_payload_length_does_not_wedge_the_commands_behind_it():
    async def body(engine, modem):
        modem.answers["AT+USORD=0,64"] = b'\r\n+USORD: 0,99999999,"\r\n\r\nOK\r\n'
        for i in range(9):
            modem.answers[f"AT+UPSND=0,{i}"] = b"\r\nOK\r\n"
        first = await engine.command("AT+USORD=0,64", timeout_s=2.0)
        finals = [(await engine.command(f"AT+UPSND=0,{i}", timeout_s=5.0)).final for i in range(9)]
        return first, finals, engine.status()

    first, finals, status = run_with({}, body)
    assert first.final == "OK" and first.lines == ()
    assert finals == ["OK"] * 9
    assert status["malformed"] == 1 and status["timeouts"] == 0


def test_a_payload_cut_short_costs_one_timeout_not_the_next_command():
    async def body(engine, modem):
        modem.answers["AT+USORD=0,500"] = b'\r\n+USORD: 0,500,"only part of it'
        modem.answers["AT+CSQ"] = b"\r\n+CSQ: 9,0\r\n\r\nOK\r\n"
        with pytest.raises(AtTimeout):
            await engine.command("AT+USORD=0,500", timeout_s=0.3)
        return await engine.command("AT+CSQ", timeout_s=5.0), engine.status()

    response, status = run_with({}, body)
    assert response.info("+CSQ:") == "+CSQ: 9,0"
    assert status["timeouts"] == 1


FUZZ_PIECES = st.sampled_from(
    [
        b"\r\n",
        b"\t\r\n",
        b"OK\r\n",
        b"ERROR\r\n",
        b"+CME ERROR: 3\r\n",
        b"+UUSOCL: 1\r\n",
        b'+USORD: 0,99999999,"',
        b'+USORD: 0,9,"',
        b'+USORF: 0,"1.2.3.4",7,4,"',
        b'"',
        b"\x00\xff",
    ]
)


@pytest.mark.slow
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(FUZZ_PIECES, st.binary(max_size=40)), max_size=40))
@example([b'+USORD: 0,99999999,"', b"\r\n"] + [b"\r\nOK\r\n"] * 9)
@example([b"\t\r\n"] * 1000 + [b"OK\r\n"])
def test_fuzz_any_reply_to_one_command_never_costs_the_next_one(pieces):
    """Whatever one command gets back (answer, error, garbage, nothing), the next is answered."""

    async def body(engine, modem):
        modem.answers["AT+USORD=0,16"] = b"\r\n" + b"".join(pieces)
        modem.answers["AT"] = b"\r\nOK\r\n"
        with contextlib.suppress(AtTimeout, AtCommandError):
            await engine.command("AT+USORD=0,16", timeout_s=0.2)
        return await engine.command("AT", timeout_s=10.0)

    assert run_with({}, body).final == "OK"
