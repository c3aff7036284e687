"""scout bench pipeline-2d: the generated session is the sensors' real byte streams, and the timed
pipeline runs every stage on it (IMU-deskewed, matched, mapped, classified)."""

from __future__ import annotations

import argparse
from pathlib import Path

from runtime.bench import pipeline2d

REPO = Path(__file__).resolve().parents[1]


def test_generated_session_is_real_wire_bytes_in_receive_order() -> None:
    from drivers import lakibeam as lk
    from drivers import wt61c as wt

    stream, _ = pipeline2d.generate(2.0)
    imu = [r for r in stream if r[1] == "imu"]
    lid = [r for r in stream if r[1] == "lidar"]
    assert len(imu) == 200 and len(lid) == 150  # 100 Hz; 10 Hz x 1440 points / 192 per packet
    assert [r[0] for r in stream] == sorted(r[0] for r in stream)
    assert all(len(r[2]) == 33 for r in imu) and all(len(r[2]) == 1206 for r in lid)
    dec = wt.Wt61cDecoder()
    samples = [s for recv, _, data in imu for s in dec.feed(data, recv)]
    assert len(samples) == 200 and dec.parser.checksum_failures == 0
    asm = lk.ScanAssembler(lk.AssemblerParams(resolution=0.25, frequency=10.0))
    scans = [s for recv, _, data in lid for s in asm.feed(data, recv)]
    assert len(scans) >= 18 and all(s.ranges.shape[0] == 1440 for s in scans)


def test_short_session_runs_every_stage() -> None:
    args = argparse.Namespace(seconds=3.0, config=str(REPO / "config" / "handheld.toml"), seed=0, repeat=1)
    res = pipeline2d.run(args)
    print("pipeline-2d (3 s):", res["rtf_cpu"], res["rtf_wall"], res["cpu_ms_per_scan_by_stage"])
    p = res["pipeline"]
    scans = res["inputs"]["scans"]
    assert scans >= 28
    # every scan deskewed with the gyro (held until covered), except the last one at the end of input
    assert p["counters"]["deskew_imu"] >= scans - 1 and p["scans_without_gyro_cover"] <= 1
    assert p["odometry"]["matched"] >= scans - 3
    assert p["grid_scans"] >= 1 and sum(p["obstacle_levels"].values()) == scans
    assert p["lakibeam"]["rejected_missing"] == 0 and p["lakibeam"]["rejected_partial"] <= 1
    assert res["rtf_cpu"] > 0 and res["verdict"] in ("pass", "FAIL")
    assert set(res["cpu_s_by_stage"]) == {"decode", "imu", "pipeline", "grid", "obstacles"}
    # the per-stage budget table: the pipeline stage split into deskew, match and the rest, the
    # parts adding up to the measured total (to rounding), each with its share
    parts = dict(pipeline2d.stage_budget(res))
    assert set(parts) == {"decode", "imu", "pipeline: deskew", "pipeline: match", "pipeline: other", "grid", "obstacles"}
    assert parts["pipeline: match"] > 0 and parts["pipeline: deskew"] > 0
    assert abs(sum(parts.values()) - res["cpu_ms_per_scan_total"]) < 0.05 * res["cpu_ms_per_scan_total"] + 0.01
    ys = {"unit_ms": 0.25}
    rows = pipeline2d.checks({**res, "yardstick": ys})
    stage = [r for r in rows if r["figure"].strip().startswith("stage ")]
    assert len(stage) == 7 and all(" u)" in r["figure"] and r["verdict"] == "INFO" for r in stage)
    # with a yardstick the budget is judged in its units; the bare real-time factor is then a figure
    by = {r["figure"]: r for r in rows}
    assert by["real-time factor (CPU time)"]["verdict"] == "INFO"
    assert by["CPU per scan, CSM-aces units"]["verdict"] in ("PASS", "FAIL")
    assert pipeline2d.checks(res)[0]["verdict"] in ("PASS", "FAIL")  # without one: the 25x budget


def test_session_longer_than_one_walk_has_no_pose_jump() -> None:
    """The default 60 s outlasts the 53 s walk: the next lap must follow on as a person would walk it
    (a looped walk snapped the heading by 90° at the seam, which no gyro reading accounts for)."""
    import numpy as np

    from runtime.sim.scenario import build_scenario
    from runtime.settings.sim import SimSettings

    one = build_scenario(SimSettings(motion="handheld", loop_motion=False), t0=0.0).trajectory.duration
    sc = pipeline2d.walk_scenario()
    assert sc.loop_motion and sc.trajectory.duration >= one
    t = np.arange(0.0, one + 10.0, 0.01)
    p = sc.poses_at(t)
    step = np.hypot(np.diff(p[:, 0]), np.diff(p[:, 1]))
    dyaw = np.abs((np.diff(p[:, 2]) + np.pi) % (2 * np.pi) - np.pi)
    assert step.max() < 0.05 and dyaw.max() < 0.05  # walking speed and 3 rad/s turns, over 10 ms
    # after the seam the walk goes on through the building: it is back on the first leg, not standing
    assert np.ptp(p[t > one + 3.0, 1]) > 1.0
