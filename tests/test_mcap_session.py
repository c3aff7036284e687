"""session.mcap: written with every session save (here: ``scout replay`` of a CARMEN slice) and by
``scout export SESSION --mcap``, read back with the ``mcap`` package's reader (an independent
implementation of the spec): schemas, channels, statistics and message contents."""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any, Dict, List

import numpy as np
import pytest

mcap_reader = pytest.importorskip("mcap.reader")

from drivers.formats.mcap_writer import McapWriter  # noqa: E402
from runtime.cli import main as cli_main  # noqa: E402
from runtime.commands.export import read_tum
from runtime.sim.mapcheck import read_pgm  # noqa: E402
from tests.test_rosbag_replay import carmen_slice  # noqa: E402

SCHEMAS = {"/map": "foxglove.Grid", "/trajectory": "foxglove.PosesInFrame", "/tf": "foxglove.FrameTransform",
           "/tf_static": "foxglove.FrameTransform"}


def read_all(path: Path) -> Dict[str, List[Any]]:
    out: Dict[str, List[Any]] = {}
    with open(path, "rb") as f:
        r = mcap_reader.make_reader(f)
        summ = r.get_summary()
        assert summ is not None and summ.statistics is not None
        for schema, channel, message in r.iter_messages():
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            assert schema.name == SCHEMAS[channel.topic]
            json.loads(schema.data)
            out.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
        assert summ.statistics.message_count == sum(len(v) for v in out.values())
        assert {c.topic for c in summ.channels.values()} == set(SCHEMAS)
    return out


def check_session(folder: Path, msgs: Dict[str, List[Any]]) -> None:
    pgm = read_pgm(folder / "map.pgm")
    traj = read_tum(folder / "trajectory.tum")
    (_, g), = msgs["/map"]
    assert g["column_count"] == pgm.shape[1] and g["fields"][0]["type"] == 2
    cells = np.frombuffer(base64.b64decode(g["data"]), dtype=np.int8).reshape(pgm.shape)[::-1]
    assert np.array_equal(cells == 100, pgm == 0) and np.array_equal(cells == 0, pgm == 254)
    (_, path), = msgs["/trajectory"]
    assert len(path["poses"]) == traj.shape[0]
    p = path["poses"][-1]["position"]
    assert abs(p["x"] - traj[-1, 1]) < 1e-5 and abs(p["y"] - traj[-1, 2]) < 1e-5
    tfs = [m for _, m in msgs["/tf"]]
    assert tfs[0]["parent_frame_id"] == "map" and tfs[0]["child_frame_id"] == "odom"
    assert all(m["child_frame_id"] == "base_link" for m in tfs[1:])
    assert [t for t, _ in msgs["/tf"]] == sorted(t for t, _ in msgs["/tf"])


def test_replay_writes_session_mcap_and_export_rebuilds_it(shared_data: Path, tmp_path: Path, capsys: Any) -> None:
    log = carmen_slice(shared_data, tmp_path / "a.clf", 120)
    assert cli_main(["replay", str(log), "--out", str(tmp_path / "r")]) == 0
    folder = Path(capsys.readouterr().out.strip().splitlines()[-1])
    msgs = read_all(folder / "session.mcap")
    check_session(folder, msgs)
    assert len(msgs["/tf"]) == 1 + 120
    # an older session without it: scout export rebuilds it from the map files
    (folder / "session.mcap").unlink()
    assert cli_main(["export", str(folder), "--mcap"]) == 0
    check_session(folder, read_all(folder / "session.mcap"))
    assert cli_main(["export", str(folder), "--mcap"]) == 1  # exists: needs --force
    # bounded: a small budget keeps the map and the path, and fewer transforms
    size = (folder / "session.mcap").stat().st_size
    assert cli_main(["export", str(folder), "--mcap", "--force", "--max-bytes", str(size - 15000)]) == 0
    small = read_all(folder / "session.mcap")
    assert (folder / "session.mcap").stat().st_size <= size - 15000
    assert 2 < len(small["/tf"]) < 1 + 120
    a, b = small["/tf"][-1][1]["translation"], msgs["/tf"][-1][1]["translation"]  # the last pose is kept
    assert abs(a["x"] - b["x"]) < 1e-5 and abs(a["y"] - b["y"]) < 1e-5


def test_mcap_off_writes_none(shared_data: Path, tmp_path: Path, capsys: Any) -> None:
    log = carmen_slice(shared_data, tmp_path / "a.clf", 20)
    cfg = tmp_path / "c.toml"
    cfg.write_text("[mapping]\nmcap = false\n")
    assert cli_main(["replay", str(log), "--config", str(cfg), "--out", str(tmp_path / "r")]) == 0
    folder = Path(capsys.readouterr().out.strip().splitlines()[-1])
    assert (folder / "map.pgm").exists() and not (folder / "session.mcap").exists()


def test_writer_empty_and_raw_channels(tmp_path: Path) -> None:
    """A file with a schema-less channel and no messages is still valid MCAP."""
    w = McapWriter()
    w.add_channel("/raw", 0, "json")
    p = tmp_path / "e.mcap"
    p.write_bytes(w.finish())
    with open(p, "rb") as f:
        r = mcap_reader.make_reader(f)
        assert list(r.iter_messages()) == []
        assert r.get_summary().statistics.channel_count == 1
