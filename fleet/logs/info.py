"""``fleet info``: what a log holds, as ``ros2 bag info`` tells of a bag.

:func:`log_info` reads the whole file once and returns a :class:`LogInfo` (sizes, times,
topics with their message types and counts, the recorded scenario, seed and configuration
hash, and the damage the reader skipped); :func:`format_info` renders it as text. Both are
pure but for the one read of the file.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

from fleet.errors import LogError
from fleet.logs.reader import LogHealth, iter_messages, read_metadata, topic_namespace
from fleet.logs.run_info import log_namespace
from fleet.messages import key_suffix, message_type_for_key


@dataclass
class TopicInfo:
    """One recorded key: its suffix under the namespace (the stable topic), message type and count."""

    topic: str
    type: str
    count: int


@dataclass
class LogInfo:
    """What :func:`log_info` found in one log."""

    path: str
    size_bytes: int
    messages: int
    start_s: float | None  # first and last simulated stamps (s)
    end_s: float | None
    wall_s: float | None  # the recorder's clock from first to last message (s)
    namespace: str | None
    scenario: str | None
    seed: str | None
    robots: str | None
    mode: str | None
    version: str | None
    config_sha256: str | None
    #: The channel topics are the keys under the namespace (False: an older log, whose
    #: topics are the full keys, namespace included).
    topics_relative: bool = False
    topics: list[TopicInfo] = field(default_factory=list)
    damage: str | None = None  # the reader's one line on damage and a cut-short end, or None
    messages_lost: int | None = 0

    @property
    def duration_s(self) -> float | None:
        return None if self.start_s is None or self.end_s is None else self.end_s - self.start_s


def log_info(path: str | os.PathLike[str]) -> LogInfo:
    """Read ``path`` once and say what it holds (see :class:`LogInfo`)."""
    meta = read_metadata(path)
    rec = meta.get("fleet", {})
    namespace = log_namespace(meta)
    counts: dict[str, int] = {}
    first_ns = last_ns = first_log = last_log = None
    health = LogHealth()
    n = 0
    try:
        for m in iter_messages(path, health=health):
            n += 1
            counts[m.key] = counts.get(m.key, 0) + 1
            first_ns = m.publish_time_ns if first_ns is None else min(first_ns, m.publish_time_ns)
            last_ns = m.publish_time_ns if last_ns is None else max(last_ns, m.publish_time_ns)
            first_log = m.log_time_ns if first_log is None else first_log
            last_log = m.log_time_ns
    except LogError:
        if health.describe() is None:
            raise
    if namespace is None and counts:  # an older log that records no namespace: its keys' first chunk
        namespace = log_namespace(meta, min(counts))
    topics = []
    for key, count in sorted(counts.items()):
        suffix = key_suffix(key, namespace) or key
        cls = message_type_for_key(suffix)
        topics.append(TopicInfo(suffix, f"fleet/{cls.__name__}" if cls else "unknown", count))
    config = rec.get("config")
    return LogInfo(
        path=str(path), size_bytes=Path(path).stat().st_size, messages=n,
        start_s=None if first_ns is None else first_ns / 1e9, end_s=None if last_ns is None else last_ns / 1e9,
        wall_s=None if first_log is None or last_log is None else (last_log - first_log) / 1e9,
        namespace=namespace, scenario=rec.get("scenario_name") or None, seed=rec.get("seed"),
        robots=rec.get("robots"), mode=rec.get("mode"), version=rec.get("version"),
        config_sha256=hashlib.sha256(config.encode()).hexdigest() if config else None,
        topics_relative=topic_namespace(meta) is not None, topics=topics, damage=health.describe(), messages_lost=health.messages_lost,
    )


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{n} B"
        n /= 1024  # type: ignore[assignment]
    return f"{n} B"


def format_info(info: LogInfo) -> str:
    """``info`` as aligned text, one fact per line, then one line per topic."""
    rows = [
        ("Files", info.path),
        ("Size", _size(info.size_bytes)),
        ("Duration", "-" if info.duration_s is None else f"{info.duration_s:.3f} s simulated"
         + ("" if info.wall_s is None else f" ({info.wall_s:.1f} s on the recorder's clock)")),
        ("Start", "-" if info.start_s is None else f"{info.start_s:.3f} s"),
        ("End", "-" if info.end_s is None else f"{info.end_s:.3f} s"),
        ("Messages", str(info.messages)),
        ("Namespace", (info.namespace or "-") + ("" if info.topics_relative or not info.namespace
                                                 else " (an older log: in every recorded topic)")),
        ("Scenario", info.scenario or "-"),
        ("Seed", info.seed or "-"),
        ("Robots", info.robots or "-"),
        ("Mode", info.mode or "-"),
        ("Config", (info.config_sha256 or "-")[:16] + (" (sha256)" if info.config_sha256 else "")),
        ("Recorded by", f"rgbrhc-fleet {info.version}" if info.version else "-"),
        ("Damage", info.damage or "none"),
    ]
    width = max(len(k) for k, _ in rows) + 2
    lines = [f"{k + ':':<{width}}{v}" for k, v in rows]
    if info.topics:
        t_w = max(len(t.topic) for t in info.topics)
        y_w = max(len(t.type) for t in info.topics)
        lines.append(f"{'Topics:':<{width}}{len(info.topics)}")
        lines += [f"  {t.topic:<{t_w}}  {t.type:<{y_w}}  {t.count:>8}" for t in info.topics]
    return "\n".join(lines)
