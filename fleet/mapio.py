"""ROS ``map_server`` occupancy maps: a YAML header plus an image (PGM, PNG, BMP, ...).

The pure functions here take text or bytes and return arrays; only :func:`read_ros_map`,
:func:`read_map_file` and :func:`write_ros_map` touch files. Every bad input raises
:class:`MapError` naming the file, the field and the reason in the user's terms.

What a map means is what nav2_map_server's ``map_io`` makes of it (read from
ros-navigation/navigation2, ``nav2_map_server/src/map_io.cpp`` at a3a97043; see
``docs/scenario.md``, "Map files"):

* the YAML is any valid YAML (PyYAML ``safe_load``); ``image``, ``resolution``, ``origin``,
  ``negate``, ``occupied_thresh`` and ``free_thresh`` are required, ``mode`` defaults to
  ``trinary``, other keys are ignored;
* the image is read with Pillow and made 8-bit grey: colour by the Rec. 601 luma,
  16-bit samples by ``(v + 128) // 257``, alpha kept apart;
* ``trinary`` / ``scale``: ``p = v / 255`` if ``negate`` else ``1 - v / 255`` (float32, as
  map_io's Eigen code), occupied (100) when ``p >= occupied_thresh``, then free (0) when
  ``p <= free_thresh``, else unknown (-1); ``scale`` gives the cells in between
  ``round(100 (p - free) / (occ - free))``; a pixel with alpha < 255 is unknown;
* ``raw``: the grey value itself, values above 100 unknown; ``negate`` and alpha unused.

:func:`nav2_values` returns exactly those int8 values. The fleet's grid is trinary, so
:func:`decode_map` then reads a value ``v`` as map_saver writes it: ``v == -1`` unknown,
``v >= rint(100 occupied_thresh)`` occupied, ``v <= rint(100 free_thresh)`` free, else
unknown. A trinary map is unchanged by this.

Conventions (see ``docs/grid.md``): :class:`OccupancyMap.data` is ``int8`` with shape
``(rows, cols)``; row 0 is the **bottom** row of the image (image rows run top-down, so
the reader flips them). Cell (i, j) has its centre at
``origin + R(yaw) ((j + 1/2) res, (i + 1/2) res)`` in the world frame.
"""

from __future__ import annotations

import io
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fleet.errors import MapError
from fleet.files import MAX_IMAGE_FILE_BYTES, MAX_TEXT_FILE_BYTES, read_bytes
from fleet.limits import MAX_GRID_CELLS, MAX_GRID_SIDE_CELLS

FREE: int = 0
OCCUPIED: int = 100
UNKNOWN: int = -1

#: Pixel values written by :func:`encode_map` (those of ``map_saver``).
PGM_OCCUPIED: int = 0
PGM_FREE: int = 254
PGM_UNKNOWN: int = 205

#: Limits checked before a byte of the data is decoded (issue 12, item 5): the file sizes of
#: fleet.files, the grid's cells of fleet.limits (from the image header, before decoding).
MAX_YAML_BYTES: int = MAX_TEXT_FILE_BYTES
MAX_IMAGE_BYTES: int = MAX_IMAGE_FILE_BYTES
MAX_MAP_SIDE_CELLS: int = MAX_GRID_SIDE_CELLS
MAX_MAP_CELLS: int = MAX_GRID_CELLS
#: The finest map resolution (m) accepted.
MIN_RESOLUTION_M: float = 1e-3

MODES = ("trinary", "scale", "raw")
_IMAGE_FORMATS = ("PNG", "PPM", "BMP", "TIFF", "GIF", "JPEG", "WEBP")


@dataclass(frozen=True)
class OccupancyMap:
    """A trinary occupancy grid placed in the world.

    ``data``: int8 (rows, cols), row 0 the bottom row of the image.
    ``resolution_m``: cell side in metres. ``origin_xy_m``: world position (m) of the
    lower-left corner of cell (0, 0). ``yaw_rad``: rotation of the grid's axes in the world
    (counter-clockwise, rad), about that corner.
    """

    data: np.ndarray
    resolution_m: float
    origin_xy_m: tuple[float, float]
    yaw_rad: float = 0.0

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

    def world_to_grid_units(self, xy: np.ndarray) -> np.ndarray:
        """World points (..., 2) (m) -> (col, row) in cell units, unfloored (see :func:`world_to_grid_units`)."""
        return world_to_grid_units(xy, self.origin_xy_m, self.resolution_m, self.yaw_rad)

    def grid_units_to_world(self, uv: np.ndarray) -> np.ndarray:
        """(col, row) cell units (..., 2) -> world points (m); cell centres are at index + 1/2."""
        return grid_units_to_world(uv, self.origin_xy_m, self.resolution_m, self.yaw_rad)


def world_to_grid_units(xy: np.ndarray, origin_xy_m: tuple[float, float], resolution_m: float,
                        yaw_rad: float = 0.0) -> np.ndarray:
    """World points (..., 2) (m) -> grid units (..., 2) (col, row), ``R(-yaw) (p - origin) / res``.

    ``floor`` of the result is the cell (8). With yaw 0 this is ``(p - origin) / res``,
    bit for bit, so an unrotated map behaves as before rotations were supported.
    """
    xy = np.asarray(xy, dtype=np.float64)
    dx = xy[..., 0] - origin_xy_m[0]
    dy = xy[..., 1] - origin_xy_m[1]
    if yaw_rad != 0.0:
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        dx, dy = c * dx + s * dy, c * dy - s * dx
    return np.stack([dx / resolution_m, dy / resolution_m], axis=-1)


def grid_units_to_world(uv: np.ndarray, origin_xy_m: tuple[float, float], resolution_m: float,
                        yaw_rad: float = 0.0) -> np.ndarray:
    """Grid units (..., 2) (col, row) -> world points (m), ``origin + R(yaw) (res uv)``."""
    uv = np.asarray(uv, dtype=np.float64)
    u = uv[..., 0] * resolution_m
    v = uv[..., 1] * resolution_m
    if yaw_rad != 0.0:
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        u, v = c * u - s * v, s * u + c * v
    return np.stack([origin_xy_m[0] + u, origin_xy_m[1] + v], axis=-1)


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
    yaw_rad: float = 0.0
    mode: str = "trinary"


_REQUIRED_KEYS = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")


def _number(value: Any, source: str, key: str) -> float:
    # yaml-cpp scalars are untyped, so map_server also takes a quoted number.
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise MapError(f"expected a number, got {value!r}", file=source, field=key)
    try:
        number = float(value)
    except ValueError:
        raise MapError(f"expected a number, got {value!r}", file=source, field=key) from None
    if not math.isfinite(number):
        raise MapError(f"must be finite, got {value!r}", file=source, field=key)
    return number


def _yaml_text(data: bytes | str, source: str) -> str:
    if isinstance(data, str):
        return data
    if b"\x00" in data:
        raise MapError("not a map YAML: the file is binary (it holds NUL bytes)", file=source)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MapError(f"not a map YAML: not UTF-8 text (byte {exc.start})", file=source) from None


class _DuplicateKey(Exception):
    def __init__(self, key: str, line: int) -> None:
        super().__init__(key)
        self.key, self.line = key, line


def _safe_loader() -> Any:
    """PyYAML's SafeLoader (what ``safe_load`` uses) that refuses a key given twice.

    PyYAML keeps the last of two equal keys and yaml-cpp the first: refusing the file is the
    one reading that cannot differ from map_server's.
    """
    import yaml

    class Loader(yaml.SafeLoader):  # type: ignore[misc]  # PyYAML ships no stubs here
        pass

    def mapping(loader: Any, node: Any, deep: bool = False) -> Any:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = loader.construct_object(key_node, deep=True)
            try:
                if key in seen:
                    raise _DuplicateKey(str(key), key_node.start_mark.line + 1)
                seen.add(key)
            except TypeError:  # an unhashable key: the constructor's own error follows
                pass
        return yaml.SafeLoader.construct_mapping(loader, node, deep=deep)

    Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, mapping)
    return Loader


def parse_map_yaml(data: bytes | str, source: str = "<map yaml>") -> MapYaml:
    """Parse a ``map_server`` YAML file (text or its bytes) as map_server's ``loadMapYaml`` does.

    Any YAML is accepted (block or flow style); keys map_server does not read are ignored.
    ``source`` names the file in errors.
    """
    import yaml  # PyYAML; imported here so that the module loads without it until needed

    text = _yaml_text(data, source)
    try:
        raw = yaml.load(text, Loader=_safe_loader())  # noqa: S506 - a SafeLoader (safe_load's own)
    except _DuplicateKey as exc:
        raise MapError(f"line {exc.line}: the key appears twice", file=source, field=exc.key) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise MapError(f"not valid YAML: {where}{problem}", file=source) from None
    if not isinstance(raw, dict):
        raise MapError(f"expected a mapping of keys (image: ..., resolution: ...), got {type(raw).__name__}",
                       file=source)
    for key in _REQUIRED_KEYS:
        if key not in raw or raw[key] is None:
            raise MapError("missing key", file=source, field=key)

    image = raw["image"]
    if isinstance(image, bool) or not isinstance(image, (str, int, float)):
        raise MapError(f"expected a file name, got {image!r}", file=source, field="image")
    image = str(image)
    if not image:
        raise MapError("must name the image file", file=source, field="image")

    resolution = _number(raw["resolution"], source, "resolution")
    if resolution <= 0:
        raise MapError(f"must be > 0, got {resolution}", file=source, field="resolution")
    if resolution < MIN_RESOLUTION_M:
        raise MapError(f"{resolution} m is finer than the limit of {MIN_RESOLUTION_M} m", file=source,
                       field="resolution")

    origin = raw["origin"]
    if not isinstance(origin, (list, tuple)):
        raise MapError(f"expected [x, y, yaw], got {origin!r}", file=source, field="origin")
    if len(origin) != 3:
        raise MapError(f"expected 3 values [x, y, yaw], got {len(origin)}", file=source, field="origin")
    ox, oy, yaw = (_number(v, source, "origin") for v in origin)

    negate = raw["negate"]
    if isinstance(negate, bool):
        negate_flag = negate
    elif isinstance(negate, int):
        negate_flag = negate != 0  # map_server reads an int and tests it for non-zero
    elif isinstance(negate, str) and negate.strip().lstrip("+-").isdigit():
        negate_flag = int(negate) != 0
    else:
        raise MapError(f"expected 0 or 1 (or true / false), got {negate!r}", file=source, field="negate")

    occ = _number(raw["occupied_thresh"], source, "occupied_thresh")
    free = _number(raw["free_thresh"], source, "free_thresh")

    mode = raw.get("mode", "trinary")
    if not isinstance(mode, str) or mode.lower() not in MODES:
        raise MapError(f"expected one of {', '.join(MODES)}, got {mode!r}", file=source, field="mode")

    return MapYaml(image=image, resolution_m=resolution, origin_xy_m=(ox, oy), negate=negate_flag,
                   occupied_thresh=occ, free_thresh=free, source=source, yaw_rad=yaw, mode=mode.lower())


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
            raise MapError("truncated PGM header", file=source, field=names[len(tokens)])
        start = i
        while i < n and data[i] not in _WS and data[i] != ord("#"):
            i += 1
        tokens.append(data[start:i])
    if i < n:
        i += 1  # exactly one whitespace byte separates the header from the raster
    return tokens, i


def _check_pgm(data: bytes, source: str) -> None:
    """Header checks of a P2 / P5 PGM, for errors in PGM terms before Pillow decodes it."""
    if len(data) > 2 and data[2] not in _WS and data[2] != ord("#"):
        raise MapError(f"bad PGM magic {data[:3]!r}", file=source, field="magic")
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
    if not (1 <= maxval <= 65535):
        raise MapError(f"must be 1..65535, got {maxval}", file=source, field="maxval")
    _check_cells(width, height, source)
    if data[:2] == b"P5":
        need = width * height * (1 if maxval < 256 else 2)
        have = len(data) - offset
        if have < need:
            raise MapError(f"truncated: {have} raster bytes for {width} x {height} pixels ({need} bytes)",
                           file=source, field="data")


def _check_cells(width: int, height: int, source: str) -> None:
    if width > MAX_MAP_SIDE_CELLS or height > MAX_MAP_SIDE_CELLS or width * height > MAX_MAP_CELLS:
        raise MapError(f"{width} x {height} pixels exceeds the limit of {MAX_MAP_SIDE_CELLS} cells a side and "
                       f"{MAX_MAP_CELLS} in all", file=source, field="size")


def _sniff(data: bytes) -> str:
    """What the first bytes say the file is, in words for an error message."""
    for magic, name in ((b"\x89PNG", "PNG"), (b"BM", "BMP"), (b"P5", "PGM"), (b"P2", "PGM"), (b"GIF8", "GIF"),
                        (b"\xff\xd8", "JPEG"), (b"II*\x00", "TIFF"), (b"MM\x00*", "TIFF")):
        if data.startswith(magic):
            return f"a {name} file"
    head = data[:64]
    if head and all(32 <= b < 127 or b in b"\t\r\n" for b in head):
        return "a text file"
    return f"an unknown format (it starts with {data[:8]!r})"


def decode_image(data: bytes, source: str = "<image>") -> tuple[np.ndarray, np.ndarray | None]:
    """Decode a map image as map_server's GraphicsMagick reader presents it.

    Returns ``(grey, alpha)``: uint8 (height, width) in **file order** (row 0 = top), and the
    alpha channel (uint8, same shape) or ``None`` when the image has none. The pixel count
    is checked against :data:`MAX_MAP_CELLS` from the header, before decoding.
    """
    from PIL import Image, UnidentifiedImageError

    if not data:
        raise MapError("the image file is empty", file=source, field="image")
    if data[:2] in (b"P5", b"P2"):
        _check_pgm(data, source)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Pillow's DecompressionBombWarning: our own cap is below
            img = Image.open(io.BytesIO(data))
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        what = _sniff(data)
        if what.startswith("a ") and what.endswith(" file") and what != "a text file":
            # The magic number says PNG (or BMP...): say so, not "not an image".
            raise MapError(f"{what[2:-5]} file that cannot be read, truncated or damaged ({exc})", file=source,
                           field="data") from None
        raise MapError(f"not an image that can be read (PNG, PGM, BMP, ...): {what}", file=source,
                       field="image") from None
    if img.format not in _IMAGE_FORMATS:
        raise MapError(f"unsupported image format {img.format}", file=source, field="image")
    width, height = img.size
    _check_cells(width, height, source)
    try:
        img.load()
        grey, alpha = _grey_alpha(img)
    except (OSError, ValueError, SyntaxError) as exc:
        reason = str(exc)
        word = "truncated" if ("truncat" in reason or "not enough" in reason) else "corrupt"
        raise MapError(f"{word} {img.format} image data: {reason}", file=source, field="data") from None
    return grey, alpha


def _grey_alpha(img: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """(grey uint8, alpha uint8 or None) of a loaded Pillow image."""
    mode = img.mode
    if mode == "P" or mode == "PA":
        img = img.convert("RGBA" if ("transparency" in img.info or mode == "PA") else "RGB")
        mode = img.mode
    elif "transparency" in img.info and mode in ("L", "RGB"):
        img = img.convert("LA" if mode == "L" else "RGBA")
        mode = img.mode
    if mode in ("I", "I;16", "I;16B", "I;16L", "I;16N"):
        # 16-bit samples to 8 bits as GraphicsMagick's ScaleQuantumToChar does.
        wide = np.asarray(img, dtype=np.int64)
        return np.ascontiguousarray(np.clip((wide + 128) // 257, 0, 255), dtype=np.uint8), None
    alpha = None
    if mode in ("LA", "La", "RGBA", "RGBa"):
        alpha = np.ascontiguousarray(np.asarray(img.getchannel("A"), dtype=np.uint8))
    if mode in ("RGB", "RGBA", "RGBa", "RGBX", "CMYK", "YCbCr", "LAB", "HSV"):
        rgb = np.asarray(img.convert("RGB"), dtype=np.float64)
        # Rec. 601 luma, the weights of GraphicsMagick's grayscale conversion.
        grey = np.floor(0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2] + 0.5)
        return np.ascontiguousarray(np.clip(grey, 0, 255), dtype=np.uint8), alpha
    if mode in ("LA", "La"):
        return np.ascontiguousarray(np.asarray(img.getchannel("L"), dtype=np.uint8)), alpha
    if mode == "F":
        return np.ascontiguousarray(np.clip(np.rint(np.asarray(img)), 0, 255), dtype=np.uint8), None
    return np.ascontiguousarray(np.asarray(img.convert("L"), dtype=np.uint8)), alpha


def parse_pgm(data: bytes, source: str = "<pgm>") -> np.ndarray:
    """Decode a PGM (or any supported) image to uint8 grey in file order (kept for callers of old)."""
    return decode_image(data, source)[0]


def nav2_values(meta: MapYaml, grey: np.ndarray, alpha: np.ndarray | None = None) -> np.ndarray:
    """The int8 cell values nav2_map_server publishes for this image, in **file order**.

    ``grey`` and ``alpha`` as :func:`decode_image` returns them. The arithmetic is float32,
    as map_io's Eigen code does it (so a pixel on a threshold lands where it does there).
    """
    g = np.asarray(grey, dtype=np.uint8)
    if meta.mode == "raw":
        v = g.astype(np.int16)
        return np.where(v > OCCUPIED, UNKNOWN, v).astype(np.int8)
    f32 = np.float32
    p = g.astype(f32) / f32(255.0)
    if not meta.negate:
        p = f32(1.0) - p
    occ_t, free_t = f32(meta.occupied_thresh), f32(meta.free_thresh)
    out = np.full(g.shape, UNKNOWN, dtype=np.int8)
    out[p >= occ_t] = OCCUPIED
    out[p <= free_t] = FREE
    if meta.mode == "scale":
        between = (p > free_t) & (p < occ_t)
        if between.any():
            scaled = (p - free_t) / f32(meta.occupied_thresh - meta.free_thresh) * f32(100.0)
            # std::round: half away from zero; the values here are positive.
            out[between] = np.floor(scaled[between].astype(np.float64) + 0.5).astype(np.int8)
    if alpha is not None:
        out[np.asarray(alpha) < 255] = UNKNOWN
    return out


def trinary_of(values: np.ndarray, meta: MapYaml) -> np.ndarray:
    """map_server's values -> the fleet's trinary cells, as ``map_saver`` writes them (see the module doc)."""
    v = np.asarray(values, dtype=np.int8)
    if meta.mode == "trinary":
        return v.copy()
    occ_int = min(max(int(np.rint(meta.occupied_thresh * 100.0)), 1), OCCUPIED)
    free_int = min(max(int(np.rint(meta.free_thresh * 100.0)), 0), OCCUPIED - 1)
    out = np.full(v.shape, UNKNOWN, dtype=np.int8)
    known = v >= 0
    out[known & (v >= occ_int)] = OCCUPIED
    out[known & (v <= free_int)] = FREE
    return out


def decode_map(meta: MapYaml, grey: np.ndarray, alpha: np.ndarray | None = None) -> OccupancyMap:
    """The fleet's trinary map of an image (file order) under ``meta`` (row 0 becomes the bottom)."""
    data = trinary_of(nav2_values(meta, grey, alpha), meta)
    return OccupancyMap(data=np.ascontiguousarray(data[::-1]), resolution_m=meta.resolution_m,
                        origin_xy_m=meta.origin_xy_m, yaw_rad=meta.yaw_rad)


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
        f"origin: [{float(ox)!r}, {float(oy)!r}, {float(m.yaw_rad)!r}]\n"
        "negate: 0\n"
        "occupied_thresh: 0.65\n"
        "free_thresh: 0.196\n"
        "mode: trinary\n"
    )
    return yaml_text, pgm


def read_map_file(path: Path, limit_bytes: int, what: str, *, file: str | None = None,
                  field: str | None = None) -> bytes:
    """The bytes of a regular file of at most ``limit_bytes`` (:func:`fleet.files.read_bytes`).

    A FIFO, a device (``/dev/zero``) or a directory is refused from its ``fstat``, before a
    byte is read. Errors name ``file`` and ``field`` (the YAML and its ``image`` key for an
    image) and the path, or the path alone.
    """
    try:
        return read_bytes(path, limit_bytes, what, MapError)
    except MapError as exc:
        if file is None:
            raise
        raise MapError(f"the {what} {str(path)!r}: {exc.reason}", file=file, field=field) from None


def read_map_yaml(yaml_path: Path) -> MapYaml:
    """Read and parse a map YAML (a regular file of at most :data:`MAX_YAML_BYTES`)."""
    yaml_path = Path(yaml_path)
    return parse_map_yaml(read_map_file(yaml_path, MAX_YAML_BYTES, "map YAML"), str(yaml_path))


def image_path_of(meta: MapYaml, yaml_path: Path) -> Path:
    """The image path; relative to the YAML's folder, ``~/`` expanded, as map_server does."""
    image = meta.image
    if image.startswith("~/"):
        image = os.path.expanduser(image)
    image_path = Path(image)
    return image_path if image_path.is_absolute() else Path(yaml_path).parent / image_path


def read_ros_map(yaml_path: Path, resolution_m: float | None = None) -> OccupancyMap:
    """Read a ``map_server`` map; the image path is relative to the YAML file.

    ``resolution_m`` (the fleet's ``grid.resolution_m``): the map comes back on cells of that
    side (:func:`resample`); None keeps the file's own resolution (for tools that look at the
    file itself). Every process of a fleet reads its map with its configuration's value, so
    the graph, the world's raster and ray caster, the map server and the design agree.
    """
    yaml_path = Path(yaml_path)
    meta = read_map_yaml(yaml_path)
    image_path = image_path_of(meta, yaml_path)
    raw = read_map_file(image_path, MAX_IMAGE_BYTES, "map image", file=str(yaml_path), field="image")
    grey, alpha = decode_image(raw, str(image_path))
    m = decode_map(meta, grey, alpha)
    return m if resolution_m is None else resample(m, resolution_m, str(yaml_path))


#: Relative slack of the resampling's cell bounds: a boundary that floating point puts a hair
#: inside a neighbouring cell does not drag that cell in (0.15 / 0.05 is 2.9999999999999996).
_RESAMPLE_EPS = 1e-9
#: Rank of each trinary value in :func:`resample`: the worse value wins.
_RANK_VALUES = np.array([FREE, UNKNOWN, OCCUPIED], dtype=np.int8)


def _cover(n_src: int, src_m: float, dst_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Along one axis: for each target cell, the first and one-past-last source cell it
    overlaps (with positive length), and whether it reaches past the source's last cell."""
    n_dst = max(1, math.ceil(n_src * src_m / dst_m - _RESAMPLE_EPS))
    j = np.arange(n_dst, dtype=np.float64)
    lo = np.floor(j * dst_m / src_m + _RESAMPLE_EPS).astype(np.int64)
    end = (j + 1.0) * dst_m / src_m
    hi = np.ceil(end - _RESAMPLE_EPS).astype(np.int64)
    partial = end > n_src + _RESAMPLE_EPS
    return np.clip(lo, 0, n_src - 1), np.clip(hi, 1, n_src), partial


def _worst_along(rank: np.ndarray, lo: np.ndarray, hi: np.ndarray, axis: int) -> np.ndarray:
    out = rank.take(lo, axis=axis)
    for o in range(1, int((hi - lo).max())):
        out = np.maximum(out, rank.take(np.minimum(lo + o, hi - 1), axis=axis))
    return out


def resample(m: OccupancyMap, resolution_m: float, source: str = "<map>") -> OccupancyMap:
    """``m`` on square cells of side ``resolution_m`` (m), conservatively, finer or coarser.

    The new grid has the same origin and yaw (its cell (0, 0) starts at the same corner,
    its axes are the same), and covers the whole of ``m``. Each new cell takes the worst
    value of the cells of ``m`` it overlaps with positive area: occupied if any is
    occupied, else unknown if any is unknown (or the cell reaches past the edge of ``m``,
    where nothing is known), else free. So a free cell is free everywhere in ``m``, and an
    obstacle of ``m`` lies wholly inside occupied cells. A map whose resolution is
    already ``resolution_m`` (to 1e-9) is returned as is, with that exact resolution.
    A grid beyond :data:`MAX_MAP_SIDE_CELLS` / :data:`MAX_MAP_CELLS` is refused first,
    naming ``source`` and the fix.
    """
    res = float(resolution_m)
    if not (res > 0 and math.isfinite(res)):
        raise MapError(f"must be > 0, got {resolution_m}", field="grid.resolution_m")
    src = float(m.resolution_m)
    if abs(src - res) <= _RESAMPLE_EPS * res:
        return m if src == res else OccupancyMap(m.data, res, m.origin_xy_m, m.yaw_rad)
    data = np.asarray(m.data)
    bad = ~np.isin(data, (FREE, OCCUPIED, UNKNOWN))
    if bad.any():
        raise MapError(f"{int(bad.sum())} cells hold values other than 0, 100, -1", file=source, field="data")
    rows, cols = data.shape
    n_r = max(1, math.ceil(rows * src / res - _RESAMPLE_EPS))
    n_c = max(1, math.ceil(cols * src / res - _RESAMPLE_EPS))
    if n_r > MAX_MAP_SIDE_CELLS or n_c > MAX_MAP_SIDE_CELLS or n_r * n_c > MAX_MAP_CELLS:
        raise MapError(f"its {rows} x {cols} cells of {src:g} m are {n_r} x {n_c} cells at grid.resolution_m = "
                       f"{res:g} m; the limit is {MAX_MAP_SIDE_CELLS} a side and {MAX_MAP_CELLS} in all: set a "
                       "coarser grid.resolution_m", file=source, field="resolution")
    rank = np.where(data == OCCUPIED, 2, np.where(data == UNKNOWN, 1, 0)).astype(np.int8)
    lo_r, hi_r, part_r = _cover(rows, src, res)
    lo_c, hi_c, part_c = _cover(cols, src, res)
    out = _worst_along(_worst_along(rank, lo_r, hi_r, 0), lo_c, hi_c, 1)
    out[part_r, :] = np.maximum(out[part_r, :], 1)
    out[:, part_c] = np.maximum(out[:, part_c], 1)
    return OccupancyMap(np.ascontiguousarray(_RANK_VALUES[out]), res, m.origin_xy_m, m.yaw_rad)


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
