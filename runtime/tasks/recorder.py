"""The recorder task: writes every RawInput published on ``raw`` into a recording file.

Records are encoded on the loop (cheap msgpack) and each chunk is written and fsynced in the default
executor, so a slow SD card never stalls the loop. The mailbox is bounded (``queue_depth``); if the
disk cannot keep up, records are dropped and counted, never queued without limit.
"""

from __future__ import annotations

import asyncio
import datetime as _dt
import logging
import os
import socket
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict, List, Optional

from runtime import __version__
from runtime.aio import wait_for
from drivers.formats.recording import RecordingWriter
from runtime.supervisor import ORDER_SESSION, TaskSpec

if TYPE_CHECKING:  # pragma: no cover
    from runtime.app import App

log = logging.getLogger("scout.recorder")


def recording_path(configured: str, now: Optional[_dt.datetime] = None) -> Path:
    p = Path(configured)
    if p.is_dir():
        stamp = (now or _dt.datetime.now()).strftime("%Y-%m-%dT%H-%M-%S")
        return p / f"{stamp}.scoutrec"
    return p


def _config_text(app: "App") -> str:
    try:
        return Path(app.cfg.source).read_text() if app.cfg.source else ""
    except OSError:
        return ""


def build(app: "App") -> List[TaskSpec]:
    rc = app.cfg.recording
    if not rc.enabled:
        return []
    state: Dict[str, Any] = {"writer": None, "path": "", "dropped": 0}
    sub = app.bus.subscribe("raw", "recorder", depth=rc.queue_depth, policy="all")

    async def run(st: Any) -> None:
        loop = asyncio.get_running_loop()
        path = recording_path(rc.path)
        path.parent.mkdir(parents=True, exist_ok=True)
        header = {
            "created": _dt.datetime.now().isoformat(timespec="seconds"),
            "config": _config_text(app),
            "config_path": app.cfg.source,
            "host": socket.gethostname(),
            "scout": __version__,
            "devices": {n: c.config.type_name for n, c in app.devices.items()},
            "monotonic_at_start": app.clock(),
        }
        writer = await loop.run_in_executor(None, lambda: RecordingWriter(path, header, rc.chunk_bytes))
        state["writer"], state["path"] = writer, str(path)
        log.info("recording raw input to %s", path)
        last_flush = app.clock()
        try:
            while True:
                try:
                    rec = await wait_for(sub.get(), rc.flush_interval)
                    full = writer.add(rec)
                    for r in sub.drain():
                        full = writer.add(r) or full
                except asyncio.TimeoutError:
                    full = False
                now = app.clock()
                if full or now - last_flush >= rc.flush_interval:
                    chunk = writer.take_chunk()
                    if chunk is not None:
                        t0 = time.perf_counter()
                        await loop.run_in_executor(None, writer.write_chunk, chunk)
                        st.step(time.perf_counter() - t0)
                    last_flush = now
                st.beat()
        finally:
            state["dropped"] = sub.dropped

    async def on_shutdown() -> None:
        w: Optional[RecordingWriter] = state["writer"]
        if w is None:
            return
        for r in sub.drain():
            w.add(r)
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, w.close)
        log.info("recording closed: %s (%d records, %d chunks, %d dropped)", w.path, w.records, w.chunks, sub.dropped)

    def status() -> Dict[str, Any]:
        w: Optional[RecordingWriter] = state["writer"]
        return {
            "path": state["path"],
            "records": w.records if w else 0,
            "chunks": w.chunks if w else 0,
            "bytes": w.bytes_written if w else 0,
            "dropped": sub.dropped,
        }

    app.status_providers["recording"] = status
    return [TaskSpec("recorder", run, order=ORDER_SESSION + 5, on_shutdown=on_shutdown)]
