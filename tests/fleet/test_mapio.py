"""ROS map I/O: round trips, nav2_map_server's three modes, Nav2's own maps, yaw, limits and every error."""

from __future__ import annotations

import math
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.errors import MapError
from fleet.mapio import (FREE, MAX_MAP_CELLS, MAX_MAP_SIDE_CELLS, MIN_RESOLUTION_M, OCCUPIED, UNKNOWN, MapYaml, OccupancyMap, decode_image,
                         decode_map, encode_map, nav2_values, parse_map_yaml, parse_pgm, read_ros_map, write_ros_map)

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
MAPS = Path(__file__).resolve().parent / "data" / "maps"
NAV2 = MAPS / "nav2"
#: nav2_map_server/test/test_constants.cpp, g_valid_image_content: the cells map_server
#: publishes for testmap.{png,bmp,pgm}, row 0 the bottom row (see tests/fleet/data/maps/README.md).
NAV2_TESTMAP = [
    0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
    100, 100, 100, 100, 0, 0, 100, 100, 100, 0,
    100, 100, 100, 100, 0, 0, 100, 100, 100, 0,
    100, 0, 0, 0, 0, 0, 0, 0, 0, 0,
    100, 0, 0, 0, 0, 0, 0, 0, 0, 0,
    100, 0, 0, 0, 0, 0, 100, 100, 0, 0,
    100, 0, 0, 0, 0, 0, 100, 100, 0, 0,
    100, 0, 0, 0, 0, 0, 100, 100, 0, 0,
    100, 0, 0, 0, 0, 0, 100, 100, 0, 0,
    100, 0, 0, 0, 0, 0, 0, 0, 0, 0,
]

GOOD_YAML = """image: map.pgm
resolution: 0.050000
origin: [-16.250000, -16.250000, 0.000000]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
"""


def _meta(**kw: object) -> MapYaml:
    base = dict(image="m.pgm", resolution_m=0.05, origin_xy_m=(0.0, 0.0), negate=False,
                occupied_thresh=0.65, free_thresh=0.196)
    base.update(kw)
    return MapYaml(**base)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), rows=st.integers(1, 30), cols=st.integers(1, 30),
       res=st.floats(0.001, 2.0), ox=st.floats(-1e3, 1e3), oy=st.floats(-1e3, 1e3), yaw=st.floats(-4.0, 4.0))
def test_round_trip_in_memory_and_on_disk(tmp_path_factory, seed, rows, cols, res, ox, oy, yaw) -> None:
    rng = np.random.default_rng(seed)
    data = rng.choice(np.array([FREE, OCCUPIED, UNKNOWN], np.int8), size=(rows, cols))
    m = OccupancyMap(data=data, resolution_m=res, origin_xy_m=(ox, oy), yaw_rad=yaw)
    yaml_text, pgm = encode_map(m)
    back = decode_map(parse_map_yaml(yaml_text, "t.yaml"), parse_pgm(pgm, "t.pgm"))
    np.testing.assert_array_equal(back.data, data)
    assert back.resolution_m == res and back.origin_xy_m == (ox, oy) and back.yaw_rad == yaw
    path = tmp_path_factory.mktemp("m") / "floor.yaml"
    write_ros_map(m, path)
    assert "image: floor.pgm" in path.read_text()
    disk = read_ros_map(path)
    np.testing.assert_array_equal(disk.data, data)
    assert disk.resolution_m == res and disk.origin_xy_m == (ox, oy) and disk.yaw_rad == yaw


def test_trinary_rule_like_map_io() -> None:
    """map_io: p = 1 - v/255 (v/255 with negate); occupied if p >= occ, then free if p <= free."""
    v = np.arange(256, dtype=np.uint8).reshape(16, 16)
    for negate in (False, True):
        m = decode_map(_meta(negate=negate), v)
        flat = m.data[::-1].reshape(-1)  # back to file order
        for value, got in enumerate(flat.tolist()):
            p = np.float32(value) / np.float32(255.0)
            p = p if negate else np.float32(1.0) - p
            expected = FREE if p <= np.float32(0.196) else OCCUPIED if p >= np.float32(0.65) else UNKNOWN
            assert got == expected, (negate, value)
    # map_saver's three values.
    m = decode_map(_meta(), np.array([[0, 254, 205]], np.uint8))
    assert m.data.tolist() == [[OCCUPIED, FREE, UNKNOWN]]
    # The thresholds are inclusive (map_io's >= and <=): p = 1 exactly is occupied at 1.0, p = 0 free at 0.0.
    edge = decode_map(_meta(occupied_thresh=1.0, free_thresh=0.0), np.array([[0, 255, 128]], np.uint8))
    assert edge.data.tolist() == [[OCCUPIED, FREE, UNKNOWN]]


def test_scale_mode_like_map_io() -> None:
    """Nav2's TenByTen grey levels (0, 26, 51, 179, 255) in scale mode: the cells in between get
    round(100 (p - free) / (occ - free)), computed here in plain doubles."""
    grey = np.array([[0, 26, 51, 179, 205, 255]], np.uint8)
    meta = _meta(mode="scale", occupied_thresh=0.9, free_thresh=0.1)
    got = nav2_values(meta, grey)[0].tolist()
    want = []
    for g in grey[0].tolist():
        p = 1.0 - g / 255.0
        want.append(100 if p >= 0.9 else 0 if p <= 0.1 else int(math.floor(100 * (p - 0.1) / 0.8 + 0.5)))
    assert got == want and any(0 < w < 100 for w in got)
    # The fleet's grid reads those values as map_saver writes them: >= 90 occupied, <= 10 free.
    trin = decode_map(meta, grey).data[0].tolist()
    assert trin == [OCCUPIED if w >= 90 else FREE if w <= 10 else UNKNOWN for w in want]
    # map_saver's "unknown" grey 205 is p = 0.19608, just above free_thresh 0.196: in scale mode
    # map_io gives it round(0.017) = 0, free. So does the fleet (docs/scenario.md warns of it).
    tri = np.array([[0, 254, 205]], np.uint8)
    assert nav2_values(_meta(mode="scale"), tri).tolist() == [[OCCUPIED, FREE, FREE]]
    assert decode_map(_meta(), tri).data.tolist() == [[OCCUPIED, FREE, UNKNOWN]]


def test_raw_mode_like_map_io() -> None:
    """raw: the grey value is the cell value; above 100 unknown; negate and alpha unused."""
    grey = np.arange(256, dtype=np.uint8).reshape(1, -1)
    for negate in (False, True):
        vals = nav2_values(_meta(mode="raw", negate=negate), grey, alpha=np.zeros_like(grey))[0]
        assert vals.tolist() == [g if g <= 100 else UNKNOWN for g in range(256)]
    trin = decode_map(_meta(mode="raw", occupied_thresh=0.65, free_thresh=0.196), grey).data[0].tolist()
    assert trin == [OCCUPIED if 65 <= g <= 100 else FREE if g <= 20 else UNKNOWN for g in range(256)]


def test_alpha_makes_cells_unknown_except_in_raw(tmp_path: Path) -> None:
    from PIL import Image

    la = np.zeros((2, 3, 2), np.uint8)
    la[..., 0] = [[0, 254, 0], [254, 0, 254]]
    la[..., 1] = [[255, 255, 0], [128, 255, 255]]
    Image.fromarray(la, "LA").save(tmp_path / "a.png")
    grey, alpha = decode_image((tmp_path / "a.png").read_bytes(), "a.png")
    assert alpha is not None
    for mode in ("trinary", "scale"):
        got = nav2_values(_meta(mode=mode), grey, alpha).tolist()
        assert got == [[OCCUPIED, FREE, UNKNOWN], [UNKNOWN, OCCUPIED, FREE]], mode
    raw = nav2_values(_meta(mode="raw"), grey, alpha).tolist()
    assert raw == [[0, UNKNOWN, 0], [UNKNOWN, 0, UNKNOWN]]


def test_16_bit_pgm_and_colour_images(tmp_path: Path) -> None:
    """16-bit samples become (v + 128) // 257 (GraphicsMagick's 16 to 8 bits); colour the Rec. 601 luma."""
    from PIL import Image

    v16 = [0, 1000, 32896, 65535]
    p5 = b"P5\n4 1\n65535\n" + b"".join(v.to_bytes(2, "big") for v in v16)
    p2 = b"P2\n4 1\n65535\n" + " ".join(map(str, v16)).encode() + b"\n"
    for data in (p5, p2):
        grey, alpha = decode_image(data, "16.pgm")
        assert grey.tolist() == [[(v + 128) // 257 for v in v16]] and alpha is None
    rgb = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 200, 30]]], np.uint8)
    Image.fromarray(rgb, "RGB").save(tmp_path / "c.bmp")
    grey, _ = decode_image((tmp_path / "c.bmp").read_bytes(), "c.bmp")
    want = [int(math.floor(0.299 * r + 0.587 * g + 0.114 * b + 0.5)) for r, g, b in rgb[0].tolist()]
    assert grey.tolist() == [want]


def test_rows_are_flipped_so_row_zero_is_the_bottom() -> None:
    pgm = b"P5\n2 2\n255\n" + bytes([0, 254, 254, 254])  # top-left pixel occupied
    m = decode_map(_meta(), parse_pgm(pgm, "x.pgm"))
    assert m.data[1, 0] == OCCUPIED and m.data[0, 0] == FREE


def test_ascii_pgm_comments_and_small_maxval() -> None:
    p2 = b"P2\n# a comment\n3 2\n# another\n15\n0 15 7\n15 15 # tail\n 0\n"
    img = parse_pgm(p2, "a.pgm")
    np.testing.assert_array_equal(img, [[0, 255, 119], [255, 255, 0]])
    p5 = b"P5 # c\n2 1 255\n" + bytes([7, 9])
    np.testing.assert_array_equal(parse_pgm(p5, "b.pgm"), [[7, 9]])


def test_paper_map() -> None:
    yaml_path = SHARED / "maps" / "paper-factory" / "map.yaml"
    if not yaml_path.exists():
        pytest.skip("the paper's map is not in ../shared")
    m = read_ros_map(yaml_path)
    assert m.shape == (650, 650)
    assert m.origin_xy_m == (-16.25, -16.25) and m.resolution_m == 0.05
    c = m.counts()
    assert 4000 <= c["occupied"] <= 5000
    assert 145_000 <= c["free"] <= 153_000
    assert 265_000 <= c["unknown"] <= 273_000
    assert sum(c.values()) == 650 * 650


@pytest.mark.parametrize("text, field, words", [
    (GOOD_YAML.replace("image: map.pgm\n", ""), "image", "missing"),
    (GOOD_YAML.replace("resolution: 0.050000", "resolution: fine"), "resolution", "number"),
    (GOOD_YAML.replace("resolution: 0.050000", "resolution: -1"), "resolution", "> 0"),
    (GOOD_YAML.replace("resolution: 0.050000", "resolution: 0.0001"), "resolution", f"limit of {MIN_RESOLUTION_M} m"),
    (GOOD_YAML.replace("resolution: 0.050000", "resolution: .nan"), "resolution", "finite"),
    (GOOD_YAML.replace("[-16.250000, -16.250000, 0.000000]", "[1, 2]"), "origin", "3 values"),
    (GOOD_YAML.replace("[-16.250000, -16.250000, 0.000000]", "1, 2, 3"), "origin", "[x, y, yaw]"),
    (GOOD_YAML.replace("[-16.250000, -16.250000, 0.000000]", "[1, 2, north]"), "origin", "number"),
    (GOOD_YAML.replace("negate: 0", "negate: maybe"), "negate", "0 or 1"),
    (GOOD_YAML + "mode: fancy\n", "mode", "trinary, scale, raw"),
    (GOOD_YAML + "resolution: 0.1\n", "resolution", "twice"),
    ("- image: map.pgm\n", "", "expected a mapping"),
    ("image: [unclosed\n", "", "not valid YAML: line"),
])
def test_yaml_errors_name_file_and_field(text: str, field: str, words: str) -> None:
    with pytest.raises(MapError) as info:
        parse_map_yaml(text, "floor.yaml")
    assert info.value.file == "floor.yaml" and (info.value.field or "") == field
    assert words in info.value.reason


def test_any_valid_yaml_as_map_server_reads_it() -> None:
    """Block lists, flow mappings, quoted numbers, booleans, comments, other keys: all as map_server."""
    block = ("# header\nimage: 'my map.pgm'  # the image\nresolution: 0.05\norigin:\n  - -16.25\n  - -16.25\n"
             "  - 0.0\nnegate: false\noccupied_thresh: '0.65'\nfree_thresh: 0.196\nmode: Trinary\nmap_type: occupancy\n")
    flow = ('{image: "my map.pgm", resolution: 0.05, origin: [-16.25, -16.25, 0], negate: 0,'
            " occupied_thresh: 0.65, free_thresh: 0.196}")
    for text in (block, flow, "---\n" + flow + "\n...\n"):
        meta = parse_map_yaml(text, "f.yaml")
        assert meta.image == "my map.pgm" and meta.origin_xy_m == (-16.25, -16.25) and not meta.negate
        assert meta.occupied_thresh == 0.65 and meta.mode == "trinary" and meta.yaw_rad == 0.0
    assert parse_map_yaml(GOOD_YAML.replace("negate: 0", "negate: true"), "f").negate
    assert parse_map_yaml(GOOD_YAML.replace("negate: 0", "negate: 2"), "f").negate  # map_server: int != 0
    assert parse_map_yaml(GOOD_YAML.replace("0.000000]", "1.5]"), "f").yaw_rad == 1.5


def test_binary_or_non_utf8_yaml_gets_one_line() -> None:
    for data, words in ((b"\x89PNG\r\n\x1a\n\x00\x00", "binary"), (b"image: \xff\xfe.pgm\n", "UTF-8")):
        with pytest.raises(MapError) as info:
            parse_map_yaml(data, "m.yaml")
        assert info.value.file == "m.yaml" and words in info.value.reason
        assert "\n" not in info.value.one_line()


@pytest.mark.parametrize("data, field, words", [
    (b"", "image", "empty"),
    (b"\x00\x01\x02garbage", "image", "not an image that can be read (PNG, PGM, BMP, ...): an unknown format"),
    (b"P5x\n1 1\n255\n\x00", "magic", "bad PGM magic"),
    (b"P5\n2 2\n255\n\x00\x00\x00", "data", "truncated"),
    (b"P5\n0 2\n255\n", "width", "wrong dims"),
    (b"P5\n2", "height", "truncated"),
    (b"P5\nab 2\n255\n\x00", "width", "integer"),
    (b"P5\n1 1\n70000\n\x00\x00", "maxval", "1..65535"),
    (b"P5\n100000 100000\n255\n\x00", "size", f"limit of {MAX_MAP_SIDE_CELLS} cells a side and {MAX_MAP_CELLS}"),
    (b"P2\n2 1\n255\n1\n", "data", "truncated"),
    (b"image: map.pgm\n", "image", "a text file"),
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\x0dIHDR", "data", "PNG file that cannot be read, truncated or damaged"),
    (b"BM\x00\x00", "data", "BMP file that cannot be read"),
])
def test_image_errors_name_file_and_field(data: bytes, field: str, words: str) -> None:
    with pytest.raises(MapError) as info:
        decode_image(data, "floor.pgm")
    assert info.value.file == "floor.pgm" and info.value.field == field
    assert words in info.value.reason
    assert "\n" not in info.value.one_line()


def test_a_png_is_read_as_a_png_whatever_its_name(tmp_path: Path) -> None:
    """The image's content says what it is: a PNG named .pgm loads (map_server's reader sniffs too)."""
    (tmp_path / "m.yaml").write_text(GOOD_YAML)
    (tmp_path / "map.pgm").write_bytes((NAV2 / "testmap.png").read_bytes())
    m = read_ros_map(tmp_path / "m.yaml")
    assert m.data.reshape(-1).tolist() == NAV2_TESTMAP


def test_huge_png_is_refused_from_its_header(tmp_path: Path) -> None:
    from PIL import Image

    Image.new("L", (MAX_MAP_SIDE_CELLS + 1, 2), 254).save(tmp_path / "big.png")
    assert (tmp_path / "big.png").stat().st_size < 10_000
    with pytest.raises(MapError) as info:
        decode_image((tmp_path / "big.png").read_bytes(), "big.png")
    assert info.value.field == "size" and f"{MAX_MAP_SIDE_CELLS} cells a side" in info.value.reason


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(MapError) as info:
        read_ros_map(tmp_path / "none.yaml")
    assert info.value.file == str(tmp_path / "none.yaml")
    yaml_path = tmp_path / "map.yaml"
    yaml_path.write_text(GOOD_YAML)
    with pytest.raises(MapError) as info:  # the image is missing
        read_ros_map(yaml_path)
    assert info.value.file == str(yaml_path) and info.value.field == "image"
    (tmp_path / "map.pgm").write_bytes(b"P5\n650 650\n255\n" + b"\x00" * 100)
    with pytest.raises(MapError) as info:  # truncated image
        read_ros_map(yaml_path)
    assert info.value.file == str(tmp_path / "map.pgm") and info.value.field == "data"


def test_encode_rejects_bad_values() -> None:
    with pytest.raises(MapError):
        encode_map(OccupancyMap(np.array([[5]], np.int8), 0.05, (0.0, 0.0)))


def test_nav2_testmap_in_png_bmp_and_pgm(tmp_path: Path) -> None:
    """Nav2's map_io unit-test map loads to the cells Nav2's test expects, from each format, yaw 1.0 kept."""
    m = read_ros_map(NAV2 / "testmap.yaml")  # image: "testmap.png", origin [2.0, 3.0, 1.0]
    assert m.shape == (10, 10) and m.resolution_m == 0.1
    assert m.origin_xy_m == (2.0, 3.0) and m.yaw_rad == 1.0
    assert m.data.reshape(-1).tolist() == NAV2_TESTMAP
    for ext in ("bmp", "pgm"):
        text = (NAV2 / "testmap.yaml").read_text().replace('"testmap.png"', f'"{NAV2 / ("testmap." + ext)}"')
        (tmp_path / f"{ext}.yaml").write_text(text)
        assert read_ros_map(tmp_path / f"{ext}.yaml").data.reshape(-1).tolist() == NAV2_TESTMAP, ext


@pytest.mark.parametrize("name, shape, lo_free, lo_occ", [
    ("nav2/depot", (307, 604), 150_000, 5_000),
    ("nav2/warehouse", (1674, 1006), 1_300_000, 25_000),
    ("turtlebot3/map", (384, 384), 7_000, 700),
    ("nav2/TenByTen", (10, 10), 1, 1),
])
def test_published_ros_maps_load(name: str, shape: tuple[int, int], lo_free: int, lo_occ: int) -> None:
    m = read_ros_map(MAPS / f"{name}.yaml")
    c = m.counts()
    assert m.shape == shape and c["free"] >= lo_free and c["occupied"] >= lo_occ
    assert sum(c.values()) == shape[0] * shape[1]


def test_tenbyten_grey_levels_follow_the_thresholds() -> None:
    """TenByTen holds grey 0, 26, 51, 179, 255: with 0.65 / 0.196 those are occ, occ, occ, unknown, free."""
    from PIL import Image

    grey = np.asarray(Image.open(NAV2 / "TenByTen.pgm"))[::-1]
    m = read_ros_map(NAV2 / "TenByTen.yaml")
    expect = {0: OCCUPIED, 26: OCCUPIED, 51: OCCUPIED, 179: UNKNOWN, 255: FREE}
    assert set(np.unique(grey).tolist()) == set(expect)
    for g, want in expect.items():
        assert set(m.data[grey == g].tolist()) == {want}, g


def _yaml_with_image(tmp_path: Path, image: str) -> Path:
    path = tmp_path / "m.yaml"
    path.write_text(f"image: {image}\n" + GOOD_YAML.split("\n", 1)[1])
    return path


def test_map_files_must_be_regular_and_small(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """/dev/zero, a FIFO with no writer, a folder: refused at once from fstat; a big file from its size."""
    import fleet.mapio as mapio

    fifo = tmp_path / "fifo.pgm"
    os.mkfifo(fifo)
    (tmp_path / "folder.pgm").mkdir()
    for image, words in (("/dev/zero", "a character device"), (str(fifo), "a FIFO"),
                         (str(tmp_path / "folder.pgm"), "a directory")):
        done: list[BaseException] = []

        def load(image: str = image) -> None:
            try:
                read_ros_map(_yaml_with_image(tmp_path, image))
            except BaseException as exc:  # noqa: BLE001 - handed to the main thread
                done.append(exc)

        t0 = time.monotonic()
        th = threading.Thread(target=load, daemon=True)
        th.start()
        th.join(5.0)
        assert not th.is_alive(), f"{image}: still reading after 5 s"
        assert time.monotonic() - t0 < 2.0
        assert done and isinstance(done[0], MapError), (image, done)
        assert done[0].field == "image" and words in done[0].reason and "regular file" in done[0].reason
    monkeypatch.setattr(mapio, "MAX_IMAGE_BYTES", 50)
    (tmp_path / "map.pgm").write_bytes((NAV2 / "testmap.pgm").read_bytes())  # 113 bytes
    with pytest.raises(MapError) as info:
        read_ros_map(_yaml_with_image(tmp_path, "map.pgm"))
    assert "the limit is 50" in info.value.reason
    monkeypatch.setattr(mapio, "MAX_YAML_BYTES", 10)
    with pytest.raises(MapError) as info:
        read_ros_map(_yaml_with_image(tmp_path, "map.pgm"))
    assert info.value.file == str(tmp_path / "m.yaml") and "the limit is 10" in info.value.reason
    with pytest.raises(MapError) as info:
        read_ros_map(Path("/dev/zero"))
    assert "not a regular file" in info.value.reason


def test_cell_centres_follow_the_origin_yaw() -> None:
    """Cell (i, j) lies at origin + R(yaw) ((j + 1/2) res, (i + 1/2) res), and back."""
    from fleet.grid import GridGraph

    m = read_ros_map(NAV2 / "testmap.yaml")
    g = GridGraph.from_occupancy(m, 0.1, True)
    c, s = math.cos(1.0), math.sin(1.0)
    rc = np.array([(i, j) for i in range(10) for j in range(10)])
    u, v = (rc[:, 1] + 0.5) * 0.1, (rc[:, 0] + 0.5) * 0.1
    want = np.stack([2.0 + c * u - s * v, 3.0 + s * u + c * v], axis=1)
    np.testing.assert_allclose(g.cell_to_world(rc), want, atol=1e-12)
    np.testing.assert_array_equal(g.world_to_cell(want), rc)
    # The cell that the unrotated reading would pick is another one: the yaw is not ignored.
    assert not np.array_equal(g.world_to_cell(want), np.floor((want - [2.0, 3.0]) / 0.1)[:, ::-1].astype(int))
