"""The live view: a WebSocket client speaking the Foxglove protocol (subprotocol foxglove.websocket.v1;
foxglove-sdk 0.30 names it foxglove.sdk.v1, the client offers both) connects to a running demo App,
gets the advertised channels, subscribes to /map and receives a foxglove.Grid; without the extra,
``scout demo --viz`` says in one line which to install."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import sys
from pathlib import Path
from typing import Any, Dict

import msgspec
import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")

from runtime.app import App  # noqa: E402
from runtime.cli import main as cli_main  # noqa: E402
from runtime.commands.demo import demo_config  # noqa: E402
from runtime.sim.scenario import build_scenario  # noqa: E402
from tests.conftest import run_async  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def client(port: int, got: Dict[str, Any]) -> None:
    deadline = asyncio.get_running_loop().time() + 60.0
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"],
                                  max_size=None) as ws:
        channels: Dict[int, Dict[str, Any]] = {}
        subscribed = False
        while asyncio.get_running_loop().time() < deadline:
            msg = await asyncio.wait_for(ws.recv(), timeout=max(deadline - asyncio.get_running_loop().time(), 0.1))
            if isinstance(msg, str):
                doc = json.loads(msg)
                if doc.get("op") == "serverInfo":
                    got["server"] = doc
                elif doc.get("op") == "advertise":
                    for ch in doc["channels"]:
                        channels[ch["id"]] = ch
                    got["channels"] = {c["topic"]: c["schemaName"] for c in channels.values()}
                    mid = next((c["id"] for c in channels.values() if c["topic"] == "/map"), None)
                    if mid is not None and not subscribed:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": mid}]}))
                        subscribed = True
            elif msg[0] == 0x01:  # MessageData: opcode, subscription id u32, log time u64, payload
                sub_id, _t = struct.unpack_from("<IQ", msg, 1)
                assert sub_id == 7
                got["grid"] = json.loads(msg[13:])
                return


def test_client_receives_channels_and_a_grid(tmp_path: Path) -> None:
    port = free_port()
    cfg = demo_config("handheld", tmp_path / "maps", tmp_path, 1.0, 0)
    cfg = msgspec.structs.replace(cfg, viz=msgspec.structs.replace(cfg.viz, foxglove=True, port=port, map_interval=0.5))
    got: Dict[str, Any] = {}

    async def main() -> None:
        app = App(cfg)
        app.sim = build_scenario(cfg.sim)
        tasks = []

        async def drive() -> None:
            try:
                if not app.mapping.running:
                    await app.control.call("map.start", {})
                await client(port, got)
                got["status"] = app.status().get("viz")
            finally:
                app.request_stop("test done")

        await app.run(ready=lambda: tasks.append(asyncio.ensure_future(drive())))
        if tasks:
            await tasks[0]

    run_async(main())
    assert got["server"]["name"] == "scout"
    assert got["channels"]["/map"] == "foxglove.Grid" and got["channels"]["/scan"] == "foxglove.LaserScan"
    assert {"/tf", "/pose", "/obstacles", "/drive"} <= set(got["channels"])
    g = got["grid"]
    assert g["frame_id"] == "map" and g["column_count"] > 0 and g["fields"][0]["name"] == "occupancy"
    assert got["status"]["port"] == port and got["status"]["maps"] >= 1


def test_demo_viz_without_extra_is_one_line(tmp_path: Path, capsys: Any, monkeypatch: Any) -> None:
    monkeypatch.setitem(sys.modules, "foxglove", None)
    assert cli_main(["demo", "--viz", "--out", str(tmp_path), "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'scout[foxglove]'" in err[0]
