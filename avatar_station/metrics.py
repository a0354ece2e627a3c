"""``GET /metrics``: the avatar's counters in the Prometheus text exposition format (version 0.0.4).

Written by hand (a few gauges and counters do not need a client library): jobs per state, link traffic,
rejections by reason, the operator site's and the robot's reachability, and learning totals.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from avatar_station.store import JobStore


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")


class _Writer:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def metric(self, name: str, kind: str, help_text: str, samples: Mapping[str, float] | float) -> None:
        self.lines.append(f"# HELP {name} {help_text}")
        self.lines.append(f"# TYPE {name} {kind}")
        if isinstance(samples, Mapping):
            for labels, value in samples.items():
                self.lines.append(f"{name}{{{labels}}} {float(value):.17g}")
        else:
            self.lines.append(f"{name} {float(samples):.17g}")

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


def render_metrics(
    store: JobStore,
    counters: Mapping[str, int],
    rejections: Mapping[str, int],
    peer: Mapping[str, Any],
    pipeline: Mapping[str, float],
    robot: Mapping[str, Any] | None = None,
) -> str:
    w = _Writer()
    w.metric(
        "mmt_avatar_jobs",
        "gauge",
        "Jobs in the store by state.",
        {f'state="{_escape(s)}"': n for s, n in store.counts().items()},
    )
    w.metric(
        "mmt_avatar_link_messages_total",
        "counter",
        "Link messages by outcome (received, accepted, duplicates, rejected, published, results_resent, "
        "heartbeats_received).",
        {f'kind="{_escape(k)}"': v for k, v in counters.items()},
    )
    w.metric(
        "mmt_avatar_rejections_total",
        "counter",
        "Rejected uplink messages by reason since start.",
        {f'reason="{_escape(k)}"': v for k, v in rejections.items()} or {'reason="none"': 0},
    )
    w.metric(
        "mmt_avatar_peer_reachable",
        "gauge",
        "1 if the input station's heartbeats arrive.",
        1.0 if peer.get("reachable") else 0.0,
    )
    age = peer.get("last_heard_age_s")
    w.metric(
        "mmt_avatar_peer_heartbeat_age_seconds",
        "gauge",
        "Seconds since the last heartbeat from the input station (-1: never).",
        -1.0 if age is None else float(age),
    )
    r = robot or {}
    w.metric(
        "mmt_avatar_robot_reachable",
        "gauge",
        "1 if the robot driver answers (0: unreachable or not heard from yet).",
        1.0 if r.get("reachable") else 0.0,
    )
    for key, help_text in (
        ("unreachable_total", "Times the robot driver stopped answering."),
        ("driver_boots_total", "Robot driver starts the avatar has heard (a restart adds one)."),
        ("refused_replies_total", "Robot replies refused (NaN, wrong shape, unknown object, ...)."),
        ("restarts_total", "Times the avatar started its robot driver child again."),
    ):
        w.metric(f"mmt_avatar_robot_{key}", "counter", help_text, float(r.get(key) or 0))
    for key, value in sorted(pipeline.items()):
        w.metric(
            f"mmt_avatar_{key}",
            "counter" if key.endswith("_total") else "gauge",
            f"Pipeline statistic {key}.",
            float(value),
        )
    return w.text()
