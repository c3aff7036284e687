"""The mapper and the mapping session: registered scans -> occupancy grid -> session folders.

What it does:

* Subscribes ``mapping.scan_topic`` (``scan.registered``: the odometry task's
  :class:`runtime.messages.RegisteredScan`, the deskewed scan together with its pose, so no join by
  timestamp is needed) and, for the rotation gate, ``imu.corrected``. Each registered scan's pose goes
  into the trajectory and its scan, unless the gate or ``min_travel`` refuses it, into the grid.
* The session state machine: ``idle -> mapping -> saving -> idle``. ``map.start`` creates a folder named
  by the start time under ``maps_dir`` (and points ``latest`` at it), ``map.stop`` saves and ends the
  session, ``map.save`` writes a snapshot and keeps mapping, ``map.discard`` ends it and deletes its
  folder, ``map.toggle`` is the button's short press. A snapshot is also written every
  ``autosave_interval`` s, and SIGTERM while mapping saves before exit (the ``on_shutdown`` hook).
* ``maps_dir`` is checked for writability (and interrupted saves are recovered) when the task starts;
  every failure says why (no space, permission, read-only) in status, in a MappingEvent and in the log.

Modules: :mod:`.builder` (the mapper core shared with ``scout replay``: :class:`MapBuilder`,
:class:`OfflineMapper`), :mod:`.session` (state machine, data path, the coroutine), :mod:`.saving`
(files and session.json), :mod:`.status`; with ``[slam] enabled``, :mod:`.live_slam` (the back end's
worker thread), :mod:`.slam` (the back end) and :mod:`.rebuild` (the grid from corrected nodes). The session is ``app.mapping`` (a
:class:`runtime.services.MappingService`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Dict, List

from runtime.supervisor import ORDER_SESSION, TaskSpec
from runtime.tasks.mapping.session import MappingSession

if TYPE_CHECKING:  # pragma: no cover
    from runtime.app import App


def build(app: "App") -> List[TaskSpec]:
    if not app.cfg.mapping.enabled:
        return []
    session = MappingSession(app)
    app.mapping = session
    app.idle_checks.append(session.idle)
    c = app.control
    c.register("map.start", session.start)
    c.register("map.stop", session.stop)
    c.register("map.save", session.save)
    c.register("map.toggle", session.toggle)
    c.register("map.discard", session.discard)

    async def _status(args: Dict[str, Any]) -> Dict[str, Any]:
        return session.status()

    c.register("map.status", _status)
    app.status_providers["mapping"] = session.status
    app.summary_providers["mapping"] = session.summary
    return [TaskSpec("mapping", session.run, order=ORDER_SESSION, on_shutdown=session.on_shutdown)]
