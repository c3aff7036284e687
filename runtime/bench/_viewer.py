"""A Foxglove viewer in a process of its own, for benchmarks that measure the runtime with a client.

A WebSocket client speaking the Foxglove protocol (it offers ``foxglove.websocket.v1`` and
``foxglove.sdk.v1``, the name foxglove-sdk 0.30 uses) connects to the live view (``[viz] foxglove``),
subscribes to every channel the server advertises and counts what arrives, per topic. Two modes:

* ``reading``: it reads everything, as Foxglove Studio does;
* ``stalled``: it subscribes, then never reads again (a viewer frozen on a laptop). Its socket
  buffers fill, and the server's per-client backlog (``[viz] backlog``) is what keeps the runtime's
  loop from paying for it.

Why a process and not a thread with its own event loop: a thread would share the GIL with the loop
being measured, so the client's frame parsing would show up as loop stalls that a real viewer, on
another machine, never causes. As a process it only competes for a CPU, like the twins process
(:mod:`runtime.bench._twins`) does.

    python -m runtime.bench._viewer --port PORT [--mode reading|stalled]

prints one JSON line when it has subscribed (``{"subscribed": true, "channels": {...}}``), then a
line of cumulative counts every ``--report`` seconds, and a last one on SIGTERM/SIGINT. A line:
``{"received": {topic: n}, "bytes": n, "subscribed": bool, "closed": null | "why"}``.
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for them.

import argparse
import asyncio
import json
import os
import signal
import struct
import sys
from typing import Any, Dict, Optional, Sequence

from runtime.aio import wait_for

MODES = ("reading", "stalled")
#: the subprotocols offered: the protocol's name, and the one foxglove-sdk 0.30 answers to
SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")


def require() -> None:
    """Raise :class:`runtime.extras.MissingExtra` (one line) unless the server and the client can run:
    foxglove-sdk serves the view, websockets is the client."""
    from runtime.extras import need

    need("foxglove", "foxglove", "the latency bench's --viewer")
    need("websockets", "test", "the latency bench's --viewer (its client)")


class _Counts:
    """What the client has seen, printed as one JSON line."""

    def __init__(self) -> None:
        self.channels: Dict[int, str] = {}  # channel id -> topic
        self.subs: Dict[int, str] = {}  # subscription id -> topic
        self.received: Dict[str, int] = {}
        self.bytes = 0
        self.subscribed = False
        self.closed: Optional[str] = None

    def line(self) -> str:
        return json.dumps({"received": self.received, "bytes": self.bytes, "subscribed": self.subscribed,
                           "closed": self.closed})

    def on_text(self, doc: Dict[str, Any]) -> Optional[str]:
        """A JSON message from the server; the subscribe request to send for new channels, if any."""
        if doc.get("op") != "advertise":
            return None
        new = []
        for ch in doc.get("channels", []):
            if ch["id"] not in self.channels:
                self.channels[ch["id"]] = ch["topic"]
                sid = len(self.subs) + 1
                self.subs[sid] = ch["topic"]
                self.received.setdefault(ch["topic"], 0)
                new.append({"id": sid, "channelId": ch["id"]})
        return json.dumps({"op": "subscribe", "subscriptions": new}) if new else None

    def on_binary(self, msg: bytes) -> None:
        self.bytes += len(msg)
        if msg[:1] == b"\x01":  # MessageData: opcode, subscription id u32, log time u64, payload
            (sid,) = struct.unpack_from("<I", msg, 1)
            topic = self.subs.get(sid, f"?{sid}")
            self.received[topic] = self.received.get(topic, 0) + 1


async def _client(url: str, mode: str, counts: _Counts, settle: float) -> None:
    """Connect; read until ``settle`` s after the first advertisement, subscribing to every channel
    advertised; say so; then read on (``reading``) or never read again (``stalled``) until cancelled."""
    import websockets

    # no keepalive pings: a stalled client would never see the pong and close on its own; a small
    # receive queue, so that a client which stops reading stops reading its socket too
    async with websockets.connect(url, subprotocols=list(SUBPROTOCOLS), max_size=None, compression=None,
                                  ping_interval=None, proxy=None, max_queue=4, close_timeout=1.0) as ws:
        loop = asyncio.get_running_loop()
        until: Optional[float] = None

        async def one(timeout: Optional[float]) -> None:
            msg = await wait_for(ws.recv(), timeout)
            if isinstance(msg, str):
                req = counts.on_text(json.loads(msg))
                if req is not None:
                    await ws.send(req)
            else:
                counts.on_binary(msg)

        try:
            while until is None or loop.time() < until:
                try:
                    await one(None if until is None else max(until - loop.time(), 0.0))
                except asyncio.TimeoutError:
                    break
                if until is None and counts.subs:
                    until = loop.time() + settle
            counts.subscribed = True
            print(json.dumps({"subscribed": True, "channels": sorted(counts.channels.values())}), flush=True)
            if mode == "stalled":
                await asyncio.Event().wait()  # connected, subscribed, never reading again
            while True:
                await one(None)
        except websockets.ConnectionClosed as e:
            counts.closed = f"closed by the server: {e}"


async def _main(args: argparse.Namespace) -> _Counts:
    counts = _Counts()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    client = asyncio.ensure_future(_client(f"ws://{args.host}:{args.port}", args.mode, counts, args.settle))

    async def report() -> None:
        while True:
            await asyncio.sleep(args.report)
            if counts.subscribed:  # the first line is the "subscribed" one
                print(counts.line(), flush=True)

    rep = asyncio.ensure_future(report())
    stopper = asyncio.ensure_future(stop.wait())
    await asyncio.wait([client, stopper], return_when=asyncio.FIRST_COMPLETED)
    for t in (client, rep, stopper):
        t.cancel()
    res = await asyncio.gather(client, rep, stopper, return_exceptions=True)
    if isinstance(res[0], Exception) and not isinstance(res[0], asyncio.CancelledError) and counts.closed is None:
        counts.closed = f"{type(res[0]).__name__}: {res[0]}"
    return counts


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m runtime.bench._viewer", description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--mode", choices=MODES, default="reading")
    p.add_argument("--report", type=float, default=0.5, help="seconds between count lines")
    p.add_argument("--settle", type=float, default=0.5,
                   help="stalled: keep reading this long after the first advertisement (to subscribe to every channel)")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = _parser().parse_args(argv)
    counts = asyncio.run(_main(args))
    print(counts.line(), flush=True)
    return 0


class Viewer:
    """Parent side: ``await Viewer.spawn(port, mode, folder)`` starts the client and waits until it has
    subscribed; ``latest()`` is its newest count line; ``await viewer.stop()`` ends it and returns the
    last one. Reading its few lines a second is all it costs the loop."""

    def __init__(self, proc: Any, mode: str, first: Dict[str, Any], log_path: str) -> None:
        self.proc = proc
        self.mode = mode
        self.channels = first.get("channels", [])
        self.log_path = log_path
        self._latest: Dict[str, Any] = {"received": {}, "bytes": 0, "subscribed": True, "closed": None}
        self._reader = asyncio.ensure_future(self._read())

    @classmethod
    async def spawn(cls, port: int, mode: str, folder: str, host: str = "127.0.0.1", timeout: float = 30.0) -> "Viewer":
        from runtime.bench._common import REPO

        if mode not in MODES:
            raise ValueError(f"viewer mode {mode!r} (one of {', '.join(MODES)})")
        argv = [sys.executable, "-m", "runtime.bench._viewer", "--host", host, "--port", str(port), "--mode", mode]
        env = dict(os.environ)
        env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
        log_path = os.path.join(folder, "viewer.log")
        with open(log_path, "wb") as log:
            proc = await asyncio.create_subprocess_exec(*argv, stdout=asyncio.subprocess.PIPE, stderr=log, env=env,
                                                        cwd=str(REPO))
        assert proc.stdout is not None
        try:
            line = await wait_for(proc.stdout.readline(), timeout)
        except asyncio.TimeoutError:
            line = b""
        if not line.startswith(b"{\"subscribed\""):
            if proc.returncode is None:
                proc.kill()
            await proc.wait()
            with open(log_path, "rb") as f:
                raise RuntimeError(f"the viewer did not subscribe: {line[-500:]!r} {f.read()[-2000:].decode(errors='replace')}")
        return cls(proc, mode, json.loads(line), log_path)

    async def _read(self) -> None:
        assert self.proc.stdout is not None
        while True:
            line = await self.proc.stdout.readline()
            if not line:
                return
            try:
                self._latest = json.loads(line)
            except json.JSONDecodeError:
                pass

    def latest(self) -> Dict[str, Any]:
        return self._latest

    def received(self) -> Dict[str, int]:
        return dict(self._latest.get("received") or {})

    async def stop(self, timeout: float = 10.0) -> Dict[str, Any]:
        proc = self.proc
        if proc.returncode is None:
            proc.send_signal(signal.SIGTERM)
        try:
            await wait_for(asyncio.shield(self._reader), timeout)
            await wait_for(proc.wait(), timeout)
        except asyncio.TimeoutError:
            proc.kill()
            await proc.wait()
            self._reader.cancel()
            return {**self._latest, "error": "the viewer did not stop on SIGTERM (killed)"}
        return dict(self._latest)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
