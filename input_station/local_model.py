"""The operator's local model of the remote world: where the objects are, as last reported.

The operator demonstrates against this model, so it answers at once whatever the delay. It starts from the
scene's default poses and follows the avatar's WorldState reports as they arrive (late, by the one-way
delay); every pose carries the age of the report it came from, so a display can say how old the operator's
picture of the world is. A reported pose outside the workspace (:mod:`common.workspace`) is not applied
and is counted (``refused_poses``): what crossed the link never moves the operator's world off the table.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.messages import WorldState
from common.scene import OBJECTS, resolve_object
from common.workspace import in_workspace

Array = NDArray[np.float64]


class LocalModel:
    """Object poses of the local replica (thread-safe)."""

    def __init__(self, *, clock: Callable[[], float] = time.time) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._poses: dict[str, Array] = {name: spec.default_pose.copy() for name, spec in OBJECTS.items()}
        self.world_seq: int | None = None
        self.world_stamp: float | None = None
        self.world_received_at: float | None = None
        self.refused_poses = 0

    def pose(self, target: str) -> Array:
        """The pose the operator sees for ``target`` (an object name or kind) now."""
        with self._lock:
            return self._poses[resolve_object(target)].copy()

    def apply(self, world: WorldState) -> bool:
        """Move the objects to a report's poses unless it is older than the one applied; True if applied."""
        with self._lock:
            if (
                self.world_seq is not None
                and world.seq <= self.world_seq
                and world.stamp <= (self.world_stamp or 0.0)
            ):
                return False
            for name, pose in world.objects.items():
                if name not in self._poses:
                    continue
                if in_workspace(pose):
                    self._poses[name] = np.array(pose, dtype=float)
                else:
                    self.refused_poses += 1
            self.world_seq = world.seq
            self.world_stamp = world.stamp
            self.world_received_at = self._clock()
            return True

    def snapshot(self) -> dict[str, Any]:
        now = self._clock()
        with self._lock:
            return {
                "objects": {name: [float(v) for v in pose] for name, pose in self._poses.items()},
                "world_seq": self.world_seq,
                "refused_poses": self.refused_poses,
                "report_age_s": None if self.world_stamp is None else now - self.world_stamp,
                "received_age_s": None if self.world_received_at is None else now - self.world_received_at,
            }
