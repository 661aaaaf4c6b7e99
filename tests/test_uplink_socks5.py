"""The SOCKS5 bridge: loopback clients only, CONNECT relayed (PySocks as the client)."""

from __future__ import annotations

import asyncio
import socket
import threading

import pytest
import socks

from gyrogate.uplink.socks5 import DirectConnector, Socks5Server, is_loopback


@pytest.mark.parametrize(
    "peer,ok",
    [
        (("127.0.0.1", 5000), True),
        (("127.8.9.10", 1), True),
        (("::1", 5000, 0, 0), True),
        (("::ffff:127.0.0.1", 5000, 0, 0), True),
        (("10.0.0.5", 5000), False),
        (("192.168.1.2", 5000), False),
        (("::ffff:10.0.0.5", 5000, 0, 0), False),
        (("2001:db8::1", 1, 0, 0), False),
        (None, False),
        (("not-an-address", 1), False),
    ],
)
def test_peer_check_of_the_accept_path(peer, ok):
    assert is_loopback(peer) is ok
    server = Socks5Server(DirectConnector())
    assert server.accept_peer(peer) is ok
    assert server.stats.refused_peers == (0 if ok else 1)


def _echo_server() -> tuple[socket.socket, int]:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()

    def run() -> None:
        while True:
            try:
                conn, _ = srv.accept()
            except OSError:
                return
            with conn:
                while data := conn.recv(4096):
                    conn.sendall(data)

    threading.Thread(target=run, daemon=True).start()
    return srv, srv.getsockname()[1]


def _non_loopback_address() -> str | None:
    """An address of this machine outside 127/8, if it has one."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.1", 9))  # TEST-NET-1: no packet is sent by a UDP connect
            addr = s.getsockname()[0]
        except OSError:
            return None
    return None if addr.startswith("127.") else addr


def test_connect_is_relayed_with_a_host_name_resolved_on_the_far_side():
    srv, port = _echo_server()

    async def main() -> bytes:
        async with Socks5Server(DirectConnector()) as server:

            def client() -> bytes:
                s = socks.socksocket()
                s.set_proxy(socks.SOCKS5, "127.0.0.1", server.port, rdns=True)
                s.settimeout(5)
                s.connect(("localhost", port))
                s.sendall(b"hello\x00\r\n")
                got = s.recv(100)
                s.close()
                return got

            got = await asyncio.to_thread(client)
            assert server.stats.accepted == 1
            return got

    assert asyncio.run(main()) == b"hello\x00\r\n"
    srv.close()


def test_a_client_from_a_non_loopback_address_is_refused():
    addr = _non_loopback_address()
    if addr is None:
        pytest.skip("this machine has no address outside 127/8")
    srv, _ = _echo_server()

    async def main() -> tuple[bytes, int]:
        # Bound to all addresses on purpose: the peer check must hold even then.
        async with Socks5Server(DirectConnector(), host="0.0.0.0") as server:

            def client() -> bytes:
                s = socket.create_connection((addr, server.port), timeout=5)
                try:
                    s.sendall(b"\x05\x01\x00")
                    return s.recv(10)
                except ConnectionResetError:
                    return b""
                finally:
                    s.close()

            got = await asyncio.to_thread(client)
            return got, server.stats.refused_peers

    got, refused = asyncio.run(main())
    assert got == b""  # closed without a method selection
    assert refused == 1
    srv.close()


def test_unreachable_target_gets_a_socks_error_reply():
    free = socket.socket()
    free.bind(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()  # nothing listens there

    async def main() -> None:
        async with Socks5Server(DirectConnector()) as server:

            def client() -> None:
                s = socks.socksocket()
                s.set_proxy(socks.SOCKS5, "127.0.0.1", server.port)
                s.settimeout(5)
                with pytest.raises(socks.GeneralProxyError):
                    s.connect(("127.0.0.1", port))
                s.close()

            await asyncio.to_thread(client)
            assert server.stats.connect_failures == 1

    asyncio.run(main())
