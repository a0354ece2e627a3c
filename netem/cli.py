"""``netem``: the link relay daemon (``python -m netem`` is the same).

    netem --scenario NAME|FILE [--config F] [--seed N] [--log-level LEVEL]
    netem --list

Runs like the station daemons (``common.service.run_daemon``) until SIGINT or SIGTERM: the first sets the
shutdown event (held copies are dropped and counted, sessions closed with a timeout, exit code 0); a
second forces an immediate exit (code 128 + signal). A bad config or scenario exits 2 naming the field; a
relay whose scheduler thread keeps failing stops with exit code 1. With ``stats_file`` set the counters
are written there as JSON every ``stats_interval`` seconds and at exit; they are always available as a
Zenoh query on ``mmt/netem/stats`` on either side.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.runner import Supervisor, Timers
from common.service import run_daemon
from common.settings import load_toml, validate
from netem.config import RelayConfig
from netem.relay import Relay
from netem.scenario import load_scenario, scenario_names

log = logging.getLogger("netem")
_TICK = 0.1  # seconds: how often the stats timer looks at the clock


class _ListScenarios(argparse.Action):
    """``--list``: print the named scenarios and exit, like ``--help`` does (no config is read)."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, *_: object) -> None:
        for name in scenario_names():
            s = load_scenario(name)
            print(f"{name:18s} {s.one_way_delay * 1000:8.1f} ms  {s.description}")
        parser.exit()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", help="a named scenario (see --list) or a scenario TOML file")
    p.add_argument("--seed", type=int, help="override the config's seed")
    p.add_argument("--list", action=_ListScenarios, help="list the named scenarios and exit")


def load_config(args: argparse.Namespace) -> RelayConfig:
    """The config file (or defaults) with the command line's overrides applied and re-validated; its
    scenario loaded once here, so that a bad one fails start-up with the field named."""
    config = load_toml(RelayConfig, args.config) if args.config else RelayConfig()
    changes: dict[str, Any] = {}
    if args.scenario:
        changes["scenario"] = args.scenario
    if args.seed is not None:
        changes["seed"] = args.seed
    if changes:
        config = validate(RelayConfig, config.model_dump() | changes, "command line")
    load_scenario(config.scenario)
    return config


def write_stats(path: Path, stats: dict[str, Any]) -> None:
    """Atomically replace ``path`` with the stats as JSON."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(stats, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


class RelayDaemon:
    """The relay as a daemon: :class:`netem.relay.Relay` and, with ``stats_file`` set, a supervised timer
    that rewrites the file every ``stats_interval`` seconds (and once more at close)."""

    def __init__(self, config: RelayConfig) -> None:
        self.config = config
        self.relay = Relay(config, load_scenario(config.scenario))
        self._stop = threading.Event()
        self._supervisor = Supervisor(self._stop, owner="netem")
        self._timers = Timers(time.monotonic)

    def start(self) -> RelayDaemon:
        self.relay.start()
        stats_file = self.config.stats_file
        if stats_file is not None:
            self._timers.every(self.config.stats_interval, self._write_stats, at_once=False)
            self._supervisor.spawn("netem-stats", lambda: self._timers.run(self._stop, _TICK))
        log.info("ready; stats on mmt/netem/stats%s", f" and in {stats_file}" if stats_file else "")
        return self

    @property
    def failure(self) -> str | None:
        return self.relay.failure or self._supervisor.failure

    def close(self) -> None:
        log.info("shutting down")
        self._stop.set()
        self._supervisor.join(self.config.close_timeout)
        self.relay.close()
        self._write_stats()

    def _write_stats(self) -> None:
        if self.config.stats_file is not None:
            write_stats(self.config.stats_file, self.relay.stats())


def main(argv: Sequence[str] | None = None) -> int:
    return run_daemon(
        argv,
        prog="netem",
        description="Delay, jitter and loss between the two sites.",
        load=load_config,
        make=RelayDaemon,
        arguments=add_arguments,
        config_help="relay settings (TOML)",
    )
