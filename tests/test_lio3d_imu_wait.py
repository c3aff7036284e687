"""issue 17: the live 3D task holds a frame until the IMU covers it (``[lio] max_imu_wait``).

A loaded loop reads a frame's closing point packet before the IMU packets of its last milliseconds
(the Mid-360's points and IMU come through two sockets): without a wait that frame was deskewed with
the last motion. Here, without sockets: the twin's packets replayed with every IMU packet received
30 ms late (the frame waits and is deskewed by the IMU once they come), with the IMU stopping halfway
(the bound expires, the frame is deskewed with the last motion and counted), and the task on a live
App (real clock, messages published on the bus) with the IMU published after the frame.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any, Dict, List, Tuple

import msgspec
import numpy as np

from drivers.formats.recording import RecordingWriter
from runtime import config as config_mod
from runtime.app import App
from runtime.messages import ImuSample, PointCloud, RawInput
from runtime.replay_live import replay_file
from runtime.supervisor import TaskState
from runtime.tasks import lio as lio_task
from tests.conftest import eventually, run_async
from tests.test_lio3d_live_replay import CONFIG, IMU_PORTS, SECONDS, SENSOR, STILL, _datagrams

#: How late every IMU packet is received in the replays (s): after the point packet that closes the
#: frame it ends (the frame closes 2 ms past its end), well within ``max_imu_wait`` (0.1 s).
IMU_LATE = 0.03


def _replay(tmp: Path, datagrams: List[Tuple[float, int, int, bytes]]) -> Dict[str, Any]:
    rec = tmp / "walk.scoutrec"
    with RecordingWriter(rec, {"config": CONFIG}, fsync=False) as w:
        for recv, sport, _dport, payload in sorted(datagrams, key=lambda r: r[0]):
            w.add(RawInput(recv=recv, device="mid360", data=payload, source=f"{SENSOR}:{sport}"))
    s = replay_file(rec, None, tmp / "out", log_setup=False)
    assert s["problems"] == [] and s["exit_code"] == 0, s
    return s["lio"]


def _late_imu(datagrams: List[Tuple[float, int, int, bytes]]) -> List[Tuple[float, int, int, bytes]]:
    return [(r + IMU_LATE, sp, dp, p) if sp in IMU_PORTS else (r, sp, dp, p) for r, sp, dp, p in datagrams]


def test_a_frame_waits_for_late_imu_packets_and_is_deskewed_by_them(tmp_path: Path) -> None:
    # the point packets end 0.25 s before the IMU's, so that the IMU covers the last frame too
    end = 1000.0 + SECONDS - 0.25
    lio = _replay(tmp_path, [r for r in _late_imu(_datagrams()) if r[1] in IMU_PORTS or r[0] <= end])
    # Without the wait every frame after the still start went to the worker before the IMU of its
    # last 30 ms had been received: all deskewed with the last motion (23 of 23 seen, deskew_imu 0).
    assert lio["frames"] >= 15 and lio["skipped"] == 0, lio
    assert lio["deskew_imu"] == lio["frames"] and lio["deskew_cv"] == 0, lio
    assert lio["imu_waits"] >= lio["frames"] and lio["imu_timeouts"] == 0, lio


def test_the_wait_is_bounded_when_the_imu_stops(tmp_path: Path) -> None:
    stop = 1000.0 + STILL + 0.8  # the IMU's last packet (receive time; the walk is under way)
    data = [r for r in _late_imu(_datagrams()) if r[1] not in IMU_PORTS or r[0] <= stop]
    lio = _replay(tmp_path, data)
    assert lio["frames"] >= 15 and lio["deskew_imu"] + lio["deskew_cv"] == lio["frames"], lio
    assert lio["deskew_imu"] >= 3, lio  # the frames before the stop
    # The frames after it waited max_imu_wait each and went on with the last motion; once the IMU had
    # been quiet for IMU_QUIET (1 s) they no longer wait (3.2 s recorded: about 0.2 s of that).
    assert 3 <= lio["imu_timeouts"] <= lio["deskew_cv"], lio


def _live_cfg() -> Any:
    cfg = config_mod.parse(config_mod.tomllib.loads(CONFIG), source="test")
    return msgspec.structs.replace(cfg, lio=msgspec.structs.replace(cfg.lio, still_samples=20, max_imu_wait=1.0))


def _imu(t: float, recv: float) -> ImuSample:
    return ImuSample(stamp=t, recv=recv, device="mid360", frame_id="base_link", accel=(0.0, 0.0, 9.81),
                     gyro=(0.0, 0.0, 0.5))


def _cloud(t0: float, recv: float, rng: np.random.Generator) -> PointCloud:
    xyz = rng.uniform(-5.0, 5.0, (2000, 3)).astype(np.float32)
    off = np.sort(rng.uniform(0.0, 0.1, 2000)).astype(np.float32)
    return PointCloud(stamp=t0, recv=recv, device="mid360", xyz=xyz, reflectivity=np.zeros(2000, np.uint8),
                      tag=np.zeros(2000, np.uint8), time_offsets=off)


def test_live_task_holds_the_frame_until_the_imu_is_published() -> None:
    """The live path (host clock, a wait on the arrival of samples, no replay polling)."""

    async def main() -> Dict[str, Any]:
        app = App(_live_cfg())
        (spec,) = lio_task.build(app)
        run = asyncio.ensure_future(spec.run(TaskState(spec)))
        try:
            rng = np.random.default_rng(3)
            subscribed = lambda: all(app.bus.topic(t).subscribers for t in ("cloud", "imu.livox"))  # noqa: E731
            assert await eventually(subscribed, 5.0)
            now = app.clock()
            t = now - 1.0
            for _ in range(40):  # the still start, up to the frame's first point
                app.bus.publish("imu.livox", _imu(t, now))
                t += 0.005
            app.bus.publish("cloud", _cloud(t, app.clock(), rng))  # its last 100 ms of IMU not yet sent
            await asyncio.sleep(0.2)
            assert app.status_providers["lio"]()["frames"] == 0  # held, not processed with the last motion
            for _ in range(25):
                app.bus.publish("imu.livox", _imu(t, app.clock()))
                t += 0.005
            status = app.status_providers["lio"]
            assert await eventually(lambda: status()["frames"] == 1, 10.0), status()
            return status()
        finally:
            run.cancel()
            await asyncio.gather(run, return_exceptions=True)

    st = run_async(main())
    assert st["deskew_imu"] == 1 and st["deskew_cv"] == 0 and st["imu_waits"] == 1 and st["imu_timeouts"] == 0, st
