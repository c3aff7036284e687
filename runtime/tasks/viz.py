"""The live view: the Foxglove WebSocket protocol served from the running process (``[viz] foxglove``).

foxglove-sdk (extra ``scout[foxglove]``) runs the server on its own thread; this task only hands it
encoded messages. What costs the loop is bounded by construction:

* every input is a ``latest`` mailbox of depth 1 (a burst leaves only the newest message);
* a message goes out at most ``[viz] rate`` times a second per topic, and nothing is encoded while
  no client is subscribed (``Channel.has_sinks``);
* the map is rasterised on the mapping worker (:meth:`MappingService.in_worker`, serialised with
  the integration, off the loop) every ``map_interval`` seconds at most, and only with a client;
* ``Channel.log`` only queues for the server thread, which keeps at most ``backlog`` messages per
  client and drops for a client that does not read: a stalled viewer never blocks the loop.

Topics (Foxglove JSON schemas, :mod:`drivers.formats.foxglove_schemas`): ``/map`` (Grid), ``/scan``
(LaserScan in base_link), ``/tf`` (map -> odom, odom -> base_link), ``/pose`` (PosesInFrame, the
latest pose), ``/obstacles`` and ``/drive``.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import TYPE_CHECKING, Any, Dict, List, Optional

from drivers.formats import foxglove_schemas as fx
from runtime.extras import MissingExtra, need
from runtime.mapsave import rasterize
from runtime.supervisor import ORDER_SERVICE, TaskSpec

if TYPE_CHECKING:  # pragma: no cover
    from runtime.app import App

log = logging.getLogger("scout.viz")

#: Foxglove topic -> schema
TOPICS = {"/map": "foxglove.Grid", "/scan": "foxglove.LaserScan", "/tf": "foxglove.FrameTransform",
          "/pose": "foxglove.PosesInFrame", "/obstacles": "scout.ObstacleState", "/drive": "scout.DriveCommand"}
#: bus topic -> what it feeds
INPUTS = ("scan.registered", "obstacles", "drive")


class LiveView:
    """The server, its channels and the counters shown in status."""

    def __init__(self, app: "App", foxglove: Any) -> None:
        self.app = app
        self.cfg = app.cfg.viz
        self.fg = foxglove
        self.server: Any = None
        self.channels: Dict[str, Any] = {}
        self.counters: Dict[str, int] = {"sent": 0, "maps": 0, "skipped_no_client": 0, "errors": 0}
        self.last_map = -1e9

    def start(self) -> None:
        c = self.cfg
        self.server = self.fg.start_server(name="scout", host=c.host, port=c.port, message_backlog_size=c.backlog)
        for topic, schema in TOPICS.items():
            self.channels[topic] = self.fg.Channel(
                topic, message_encoding="json",
                schema=self.fg.Schema(name=schema, encoding="jsonschema", data=fx.schema_bytes(schema)))
        log.info("live view on ws://%s:%d", c.host, self.port)

    @property
    def port(self) -> int:
        return int(self.server.port) if self.server is not None else 0

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None
        for ch in self.channels.values():
            ch.close()
        self.channels.clear()

    def status(self) -> Dict[str, Any]:
        return {"host": self.cfg.host, "port": self.port, "url": f"ws://{self.cfg.host}:{self.port}", **self.counters}

    def _log(self, topic: str, msg: Dict[str, Any], stamp: float) -> None:
        ch = self.channels.get(topic)
        if ch is None:
            return
        if not ch.has_sinks():
            self.counters["skipped_no_client"] += 1
            return
        ch.log(fx.encode(msg), log_time=int(max(stamp, 0.0) * 1e9))
        self.counters["sent"] += 1

    def publish(self, latest: Dict[str, Any]) -> None:
        """Encode and hand over the newest message of each input."""
        reg = latest.get("scan.registered")
        if reg is not None:
            s = reg.scan
            x, y, yaw = reg.pose
            self._log("/tf", fx.frame_transform(reg.stamp, "map", "odom"), reg.stamp)
            self._log("/tf", fx.frame_transform(reg.stamp, "odom", "base_link", (x, y, 0.0), yaw), reg.stamp)
            self._log("/pose", fx.poses_in_frame(reg.stamp, "odom", [reg.pose]), reg.stamp)
            self._log("/scan", fx.laser_scan(s.stamp, "base_link", s.origin, 0.0, s.angle_min, s.angle_increment,
                                             s.ranges, s.intensities), s.stamp)
        ob = latest.get("obstacles")
        if ob is not None:
            self._log("/obstacles", fx.obstacle_state(ob), ob.stamp)
        dr = latest.get("drive")
        if dr is not None:
            self._log("/drive", fx.drive_command(dr), dr.stamp)

    async def maybe_map(self, now: float) -> None:
        """The grid, rasterised on the mapping worker, at most every ``map_interval``."""
        m = self.app.mapping
        ch = self.channels.get("/map")
        if m is None or ch is None or now - self.last_map < self.cfg.map_interval:
            return
        self.last_map = now
        if not ch.has_sinks():
            return
        mc = self.app.cfg.mapping
        raster = await m.in_worker(rasterize, m.grid, mc.occupied_thresh, mc.free_thresh)
        msg = fx.grid(now, "map", raster.origin, raster.resolution, fx.pgm_to_cells(raster.pgm))
        self._log("/map", msg, now)
        self.counters["maps"] += 1


async def _run(view: LiveView, state: Any) -> None:
    app = view.app
    subs = {t: app.bus.subscribe(t, "viz", depth=1, policy="latest") for t in INPUTS}
    period = 1.0 / view.cfg.rate
    try:
        view.start()
        while True:
            await asyncio.sleep(period)
            t0 = time.perf_counter()
            latest: Dict[str, Any] = {}
            for t, sub in subs.items():
                got: List[Any] = sub.drain()
                if got:
                    latest[t] = got[-1]
            try:
                view.publish(latest)
                await view.maybe_map(app.clock())
            except (ValueError, RuntimeError, OSError) as e:  # a bad message must not stop the view
                view.counters["errors"] += 1
                log.warning("live view: %s", e)
            state.step(time.perf_counter() - t0)
    finally:
        for sub in subs.values():
            sub.close()
        view.stop()


def build(app: "App") -> List[TaskSpec]:
    if not app.cfg.viz.foxglove or app.replay:
        return []
    try:
        fg = need("foxglove", "foxglove", "[viz] foxglove")
    except MissingExtra as e:
        log.error("%s; running without the live view", e)
        return []
    view = LiveView(app, fg)
    app.status_providers["viz"] = view.status
    return [TaskSpec("viz", lambda st: _run(view, st), order=ORDER_SERVICE)]


def require() -> Optional[str]:
    """None when the live view can run, else the one line naming the extra (for ``scout demo --viz``)."""
    try:
        need("foxglove", "foxglove", "the live view (--viz)")
    except MissingExtra as e:
        return str(e)
    return None
