"""Coverage-guided fuzzing of every wire decoder with atheris (``pip install atheris``).

``python -m tests.faults.atheris_fuzz -runs=N`` feeds atheris' inputs to the decoder of the
message class the first byte picks; anything but a DecodeError, or a decoded message that
breaks its own field constraints, is a crash (atheris then exits non-zero and prints it).
"""

from __future__ import annotations

import sys

import atheris

with atheris.instrument_imports(include=["fleet"]):
    from fleet import messages as m
    from fleet.errors import DecodeError

from tests.faults.garbage import broken_fields


def one_input(data: bytes) -> None:
    if not data:
        return
    cls = m.ALL_MESSAGES[data[0] % len(m.ALL_MESSAGES)]
    try:
        msg = cls.decode(data[1:])
    except DecodeError:
        return
    bad = broken_fields(msg)
    if bad:
        raise AssertionError(f"{cls.__name__} decoded with broken fields {bad}")


def main() -> None:
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
