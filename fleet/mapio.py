"""ROS ``map_server`` occupancy maps: a YAML header plus a PGM image.

The pure functions here take text or bytes and return arrays; only :func:`read_ros_map`
and :func:`write_ros_map` touch files. Every bad input raises :class:`MapError` naming the
file, the field and the reason.

Conventions (see ``docs/architecture.md``): :class:`OccupancyMap.data` is ``int8`` with
shape ``(rows, cols)``; row 0 is the **bottom** row (``y = origin_y``) and column 0 is
``x = origin_x``. PGM rows run top-down, so the reader flips them. Values are
``FREE = 0``, ``OCCUPIED = 100``, ``UNKNOWN = -1``.

Only the trinary interpretation of ``map_server`` is supported (``mode: trinary``, the
default): with ``p = (255 - v) / 255`` (or ``v / 255`` when ``negate`` is 1), a pixel is
occupied when ``p > occupied_thresh``, free when ``p < free_thresh`` and unknown otherwise.
Images with ``maxval < 255`` are first rescaled to 0..255 (``round(v * 255 / maxval)``),
as an 8-bit image loader would present them.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleet.errors import MapError

FREE: int = 0
OCCUPIED: int = 100
UNKNOWN: int = -1

#: Pixel values written by :func:`encode_map` (those of ``map_saver``).
PGM_OCCUPIED: int = 0
PGM_FREE: int = 254
PGM_UNKNOWN: int = 205


@dataclass(frozen=True)
class OccupancyMap:
    """A trinary occupancy grid.

    ``data``: int8 (rows, cols), row 0 at ``y = origin_xy_m[1]`` (bottom).
    ``resolution_m``: cell side in metres. ``origin_xy_m``: world position (m) of the
    lower-left corner of cell (0, 0).
    """

    data: np.ndarray
    resolution_m: float
    origin_xy_m: tuple[float, float]

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols)."""
        return (int(self.data.shape[0]), int(self.data.shape[1]))

    def counts(self) -> dict[str, int]:
        """Number of free, occupied and unknown cells."""
        return {
            "free": int(np.count_nonzero(self.data == FREE)),
            "occupied": int(np.count_nonzero(self.data == OCCUPIED)),
            "unknown": int(np.count_nonzero(self.data == UNKNOWN)),
        }


@dataclass(frozen=True)
class MapYaml:
    """The fields of a ``map_server`` YAML file that this project reads."""

    image: str
    resolution_m: float
    origin_xy_m: tuple[float, float]
    negate: bool
    occupied_thresh: float
    free_thresh: float
    source: str = "<map yaml>"


_REQUIRED_KEYS = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")


def _strip_comment(line: str) -> str:
    # A '#' starts a comment unless it sits inside quotes.
    out = []
    quote = ""
    for ch in line:
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "'\"":
            quote = ch
        elif ch == "#":
            break
        out.append(ch)
    return "".join(out)


def _unquote(value: str) -> str:
    if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
        return value[1:-1]
    return value


def _number(value: str, source: str, key: str) -> float:
    try:
        number = float(_unquote(value.strip()))
    except ValueError:
        raise MapError(f"expected a number, got {value.strip()!r}", file=source, field=key) from None
    if not math.isfinite(number):
        raise MapError(f"must be finite, got {value.strip()!r}", file=source, field=key)
    return number


def parse_map_yaml(text: str, source: str = "<map yaml>") -> MapYaml:
    """Parse the flat ``key: value`` YAML of a ``map_server`` map.

    Only the flat subset that map files use is understood (scalars and one ``[a, b, c]``
    list for ``origin``); that avoids a YAML dependency. ``source`` names the file in errors.
    """
    raw: dict[str, str] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        body = _strip_comment(line).strip()
        if not body or body == "---":
            continue
        key, sep, value = body.partition(":")
        if not sep or not key.strip():
            raise MapError(f"line {lineno}: expected 'key: value', got {body!r}", file=source)
        key = key.strip()
        if key in raw:
            raise MapError(f"line {lineno}: duplicate key", file=source, field=key)
        raw[key] = value.strip()
    for key in _REQUIRED_KEYS:
        if key not in raw:
            raise MapError("missing key", file=source, field=key)

    image = _unquote(raw["image"])
    if not image:
        raise MapError("must name the image file", file=source, field="image")

    resolution = _number(raw["resolution"], source, "resolution")
    if resolution <= 0:
        raise MapError(f"must be > 0, got {resolution}", file=source, field="resolution")

    origin_text = raw["origin"]
    match = re.fullmatch(r"\[(.*)\]", origin_text)
    if not match:
        raise MapError(f"expected [x, y, yaw], got {origin_text!r}", file=source, field="origin")
    items = [s for s in match.group(1).split(",")]
    if len(items) != 3:
        raise MapError(f"expected 3 values [x, y, yaw], got {len(items)}", file=source, field="origin")
    ox, oy, yaw = (_number(s, source, "origin") for s in items)
    if yaw != 0.0:
        raise MapError(f"a rotated map (yaw = {yaw}) is unsupported; yaw must be 0", file=source, field="origin")

    negate_text = _unquote(raw["negate"]).strip().lower()
    if negate_text in ("0", "false"):
        negate = False
    elif negate_text in ("1", "true"):
        negate = True
    else:
        raise MapError(f"expected 0 or 1, got {raw['negate']!r}", file=source, field="negate")

    occ = _number(raw["occupied_thresh"], source, "occupied_thresh")
    free = _number(raw["free_thresh"], source, "free_thresh")
    if not (0.0 <= free <= 1.0):
        raise MapError(f"must lie in [0, 1], got {free}", file=source, field="free_thresh")
    if not (0.0 <= occ <= 1.0):
        raise MapError(f"must lie in [0, 1], got {occ}", file=source, field="occupied_thresh")
    if not free < occ:
        raise MapError(
            f"thresholds out of order: free_thresh = {free} must be below occupied_thresh = {occ}",
            file=source,
            field="free_thresh",
        )

    if "mode" in raw:
        mode = _unquote(raw["mode"]).strip()
        if mode != "trinary":
            raise MapError(f"only mode 'trinary' is supported, got {mode!r}", file=source, field="mode")

    return MapYaml(image=image, resolution_m=resolution, origin_xy_m=(ox, oy), negate=negate,
                   occupied_thresh=occ, free_thresh=free, source=source)


_WS = b" \t\r\n\v\f"


def _pgm_tokens(data: bytes, count: int, source: str) -> tuple[list[bytes], int]:
    """Read ``count`` whitespace-separated header tokens (skipping ``#`` comments).

    Returns the tokens and the offset just past the single whitespace byte that ends
    the last token (where P5 raster data begins).
    """
    tokens: list[bytes] = []
    i = 0
    n = len(data)
    while len(tokens) < count:
        while i < n and data[i] in _WS:
            i += 1
        if i < n and data[i] == ord("#"):
            while i < n and data[i] not in b"\r\n":
                i += 1
            continue
        if i >= n:
            names = ("magic", "width", "height", "maxval")
            raise MapError("truncated header", file=source, field=names[len(tokens)])
        start = i
        while i < n and data[i] not in _WS and data[i] != ord("#"):
            i += 1
        tokens.append(data[start:i])
    if i < n:
        i += 1  # exactly one whitespace byte separates the header from the raster
    return tokens, i


def parse_pgm(data: bytes, source: str = "<pgm>") -> np.ndarray:
    """Decode a PGM image (P5 binary or P2 ASCII, ``maxval <= 255``).

    Returns uint8 (height, width) in **file order** (row 0 = top), rescaled to 0..255.
    """
    if len(data) < 2:
        raise MapError("empty or truncated file", file=source, field="magic")
    magic = data[:2]
    if magic not in (b"P5", b"P2"):
        raise MapError(f"bad magic {magic!r}: expected P5 (binary) or P2 (ASCII) PGM", file=source, field="magic")
    if len(data) > 2 and data[2] not in _WS and data[2] != ord("#"):
        raise MapError(f"bad magic {data[:3]!r}", file=source, field="magic")
    tokens, offset = _pgm_tokens(data, 4, source)
    values: list[int] = []
    for name, tok in zip(("width", "height", "maxval"), tokens[1:]):
        try:
            values.append(int(tok))
        except ValueError:
            raise MapError(f"expected an integer, got {tok!r}", file=source, field=name) from None
    width, height, maxval = values
    if width <= 0 or height <= 0:
        raise MapError(f"wrong dims {width} x {height}: both must be positive", file=source, field="width")
    if not (1 <= maxval <= 255):
        raise MapError(f"must be 1..255 (16-bit PGM is unsupported), got {maxval}", file=source, field="maxval")
    size = width * height
    if magic == b"P5":
        raster = data[offset:]
        if len(raster) < size:
            raise MapError(
                f"truncated: {len(raster)} raster bytes for {width} x {height} = {size} pixels",
                file=source, field="data",
            )
        if len(raster) > size and raster[size:].strip(_WS):
            raise MapError(
                f"wrong dims: {len(raster) - size} bytes beyond {width} x {height} pixels",
                file=source, field="data",
            )
        img = np.frombuffer(raster, dtype=np.uint8, count=size).reshape(height, width)
    else:
        body = re.sub(rb"#[^\r\n]*", b" ", data[offset:])
        try:
            img = np.array(body.split(), dtype=np.int64)
        except ValueError:
            raise MapError("non-integer pixel value", file=source, field="data") from None
        if img.size < size:
            raise MapError(f"truncated: {img.size} pixel values for {width} x {height} = {size}",
                           file=source, field="data")
        if img.size > size:
            raise MapError(f"wrong dims: {img.size - size} values beyond {width} x {height} pixels",
                           file=source, field="data")
        img = img.reshape(height, width)
    if img.max(initial=0) > maxval:
        raise MapError(f"pixel value {int(img.max())} exceeds maxval {maxval}", file=source, field="data")
    if maxval != 255:
        img = np.rint(img.astype(np.float64) * (255.0 / maxval))
    return np.ascontiguousarray(img, dtype=np.uint8)


def decode_map(meta: MapYaml, pgm: np.ndarray) -> OccupancyMap:
    """Apply the trinary thresholds of ``meta`` to the image ``pgm`` (file order)."""
    v = pgm.astype(np.float64)
    p = v / 255.0 if meta.negate else (255.0 - v) / 255.0
    data = np.full(pgm.shape, UNKNOWN, dtype=np.int8)
    data[p > meta.occupied_thresh] = OCCUPIED
    data[p < meta.free_thresh] = FREE
    return OccupancyMap(data=np.ascontiguousarray(data[::-1]), resolution_m=meta.resolution_m,
                        origin_xy_m=meta.origin_xy_m)


def encode_map(m: OccupancyMap, image: str = "map.pgm") -> tuple[str, bytes]:
    """Encode ``m`` as (YAML text, P5 PGM bytes) with pixels 0 / 254 / 205.

    Floats are written with ``repr`` so that a round trip is exact.
    """
    data = np.asarray(m.data)
    if data.ndim != 2 or data.size == 0:
        raise MapError(f"map data must be a non-empty 2-D array, got shape {data.shape}", field="data")
    bad = ~np.isin(data, (FREE, OCCUPIED, UNKNOWN))
    if bad.any():
        raise MapError(f"{int(bad.sum())} cells hold values other than 0, 100, -1", field="data")
    img = np.full(data.shape, PGM_UNKNOWN, dtype=np.uint8)
    img[data == FREE] = PGM_FREE
    img[data == OCCUPIED] = PGM_OCCUPIED
    rows, cols = data.shape
    pgm = f"P5\n{cols} {rows}\n255\n".encode("ascii") + np.ascontiguousarray(img[::-1]).tobytes()
    ox, oy = m.origin_xy_m
    yaml_text = (
        f"image: {image}\n"
        f"resolution: {float(m.resolution_m)!r}\n"
        f"origin: [{float(ox)!r}, {float(oy)!r}, 0.0]\n"
        "negate: 0\n"
        "occupied_thresh: 0.65\n"
        "free_thresh: 0.196\n"
        "mode: trinary\n"
    )
    return yaml_text, pgm


def read_ros_map(yaml_path: Path) -> OccupancyMap:
    """Read a ``map_server`` map; the image path is relative to the YAML file."""
    yaml_path = Path(yaml_path)
    try:
        text = yaml_path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError(f"cannot read map YAML: {exc}", file=str(yaml_path)) from exc
    meta = parse_map_yaml(text, str(yaml_path))
    image_path = Path(meta.image)
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path
    try:
        raw = image_path.read_bytes()
    except OSError as exc:
        raise MapError(f"cannot read the map image {str(image_path)!r}: {exc.strerror or exc}",
                       file=str(yaml_path), field="image") from exc
    return decode_map(meta, parse_pgm(raw, str(image_path)))


def write_ros_map(m: OccupancyMap, yaml_path: Path) -> None:
    """Write ``m`` as ``<stem>.yaml`` and ``<stem>.pgm`` beside it."""
    yaml_path = Path(yaml_path)
    image_name = yaml_path.with_suffix(".pgm").name
    yaml_text, pgm = encode_map(m, image=image_name)
    try:
        yaml_path.parent.mkdir(parents=True, exist_ok=True)
        (yaml_path.parent / image_name).write_bytes(pgm)
        yaml_path.write_text(yaml_text, encoding="utf-8")
    except OSError as exc:
        raise MapError(f"cannot write map: {exc}", file=str(yaml_path)) from exc
