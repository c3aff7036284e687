"""Control socket: replies, malformed and oversized requests, concurrency, permissions."""

from __future__ import annotations

import asyncio
import json
import os
import stat

from runtime.control import CommandError, ControlServer
from tests.conftest import run_async


async def _roundtrip(path, payload: bytes, read_lines=1):
    r, w = await asyncio.open_unix_connection(path)
    w.write(payload)
    await w.drain()
    out = [json.loads(await asyncio.wait_for(r.readline(), 2.0)) for _ in range(read_lines)]
    w.close()
    return out


def test_requests_and_errors(tmp_path):
    async def main():
        path = str(tmp_path / "c.sock")
        srv = ControlServer(path, max_request_bytes=256)

        async def echo(args):
            return {"echo": args, "inf": float("inf")}

        async def refuse(args):
            raise CommandError("not now")

        async def broken(args):
            raise ZeroDivisionError("bug")

        srv.register("echo", echo)
        srv.register("refuse", refuse)
        srv.register("broken", broken)
        await srv.start()
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o660
        replies = await _roundtrip(
            path,
            b'{"cmd":"echo","args":{"a":1},"id":5}\n'
            b"not json\n"
            b'{"cmd":"nosuch"}\n'
            b'["cmd"]\n'
            b'{"cmd":"refuse"}\n'
            b'{"cmd":"broken"}\n'
            b'{"cmd":"ping"}\n',
            read_lines=7,
        )
        assert replies[0] == {"ok": True, "result": {"echo": {"a": 1}, "inf": None}, "id": 5}
        assert not replies[1]["ok"] and "malformed JSON" in replies[1]["error"]
        assert not replies[2]["ok"] and "unknown command" in replies[2]["error"]
        assert not replies[3]["ok"]
        assert replies[4] == {"ok": False, "error": "not now"}
        assert not replies[5]["ok"] and "ZeroDivisionError" in replies[5]["error"]
        assert replies[6] == {"ok": True, "result": "pong"}
        (big,) = await _roundtrip(path, b'{"cmd":"echo","args":{"x":"' + b"a" * 1000 + b'"}}\n')
        assert not big["ok"] and "longer than" in big["error"]
        # still serving after all that
        results = await asyncio.gather(*[_roundtrip(path, b'{"cmd":"ping"}\n') for _ in range(10)])
        assert all(r[0]["result"] == "pong" for r in results)
        await srv.close()
        assert not os.path.exists(path)

    run_async(main())


def test_refuses_live_socket_and_replaces_stale(tmp_path):
    async def main():
        path = str(tmp_path / "c.sock")
        a = ControlServer(path)
        await a.start()
        b = ControlServer(path)
        try:
            await b.start()
            raise AssertionError("second server started on a live socket")
        except RuntimeError as e:
            assert "in use" in str(e)
        # simulate a crash: the socket file stays but nobody listens
        a._server.close()
        await a._server.wait_closed()
        c = ControlServer(path)
        await c.start()
        assert (await _roundtrip(path, b'{"cmd":"ping"}\n'))[0]["ok"]
        await c.close()

    run_async(main())


def test_client_error_when_no_service(tmp_path):
    from runtime.control import ControlClientError, request

    try:
        request(str(tmp_path / "none.sock"), "status")
    except ControlClientError as e:
        assert "no Scout service is running" in str(e)
    else:
        raise AssertionError("expected ControlClientError")


# -- idle connections (issue 14 item 15) ------------------------------------------------------------


async def _wait(pred, timeout: float, what: str) -> None:
    """Poll ``pred`` until true; the deadline is generous, the poll returns as soon as it holds."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not pred():
        if loop.time() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


async def _idle_clients(path: str, n: int):
    """Open ``n`` connections that say nothing; returns their (reader, writer) pairs."""
    return [await asyncio.open_unix_connection(path) for _ in range(n)]


async def _cli(path: str, cmd: str):
    """The CLI's blocking client, off the loop so the server keeps running meanwhile."""
    from runtime.control import ControlClientError, request

    def call():
        try:
            return request(path, cmd, timeout=5.0)
        except ControlClientError as e:
            return e

    return await asyncio.get_running_loop().run_in_executor(None, call)


def test_idle_connections_are_closed_and_the_cli_gets_in(tmp_path):
    async def main():
        path = str(tmp_path / "c.sock")
        # 3 s: long enough for the "too many" check below to run while the slots are held on a loaded
        # machine; nothing waits for it to pass except the reads, which return as soon as it has.
        srv = ControlServer(path, max_clients=16, idle_timeout=3.0)
        await srv.start()
        clients = await _idle_clients(path, 64)
        await _wait(lambda: srv._clients == 16, 10.0, "16 idle connections holding every slot")
        refused = await _cli(path, "ping")
        assert "too many control connections" in str(refused)
        # each held connection gets a clear last line, then EOF; the 48 refused ones got "too many"
        lines = [await asyncio.wait_for(r.read(), 30.0) for r, _ in clients]
        idle = [l for l in lines if b"no request for 3 s" in l]
        assert len(idle) == 16 and all(b"too many" in l for l in lines if l not in idle)
        await _wait(lambda: srv._clients == 0, 10.0, "slots freed")
        assert srv.idle_closed == 16
        assert await _cli(path, "ping") == "pong"
        for _, w in clients:
            w.close()
        await srv.close()

    run_async(main())


def test_slow_and_unread_clients_lose_their_slot(tmp_path):
    """A line dribbled out slower than idle_timeout, and replies never read, also free the slot."""
    async def main():
        path = str(tmp_path / "c.sock")
        srv = ControlServer(path, max_clients=2, idle_timeout=0.5)
        srv.register("big", lambda args: _big())
        await srv.start()
        r1, w1 = await asyncio.open_unix_connection(path)
        w1.write(b'{"cmd":')  # never finished
        r2, w2 = await asyncio.open_unix_connection(path)
        w2.write(b'{"cmd":"big"}\n' * 200)  # ~200 MB of replies it never reads
        await _wait(lambda: srv.idle_closed == 2, 20.0, "both connections closed as idle")
        await _wait(lambda: srv._clients == 0, 10.0, "both slots freed")
        assert await _cli(path, "ping") == "pong"
        for w in (w1, w2):
            w.close()
        await srv.close()

    async def _big():
        return "x" * 1_000_000

    run_async(main())


def test_idle_timeout_setting_reaches_the_server():
    from runtime.app import App
    from runtime.config import parse

    assert parse({}).control.idle_timeout == ControlServer("/tmp/unused.sock").idle_timeout == 5.0
    app = App(parse({"control": {"idle_timeout": 1.5}}))
    assert app.control.idle_timeout == 1.5


def test_button_works_while_the_socket_is_full(tmp_path):
    """Buttons run map.toggle in-process (ControlServer.call): a socket full of idle clients does not
    stop them. A sysfs button in a running App, with every socket slot held."""
    from runtime import config
    from tests.test_button_devices import gpio_tree, health
    from tests.test_mapping_session import with_app

    root = tmp_path / "gpio"
    gpio_tree(root, 17, value=b"1\n")
    value = root / "gpio17" / "value"
    cfg = config.parse({
        "control": {"socket": str(tmp_path / "ctl.sock"), "max_clients": 4, "idle_timeout": 60.0},
        "logging": {"level": "warning"},
        "mapping": {"maps_dir": str(tmp_path / "maps"), "autosave_interval": 0.0},
        "devices": {"button": {"type": "button-sysfs", "gpio": 17, "gpio_root": str(root), "debounce": 0.02,
                               "poll_interval": 0.005, "backoff_initial": 0.05}},
    })

    async def script(app):
        clients = await _idle_clients(cfg.control.socket, 4)
        await _wait(lambda: app.control._clients == 4, 10.0, "socket full")
        assert "too many control connections" in str(await _cli(cfg.control.socket, "status"))
        await _wait(lambda: health(app).state == "connected", 10.0, "button connected")
        value.write_bytes(b"0\n")  # pressed (active low)
        await asyncio.sleep(0.08)
        value.write_bytes(b"1\n")
        await _wait(lambda: app.mapping.state == "mapping", 10.0, "mapping started by the button")
        assert app.control._clients == 4  # still full
        for _, w in clients:
            w.close()
        return dict(health(app).counters)

    counters, _ = run_async(with_app(cfg, script))
    assert counters["actions_ok"] == 1
