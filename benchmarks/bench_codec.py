"""Benchmark of the wire codec: decode and encode microseconds per message type.

Run: ``PYTHONPATH=. /work/venv/bin/python benchmarks/bench_codec.py [--mcap run.mcap]``

With ``--mcap`` the payloads are the ones a fleet run recorded (up to ``--per-type`` of each
type, spread over the run); without it, one example message per type built from the field
metadata (arrays of 3 rows). Each type's payloads are decoded in turn, ``--repeat`` times, and
the best of 5 rounds is kept. The baseline is the straightforward codec of
``tests/fleet/codec_reference.py`` (generic checkers, dataclass ``__init__``), timed in the same
run on the same payloads, so the ratio does not depend on how loaded the machine is.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from collections import defaultdict
from pathlib import Path
from collections.abc import Callable

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleet import messages as m  # noqa: E402
from fleet.logs.reader import iter_messages  # noqa: E402
from tests.fleet import codec_reference as ref  # noqa: E402


def _payloads_from_mcap(path: Path, per_type: int) -> dict[type[m.Message], list[bytes]]:
    found: dict[type[m.Message], list[bytes]] = defaultdict(list)
    for message in iter_messages(path):  # full keys, whatever the log's topic format
        suffix = m.key_suffix(message.key)
        cls = m.message_type_for_key(suffix) if suffix else None
        if cls is not None:
            found[cls].append(message.payload)
    out = {}
    for cls, payloads in found.items():
        step = max(1, len(payloads) // per_type)
        out[cls] = payloads[::step][:per_type]
    return out


def _payloads_from_examples() -> dict[type[m.Message], list[bytes]]:
    from tests.faults.garbage import example

    return {cls: [example(cls).encode()] for cls in m.ALL_MESSAGES}


def _best_us(fn: Callable[[], object], items: int, repeat: int) -> float:
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(repeat):
            fn()
        best = min(best, time.perf_counter() - t0)
    return best / (repeat * items) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mcap", type=Path, help="a fleet run's run.mcap (default: example messages)")
    ap.add_argument("--per-type", type=int, default=50)
    ap.add_argument("--repeat", type=int, default=40)
    args = ap.parse_args()
    payloads = _payloads_from_mcap(args.mcap, args.per_type) if args.mcap else _payloads_from_examples()
    print(f"python {platform.python_version()}, payloads from {args.mcap or 'examples'}")
    print(f"{'type':14s} {'n':>4s} {'bytes':>6s} | {'decode us':>9s} {'ref':>6s} {'x':>5s} | {'encode us':>9s} {'ref':>6s} {'x':>5s}")
    for cls in m.ALL_MESSAGES:
        if cls not in payloads:
            continue
        ps = payloads[cls]
        msgs = [cls.decode(p) for p in ps]
        for p, msg in zip(ps, msgs):  # both codecs agree on what they time
            assert msg == ref.decode(cls, p) if not _has_arrays(msg) else repr(msg) == repr(ref.decode(cls, p))
            assert msg.encode() == ref.encode(msg)
        size = sum(map(len, ps)) // len(ps)
        dec = _best_us(lambda: [cls.decode(p) for p in ps], len(ps), args.repeat)
        dec_ref = _best_us(lambda: [ref.decode(cls, p) for p in ps], len(ps), args.repeat)
        enc = _best_us(lambda: [x.encode() for x in msgs], len(ps), args.repeat)
        enc_ref = _best_us(lambda: [ref.encode(x) for x in msgs], len(ps), args.repeat)
        print(f"{cls.__name__:14s} {len(ps):4d} {size:6d} | {dec:9.2f} {dec_ref:6.2f} {dec_ref / dec:5.2f} | "
              f"{enc:9.2f} {enc_ref:6.2f} {enc_ref / enc:5.2f}")


def _has_arrays(msg: m.Message) -> bool:
    import numpy as np

    return any(isinstance(v, np.ndarray) for v in vars(msg).values())


if __name__ == "__main__":
    main()
