"""Tests of ``fleet replay`` (fleet.cli.logs): the replay core on a fake clock against the
recorded timing, damaged files, and the real command over Zenoh on loopback."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest
from mcap.reader import make_reader

from fleet.logs.replay import expected_total, replay_log
from fleet.logs.reader import iter_messages, read_metadata
from fleet.logs.run_info import log_namespace
from fleet.runtime.loopback import (
    loopback_router,
    loopback_session,
    unique_namespace,
    wait_until,
)
from tests.fleet.synthetic_log import build_run

REPO = Path(__file__).resolve().parents[2]


class FakeClock:
    """A clock that only moves when slept on."""

    def __init__(self) -> None:
        self.t = 100.0

    def now_s(self) -> float:
        return self.t

    def sleep_s(self, dt: float) -> None:
        self.t += max(dt, 0.0)


def raw_messages(path: Path) -> list[tuple[str, int, int, bytes]]:
    """Every message of a complete file, read by the mcap package (not by fleet.logs.reader),
    keyed as docs/recording.md says: ``topic_namespace/topic``, or the topic in an older log."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        fleet = next((m.metadata for m in reader.iter_metadata() if m.name == "fleet"), {})
        prefix = fleet["topic_namespace"] + "/" if "topic_namespace" in fleet else ""
        return [(prefix + c.topic, m.log_time, m.publish_time, m.data) for _, c, m in reader.iter_messages(
            log_time_order=False)]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory):
    return build_run(tmp_path_factory.mktemp("run"), ticks=50)


def test_replay_puts_every_message_at_its_recorded_time(run) -> None:
    truth = raw_messages(run.mcap)
    clock = FakeClock()
    got: list[tuple[str, bytes, float]] = []
    outcome = replay_log(run.mcap, lambda k, p: got.append((k, p, clock.now_s())), clock, speed=2.0,
                         timing="recorded")
    assert outcome.error is None and len(outcome.passes) == 1
    assert [(k, p) for k, p, _ in got] == [(k, p) for k, _, _, p in truth]
    t0, l0 = got[0][2], truth[0][1]
    for (_, _, t), (_, log_ns, _, _) in zip(got, truth):
        assert t - t0 == pytest.approx((log_ns - l0) / 1e9 / 2.0, abs=1e-9)


def test_selection_rewrite_and_loop(run) -> None:
    truth = raw_messages(run.mcap)
    want = [(k, p) for k, _, pub, p in truth if k.endswith("/rays") and 1.0 <= pub / 1e9 <= 2.0]
    assert want
    got: list[tuple[str, bytes]] = []
    passes: list[int] = []
    outcome = replay_log(run.mcap, lambda k, p: got.append((k, p)), FakeClock(), speed=0, start_s=1.0, end_s=2.0,
                         topics=["*/robot/*/rays"], namespace="other/ns", loop=True, max_passes=3,
                         on_pass=passes.append)
    assert passes == [1, 2, 3] and outcome.messages == 3 * len(want)
    rewritten = [("other/ns/" + k.split("/", 1)[1], p) for k, p in want]
    assert got == rewritten * 3


def test_loop_ends_on_stop(run) -> None:
    got: list[str] = []
    outcome = replay_log(run.mcap, lambda k, p: got.append(k), FakeClock(), speed=0, topics=["*/world/clock"],
                         loop=True, stop=lambda: len(got) >= 120)
    assert outcome.stopped and len(got) == 120 and len(outcome.passes) == 3


def test_namespace_from_metadata_or_first_key(tmp_path: Path) -> None:
    with_meta = build_run(tmp_path / "a", ticks=3, namespace="alpha")
    assert log_namespace(read_metadata(with_meta.mcap)) == "alpha"
    without = build_run(tmp_path / "b", ticks=3, namespace="beta", with_namespace_meta=False)
    assert log_namespace(read_metadata(without.mcap)) is None
    assert log_namespace(read_metadata(without.mcap), "beta/world/clock") == "beta"
    got: list[str] = []
    replay_log(without.mcap, lambda k, p: got.append(k), FakeClock(), speed=0, namespace="gamma")
    assert got and all(k.startswith("gamma/") for k in got)


def test_expected_total_matches_the_file(run) -> None:
    truth = raw_messages(run.mcap)
    assert expected_total(run.mcap, None, None, None) == len(truth)
    assert expected_total(run.mcap, ["*/robot/*/rays"], None, None) == sum(k.endswith("/rays") for k, *_ in truth)
    assert expected_total(run.mcap, None, 1.0, None) is None


def test_truncated_file_replays_its_complete_chunks(run, tmp_path: Path) -> None:
    data = run.mcap.read_bytes()
    with open(run.mcap, "rb") as fh:
        summary = make_reader(fh).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 4
    cut_chunk = chunks[len(chunks) // 2]
    cut = cut_chunk.chunk_start_offset + cut_chunk.chunk_length // 2  # inside a chunk
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(data[:cut])
    complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    last_time = max(c.message_end_time for c in complete)
    truth = [m for m in raw_messages(run.mcap) if m[1] <= last_time]
    got: list[tuple[str, bytes]] = []
    outcome = replay_log(bad, lambda k, p: got.append((k, p)), FakeClock(), speed=0, loop=True)
    assert outcome.error is not None and "truncated" in outcome.error.reason
    assert str(cut_chunk.chunk_start_offset) in outcome.error.reason  # where it stopped
    assert len(outcome.passes) == 1  # a damaged file ends the loop
    assert got == [(k, p) for k, _, _, p in truth]


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "fleet.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, env=env, stdin=subprocess.DEVNULL)


def test_cli_user_errors_are_one_line(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all")
    for target in (garbage, tmp_path / "missing.mcap"):
        res = _cli("replay", str(target), "--connect", "tcp/127.0.0.1:9")
        assert res.returncode == 2, res
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("fleet: error:") and str(target) in lines[0]
        assert "Traceback" not in res.stderr


@pytest.mark.process
def test_cli_replays_over_zenoh_into_another_namespace(run, tmp_path: Path) -> None:
    """The real command: a router, a subscriber on the new namespace, and ``fleet replay`` as a
    subprocess; then the same with a truncated copy, which must end with exit 2 and one line."""
    truth = raw_messages(run.mcap)
    want = [("NS/" + k.split("/", 1)[1], p) for k, _, _, p in truth if k.endswith("/state")]
    data = run.mcap.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as sub:
        for path, code in ((run.mcap, 0), (cut, 2)):
            ns = unique_namespace("replay")
            got: list[tuple[str, bytes]] = []
            lock = threading.Lock()

            def on_sample(sample, got=got) -> None:
                with lock:
                    got.append((str(sample.key_expr), sample.payload.to_bytes()))

            s = sub.declare_subscriber(f"{ns}/**", on_sample)
            try:
                res = _cli("replay", str(path), "--speed", "0", "--topics", "*/world/robot/*/state", "--namespace",
                           ns, "--connect", endpoint, "--no-progress")
                assert res.returncode == code, res.stderr
                assert "Traceback" not in res.stderr
                expect = [(k.replace("NS", ns, 1), p) for k, p in want]
                if code == 0:
                    wait_until(lambda: len(got) >= len(expect), 5.0)
                    assert got == expect
                    assert f"replay: {len(expect)} messages" in res.stdout
                else:
                    err = res.stderr.strip().splitlines()
                    assert len(err) == 1 and "replay put" in err[0] and "truncated" in err[0]
                    n = int(err[0].split("replay put ")[1].split()[0])
                    wait_until(lambda: len(got) >= n, 5.0)
                    assert 0 < n < len(expect) and got == expect[:n]
            finally:
                s.undeclare()


@pytest.mark.process
def test_cli_replay_needs_no_router(run) -> None:
    """Issue 16 item 4 (and 14 item 6): with no --connect the replay is the router on the
    default endpoint, or joins the router already there; no Zenoh error reaches the user."""
    from fleet.config import DEFAULT_ENDPOINT
    from fleet.runtime.loopback import session_config
    from fleet.runtime.transport import open_session

    host, port = DEFAULT_ENDPOINT.split("/", 1)[1].rsplit(":", 1)
    import socket

    with socket.socket() as probe:
        if probe.connect_ex((host, int(port))) == 0:
            pytest.skip(f"something already listens on {DEFAULT_ENDPOINT}")
    res = _cli("replay", str(run.mcap), "--rate", "0", "--no-progress", "--settle", "0")
    assert res.returncode == 0, res.stderr
    assert f"routing on {DEFAULT_ENDPOINT}" in res.stdout and "messages" in res.stdout
    # A router already there (here: a listening router session of ours): the replay joins it.
    got: list[str] = []
    with open_session(session_config("router", listen=(DEFAULT_ENDPOINT,)), one_pool=False) as router:
        s = router.declare_subscriber("fleet/world/clock", lambda sample: got.append(str(sample.key_expr)))
        try:
            res = _cli("replay", str(run.mcap), "--rate", "0", "--no-progress", "--topics", "*/world/clock")
        finally:
            wait_until(lambda: len(got) >= run.ticks, 5.0)
            s.undeclare()
    assert res.returncode == 0, res.stderr
    assert f"joined the router on {DEFAULT_ENDPOINT}" in res.stdout
    assert len(got) == run.ticks and "Traceback" not in res.stderr


@pytest.mark.process
def test_cli_replay_publishes_a_clock(run) -> None:
    from fleet.messages import ReplayClock

    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as sub:
        ns = unique_namespace("clock")
        stamps: list[float] = []
        s = sub.declare_subscriber(f"{ns}/replay/clock",
                                   lambda sample: stamps.append(ReplayClock.decode(sample.payload.to_bytes()).stamp))
        try:
            res = _cli("replay", str(run.mcap), "--rate", "1", "--clock", "20", "--namespace", ns, "--connect",
                       endpoint, "--no-progress")
            assert res.returncode == 0, res.stderr
        finally:
            s.undeclare()
    # 5 s of simulated time at 20 Hz: about 100 clocks, rising to the end of the run.
    assert 60 <= len(stamps) <= 110, len(stamps)
    assert stamps == sorted(stamps) and stamps[-1] == pytest.approx((run.ticks - 1) * 0.1, abs=0.15)


@pytest.mark.process
def test_cli_replay_keeps_the_recorded_pace(run) -> None:
    """At --speed 2 the clock messages of the 5 s run arrive over about 2.5 s, evenly."""
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as sub:
        ns = unique_namespace("pace")
        arrivals: list[tuple[float, int]] = []
        s = sub.declare_subscriber(f"{ns}/world/clock", lambda sample: arrivals.append(
            (time.monotonic(), msgpack.unpackb(sample.payload.to_bytes())["tick"])))
        try:
            res = _cli("replay", str(run.mcap), "--speed", "2", "--topics", "*/world/clock", "--namespace", ns,
                       "--connect", endpoint, "--no-progress")
            assert res.returncode == 0, res.stderr
        finally:
            s.undeclare()
    assert [k for _, k in arrivals] == list(range(run.ticks))
    t0 = arrivals[0][0]
    for t, k in arrivals:
        assert abs((t - t0) - k * 0.1 / 2) < 0.15


def _start(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    fh = open(log, "wb")
    return subprocess.Popen([sys.executable, "-m", "fleet.cli", *args], stdout=fh, stderr=subprocess.STDOUT, cwd=REPO,
                            env=env, stdin=subprocess.DEVNULL)


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


@pytest.mark.process
@pytest.mark.slow
def test_replayed_rays_rebuild_the_recorded_map(tmp_path: Path) -> None:
    """Regression: a real 10 s run, then only its clock and ray batches replayed into a fresh
    map server (own router, own namespace); the server's last delta hash must be the one the
    original map server recorded at the end of the run.

    The robots' states go along because the map server places each batch's origin on its
    robot's pose. The clock goes along with the rays because the map server merges in lockstep: on
    ``world/clock`` k it waits for tick k's batch of every robot the clock lists and merges
    them in robot-id order as one merge, as in the original run. Rays alone would leave a
    lockstep server waiting for clocks that never come, and a realtime server merges batch
    by batch in arrival order, which is not the recorded merge."""
    from fleet.messages import MapDelta, MapSnapshot
    from fleet.runtime.loopback import free_tcp_port

    out = tmp_path / "run"
    res = _cli("up", "--duration", "10", "--out", str(out), "--no-progress", timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    mcap = out / "run.mcap"
    deltas = [MapDelta.decode(m.payload) for m in iter_messages(mcap, topics=["*/map/delta"])]
    assert deltas and any(len(d.cells) for d in deltas), "the run merged no rays"
    # The map server puts its content hash on every few versions only: the brief's "hash at
    # the end of the run" is the last one it recorded; the state after the very last delta
    # is checked through a snapshot of the new server against the recorded deltas.
    hashed = {d.version: d.hash for d in deltas if d.hash}
    assert hashed, "no recorded delta carries a hash"
    last_version = max(d.version for d in deltas)
    meta = read_metadata(mcap)["fleet"]
    assert meta["mode"] == "lockstep"  # fleet up tells the recorder the world's mode (fleet info shows it)
    config = tmp_path / "config.toml"
    config.write_text(meta["config"])
    scenario = meta.get("scenario_name") or "default"

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    ns = unique_namespace("rebuild")
    router = _start(["router", "--listen", endpoint, "--config", str(config)], tmp_path / "router.log")
    server = None
    try:
        assert wait_until(lambda: _port_open(endpoint), 20), (tmp_path / "router.log").read_text()
        server = _start(["map-server", "--scenario", scenario, "--config", str(config), "--connect", endpoint,
                         "--namespace", ns, "--log-level", "warning"], tmp_path / "map_server.log")
        with loopback_session(endpoint) as session:
            got: list[MapDelta] = []
            sub = session.declare_subscriber(f"{ns}/map/delta", lambda s: got.append(MapDelta.decode(
                s.payload.to_bytes())))
            started = threading.Event()
            alive = session.liveliness().declare_subscriber(f"{ns}/alive/map_server", history=True,
                                                            handler=lambda s: started.set())
            assert wait_until(started.is_set, 60), (tmp_path / "map_server.log").read_text()
            # The robots' states too: the map server checks each batch's origin against its
            # robot's pose (issue 12 item 4) and refuses a batch it cannot place.
            rep = _cli("replay", str(mcap), "--speed", "0", "--topics", "*/world/clock", "--topics", "*/robot/*/rays",
                       "--topics", "*/world/robot/*/state", "--namespace", ns, "--connect", endpoint,
                       "--no-progress", timeout=300)
            assert rep.returncode == 0, rep.stderr
            assert wait_until(lambda: any(d.version >= last_version for d in got), 60), (
                f"{len(got)} deltas, last version {max((d.version for d in got), default=None)} of {last_version}; "
                + (tmp_path / "map_server.log").read_text()[-2000:])
            snapshot = MapSnapshot.decode(next(iter(session.get(f"{ns}/map/snapshot", timeout=10))).ok.payload.to_bytes())
            sub.undeclare()
            alive.undeclare()
        replayed = {d.version: d.hash for d in got if d.hash}
        last_hashed = max(hashed)
        assert replayed.get(last_hashed) == hashed[last_hashed]  # the hash recorded last in the run
        assert {v: replayed.get(v) for v in hashed} == hashed  # and every other one
        # the state after the last delta: recorded deltas onto G_0 give the same hash
        truth = _grid_after(meta, deltas)
        assert snapshot.version == last_version and snapshot.hash == truth
    finally:
        if server is not None:
            _stop(server)
        _stop(router)


def _grid_after(meta: dict[str, str], deltas: list) -> str:
    """Content hash of the scenario's G_0 with every recorded delta applied (fleet.grid)."""
    from fleet.config import load_config
    from fleet.launch.options import load_scenario_checked

    cfg = load_config(meta["config"], "<log>")
    _, _, grid = load_scenario_checked(meta.get("scenario_name") or "default", None, None, cfg)
    for d in sorted(deltas, key=lambda d: d.version):
        grid.apply_delta(d.cells, d.values, d.version)
    return grid.content_hash()


def _port_open(endpoint: str) -> bool:
    import socket

    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex((host, int(port))) == 0
