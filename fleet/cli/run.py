"""``fleet montecarlo``: many whole-fleet runs, one seed each (:mod:`fleet.launch.montecarlo`)."""

from __future__ import annotations

import json
import math
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, Optional

import typer

from fleet.errors import ConfigError


def register(app: Any, user_errors: Callable[[Callable[..., Any]], Callable[..., Any]]) -> None:
    """Add ``fleet montecarlo`` to the typer ``app``."""
    @app.command()
    @user_errors
    def montecarlo(
        scenario: str = typer.Option("paper", "--scenario", help="Scenario TOML file, or a built-in: default, paper."),
        trials: Optional[int] = typer.Option(None, "--trials", help="Run seeds 0..N-1 (default 100)."),
        seeds: Optional[str] = typer.Option(None, "--seeds", help="Run these seeds instead, e.g. 0,1,5-9."),
        duration: float = typer.Option(300.0, "--duration", help="Simulated seconds per trial."),
        jobs: int = typer.Option(2, "--jobs", help="Trials at a time (each is a whole fleet of processes)."),
        out: Path = typer.Option(Path("montecarlo"), "--out", help="Folder of the trials and summary.json."),
        robots: Optional[int] = typer.Option(None, "--robots", help="Robots per trial (default: the scenario's)."),
        config: Optional[Path] = typer.Option(None, "--config", help="Fleet configuration TOML file."),
        set: list[str] = typer.Option([], "--set", help="Override one value: section.key=value (repeatable)."),
        realtime: bool = typer.Option(False, "--realtime/--lockstep", help="Pace each trial on the wall clock."),
        trial_timeout: Optional[float] = typer.Option(None, "--trial-timeout", help="Wall seconds before a trial is "
                                                      "stopped and counted failed (default 120 + 10 x duration)."),
        log_level: str = typer.Option("warning", "--log-level", help="Log level of the trials' processes."),
        progress: Optional[bool] = typer.Option(None, "--progress/--no-progress", help="Default: a bar on a terminal."),
        cluster: Optional[str] = typer.Option(None, "--cluster", help="Run the trials on this Dask scheduler "
                                              "(tcp://HOST:8786), one whole fleet per worker task; --jobs is then "
                                              "the cluster's business (docs/montecarlo.md)."),
    ) -> None:
        """Run the paper's Monte Carlo: independent whole-fleet trials, one seed each; writes OUT/summary.json."""
        from fleet.launch.montecarlo import MonteCarloOptions, PlainReporter, Reporter, RichReporter, parse_seeds, run_montecarlo
        from fleet.launch.options import common, load_scenario_checked

        if trials is not None and seeds is not None:
            raise ConfigError("give --trials or --seeds, not both", field="--seeds")
        if trials is not None and trials < 1:
            raise ConfigError(f"must be at least 1, got {trials}", field="--trials")
        if not (duration > 0 and math.isfinite(duration)):
            raise ConfigError(f"must be a positive number of seconds, got {duration}", field="--duration")
        seed_list = parse_seeds(seeds) if seeds is not None else tuple(range(trials if trials is not None else 100))
        shared = common([], [], "fleet", config, list(set), None, log_level, scenario=scenario)
        load_scenario_checked(scenario, robots, None, shared.cfg)  # refuse a bad scenario before the first trial
        opts = MonteCarloOptions(out=out, seeds=seed_list, scenario=scenario, duration_s=duration, jobs=jobs,
                                 robots=robots, config=config, sets=tuple(set), realtime=realtime, log_level=log_level,
                                 trial_timeout_s=trial_timeout)
        bar = sys.stderr.isatty() if progress is None else progress
        reporter: Reporter = RichReporter(len(seed_list), sys.stderr) if bar else PlainReporter(sys.stderr)

        def on_term(signum: int, _frame: Any) -> None:
            raise KeyboardInterrupt

        # SIGINT explicitly too: a process started in the background of a non-interactive
        # shell (nohup, `cmd &` in a script) inherits SIGINT ignored, and Python then installs
        # no KeyboardInterrupt handler of its own.
        previous = {sig: signal.signal(sig, on_term) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            if cluster is not None:
                from fleet.launch.cluster import run_montecarlo_on_cluster

                result = run_montecarlo_on_cluster(opts, cluster, reporter)
            else:
                result = run_montecarlo(opts, reporter)
        except KeyboardInterrupt:
            typer.echo(f"fleet montecarlo: interrupted; the finished trials are in {out / 'summary.json'}", err=True)
            raise typer.Exit(130) from None
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        typer.echo(json.dumps(result["totals"], indent=2))
        if result["totals"]["trials_failed"]:
            raise typer.Exit(1)
