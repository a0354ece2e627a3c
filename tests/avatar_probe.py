"""The avatar daemon with a probe, run by ``tests/test_robot_driver.py`` as ``python -m tests.avatar_probe``.

``--probe-report FILE`` (then the daemon's own arguments): the real ``avatar-station`` main, plus a SIGUSR1
handler that writes what the process holds to FILE as JSON: how many live objects are instances of a class
named ``SimulatedRobot`` (found by name, so the probe itself imports nothing of the robot), the type of the
daemon's robot, and the modules imported. The signal handler runs on the main thread, which
``common.service.run_daemon`` wakes every 0.2 s.
"""

from __future__ import annotations

import gc
import json
import signal
import sys
from pathlib import Path
from types import FrameType

from avatar_station import cli


def _report(path: Path) -> None:
    objects = gc.get_objects()
    simulated = sum(1 for o in objects if type(o).__name__ == "SimulatedRobot")
    daemons = [o for o in objects if type(o).__name__ == "AvatarDaemon"]
    data = {
        "simulated_robots": simulated,
        "daemons": len(daemons),
        "robot_type": type(daemons[0].robot).__name__ if daemons else None,
        "modules": sorted(m for m in sys.modules if m.split(".")[0] in ("avatar_station", "common")),
    }
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data), encoding="utf-8")
    tmp.replace(path)


def main(argv: list[str]) -> int:
    if len(argv) < 2 or argv[0] != "--probe-report":
        raise SystemExit("usage: python -m tests.avatar_probe --probe-report FILE [avatar-station arguments]")
    path = Path(argv[1])

    def on_signal(signum: int, frame: FrameType | None) -> None:
        _report(path)

    signal.signal(signal.SIGUSR1, on_signal)
    return cli.main(argv[2:])


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
