"""The report's figures as a paper needs them (issue 16 item 5): binned data against a brute
force, the disturbed bounds, the tracking figure's quantities and bounds, mathtext labels,
legends off the data, and the formats and resolutions of ``fleet report``."""

from __future__ import annotations

import dataclasses
import math
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fleet.config import DisturbanceConfig, FleetConfig, RobotConfig
from fleet.errors import FleetError
from fleet.logs import report as R
from fleet.logs.reader import iter_messages
from fleet.mapio import read_ros_map
from tests.fleet import synthetic_log as syn
from tests.fleet.synthetic_log import build_run

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory):
    return build_run(tmp_path_factory.mktemp("run"), ticks=50)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory):
    return build_run(tmp_path_factory.mktemp("small"), ticks=10)


@pytest.fixture(scope="module")
def data(run):
    return R.collect(iter_messages(run.mcap), "fleet")


# ----------------------------------------------------------------------------- pure data


def test_binning_matches_a_brute_force() -> None:
    rng = np.random.default_rng(7)
    t = np.sort(rng.uniform(0.0, 13.0, 400))
    y = rng.normal(size=400)
    y[::37] = np.nan
    b = R.bin_series(t, y, 0.7)
    assert len(b.t_s) == math.floor(t.max() / 0.7) + 1
    for k, centre in enumerate(b.t_s):
        assert centre == pytest.approx((k + 0.5) * 0.7)
        inside = y[(t >= k * 0.7) & (t < (k + 1) * 0.7) & np.isfinite(y)]
        if inside.size == 0:
            assert math.isnan(b.mean[k]) and math.isnan(b.lo[k]) and math.isnan(b.hi[k])
        else:
            assert b.mean[k] == pytest.approx(inside.mean())
            assert (b.lo[k], b.hi[k]) == (inside.min(), inside.max())
    assert R.bin_series(np.zeros(0), np.zeros(0), 1.0).t_s.size == 0


@pytest.mark.parametrize("duration, step", [(60.0, 0.1), (120.0, 0.1), (300.0, 0.1), (1.0, 0.1), (4.9, 0.01),
                                            (3600.0, 0.1)])
def test_bin_widths_are_round_and_wide_enough(duration: float, step: float) -> None:
    w = R.nice_bin_s(duration, step, bins=80)
    mantissa = w / 10 ** math.floor(math.log10(w) + 1e-12)
    assert min(abs(mantissa - m) for m in (1, 2, 5)) < 1e-9
    need = max(duration / 80, step)
    assert need * (1 - 1e-9) <= w < 2.5 * need + 1e-12


def test_velocities_carry_the_disturbed_bounds(data) -> None:
    cfg = dataclasses.replace(FleetConfig(), robot=RobotConfig(v_max_mps=0.3, w_max_radps=1.5),
                              disturbance=DisturbanceConfig(eps_v=0.2, eps_w=0.3))
    for v in R.velocity_data(data, cfg):
        assert (v.v_max, v.w_max, v.eps_v, v.eps_w) == (0.3, 1.5, 0.2, 0.3)
        assert v.v_actual_max == pytest.approx(1.2 * 0.3) and v.w_actual_max == pytest.approx(1.3 * 1.5)
        ref = R.bin_series(v.actual[:, 0], v.actual[:, 2], v.bin_s)
        assert v.w_act_bins is not None and np.array_equal(v.w_act_bins.hi, ref.hi, equal_nan=True)
        # omega of the made-up run: 0.05 sin(k / 5) per tick k
        k = np.round(v.cmd[:, 0] / syn.DT)
        assert np.allclose(v.cmd[:, 2], 0.05 * np.sin(k / 5.0))


def test_tracking_compares_z_with_the_tube_and_p_with_tube_plus_b(data) -> None:
    tr = R.tracking_data(data, {"r_0": 0.02, "r_jn": 0.05, "tube": 0.06}, b_m=0.03, bin_s=0.5)
    assert tr.tube_m == 0.06 and "tube" not in tr.radii and tr.radii == {"r_0": 0.02, "r_jn": 0.05}
    for rid, e in tr.errors.items():
        # the way-point is 0.1 m ahead on the heading: z (0.03 m ahead) is 0.07 m from it, p 0.1 m
        assert np.allclose(e[:, 1], 0.07) and np.allclose(e[:, 2], 0.1)
        assert np.allclose(tr.z_bins[rid].hi, 0.07) and np.allclose(tr.p_bins[rid].hi, 0.1)
    assert R.tracking_data(data, {"r": 0.05}, b_m=0.03).tube_m is None


# ----------------------------------------------------------------------------- the figures


@pytest.fixture()
def drawn(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Every figure a draw function makes, drawn but not written."""
    figs: list[Any] = []

    def keep(fig: Any, path: Path, dpi: float) -> None:
        fig.canvas.draw()
        figs.append(fig)

    monkeypatch.setattr(R, "_save", keep)
    return figs


def _labels(fig: Any) -> list[str]:
    legends = [*fig.legends, *(ax.get_legend() for ax in fig.axes)]
    return [t.get_text() for lg in legends if lg is not None for t in lg.get_texts()]


def _no_raw_tex(texts: list[str]) -> None:
    """Sub- and superscripts only inside $...$ (else matplotlib prints 'D^{1,2}' as it is)."""
    for text in texts:
        outside = re.sub(r"\$[^$]*\$", "", text)
        assert "^" not in outside and "_" not in outside and "\\" not in outside, text


def _off_the_data(fig: Any) -> None:
    """No legend overlaps any axes (they sit beside or below them)."""
    r = fig.canvas.get_renderer()
    legends = [*fig.legends, *(ax.get_legend() for ax in fig.axes)]
    assert any(lg is not None for lg in legends)
    for lg in legends:
        if lg is None:
            continue
        box = lg.get_window_extent(r)
        for ax in fig.axes:
            a = ax.get_window_extent(r)
            overlap_x = min(box.x1, a.x1) - max(box.x0, a.x0)
            overlap_y = min(box.y1, a.y1) - max(box.y0, a.y0)
            assert overlap_x <= 0.5 or overlap_y <= 0.5, (lg, ax)
        assert box.x0 >= -0.5 and box.x1 <= fig.bbox.x1 + 0.5  # and inside the picture


def test_figures_use_mathtext_and_keep_legends_off_the_data(run, data, drawn: list[Any]) -> None:
    cfg = FleetConfig()
    occ = read_ros_map(run.map_yaml)
    R.draw_floor_map(R.floor_map_data(data, occ, cfg, {"A": (0.0, 0.0)}), Path("f.png"))
    R.draw_map_at(R.map_at_data(data, occ, cfg, [2.5])[0], Path("m.png"))
    R.draw_pair_distances(R.pair_distance_data(data, 0.42), Path("d.png"))
    R.draw_velocities(R.velocity_data(data, cfg)[0], Path("v.png"))
    R.draw_tracking(R.tracking_data(data, {"r_0": 0.02, "r_jn": 0.05, "tube": 0.0854}, 0.05), Path("t.png"))
    assert len(drawn) == 5
    for fig in drawn:
        texts = _labels(fig) + [ax.get_ylabel() for ax in fig.axes] + [ax.get_xlabel() for ax in fig.axes]
        _no_raw_tex(texts)
        _off_the_data(fig)
    floor, _, pairs, vel, track = (_labels(f) for f in drawn)
    assert "$G_0$ vertices (free cells)" in floor and "zone" in floor
    assert "$D^{1,2}$" in pairs
    # both bounds named with their values: the command bound and the disturbed one
    assert any("v_{\\max}$ = 0.26 m/s" in t for t in vel)
    assert any("(1+\\epsilon_v)" in t and "0.286 m/s" in t for t in vel)
    assert any("(1+\\epsilon_\\omega)" in t and f"{1.25 * 1.82:.3g} rad/s" in t for t in vel)
    top, bottom = (drawn[4].axes[0], drawn[4].axes[1])
    top_labels = [t.get_text() for t in top.get_legend().get_texts()]
    bottom_labels = [t.get_text() for t in bottom.get_legend().get_texts()]
    assert any(t.startswith("tube 8.54 cm") and "z - w" in t for t in top_labels)
    assert any(t.startswith("tube + $b$ 13.54 cm") and "p - w" in t for t in bottom_labels)
    assert "z - w" in top.get_ylabel() and "p - w" in bottom.get_ylabel()
    # the bound lines are where the labels say (cm)
    ys = {round(float(ln.get_ydata()[0]), 4) for ln in top.get_lines() if len(set(ln.get_ydata())) == 1}
    assert 8.54 in ys
    ys = {round(float(ln.get_ydata()[0]), 4) for ln in bottom.get_lines() if len(set(ln.get_ydata())) == 1}
    assert 13.54 in ys


def test_dense_omega_is_binned(data, drawn: list[Any]) -> None:
    """Many samples per bin: omega is a mean line over a min-max band, not thousands of dots."""
    cfg = FleetConfig()
    v = R.velocity_data(data, cfg)[0]
    dense = dataclasses.replace(v, bin_s=1.0, w_cmd_bins=R.bin_series(v.cmd[:, 0], v.cmd[:, 2], 1.0),
                                w_act_bins=R.bin_series(v.actual[:, 0], v.actual[:, 2], 1.0))
    R.draw_velocities(dense, Path("v.png"))
    ax = drawn[0].axes[1]
    assert ax.collections, "no min-max band"
    means = [ln for ln in ax.get_lines() if ln.get_label().endswith(": mean")]
    assert len(means) == 2 and all(len(ln.get_xdata()) == len(dense.w_cmd_bins.t_s) for ln in means)
    assert all(ln.get_marker() in ("None", "", None) for ln in ax.get_lines())


# ----------------------------------------------------------------------------- formats


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def test_formats_and_dpi(small_run, tmp_path: Path) -> None:
    run = small_run
    low = R.write_report(run.dir, tmp_path / "low", dpi=60)
    high = R.write_report(run.dir, tmp_path / "high", dpi=120)
    assert low.figures == high.figures and "tracking.png" in low.figures
    for name in low.figures:
        (w1, h1), (w2, h2) = _png_size(tmp_path / "low" / name), _png_size(tmp_path / "high" / name)
        assert abs(w2 - 2 * w1) <= 2 and abs(h2 - 2 * h1) <= 2, name

    pdf = R.write_report(run.dir, tmp_path / "pdf", fmt="pdf", dpi=100)
    page = (tmp_path / "pdf" / "index.html").read_text()
    assert pdf.figures and all(f.endswith(".pdf") for f in pdf.figures)
    for name in pdf.figures:
        assert (tmp_path / "pdf" / name).read_bytes()[:5] == b"%PDF-"
        preview = name[:-4] + ".png"
        assert _png_size(tmp_path / "pdf" / preview)[0] > 200
        assert f"href='{name}'" in page and f"src='{preview}'" in page

    svg = R.write_report(run.dir, tmp_path / "svg", fmt="svg")
    page = (tmp_path / "svg" / "index.html").read_text()
    for name in svg.figures:
        assert name.endswith(".svg") and b"<svg" in (tmp_path / "svg" / name).read_bytes()[:2000]
        assert f"src='{name}'" in page
    assert not list((tmp_path / "svg").glob("*.png"))
    # the same log gives the same SVG (no creation date inside)
    again = R.write_report(run.dir, tmp_path / "svg2", fmt="svg")
    assert all((tmp_path / "svg" / n).read_bytes() == (tmp_path / "svg2" / n).read_bytes() for n in again.figures)


@pytest.mark.parametrize("fmt, dpi, field", [("jpg", 100.0, "--format"), ("PNG", 100.0, "--format"),
                                             ("png", 0.0, "--dpi"), ("png", math.nan, "--dpi"),
                                             ("png", 5000.0, "--dpi")])
def test_bad_format_or_dpi(small_run, tmp_path: Path, fmt: str, dpi: float, field: str) -> None:
    with pytest.raises(FleetError) as e:
        R.write_report(small_run.dir, tmp_path / "x", fmt=fmt, dpi=dpi)
    assert e.value.field == field
    assert not (tmp_path / "x").exists()


def test_cli_format_and_dpi(small_run, tmp_path: Path) -> None:
    run = small_run
    env = dict(os.environ, PYTHONPATH=str(REPO))
    p = subprocess.run([sys.executable, "-m", "fleet.cli", "report", str(run.mcap), "--out", str(tmp_path / "r"),
                        "--format", "svg", "--dpi", "72", "--no-progress"], capture_output=True, text=True, env=env,
                       timeout=180)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "r" / "tracking.svg").is_file() and "tracking.svg" in (tmp_path / "r" / "index.html").read_text()
    assert "report: reading ..." in p.stdout  # --no-progress: plain lines, as fleet up and fleet replay take it
    p = subprocess.run([sys.executable, "-m", "fleet.cli", "report", str(run.mcap), "--out", str(tmp_path / "q"),
                        "--format", "gif"], capture_output=True, text=True, env=env, timeout=180)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines() == ["fleet: error: --format: must be one of png, pdf, svg, got 'gif'"]
