"""Map file formats, byte by byte, and the Nav2 map_server loading rules on a map of known layout.

The loader below is written from nav2_map_server's documented behaviour (ros-navigation/navigation2:
nav2_map_server/src/map_io.cpp, ``loadMapYaml`` and ``loadMapFromFile``), independently of
drivers.formats (nav2map, png, preview, tum) and runtime.mapsave:

* yaml: ``image`` (relative to the yaml's folder), ``resolution``, ``origin`` (exactly 3 numbers),
  ``free_thresh``, ``occupied_thresh``, ``negate`` (int, or bool) are required; ``mode`` defaults to
  trinary;
* pixel shade = value / maxval (averaged over channels); ``occ = 1 - shade`` unless negate;
  trinary: occupied (100) if ``occupied_thresh < occ``, free (0) if ``occ < free_thresh``, else -1;
* ``data[width * (height - y - 1) + x]`` = cell of image pixel (x, y): image row 0 is the top, i.e.
  the highest map y; the origin is the map position of the lower-left pixel's corner.
"""

from __future__ import annotations

import math
import re
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from algos.grid import OccupancyGrid
from drivers.formats import nav2map, png, preview, tum
from runtime import mapsave
from tests import product_params as pp

# -- an independent Nav2-style loader --------------------------------------------------------------


def parse_yaml_subset(text: str) -> dict:
    """Block mapping of plain scalars and flow sequences (what map.yaml files use), YAML 1.2 typing."""
    out = {}
    for raw in text.splitlines():
        line = raw.split(" #")[0].rstrip()
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        m = re.fullmatch(r"([A-Za-z_][A-Za-z0-9_]*):\s*(.*)", line)
        assert m, f"not a 'key: value' line: {raw!r}"
        key, val = m.group(1), m.group(2).strip()
        assert key not in out, f"duplicate key {key}"
        if val.startswith("["):
            assert val.endswith("]"), raw
            out[key] = [_scalar(v.strip()) for v in val[1:-1].split(",") if v.strip()]
        else:
            out[key] = _scalar(val)
    return out


def _scalar(v: str):
    if re.fullmatch(r"[-+]?[0-9]+", v):
        return int(v)
    if re.fullmatch(r"[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?", v):
        return float(v)
    if v in ("true", "false"):
        return v == "true"
    return v.strip("'\"")


def read_pgm(data: bytes):
    """Netpbm P5: magic, whitespace-separated width, height, maxval (comments from '#' to end of
    line allowed in the header), then exactly one whitespace byte, then the raster."""
    assert data[:2] == b"P5", "not a binary PGM"
    pos = 2
    fields = []
    while len(fields) < 3:
        c = data[pos : pos + 1]
        if c == b"#":
            pos = data.index(b"\n", pos) + 1
        elif c.isspace():
            pos += 1
        else:
            m = re.match(rb"[0-9]+", data[pos:])
            assert m, f"bad header at byte {pos}"
            fields.append(int(m.group()))
            pos += m.end()
    assert data[pos : pos + 1].isspace(), "the raster must follow one whitespace byte"
    pos += 1
    w, h, maxval = fields
    assert 0 < maxval < 65536
    depth = 1 if maxval < 256 else 2
    raster = np.frombuffer(data, dtype=np.uint8 if depth == 1 else ">u2", count=w * h, offset=pos)
    assert len(data) == pos + w * h * depth, "trailing or missing raster bytes"
    return raster.reshape(h, w), maxval


def nav2_load(yaml_path: Path):
    doc = parse_yaml_subset(yaml_path.read_text())
    for key in ("image", "resolution", "origin", "free_thresh", "occupied_thresh", "negate"):
        assert key in doc, f"map_server requires {key!r}"
    assert doc["image"], "the image tag was empty"
    image = Path(doc["image"])
    if not image.is_absolute():
        image = yaml_path.parent / image
    assert isinstance(doc["origin"], list) and len(doc["origin"]) == 3
    assert isinstance(doc["negate"], (int, bool))
    mode = doc.get("mode", "trinary")
    assert mode == "trinary"
    pix, maxval = read_pgm(image.read_bytes())
    h, w = pix.shape
    shade = pix.astype(np.float64) / maxval
    occ = shade if doc["negate"] else 1.0 - shade
    cells = np.full((h, w), -1, dtype=np.int8)
    cells[doc["occupied_thresh"] < occ] = 100
    cells[(occ < doc["free_thresh"]) & ~(doc["occupied_thresh"] < occ)] = 0
    data = np.empty(w * h, dtype=np.int8)
    for y in range(h):  # data[width * (height - y - 1) + x] = pixel (x, y)
        data[w * (h - y - 1) : w * (h - y)] = cells[y]
    return {"width": w, "height": h, "resolution": float(doc["resolution"]),
            "origin": [float(v) for v in doc["origin"]], "data": data}


def cell_at(m, x, y):
    """The loaded map's value at world point (x, y) (origin = lower-left corner of pixel row 0)."""
    i = math.floor((x - m["origin"][0]) / m["resolution"])
    j = math.floor((y - m["origin"][1]) / m["resolution"])
    assert 0 <= i < m["width"] and 0 <= j < m["height"], (x, y)
    return int(m["data"][j * m["width"] + i])


# -- the known layout ----------------------------------------------------------------------------


def known_grid():
    """A sensor at (1.05, 2.05) sees a wall 2 m east and a post 1 m north; nothing south or west.

    Asymmetric on purpose: a missing row flip or a misplaced origin moves the walls."""
    g = OccupancyGrid(pp.grid(resolution=0.1, max_range=10.0, no_return_range=0.0, tile_size=16))
    angles = np.array([0.0, math.pi / 2, 0.05])
    ranges = np.array([2.0, 1.0, 2.0 / math.cos(0.05)])
    for _ in range(5):  # p_miss 0.4: four passes take a cell below free_thresh 0.196
        g.integrate((1.05, 2.05, 0.0), ranges, angles)
    return g


def test_nav2_loader_rules_on_a_known_layout(tmp_path):
    g = known_grid()
    res = mapsave.save_session(tmp_path, g, np.array([[0.0, 1.05, 2.05, 0.0]]), {})
    m = nav2_load(tmp_path / "map.yaml")
    doc = parse_yaml_subset((tmp_path / "map.yaml").read_text())
    # The keys map_server's saver writes, in its order, with trinary mode and no negation.
    assert list(doc) == ["image", "mode", "resolution", "origin", "negate", "occupied_thresh", "free_thresh"]
    assert doc["image"] == "map.pgm" and doc["mode"] == "trinary" and doc["negate"] == 0
    assert (doc["occupied_thresh"], doc["free_thresh"]) == (0.65, 0.196)
    assert m["resolution"] == 0.1
    assert (m["width"], m["height"]) == (res.width, res.height)
    assert m["origin"][2] == 0.0
    # The origin is a cell corner on the grid's lattice.
    assert m["origin"][0] / 0.1 == pytest.approx(round(m["origin"][0] / 0.1), abs=1e-9)
    # Walls where the beams ended, free space along them, unknown elsewhere.
    assert cell_at(m, 3.05, 2.05) == 100  # east wall
    assert cell_at(m, 1.05, 3.05) == 100  # north post
    for x in (1.15, 1.55, 2.05, 2.95):
        assert cell_at(m, x, 2.05) == 0
    for y in (2.15, 2.55, 2.95):
        assert cell_at(m, 1.05, y) == 0
    # The map spans exactly the observed cells: x 1.0..3.1, y 2.0..3.1.
    assert m["origin"][:2] == [pytest.approx(1.0), pytest.approx(2.0)]
    assert (m["width"], m["height"]) == (21, 11)
    # Space never seen is unknown: the top right. (With the rows flipped, the top row would be
    # the beams' row y = 2.0..2.1 and this cell free, and the north post would sit at y = 2.05.)
    assert cell_at(m, 2.5, 3.05) == -1
    assert cell_at(m, 1.55, 2.55) == -1
    # Every map cell loads exactly as the grid classified it.
    codes, (ix0, iy0) = g.classify(0.65, 0.196)
    assert np.array_equal(m["data"].reshape(m["height"], m["width"]), codes)


def test_trinary_pixels_load_back_as_their_class(tmp_path):
    g = known_grid()
    mapsave.save_session(tmp_path, g, np.zeros((0, 4)), {})
    pix, maxval = read_pgm((tmp_path / "map.pgm").read_bytes())
    assert maxval == 255 and set(np.unique(pix).tolist()) == {0, 205, 254}
    occ = 1.0 - np.array([0, 254, 205]) / 255.0
    assert 0.65 < occ[0]  # occupied
    assert occ[1] < 0.196  # free
    assert not (0.65 < occ[2]) and not (occ[2] < 0.196)  # unknown (0.19608 vs 0.196)


# -- byte-level checks ---------------------------------------------------------------------------


def test_pgm_bytes():
    img = np.array([[0, 254, 205], [205, 0, 254]], dtype=np.uint8)
    data = nav2map.encode_pgm(img, "CREATOR: test 0.050 m/pix")
    assert data == b"P5\n# CREATOR: test 0.050 m/pix\n3 2\n255\n" + bytes([0, 254, 205, 205, 0, 254])
    assert nav2map.encode_pgm(img) == b"P5\n3 2\n255\n" + img.tobytes()
    with pytest.raises(ValueError):
        nav2map.encode_pgm(np.zeros((0, 3), np.uint8))


def test_yaml_bytes():
    y = nav2map.encode_map_yaml("map.pgm", 0.05, (-12.35, -8.200000000000001, 0.0))
    assert y == (
        b"image: map.pgm\nmode: trinary\nresolution: 0.05\norigin: [-12.35, -8.2, 0.0]\n"
        b"negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    assert parse_yaml_subset(y.decode())["origin"] == [-12.35, -8.2, 0.0]


def _png_chunks(data: bytes):
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, out = 8, []
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n : pos + 12 + n])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF, kind
        out.append((kind, body))
        pos += 12 + n
    assert pos == len(data)
    return out


def test_png_indexed_bytes():
    idx = np.array([[0, 1, 2], [3, 4, 5]], dtype=np.uint8)
    data = png.encode_png(idx, preview.PREVIEW_PALETTE)
    chunks = _png_chunks(data)
    assert [k for k, _ in chunks] == [b"IHDR", b"PLTE", b"IDAT", b"IEND"]
    assert chunks[0][1] == struct.pack(">IIBBBBB", 3, 2, 8, 3, 0, 0, 0)
    assert chunks[1][1] == preview.PREVIEW_PALETTE.tobytes()
    assert zlib.decompress(chunks[2][1]) == bytes([0, 0, 1, 2, 0, 3, 4, 5])
    assert chunks[3][1] == b""


def test_png_grey_and_rgb_bytes():
    grey = np.array([[7, 9]], dtype=np.uint8)
    ch = _png_chunks(png.encode_png(grey))
    assert ch[0][1][8:10] == bytes([8, 0]) and zlib.decompress(ch[1][1]) == b"\x00\x07\x09"
    rgb = np.array([[[1, 2, 3], [4, 5, 6]]], dtype=np.uint8)
    ch = _png_chunks(png.encode_png(rgb))
    assert ch[0][1][8:10] == bytes([8, 2]) and zlib.decompress(ch[1][1]) == b"\x00" + bytes(range(1, 7))
    with pytest.raises(ValueError):
        png.encode_png(np.array([[9]], np.uint8), preview.PREVIEW_PALETTE)  # index out of palette


def test_preview_png_shows_map_and_trajectory(tmp_path):
    g = known_grid()
    traj = np.array([[0.0, 1.05, 2.05, 0.0], [1.0, 2.05, 2.05, 0.0]])
    mapsave.save_session(tmp_path, g, traj, {})
    chunks = dict(_png_chunks((tmp_path / "map.png").read_bytes()))
    w, h = struct.unpack(">II", chunks[b"IHDR"][:8])
    rows = np.frombuffer(zlib.decompress(chunks[b"IDAT"]), np.uint8).reshape(h, w + 1)
    assert (rows[:, 0] == 0).all()
    pgm, _ = read_pgm((tmp_path / "map.pgm").read_bytes())
    img = rows[: pgm.shape[0], 1 : 1 + pgm.shape[1]]  # the map; the legend strip is below it
    h = pgm.shape[0]
    # Outside the drawn path the preview is the map, in palette indices.
    lut = {0: preview.PREVIEW_OCCUPIED, 254: preview.PREVIEW_FREE, 205: preview.PREVIEW_UNKNOWN}
    untouched = ~np.isin(img, [preview.PREVIEW_PATH, preview.PREVIEW_START, preview.PREVIEW_END])
    expect = np.vectorize(lut.get)(pgm)
    assert np.array_equal(img[untouched], expect[untouched])
    # The path runs along the row of y = 2.05 (image row counted from the top).
    m = parse_yaml_subset((tmp_path / "map.yaml").read_text())
    row = h - 1 - math.floor((2.05 - m["origin"][1]) / m["resolution"])
    assert (img[row] == preview.PREVIEW_PATH).sum() >= 5
    assert (img == preview.PREVIEW_START).any() and (img == preview.PREVIEW_END).any()


def _preview_pixels(path: Path) -> np.ndarray:
    chunks = dict(_png_chunks(path.read_bytes()))
    w, h = struct.unpack(">II", chunks[b"IHDR"][:8])
    assert chunks[b"PLTE"] == preview.PREVIEW_PALETTE.tobytes()
    return np.frombuffer(zlib.decompress(chunks[b"IDAT"]), np.uint8).reshape(h, w + 1)[:, 1:]


def _longest_run(mask: np.ndarray) -> int:
    """Longest horizontal run of True in any row."""
    best = 0
    for row in mask:
        padded = np.concatenate([[0], row.astype(np.int8), [0]])
        edges = np.flatnonzero(np.diff(padded))
        if edges.size:
            best = max(best, int((edges[1::2] - edges[::2]).max()))
    return best


def room_grid(resolution: float) -> OccupancyGrid:
    """A round room 12 m across (walls at 6 m from the centre): a map about 12 m wide."""
    g = OccupancyGrid(pp.grid(resolution=resolution, max_range=10.0, no_return_range=0.0, tile_size=64))
    ang = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    for _ in range(4):
        g.integrate((0.0, 0.0, 0.0), np.full(ang.shape, 6.0), ang)
    return g


@pytest.mark.parametrize("resolution", [0.05, 0.1])
def test_preview_has_a_scale_bar_and_a_legend_strip(tmp_path, resolution):
    """map.png = the map, then a strip under it with a scale bar of a round length (here 2 m: the
    1-2-5 length at most a quarter of the ~12 m wide map), exactly that long in map pixels, and the
    legend's start, end and trajectory colours; the map itself is not covered."""
    traj = np.array([[0.0, -2.0, 0.0, 0.0], [1.0, 0.0, 1.0, 0.0], [2.0, 2.0, 0.0, 0.0]])
    mapsave.save_session(tmp_path, room_grid(resolution), traj, {})
    pgm, _ = read_pgm((tmp_path / "map.pgm").read_bytes())
    h, w = pgm.shape
    assert 8.0 < w * resolution < 20.0  # so the round length is 2 m
    img = _preview_pixels(tmp_path / "map.png")
    assert img.shape[0] > h and img.shape[1] >= w
    strip = img[h:]
    # The map region is the map and the trajectory only: no ink, no strip colour on it.
    assert not np.isin(img[:h, :w], [preview.PREVIEW_INK, preview.PREVIEW_MARGIN]).any()
    # The bar: the longest run of ink in the strip, 2 m long in map pixels.
    assert _longest_run(strip == preview.PREVIEW_INK) == round(2.0 / resolution)
    # The legend: a swatch of each trajectory colour (squares for start and end, a line for the path).
    for colour in (preview.PREVIEW_START, preview.PREVIEW_END, preview.PREVIEW_PATH):
        assert (strip == colour).any(), colour
    assert (strip == preview.PREVIEW_MARGIN).mean() > 0.5  # mostly background: the text is small
    # The bar's label and the words are ink beside it, not one more bar.
    assert (strip == preview.PREVIEW_INK).sum() > round(2.0 / resolution) * 2


def test_scale_bar_lengths_are_round_and_fit_a_quarter_of_the_map():
    cases = [  # (map width px, resolution) -> (metres, label, pixels)
        ((21, 0.1), (0.5, "0.5", 5)),
        ((240, 0.05), (2.0, "2", 40)),
        ((1000, 0.05), (10.0, "10", 200)),
        ((4000, 0.05), (50.0, "50", 1000)),
        ((3, 0.05), (0.02, "0.02", 1)),
        ((16000, 0.0125), (50.0, "50", 4000)),
    ]
    for (w, res), want in cases:
        bar = preview.scale_bar(w, res)
        assert (bar.metres, bar.label, bar.pixels) == want, (w, res)
        assert bar.metres <= w * res / 4 + 1e-12


def test_preview_widens_a_narrow_map_to_hold_the_legend():
    codes = np.full((6, 4), preview.PREVIEW_FREE, np.uint8)
    out = preview.render_preview(codes, (0.0, 0.0), 0.05, np.zeros((0, 4)))
    assert out.shape[1] > 4 and out.shape[0] > 6
    assert (out[:6, :4] == preview.PREVIEW_FREE).all()
    assert (out[:6, 4:] == preview.PREVIEW_MARGIN).all()  # right of the map: the strip's colour


def test_tum_bytes():
    data = tum.encode_tum(np.array([[12.5, 1.0, -2.0, math.pi / 2]]))
    lines = data.decode().splitlines()
    assert lines[0].startswith("#")
    f = lines[1].split()
    assert f[0] == "12.500000" and len(f) == 8
    assert [float(v) for v in f[1:4]] == [1.0, -2.0, 0.0]
    assert float(f[6]) == pytest.approx(math.sin(math.pi / 4)) and float(f[7]) == pytest.approx(math.cos(math.pi / 4))
    assert tum.encode_tum([]) == b"# timestamp x y z qx qy qz qw\n"


def test_session_json_and_files(tmp_path):
    import json

    g = known_grid()
    res = mapsave.save_session(tmp_path, g, np.array([[1.0, 0, 0, 0]]), {"note": "x", "bad": float("inf")})
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["map.pgm", "map.png", "map.yaml", "session.json", "trajectory.tum"]
    info = json.loads((tmp_path / "session.json").read_text())
    assert info["note"] == "x" and info["bad"] is None
    assert info["map"]["width"] == res.width and info["map"]["resolution"] == 0.1
    assert info["map"]["cells"]["occupied"] >= 2
    assert set(info["save"]["timings_s"]) >= {"classify_s", "png_s"}
    assert info["trajectory"]["poses"] == 1
