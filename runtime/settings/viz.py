"""``[viz]``: the live Foxglove view (WebSocket, needs the extra: ``pip install 'scout[foxglove]'``)."""

from __future__ import annotations

from typing import Annotated

from runtime.settings.base import Section, doc


class VizSettings(Section, frozen=True, kw_only=True):
    """``[viz]``: serve the Foxglove WebSocket protocol from the running process (map, scan, pose,
    obstacles, drive command), rate-limited and latest-wins so a viewer costs the loop a bounded amount."""

    foxglove: Annotated[bool, doc("serve the live view (Foxglove: open connection ws://HOST:PORT)")] = False
    host: Annotated[str, doc("address to listen on; anything but 127.0.0.1 exposes the view to the network", min_length=1)] = "127.0.0.1"
    port: Annotated[int, doc("TCP port of the WebSocket server (0 = any free port, shown in status)", ge=0, le=65535)] = 8765
    rate: Annotated[float, doc("most messages per second per topic (scan, pose, obstacles, drive); newer ones replace older", "Hz", gt=0, le=50)] = 10.0
    map_interval: Annotated[float, doc("time between map (grid) messages; the map is rasterised in the mapping worker", "s", ge=0.2)] = 2.0
    backlog: Annotated[int, doc("messages the server queues per client before it drops for that client", "messages", ge=1, le=10000)] = 64
