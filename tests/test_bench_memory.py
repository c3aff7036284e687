"""scout bench memory: the service config is the shipped handheld profile pointed at the twins, and a
short run of `scout run` is sampled (figures printed, not asserted)."""

from __future__ import annotations

from pathlib import Path

from runtime import config as config_mod
from runtime.bench import memory
from tests.conftest import run_async


def test_service_config_is_the_shipped_profile_on_the_twins(tmp_path: Path) -> None:
    ep = {"wt61c": "/tmp/imu-tty", "lakibeam": {"ip": "127.9.0.2", "dest_port": 4000}, "livox": {"ip": "127.9.0.3"}}
    text = memory.service_config(tmp_path, ep)
    cfg = config_mod.parse(config_mod.tomllib.loads(text))
    devs = cfg.enabled_devices()
    assert {n: d.type_name for n, d in devs.items()} == {"imu": "wt61c", "lidar": "lakibeam", "mid360": "livox"}
    shipped = config_mod.load(str(memory.REPO / "config" / "handheld.toml"))
    assert devs["lidar"].rcvbuf == shipped.devices["lidar"].rcvbuf  # the profile's own settings are kept
    assert devs["lidar"].port == 4000 and devs["lidar"].device_ip == "127.9.0.2" and not devs["lidar"].http.enabled
    assert cfg.mapping.autosave_interval == shipped.mapping.autosave_interval
    assert cfg.mapping.maps_dir == str(tmp_path / "maps")


def test_short_run_samples_the_service(tmp_path: Path) -> None:
    res = run_async(memory.measure_profile(tmp_path, "handheld", seconds=4.0, interval=0.5))
    print("memory (4 s, handheld):", {k: res[k] for k in ("peak_mb", "rss_end_mb", "rss_samples", "verdict")})
    assert res["exit_code"] == 0
    assert res["rss_samples"] >= 6 and 10.0 < res["peak_mb"] < 2000.0
    assert res["verdict"] in ("pass", "FAIL")
    devs = res["status_at_end"]["devices"]
    assert {n: d["state"] for n, d in devs.items()} == {"imu": "connected", "lidar": "connected"}
    assert res["final_save"]["path"]  # the mapping session was started and saved at the end
    assert res["twins"]["wt61c"]["readings"] > 300


def test_rows_budget_the_scans_the_odometry_dropped() -> None:
    """Issue 15, live: no scan may be dropped because matching fell behind (``scan -> odometry``)."""
    from runtime.bench import memory

    fig = {"summary": {"handheld": {"peak_mb": 120.0, "slope_mb_per_10min": 1.0,
                                    "scans_dropped": memory._scans_dropped({"status_at_end": {"bus_dropped": {}}})}}}
    rows = {r["figure"]: r for r in memory.checks(fig)}
    assert rows["handheld: scans dropped before matching"]["verdict"] == "PASS"
    st = {"status_at_end": {"bus_dropped": {"scan->odometry": 3, "scan.registered->mapping": 9}}}
    assert memory._scans_dropped(st) == 3
    fig["summary"]["handheld"]["scans_dropped"] = 3
    assert {r["figure"]: r for r in memory.checks(fig)}["handheld: scans dropped before matching"]["verdict"] == "FAIL"
    assert memory._scans_dropped({}) is None
