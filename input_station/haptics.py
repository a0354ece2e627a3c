"""Instant haptic feedback from the local model: a god-object (proxy) hand in a MuJoCo replica of the scene.

The model
---------
The local scene is the project's grasp scene (:func:`common.scene.build_scene`: table top ``z = 0``, the
task objects, the five-finger hand) used **kinematically**: nothing is stepped. For each device pose the
hand is placed at the pose (fingers curled by the grip command as the tendon would share it), and one
``mj_kinematics`` + ``mj_collision`` lists its contacts with the table and the objects (signed distances
and normals). The objects sit where the operator's local model has them (the remote world as last
reported, :class:`input_station.local_model.LocalModel`).

The proxy (god-object) is the tool point where the virtual hand may be: the device's pose moved by the
smallest translation ``δ`` that takes every hand geom out of the surfaces it penetrates. Each contact ``i``
found at a query position ``x`` is linearised into a half-space ``aᵢ·x' ≥ aᵢ·x − distᵢ`` (``aᵢ`` the unit
normal along which the hand leaves the surface), and ``δ`` is the projection of the device position onto
the intersection of these half-spaces (a 3-D least-distance problem, solved exactly by a small active-set
method). Curved shapes make the linearisation approximate, so the hand is queried again at the proxy, and
the new half-spaces are added, up to ``max_queries`` times per pose (1 query in free space, usually 2 in
contact). A collision margin reports surfaces within ``margin`` before they are touched, so a proxy pushed
off one surface is not pushed into a neighbouring one. The orientation and the grip follow the device (the
force is 3-D; torques are not rendered).

The force is a spring-damper along the contact normal ``n = δ/|δ|``, never pulling::

    depth = |δ|,   f = clip(k · depth + b · d(depth)/dt, 0, max_force),   F = f · n

with ``k`` (N/m), ``b`` (N·s/m) and ``max_force`` (N) from :class:`input_station.config.DeviceSettings`;
``dt`` comes from the device's own stamps. When the grip closes (``grip ≥ grasp_grip``) the fingers'
contacts with objects are the grasp, not a surface to stay out of: they are reported (which fingers touch)
but do not move the proxy. A device pushed deeper than half an object's thickness would see the normal
flip to the far side (a pop-through); while the device stays inside, a flipped solution is refused and the
previous step's half-spaces are kept.

The loop
--------
:class:`HapticService` subscribes to :data:`input_station.device.POSE_KEY`. The Zenoh callback only puts
the raw sample and its arrival time in a :class:`LatestSlot` (a latest-value channel: a newer pose
overwrites an unprocessed one); a dedicated thread takes the latest pose, renders it and publishes the
:class:`input_station.device.ForceFeedback` on :data:`input_station.device.FORCE_KEY`. It also hands each
rendered proxy pose to the recorder (:mod:`input_station.recorder`) and moves the scene's objects when the
local model has taken a new WorldState — except while a demonstration is being recorded, so the world the
operator demonstrates against does not jump under the hand; the new poses are applied when it stops.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import mujoco
import numpy as np
import zenoh
from numpy.typing import ArrayLike, NDArray

from common.scene import FINGERS, FLEX_RANGE, GRIP_CLOSED, GRIP_OPEN, PRESHAPE, TABLE_GEOM, build_scene
from input_station.device import (
    FLAG_CONTACT,
    FLAG_GRASPING,
    FLAG_RECORDING,
    FORCE_KEY,
    POSE_KEY,
    DeviceProtocolError,
    decode_pose,
    encode_force,
)

if TYPE_CHECKING:
    from input_station.config import DeviceSettings
    from input_station.local_model import LocalModel
    from input_station.recorder import Recorder

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
T = TypeVar("T")

_GEOM_TYPES = {
    int(mujoco.mjtGeom.mjGEOM_PLANE): "plane",
    int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere",
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
    int(mujoco.mjtGeom.mjGEOM_BOX): "box",
}


# ---------------------------------------------------------------------------------------------- channel
class LatestSlot(Generic[T]):
    """A latest-value channel of one slot: :meth:`put` never blocks and overwrites what was not taken
    (counted in :attr:`overwritten`); :meth:`get` waits for a value newer than the last one taken."""

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._item: T | None = None
        self._closed = False
        self.overwritten = 0

    def put(self, item: T) -> None:
        with self._cond:
            if self._item is not None:
                self.overwritten += 1
            self._item = item
            self._cond.notify()

    def get(self, timeout: float | None = None) -> T | None:
        """The newest value, or None on timeout or once closed."""
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


# ---------------------------------------------------------------------------------------------- geometry
def project_halfspaces(a: Array, b: Array, *, tol: float = 1e-10, max_iter: int = 64) -> Array:
    """The smallest ``δ`` (3,) with ``a @ δ ≥ b`` (``a`` (m, 3) unit normals): a least-distance problem.

    Goldfarb and Idnani's dual method with the identity Hessian: start at ``δ = 0``, take the most
    violated constraint, and step towards it in the null space of the active normals, dropping an active
    constraint whenever its multiplier would turn negative, until it is met; repeat until none is violated.
    Every step keeps the multipliers non-negative, so it ends at the optimum in a few steps (at most three
    normals are active in 3-D). If the constraints cannot all hold, the last point reached is returned.
    """
    x = np.zeros(3)
    if a.shape[0] == 0:
        return x
    active: list[int] = []
    u: list[float] = []
    for _ in range(max_iter):
        s = a @ x - b
        p = int(s.argmin())
        if s[p] >= -tol:
            return x
        ap, up = a[p], 0.0
        for _ in range(8):
            if active:
                n = a[active]  # (k, 3): the active normals as rows
                r = np.linalg.lstsq(n @ n.T, n @ ap, rcond=None)[0]
                z = ap - n.T @ r
            else:
                r, z = np.zeros(0), ap
            zz = float(z @ ap)
            full = (b[p] - float(ap @ x)) / zz if zz > 1e-12 else math.inf
            partial, k = math.inf, -1
            for j, rj in enumerate(r):
                if rj > 1e-12 and u[j] / rj < partial:
                    partial, k = u[j] / rj, j
            t = min(full, partial)
            if math.isinf(t):
                return x  # infeasible
            if zz > 1e-12:
                x = x + t * z
            u = [uj - t * float(rj) for uj, rj in zip(u, r, strict=True)]
            up += t
            if full <= partial:
                active.append(p)
                u.append(up)
                break
            del active[k], u[k]
    return x


def euler_quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """``common.frames.euler_to_quat`` for one pose, in scalar arithmetic (the per-pose hot path)."""
    cr, sr = math.cos(roll * 0.5), math.sin(roll * 0.5)
    cp, sp = math.cos(pitch * 0.5), math.sin(pitch * 0.5)
    cy, sy = math.cos(yaw * 0.5), math.sin(yaw * 0.5)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


@dataclass(frozen=True)
class HapticParams:
    """The haptic model's parameters (SI units). See the module docstring for what each does."""

    stiffness: float = 2000.0
    damping: float = 5.0
    max_force: float = 12.0
    margin: float = 0.002
    tolerance: float = 1e-4
    max_queries: int = 3
    grasp_grip: float = 0.01  # common.scripted_operator.GRIP_START: closing has started

    @classmethod
    def from_settings(cls, s: DeviceSettings) -> HapticParams:
        return cls(stiffness=s.stiffness, damping=s.damping, max_force=s.max_force)


@dataclass(frozen=True)
class HapticResult:
    """One rendered pose: the force, its contact, and where the virtual hand (proxy) is."""

    force: Array
    normal: Array
    depth: float
    proxy: Array
    contact: bool
    grasp_fingers: tuple[str, ...]
    queries: int
    touching: int = 0
    """Bit ``i``: finger ``FINGERS[i]`` touches something (bit 5: another part of the hand), within the
    collision margin of the last query: what a display colours."""


STREAM_GAP = 1.0  # s between two poses' stamps after which the stream counts as new
_FREE_NORMAL = np.zeros(3)
_FREE_NORMAL.flags.writeable = False


class HapticRenderer:
    """The god-object hand in the local scene (not thread-safe: one rendering thread owns it).

    :meth:`step` renders one device pose; :meth:`set_objects` moves the objects; :meth:`frame` computes
    where every visible geom is for a display, on its own ``MjData`` (safe beside a rendering thread).
    """

    def __init__(self, params: HapticParams | None = None) -> None:
        self.params = params or HapticParams()
        self.scene = build_scene("box")
        m = self.model = self.scene.model
        self.data = mujoco.MjData(m)
        self._display_data = mujoco.MjData(m)
        self._display_lock = threading.Lock()
        body_root = m.body_rootid
        hand_root = self.scene.hand_body_id
        collides = (m.geom_contype != 0) | (m.geom_conaffinity != 0)
        self.is_hand = np.array(
            [collides[g] and body_root[m.geom_bodyid[g]] == hand_root for g in range(m.ngeom)]
        )
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(m.ngeom)]
        self.finger_of = np.full(m.ngeom, -1, dtype=np.int64)
        for g, name in enumerate(names):
            for i, finger in enumerate(FINGERS):
                if self.is_hand[g] and name.startswith(f"{finger}_"):
                    self.finger_of[g] = i
        self.object_of: dict[int, str] = {
            g: name.removesuffix("_geom") for g, name in enumerate(names) if name.endswith("_geom")
        }
        self.is_object = np.zeros(m.ngeom, dtype=bool)
        self.is_object[list(self.object_of)] = True
        self.table_geom = names.index(TABLE_GEOM)
        # Only the hand meets the world here: objects neither touch the table nor each other.
        for g in range(m.ngeom):
            if collides[g] and not self.is_hand[g]:
                m.geom_conaffinity[g] = 2
                m.geom_contype[g] = 1
            elif self.is_hand[g]:
                m.geom_margin[g] = self.params.margin
        self._hand_adr = self.scene.hand_qpos_adr
        self._flex_adr = np.array(
            [m.jnt_qposadr[m.joint(f"{f}_flex{k}").id] for f in FINGERS for k in (1, 2, 3)], dtype=np.int64
        )
        mujoco.mj_resetData(m, self.data)
        self.objects: dict[str, Array] = {n: p.copy() for n, p in self.scene.object_poses.items()}
        self.set_objects(self.objects)
        self._proxy = np.zeros(3)
        self._in_contact = False
        self._prev_depth = 0.0
        self._prev_stamp: float | None = None
        self._touching = 0
        self._part_bit = np.where(self.finger_of >= 0, 1 << np.maximum(self.finger_of, 0), 1 << 5)

    # ------------------------------------------------------------------ world
    def set_objects(self, poses: Mapping[str, ArrayLike]) -> None:
        """Put objects (by name) at ``poses`` (6-D); unknown names are ignored."""
        for name, pose in poses.items():
            if name not in self.scene.object_qpos_adrs:
                continue
            p = np.asarray(pose, dtype=float)
            self.objects[name] = p.copy()
            adr = self.scene.object_qpos_adrs[name]
            quat = euler_quat(*p[3:6])
            self.data.qpos[adr : adr + 3] = p[:3]
            self.data.qpos[adr + 3 : adr + 7] = quat
            with self._display_lock:
                self._display_data.qpos[adr : adr + 3] = p[:3]
                self._display_data.qpos[adr + 3 : adr + 7] = quat

    # ------------------------------------------------------------------ rendering
    def reset(self) -> None:
        """Forget the proxy: the next pose starts from the device (a device that reconnects, or jumps)."""
        self._in_contact, self._prev_depth, self._prev_stamp = False, 0.0, None

    def _place_hand(self, data: mujoco.MjData, pos: Array, rpy: Array, grip: float) -> None:
        a = self._hand_adr
        data.qpos[a : a + 3] = pos
        data.qpos[a + 3 : a + 7] = euler_quat(float(rpy[0]), float(rpy[1]), float(rpy[2]))
        g = min(max(grip, 0.0), 1.0)
        flex = PRESHAPE + g * (GRIP_CLOSED - GRIP_OPEN) / 3.0
        data.qpos[self._flex_adr] = min(max(flex, FLEX_RANGE[0]), FLEX_RANGE[1])

    def _query(self, x: Array, grasping: bool) -> tuple[Array, Array, float, set[int]]:
        """Contacts of the hand with its tool point at ``x``: half-space rows ``(a, c)`` (``a·x' ≥ c``),
        the deepest penetration, and the fingers touching objects (when grasping, not constraints)."""
        d, m = self.data, self.model
        d.qpos[self._hand_adr : self._hand_adr + 3] = x
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        n = d.ncon
        if n == 0:
            self._touching = 0
            return np.zeros((0, 3)), np.zeros(0), 0.0, set()
        con = d.contact
        geoms = np.array(con.geom[:n])
        dist = np.array(con.dist[:n])
        normal = np.array(con.frame[:n, :3])
        hand_second = self.is_hand[geoms[:, 1]]
        hand_geom = np.where(hand_second, geoms[:, 1], geoms[:, 0])
        self._touching = int(np.bitwise_or.reduce(self._part_bit[hand_geom]))
        world_geom = np.where(hand_second, geoms[:, 0], geoms[:, 1])
        a = normal * np.where(hand_second, 1.0, -1.0)[:, None]
        fingers: set[int] = set()
        if grasping:
            grasp = (self.finger_of[hand_geom] >= 0) & self.is_object[world_geom]
            fingers = {int(f) for f in self.finger_of[hand_geom[grasp]]}
            keep = ~grasp
            a, dist = a[keep], dist[keep]
        c = a @ x - dist
        deepest = float(-dist.min()) if dist.size else 0.0
        return a, c, deepest, fingers

    def step(self, pose: ArrayLike, grip: float, stamp: float) -> HapticResult:
        """Render one device pose (6-D tool point) with grip command ``grip`` at the device time ``stamp``."""
        p = self.params
        pose = np.asarray(pose, dtype=float)
        device = pose[:3].copy()
        self._place_hand(self.data, device, pose[3:6], grip)
        grasping = grip >= p.grasp_grip
        rows: list[Array] = []
        offs: list[Array] = []
        fingers: set[int] = set()
        queries = 0
        delta = np.zeros(3)
        if self._in_contact:
            # Surfaces seen from the proxy, outside them: their half-spaces hold near the surface, so the
            # device may sink as deep as it likes without the proxy escaping through a side or the far face.
            a, c, _, touching = self._query(self._proxy, grasping)
            queries += 1
            fingers |= touching
            rows.append(a)
            offs.append(c)
            if a.shape[0]:
                delta = project_halfspaces(a, c - a @ device)
        for _ in range(p.max_queries):
            x = device + delta
            a, c, deepest, touching = self._query(x, grasping)
            queries += 1
            fingers |= touching
            if deepest <= p.tolerance:
                break
            rows.append(a)
            offs.append(c)
            aa, cc = np.concatenate(rows), np.concatenate(offs)
            delta = project_halfspaces(aa, cc - aa @ device)
        depth = float(np.linalg.norm(delta))
        contact = depth > p.tolerance
        if contact:
            normal = delta / depth
            dt = 1e-3 if self._prev_stamp is None else min(max(stamp - self._prev_stamp, 5e-4), 0.05)
            rate = (depth - self._prev_depth) / dt
            f = min(max(p.stiffness * depth + p.damping * rate, 0.0), p.max_force)
            force = normal * f
        else:
            normal, force, depth, delta = _FREE_NORMAL, np.zeros(3), 0.0, np.zeros(3)
        self._in_contact, self._prev_depth, self._prev_stamp = contact, depth, stamp
        self._proxy = device + delta
        proxy = pose.copy()
        proxy[:3] = self._proxy
        return HapticResult(
            force=force,
            normal=normal,
            depth=depth,
            proxy=proxy,
            contact=contact,
            grasp_fingers=tuple(FINGERS[i] for i in sorted(fingers)),
            queries=queries,
            touching=self._touching,
        )

    # ------------------------------------------------------------------ display
    def _close_on_objects(self, d: mujoco.MjData, sweep: int = 12, refine: int = 4) -> NDArray[np.bool_]:
        """Curl each finger only until it first touches an object, as the tendon's adaptive closing would
        (for the picture only: the haptic query keeps the commanded curl). A fully curled finger can pass
        over an object it would have met on the way, so the curl is swept from open, then bisected.
        Returns which fingers (``FINGERS`` order) stopped on an object."""
        m, adr = self.model, self._flex_adr.reshape(len(FINGERS), 3)
        target = d.qpos[adr[:, 0]].copy()

        def touching(flex: Array) -> NDArray[np.bool_]:
            d.qpos[adr] = flex[:, None]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_collision(m, d)
            out = np.zeros(len(FINGERS), dtype=bool)
            n = d.ncon
            if n:
                geoms = np.array(d.contact.geom[:n])[np.array(d.contact.dist[:n]) < 0]
                for g1, g2 in geoms:
                    h, w = (g2, g1) if self.is_hand[g2] else (g1, g2)
                    if self.finger_of[h] >= 0 and self.is_object[w]:
                        out[self.finger_of[h]] = True
            return out

        lo = np.full(len(FINGERS), PRESHAPE)
        hi = target.copy()
        stopped = np.zeros(len(FINGERS), dtype=bool)
        for k in range(1, sweep + 1):
            flex = np.where(stopped, lo, PRESHAPE + (target - PRESHAPE) * k / sweep)
            hit = touching(flex) & ~stopped
            hi = np.where(hit, flex, hi)
            stopped |= hit
            lo = np.where(stopped, lo, flex)
            if stopped.all():
                break
        for _ in range(refine if stopped.any() else 0):
            mid = np.where(stopped, (lo + hi) / 2, lo)
            hit = touching(mid)
            hi = np.where(stopped & hit, mid, hi)
            lo = np.where(stopped & ~hit, mid, lo)
        d.qpos[adr] = lo[:, None]
        return stopped

    def frame(
        self, hand_pose: ArrayLike | None, grip: float, objects: Mapping[str, ArrayLike] | None = None
    ) -> list[dict[str, Any]]:
        """Every visible geom (type, size, colour, position, rotation matrix) with the hand at
        ``hand_pose`` (None: no hand) and the objects at ``objects`` (default: where this scene has them)."""
        m = self.model
        with self._display_lock:
            d = self._display_data
            if objects is not None:
                for name, pose in objects.items():
                    if name in self.scene.object_qpos_adrs:
                        adr = self.scene.object_qpos_adrs[name]
                        q = np.asarray(pose, dtype=float)
                        d.qpos[adr : adr + 3] = q[:3]
                        d.qpos[adr + 3 : adr + 7] = euler_quat(*q[3:6])
            if hand_pose is not None:
                hp = np.asarray(hand_pose, dtype=float)
                self._place_hand(d, hp[:3], hp[3:6], grip)
                if grip >= self.params.grasp_grip:
                    self._close_on_objects(d)
            mujoco.mj_kinematics(m, d)
            out = []
            root = m.body_rootid
            for g in range(m.ngeom):
                kind = _GEOM_TYPES.get(int(m.geom_type[g]))
                if kind is None or m.geom_rgba[g, 3] == 0:
                    continue
                is_hand = root[m.geom_bodyid[g]] == self.scene.hand_body_id
                if is_hand and hand_pose is None:
                    continue
                out.append(
                    {
                        "type": kind,
                        "part": "hand" if is_hand else self.object_of.get(g, "table"),
                        "size": [round(float(v), 5) for v in m.geom_size[g]],
                        "rgba": [round(float(v), 3) for v in m.geom_rgba[g]],
                        "pos": [round(float(v), 5) for v in d.geom_xpos[g]],
                        "mat": [round(float(v), 5) for v in d.geom_xmat[g]],
                    }
                )
            if objects is not None:  # the display data returns to this scene's own poses
                for name, pose in self.objects.items():
                    adr = self.scene.object_qpos_adrs[name]
                    d.qpos[adr : adr + 3] = pose[:3]
                    d.qpos[adr + 3 : adr + 7] = euler_quat(*pose[3:6])
            return out


# ---------------------------------------------------------------------------------------------- stats
class LatencyLog:
    """The last ``capacity`` latencies (seconds) and the count of all, for p50/p99 on request."""

    def __init__(self, capacity: int = 20_000) -> None:
        self._buf = np.zeros(capacity)
        self._n = 0
        self._lock = threading.Lock()

    def add(self, value: float) -> None:
        with self._lock:
            self._buf[self._n % self._buf.shape[0]] = value
            self._n += 1

    def summary(self) -> dict[str, float | int | None]:
        with self._lock:
            n = self._n
            values = self._buf[: min(n, self._buf.shape[0])].copy()
        if values.size == 0:
            return {"count": n, "p50_ms": None, "p99_ms": None, "max_ms": None}
        p50, p99 = np.percentile(values, [50, 99])
        return {
            "count": n,
            "p50_ms": float(p50 * 1e3),
            "p99_ms": float(p99 * 1e3),
            "max_ms": float(values.max() * 1e3),
        }


PARTS = ("wait", "render", "publish")


class Breakdown:
    """Where each answered pose's latency went, for the last ``capacity`` poses: ``wait`` (from the pose's
    arrival in the Zenoh callback until the loop thread has it: the hand-over and the GIL), ``render``
    (the god-object step, and whatever preempted it), ``publish`` (encoding and handing the answer to
    Zenoh), and whether a garbage collection ran meanwhile (:func:`gc.callbacks`).

    :meth:`summary` says what the slowest 1 % of poses (above the p99) spent in each part, beside the
    median pose, so the tail's source can be read off instead of guessed."""

    def __init__(self, capacity: int = 20_000) -> None:
        self._rows = np.zeros((capacity, 5))  # total, wait, render, publish, gc
        self._n = 0
        self._lock = threading.Lock()
        self.gc_runs = 0
        self.gc_time = 0.0
        self._gc_started = 0.0

    def on_gc(self, phase: str, info: dict[str, Any]) -> None:
        """A :data:`gc.callbacks` hook (runs in whichever thread collects)."""
        if phase == "start":
            self._gc_started = time.perf_counter()
        else:
            self.gc_runs += 1
            self.gc_time += time.perf_counter() - self._gc_started

    def add(self, wait: float, render: float, publish: float, gc_ran: bool) -> None:
        with self._lock:
            self._rows[self._n % self._rows.shape[0]] = (
                wait + render + publish,
                wait,
                render,
                publish,
                float(gc_ran),
            )
            self._n += 1

    def summary(self) -> dict[str, Any]:
        with self._lock:
            rows = self._rows[: min(self._n, self._rows.shape[0])].copy()
        out: dict[str, Any] = {"count": self._n, "gc_runs": self.gc_runs, "gc_ms": self.gc_time * 1e3}
        if rows.shape[0] < 2:
            return out
        p99 = float(np.percentile(rows[:, 0], 99))
        tail = rows[rows[:, 0] >= p99]
        for name, i in zip(PARTS, (1, 2, 3), strict=True):
            out[f"{name}_p50_ms"] = float(np.median(rows[:, i]) * 1e3)
            out[f"{name}_tail_ms"] = float(tail[:, i].mean() * 1e3)
        out["tail_poses"] = int(tail.shape[0])
        out["tail_with_gc"] = int(tail[:, 4].sum())
        out["poses_with_gc"] = int(rows[:, 4].sum())
        return out


# ---------------------------------------------------------------------------------------------- service
@dataclass
class DeviceState:
    """The last rendered pose, for displays and the health route."""

    device: Array | None = None
    proxy: Array | None = None
    grip: float = 0.0
    force: Array = field(default_factory=lambda: np.zeros(3))
    depth: float = 0.0
    contact: bool = False
    grasp_fingers: tuple[str, ...] = ()
    touching: int = 0
    seq: int = 0
    at: float | None = None


def state_snapshot(
    s: DeviceState, now: float, world_seq: int | None, world_stamp: float | None
) -> dict[str, Any]:
    """The loop's state as the console and ``/device`` show it, the same whether the loop runs in a
    thread (:class:`HapticService`) or in its own process (``input_station.haptic_process``)."""
    return {
        "device": None if s.device is None else [float(v) for v in s.device],
        "proxy": None if s.proxy is None else [float(v) for v in s.proxy],
        "grip": s.grip,
        "force": [float(v) for v in s.force],
        "depth": s.depth,
        "contact": s.contact,
        "grasp_fingers": list(s.grasp_fingers),
        "touching": [f for i, f in enumerate(FINGERS) if s.touching >> i & 1],
        "seq": s.seq,
        "pose_age_s": None if s.at is None else now - s.at,
        "world_seq": world_seq,
        "world_age_s": None if world_stamp is None else now - world_stamp,
    }


class HapticService:
    """The device stream at the input station: subscribe to poses, render, answer with forces.

    Construct with the settings, the local model (whose WorldState poses the scene follows) and the
    recorder; :meth:`start` with the station's Zenoh session; :meth:`close` before the session closes.
    """

    def __init__(
        self,
        settings: DeviceSettings,
        model: LocalModel,
        recorder: Recorder | None = None,
        *,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.settings = settings
        self.local_model = model
        self.recorder = recorder
        self.clock = clock
        self.renderer = HapticRenderer(HapticParams.from_settings(settings))
        self.slot: LatestSlot[tuple[bytes, float]] = LatestSlot()
        self.latency = LatencyLog()
        self.breakdown = Breakdown()
        self.state = DeviceState()
        self.counters = {"poses": 0, "answered": 0, "bad": 0, "world_updates": 0}
        self.world_seq: int | None = None
        self.world_stamp: float | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sub: Any = None
        self._pub: Any = None
        self._last_stamp: float | None = None

    def start(self, session: zenoh.Session) -> HapticService:
        if self.settings.switch_interval:
            # The rendering thread shares the GIL with the station's other threads; a short switch
            # interval bounds how long it waits for it (the default 5 ms would dominate the latency).
            sys.setswitchinterval(min(sys.getswitchinterval(), self.settings.switch_interval))
        self._pub = session.declare_publisher(
            FORCE_KEY,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        slot = self.slot

        def on_pose(sample: zenoh.Sample) -> None:
            slot.put((sample.payload.to_bytes(), time.perf_counter()))

        self._sub = session.declare_subscriber(POSE_KEY, on_pose)
        gc.callbacks.append(self.breakdown.on_gc)
        self._thread = threading.Thread(target=self._run, name="haptics", daemon=True)
        self._thread.start()
        log.info("haptic loop up on %s → %s", POSE_KEY, FORCE_KEY)
        return self

    def close(self) -> None:
        self._stop.set()
        self.slot.close()
        with contextlib.suppress(ValueError):
            gc.callbacks.remove(self.breakdown.on_gc)
        for item in (self._sub, self._pub):
            if item is not None:
                with contextlib.suppress(Exception):  # best effort
                    item.undeclare()
        self._sub = self._pub = None
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    # ------------------------------------------------------------------ the loop
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._loop()
                return
            except Exception:
                log.exception("haptic loop failed; restarting it")
                time.sleep(0.1)

    def _loop(self) -> None:
        renderer, slot, recorder, breakdown = self.renderer, self.slot, self.recorder, self.breakdown
        clock = time.perf_counter
        while not self._stop.is_set():
            item = slot.get(timeout=0.1)
            self.sync_world()
            if item is None:
                continue
            payload, arrived = item
            taken = clock()
            gc_before = breakdown.gc_runs
            try:
                pose = decode_pose(payload)
            except DeviceProtocolError as exc:
                self.counters["bad"] += 1
                log.debug("bad device pose: %s", exc)
                continue
            if self._last_stamp is not None and abs(pose.stamp - self._last_stamp) > STREAM_GAP:
                renderer.reset()  # a new stream (the device reconnected): start from where it is
            self._last_stamp = pose.stamp
            result = renderer.step(pose.pose, pose.grip, pose.stamp)
            rendered = clock()
            recording = recorder is not None and recorder.recording
            flags = (
                (FLAG_CONTACT if result.contact else 0)
                | (FLAG_RECORDING if recording else 0)
                | (FLAG_GRASPING if result.grasp_fingers else 0)
            )
            data = encode_force(
                pose.seq,
                pose.stamp,
                result.force,
                result.normal,
                result.depth,
                result.proxy[:3],
                clock() - arrived,
                flags,
                result.touching,
            )
            pub = self._pub
            if pub is not None:
                pub.put(data)
            sent = clock()
            self.latency.add(sent - arrived)
            breakdown.add(taken - arrived, rendered - taken, sent - rendered, breakdown.gc_runs != gc_before)
            if recorder is not None:
                recorder.offer(pose.seq, pose.stamp, result.proxy, pose.grip)
            with self._lock:
                self.counters["poses"] += 1
                self.counters["answered"] += int(pub is not None)
                s = self.state
                s.device, s.proxy, s.grip, s.force = pose.pose, result.proxy, pose.grip, result.force
                s.depth, s.contact, s.grasp_fingers = result.depth, result.contact, result.grasp_fingers
                s.touching = result.touching
                s.seq, s.at = pose.seq, self.clock()

    def sync_world(self, *, force: bool = False) -> bool:
        """Move the scene's objects to the local model's poses if it has taken a newer WorldState (not
        while recording unless ``force``); True if they moved. Called by the rendering thread."""
        seq = self.local_model.world_seq
        if seq == self.world_seq:
            return False
        if not force and self.recorder is not None and self.recorder.recording:
            return False
        poses = {name: self.local_model.pose(name) for name in self.renderer.objects}
        self.renderer.set_objects(poses)
        with self._lock:
            self.world_seq, self.world_stamp = seq, self.local_model.world_stamp
            self.counters["world_updates"] += 1
        return True

    # ------------------------------------------------------------------ views
    def object_pose(self, target: str) -> Array:
        """Where the haptic scene has ``target`` (a name or kind) now: what the operator feels."""
        from common.scene import resolve_object

        return self.renderer.objects[resolve_object(target)].copy()

    def snapshot(self) -> dict[str, Any]:
        """The device's last pose, the proxy, the force, counters and the latency summary."""
        now = self.clock()
        with self._lock:
            out = state_snapshot(self.state, now, self.world_seq, self.world_stamp)
            out["counters"] = {**self.counters, "skipped": self.slot.overwritten}
        out["latency"] = self.latency.summary()
        out["loop"] = {"mode": "thread", **self.breakdown.summary()}
        out["objects"] = {n: [float(v) for v in p] for n, p in self.renderer.objects.items()}
        return out


# ---------------------------------------------------------------------------------------------- bundle
class DeviceStream:
    """Everything the station runs for the device: the haptic loop, the recorder and its commands.

    ``station`` is the input daemon (its ``model``, ``submit``, ``config.task`` and ``config.zenoh`` are
    used). The loop runs in a process of its own (:class:`input_station.haptic_process.HapticProcess`)
    when ``settings.process`` is set and the station listens on a TCP endpoint the process can connect
    to; otherwise in a thread of the station (:class:`HapticService`).
    """

    def __init__(self, station: Any, settings: DeviceSettings) -> None:
        from input_station.recorder import Recorder, RecordService

        self.recorder = Recorder(default_rate=settings.record_rate, max_duration=settings.max_record_s)
        endpoint = loop_endpoint(station.config.zenoh.listen) if settings.process else None
        self.haptics: Any
        if endpoint is not None:
            from input_station.haptic_process import HapticProcess

            self.haptics = HapticProcess(settings, station.model, self.recorder, endpoint=endpoint)
        else:
            if settings.process:
                log.warning("no TCP listen endpoint for the haptic process to connect to: loop in a thread")
            self.haptics = HapticService(settings, station.model, self.recorder)
        self.records = RecordService(
            self.recorder, station.submit, self.haptics.object_pose, station.config.task
        )

    def start(self, session: zenoh.Session) -> DeviceStream:
        self.haptics.start(session)
        self.records.start(session)
        return self

    def close(self) -> None:
        self.records.close()
        self.haptics.close()

    def snapshot(self) -> dict[str, Any]:
        out = self.haptics.snapshot()
        out["recording"] = {**self.recorder.status(), "last_job_id": self.records.last_job_id}
        return out


def loop_endpoint(listen: list[str]) -> str | None:
    """The endpoint a process on this machine connects to for one of the station's ``listen``
    endpoints: the first TCP one, an unspecified address (``0.0.0.0``, ``[::]``) as loopback."""
    for ep in listen:
        proto, _, rest = ep.partition("/")
        if proto != "tcp":
            continue
        host, _, port = rest.split("#")[0].rpartition(":")
        if host in ("0.0.0.0", ""):
            host = "127.0.0.1"
        elif host in ("[::]", "::"):
            host = "[::1]"
        return f"tcp/{host}:{port}"
    return None
