"""``netem``: the link relay daemon (``python -m netem`` is the same).

    netem --scenario NAME|FILE [--config F] [--seed N] [--log-level LEVEL]
    netem --list

Runs until SIGINT or SIGTERM: the first sets the shutdown event (held copies are dropped and counted,
sessions closed with a timeout, exit code 0); a second forces an immediate exit (code 128 + signal).
With ``stats_file`` set the counters are written there as JSON every ``stats_interval`` seconds and at
exit; they are always available as a Zenoh query on ``mmt/netem/stats`` on either side.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from common.settings import SettingsError, load_toml, validate
from netem.config import RelayConfig
from netem.relay import Relay
from netem.scenario import load_scenario, scenario_names

log = logging.getLogger("netem")


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="netem", description="Delay, jitter and loss between the two sites.")
    p.add_argument("--scenario", help="a named scenario (see --list) or a scenario TOML file")
    p.add_argument("--config", type=Path, help="relay settings (TOML)")
    p.add_argument("--seed", type=int, help="override the config's seed")
    p.add_argument("--list", action="store_true", help="list the named scenarios and exit")
    p.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING or ERROR")
    return p.parse_args(argv)


def load_config(args: argparse.Namespace) -> RelayConfig:
    """The config file (or defaults) with the command line's overrides applied and re-validated."""
    config = load_toml(RelayConfig, args.config) if args.config else RelayConfig()
    changes: dict[str, Any] = {}
    if args.scenario:
        changes["scenario"] = args.scenario
    if args.seed is not None:
        changes["seed"] = args.seed
    if changes:
        config = validate(RelayConfig, config.model_dump() | changes, "command line")
    return config


def write_stats(path: Path, stats: dict[str, Any]) -> None:
    """Atomically replace ``path`` with the stats as JSON."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(stats, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def install_signal_handlers(stop: threading.Event) -> None:
    def handler(signum: int, _frame: object) -> None:
        if stop.is_set():
            os._exit(128 + signum)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def run(config: RelayConfig, stop: threading.Event) -> int:
    """Run the relay until ``stop`` is set."""
    scenario = load_scenario(config.scenario)
    relay = Relay(config, scenario).start()
    log.info("ready; stats on mmt/netem/stats%s", f" and in {config.stats_file}" if config.stats_file else "")
    try:
        while not stop.wait(config.stats_interval):
            if config.stats_file:
                write_stats(config.stats_file, relay.stats())
    finally:
        log.info("shutting down")
        relay.close()
        if config.stats_file:
            write_stats(config.stats_file, relay.stats())
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    zenoh.init_log_from_env_or("error")
    if args.list:
        for name in scenario_names():
            s = load_scenario(name)
            print(f"{name:18s} {s.one_way_delay * 1000:8.1f} ms  {s.description}")
        return 0
    try:
        config = load_config(args)
        load_scenario(config.scenario)  # fail early, with the field named
    except SettingsError as exc:
        print(f"netem: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    install_signal_handlers(stop)
    return run(config, stop)
