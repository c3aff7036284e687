"""The mapping session's status document (``map.status``, ``scout status``) and summary line."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Dict

if TYPE_CHECKING:  # pragma: no cover
    from runtime.tasks.mapping.session import MappingSession

#: Mapping with no scan for this long shows as paused in status (the sensor went silent).
PAUSE_AFTER = 1.0


def paused_for(m: "MappingSession") -> float:
    """Seconds without scans while mapping (the map waits for the sensor); 0 when scans flow."""
    if not m.running:
        return 0.0
    last = m.last_scan_recv if m.last_scan_recv is not None else m.started_mono
    age = m.app.clock() - last
    return age if age > PAUSE_AFTER else 0.0


def status(m: "MappingSession") -> Dict[str, Any]:
    now = m.app.clock()
    b = m.grid.observed_bounds()
    r = m.cfg.resolution
    size = [(b[2] - b[0] + 1) * r, (b[3] - b[1] + 1) * r] if b else [0.0, 0.0]
    return {
        "state": m.state,
        "session": m.session_name,
        "folder": str(m.folder) if m.folder else "",
        "maps_dir": str(m.maps_dir),
        "maps_dir_problem": m.maps_dir_problem or "",
        "started": m.started_wall.isoformat(timespec="seconds") if m.started_wall else "",
        "duration_s": round(m.end_time() - m.started_mono, 1) if m.started_mono and m.folder else 0.0,
        "scans_integrated": m.counters.get("scans_integrated", 0),
        "counters": dict(m.counters),
        "pending": len(m.backlog),
        "last_scan_age_s": round(now - m.last_scan_recv, 3) if m.last_scan_recv is not None else None,
        "paused_s": round(paused_for(m), 1),
        "map_size_m": [round(size[0], 2), round(size[1], 2)],
        "map_memory_mb": round(m.grid.memory_bytes() / 2**20, 2),
        "trajectory_poses": len(m.trajectory),
        "autosave_in_s": round(m.next_autosave - now, 1) if m.next_autosave < math.inf else None,
        "last_save": dict(m.last_save),
        "last_error": m.last_error,
        "recovered": m.recovered,
        **({"slam": m.slam.status()} if m.slam is not None else {}),
    }


def summary(m: "MappingSession") -> str:
    if m.maps_dir_problem:
        return f"map: maps_dir {m.maps_dir_problem}"
    if m.state == "idle":
        return "map: idle"
    paused = paused_for(m)
    extra = f", no scans for {paused:.0f} s" if paused else ""
    if m.slam is not None:
        c = m.slam.status().get("counters", {})
        extra += (f"; loops tried {c.get('loops_tried', 0)}, accepted {c.get('loops_accepted', 0)}, "
                  f"rejected {c.get('loops_rejected', 0)}, solves {c.get('optimizations', 0)}")
    return f"map: {m.state} {m.session_name} ({m.counters.get('scans_integrated', 0)} scans{extra})"
