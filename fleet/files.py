"""Reading the user's files, bounded before they are read.

Every file the fleet reads on a user's word (configurations, scenarios, map YAMLs and
images, Zenoh json5, logs) must be a regular file, and a text file must be under a size
limit and UTF-8: a FIFO or ``/dev/zero`` named as a map would otherwise hang the reader
or fill the host's memory, and a binary file would end in a ``UnicodeDecodeError``. These
are the only functions in the vocabulary that open files; each error is one
:class:`~fleet.errors.ConfigError` line naming the file and why.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from fleet.errors import ConfigError, FleetError

#: The largest configuration, scenario, map YAML or json5 file read (bytes).
MAX_TEXT_FILE_BYTES = 4 * 1024 * 1024
#: The largest map image read (bytes): a 20 000 x 20 000 cell map at 16 bits, with room.
MAX_IMAGE_FILE_BYTES = 1024 * 1024 * 1024

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def _kind(mode: int) -> str:
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def open_regular(path: str | os.PathLike[str], error: type[FleetError] = ConfigError) -> int:
    """An fd open for reading on ``path``, which must be a regular file.

    Opened non-blocking, so a FIFO is refused instead of waiting for a writer; the flag is
    cleared once the file is known to be regular.
    """
    name = str(path)
    try:
        fd = os.open(name, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
    except FileNotFoundError:
        raise error("no such file", file=name) from None
    except OSError as exc:
        raise error(f"cannot read: {exc.strerror or exc}", file=name) from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise error(f"not a regular file: it is {_kind(mode)}", file=name)
    os.set_blocking(fd, True)
    return fd


def read_bytes(path: str | os.PathLike[str], max_bytes: int, what: str = "file",
               error: type[FleetError] = ConfigError) -> bytes:
    """The bytes of the regular file ``path``, refused when larger than ``max_bytes``."""
    fd = open_regular(path, error)
    with os.fdopen(fd, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size > max_bytes:
            raise error(f"too large for a {what}: {size} bytes, the limit is {max_bytes}", file=str(path))
        data = fh.read(max_bytes + 1)
    if len(data) > max_bytes:  # it grew while we read
        raise error(f"too large for a {what}: over {max_bytes} bytes", file=str(path))
    return data


def read_text(path: str | os.PathLike[str], what: str = "file", max_bytes: int = MAX_TEXT_FILE_BYTES,
              error: type[FleetError] = ConfigError) -> str:
    """The UTF-8 text of the regular file ``path`` (at most ``max_bytes``)."""
    data = read_bytes(path, max_bytes, what, error)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"not a UTF-8 text {what} (byte {exc.start} is 0x{data[exc.start]:02x}): is it a binary file?",
                    file=str(path)) from None


def resolved(path: str | os.PathLike[str]) -> Path:
    """``path`` made absolute, for messages."""
    return Path(path).resolve()
