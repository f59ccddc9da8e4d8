"""ROS map I/O: round trips, map_server's trinary rule, the paper's map and every error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.errors import MapError
from fleet.mapio import (FREE, OCCUPIED, UNKNOWN, MapYaml, OccupancyMap, decode_map, encode_map,
                         parse_map_yaml, parse_pgm, read_ros_map, write_ros_map)

SHARED = Path(__file__).resolve().parents[2].parent / "shared"

GOOD_YAML = """image: map.pgm
resolution: 0.050000
origin: [-16.250000, -16.250000, 0.000000]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
"""


def _meta(**kw) -> MapYaml:
    base = dict(image="m.pgm", resolution_m=0.05, origin_xy_m=(0.0, 0.0), negate=False,
                occupied_thresh=0.65, free_thresh=0.196)
    base.update(kw)
    return MapYaml(**base)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), rows=st.integers(1, 30), cols=st.integers(1, 30),
       res=st.floats(0.001, 2.0), ox=st.floats(-1e3, 1e3), oy=st.floats(-1e3, 1e3))
def test_round_trip_in_memory_and_on_disk(tmp_path_factory, seed, rows, cols, res, ox, oy) -> None:
    rng = np.random.default_rng(seed)
    data = rng.choice(np.array([FREE, OCCUPIED, UNKNOWN], np.int8), size=(rows, cols))
    m = OccupancyMap(data=data, resolution_m=res, origin_xy_m=(ox, oy))
    yaml_text, pgm = encode_map(m)
    back = decode_map(parse_map_yaml(yaml_text, "t.yaml"), parse_pgm(pgm, "t.pgm"))
    np.testing.assert_array_equal(back.data, data)
    assert back.resolution_m == res and back.origin_xy_m == (ox, oy)
    path = tmp_path_factory.mktemp("m") / "floor.yaml"
    write_ros_map(m, path)
    assert "image: floor.pgm" in path.read_text()
    disk = read_ros_map(path)
    np.testing.assert_array_equal(disk.data, data)
    assert disk.resolution_m == res and disk.origin_xy_m == (ox, oy)


def test_trinary_rule_like_map_server() -> None:
    v = np.arange(256, dtype=np.uint8).reshape(16, 16)
    for negate in (False, True):
        m = decode_map(_meta(negate=negate), v)
        flat = m.data[::-1].reshape(-1)  # back to file order
        for value, got in enumerate(flat.tolist()):
            p = value / 255.0 if negate else (255 - value) / 255.0
            expected = OCCUPIED if p > 0.65 else FREE if p < 0.196 else UNKNOWN
            assert got == expected, (negate, value)
    # map_saver's three values.
    m = decode_map(_meta(), np.array([[0, 254, 205]], np.uint8))
    assert m.data.tolist() == [[OCCUPIED, FREE, UNKNOWN]]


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
    (GOOD_YAML.replace("0.000000]", "0.5]"), "origin", "unsupported"),
    (GOOD_YAML.replace("[-16.250000, -16.250000, 0.000000]", "[1, 2]"), "origin", "3 values"),
    (GOOD_YAML.replace("[-16.250000, -16.250000, 0.000000]", "1, 2, 3"), "origin", "[x, y, yaw]"),
    (GOOD_YAML.replace("free_thresh: 0.196", "free_thresh: 0.7"), "free_thresh", "out of order"),
    (GOOD_YAML.replace("occupied_thresh: 0.65", "occupied_thresh: 1.5"), "occupied_thresh", "[0, 1]"),
    (GOOD_YAML.replace("negate: 0", "negate: maybe"), "negate", "0 or 1"),
    (GOOD_YAML + "mode: scale\n", "mode", "trinary"),
    (GOOD_YAML + "resolution: 0.1\n", "resolution", "duplicate"),
])
def test_yaml_errors_name_file_and_field(text: str, field: str, words: str) -> None:
    with pytest.raises(MapError) as info:
        parse_map_yaml(text, "floor.yaml")
    assert info.value.file == "floor.yaml" and info.value.field == field
    assert words in info.value.reason


def test_yaml_accepts_comments_quotes_and_mode() -> None:
    meta = parse_map_yaml("# header\nimage: 'my map.pgm'  # the image\n" + GOOD_YAML.split("\n", 1)[1]
                          + "mode: trinary\n", "f.yaml")
    assert meta.image == "my map.pgm" and meta.origin_xy_m == (-16.25, -16.25) and not meta.negate


@pytest.mark.parametrize("data, field, words", [
    (b"", "magic", "empty"),
    (b"P6\n1 1\n255\n\x00", "magic", "bad magic"),
    (b"P5x\n1 1\n255\n\x00", "magic", "bad magic"),
    (b"P5\n2 2\n255\n\x00\x00\x00", "data", "truncated"),
    (b"P5\n2 2\n255\n" + b"\x00" * 9, "data", "wrong dims"),
    (b"P5\n0 2\n255\n", "width", "wrong dims"),
    (b"P5\n2", "height", "truncated"),
    (b"P5\nab 2\n255\n\x00", "width", "integer"),
    (b"P5\n1 1\n65535\n\x00\x00", "maxval", "16-bit"),
    (b"P2\n2 1\n255\n1\n", "data", "truncated"),
    (b"P2\n2 1\n255\n1 2 3\n", "data", "wrong dims"),
    (b"P2\n2 1\n9\n1 12\n", "data", "exceeds maxval"),
    (b"P2\n2 1\n255\n1 x\n", "data", "non-integer"),
])
def test_pgm_errors_name_file_and_field(data: bytes, field: str, words: str) -> None:
    with pytest.raises(MapError) as info:
        parse_pgm(data, "floor.pgm")
    assert info.value.file == "floor.pgm" and info.value.field == field
    assert words in info.value.reason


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
