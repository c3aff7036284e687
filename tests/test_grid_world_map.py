"""The demo's map against the simulated world (issue 14): free space must lie inside the building.

A short handheld demo (20 simulated s: from the start up the west strip, round the block's north-west
corner) runs the whole runtime against the emulators; its saved map is brought into the simulator's
frame (:mod:`runtime.sim.mapcheck`) and at most 0.5 % of its free cells may lie outside the outer
walls, at most 0.5 % inside solid shapes. Before the fix the Lakibeam driver turned the blind window's
distance-0 beams into +inf and the grid cleared 5 m along each of them, through the walls behind the
walker: 20 s gave about 14 % outside and 3 % inside the central block.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import msgspec
import numpy as np

from runtime.sim import mapcheck
from runtime.sim.world import World
from tests.conftest import run_async

DEMO_S = 20.0
LIMIT_PCT = 0.5


def test_demo_map_free_space_lies_inside_the_building(tmp_path: Path) -> None:
    from runtime.commands import demo

    run = tmp_path / "run"
    run.mkdir()
    cfg = demo.demo_config("handheld", tmp_path / "maps", run, 1.0, 0)
    # any free source port for the twin: a demo running elsewhere on the machine holds 127.0.0.2:2368
    lidar = cfg.devices["lidar"]
    lidar = msgspec.structs.replace(lidar, emulator=msgspec.structs.replace(lidar.emulator, source_port=0))
    cfg = msgspec.structs.replace(cfg, devices={**cfg.devices, "lidar": lidar})
    s = run_async(demo._run(cfg, argparse.Namespace(profile="handheld", duration=DEMO_S, json=True)))
    assert s["ok"], demo.format_summary(s)
    r = mapcheck.check_session(s["session_dir"], World.default(), scan_height=0.3)
    assert r.free > 20000, r.as_dict()  # a real map, not an empty one
    assert r.outside_pct <= LIMIT_PCT, r.as_dict()
    assert r.in_solids_pct <= LIMIT_PCT, r.as_dict()


def test_mapcheck_classifies_outside_and_solids() -> None:
    world = World.from_dict({
        "polygon": [{"points": [[0, 0], [10, 0], [10, 10], [0, 10]]},
                    {"points": [[4, 4], [6, 4], [6, 6], [4, 6]]}],
        "box": [{"center": [8, 8], "size": [1, 1], "height": 0.2}],  # below the scan plane
    })
    route = np.array([[1.0, 1.0]])
    pts = np.array([[5, 5], [11, 5], [2, 2], [8, 8], [-0.02, 5], [5.01, 5.01]], dtype=float)
    outside, solid = mapcheck.classify_points(world, pts, route, scan_height=0.3, margin=0.05)
    assert outside.tolist() == [False, True, False, False, False, False]  # -0.02: on the wall
    assert solid.tolist() == [True, False, False, False, False, True]
    # map frame rotated by 90 deg and shifted: the same judgement after the transform
    T = (10.0, 0.0, np.pi / 2)  # map (x, y) -> world (10 - y, x)
    map_xy = np.array([[5, 5], [5, -1], [2, 8]], dtype=float)  # world (5, 5), (11, 5), (2, 2)
    r = mapcheck.check_free_space(world, map_xy, T, route, 0.3)
    assert (r.free, r.outside, r.in_solids) == (3, 1, 1)


def test_mapcheck_reads_a_saved_map(tmp_path: Path) -> None:
    img = np.full((3, 4), 205, dtype=np.uint8)
    img[0, 3] = mapcheck.PGM_FREE  # top row = highest y
    (tmp_path / "m.pgm").write_bytes(b"P5\n# c\n4 3\n255\n" + img.tobytes())
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 0.5\norigin: [-1.0, 2.0, 0.0]\n")
    got = mapcheck.read_pgm(tmp_path / "m.pgm")
    assert np.array_equal(got, img)
    res, origin = mapcheck.read_map_yaml(tmp_path / "m.yaml")
    assert (res, origin) == (0.5, (-1.0, 2.0))
    xy = mapcheck.free_cell_centres(got == mapcheck.PGM_FREE, origin, res)
    assert xy.tolist() == [[-1.0 + 3.5 * 0.5, 2.0 + 2.5 * 0.5]]
