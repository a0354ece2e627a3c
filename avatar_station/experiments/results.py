"""The results of a sweep: ``results.csv`` in the output folder, one row per finished run, appended as
each run finishes (flushed and synced), so an interrupted sweep loses at most the run it was in.

The file is also the resume ledger: a run whose ``key`` is already in it is not run again. A row cut off
by a kill (a torn last line, a wrong number of fields) is dropped when the file is opened, and the file
is rewritten without it before anything is appended. One process writes a folder at a time.

Rows are read back typed (:func:`typed`): integers, floats and booleans as such, empty cells as ``None``,
``costs`` (the noise-free policy's cost at every update, space-separated) and the per-step columns of a
task (space-separated, one entry per step, ``nan`` where a step does not measure the quantity) as lists.

A file written before the task columns existed (its header is the first columns of :data:`COLUMNS`) is
read with them empty (its rows are grasps) and rewritten with the whole header before anything is
appended; a file with any other header is refused.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

COLUMNS: tuple[str, ...] = (
    "key",
    "sweep",
    "scene",
    "object",
    "axis",
    "shift",
    "error",
    "direction_deg",
    "goal_std",
    "learner",
    "seed",
    "cap",
    "fixed_updates",
    "status",
    "dmp_alone_success",
    "dmp_alone_fingers",
    "ik_grasp_error",
    "updates",
    "success",
    "initial_cost",
    "final_cost",
    "best_cost",
    "final_fingers",
    "rollouts",
    "wall_time",
    "costs",
    "task",
    "steps",
    "step_kinds",
    "step_dmp_alone",
    "step_success",
    "step_updates",
    "placement_error",
    "tilt",
    "support_shift",
    "dropped",
    "dmp_alone_placement_error",
    "height_error",
    "drift",
    "on_support",
    "knocked",
    "lift",
    "fingers",
    "standing",
    "end_placement_error",
)
"""``status``: ``dmp_alone`` (update 0 grasped, no learning), ``learned`` (success after ``updates``
learner updates), ``not_within_cap`` (no success within ``cap`` updates), ``unreachable`` (the DMP alone's
grasp is out of the arm's reach; not learned, see ``SweepSize.skip_unreachable``). ``updates``: updates
to the first success (empty when none). ``wall_time``: seconds the run took (the DMP alone's check, or
the whole learning loop).

A task's row (``task`` ``place`` or ``tower``; empty in a grasp's row from before tasks, which is a grasp)
adds ``steps`` (how many), ``step_kinds``, and per step: whether the DMP alone succeeded
(``step_dmp_alone``, 1 or 0), whether the final plan did (``step_success``), the updates it took
(``step_updates``), and the final plan's measured quantities: ``placement_error`` (m), ``tilt`` (rad),
``support_shift`` (m) and ``dropped`` (1 or 0) of every place (``nan`` for a grasp), and the DMP alone's
``dmp_alone_placement_error``; then the rest of what a place is judged on, ``height_error`` (m above where
it would rest), ``drift`` (m moved after the withdrawal), ``on_support`` and ``knocked`` (1 or 0), what a
grasp is judged on, ``lift`` (m) and ``fingers`` (in contact at the end; ``nan`` for a place), and at the
task's end ``standing`` (every placed object still rests centred and upright on its support: the tower
standing after the last release) with ``end_placement_error`` (m, per placement). A file from before
these last columns reads them empty."""

FLOAT_LISTS = frozenset(
    {
        "costs",
        "step_dmp_alone",
        "step_success",
        "step_updates",
        "placement_error",
        "tilt",
        "support_shift",
        "dropped",
        "dmp_alone_placement_error",
        "height_error",
        "drift",
        "on_support",
        "knocked",
        "lift",
        "fingers",
        "end_placement_error",
    }
)
TEXT_LISTS = frozenset({"step_kinds"})
STATUSES = ("dmp_alone", "learned", "not_within_cap", "unreachable")
_INT = {"seed", "cap", "dmp_alone_fingers", "updates", "final_fingers", "rollouts", "steps"}
_FLOAT = {
    "shift",
    "error",
    "direction_deg",
    "goal_std",
    "ik_grasp_error",
    "initial_cost",
    "final_cost",
    "best_cost",
    "wall_time",
}
_BOOL = {"fixed_updates", "dmp_alone_success", "success", "standing"}


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list | tuple):
        return " ".join(v if isinstance(v, str) else f"{float(v):.6g}" for v in value)
    return str(value)


def typed(row: Mapping[str, str]) -> dict[str, Any]:
    """A row as read from the CSV, with its cells converted (module docstring)."""
    out: dict[str, Any] = {}
    for name in COLUMNS:
        text = row.get(name, "")
        if text == "":
            out[name] = [] if name in FLOAT_LISTS | TEXT_LISTS else None
        elif name in _INT:
            out[name] = int(float(text))
        elif name in _FLOAT:
            out[name] = float(text)
        elif name in _BOOL:
            out[name] = text == "true"
        elif name in FLOAT_LISTS:
            out[name] = [float(v) for v in text.split()]
        elif name in TEXT_LISTS:
            out[name] = text.split()
        else:
            out[name] = text
    return out


class ResultsStore:
    """``results.csv`` in ``folder`` (module docstring)."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.path = self.folder / "results.csv"
        self._rows: list[dict[str, str]] = []
        self._keys: set[str] = set()
        self._load()

    def _load(self) -> None:
        if not self.path.exists():
            return
        text = self.path.read_text(encoding="utf-8")
        torn = bool(text) and not text.endswith("\n")
        if torn:  # a line cut off by a kill: drop it whole (no cell of ours holds a newline)
            text = text[: text.rfind("\n") + 1]
        reader = csv.reader(io.StringIO(text))
        header = next(reader, None)
        if header is None:  # an empty file, or one cut off inside its header
            if torn:
                self._rewrite()
            return
        older = len(header) < len(COLUMNS) and tuple(header) == COLUMNS[: len(header)]
        if tuple(header) != COLUMNS and not older:
            raise ValueError(
                f"{self.path} has other columns than this version writes; use another --out folder"
            )
        for fields in reader:
            if len(fields) != len(header) or not fields[0] or fields[0] in self._keys:
                torn = True
                continue
            row = dict(zip(header, fields, strict=True)) | {c: "" for c in COLUMNS[len(header) :]}
            try:
                typed(row)
            except ValueError:
                torn = True
                continue
            self._rows.append(row)
            self._keys.add(row["key"])
        if torn or older:
            self._rewrite()

    def _rewrite(self) -> None:
        tmp = self.path.with_suffix(".csv.tmp")
        with tmp.open("w", encoding="utf-8", newline="") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(COLUMNS)
            for row in self._rows:
                w.writerow([row[c] for c in COLUMNS])
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)

    def __contains__(self, key: object) -> bool:
        return key in self._keys

    def __len__(self) -> int:
        return len(self._rows)

    def append(self, record: Mapping[str, Any]) -> None:
        """Add one finished run (its ``key`` must be new) and make it durable before returning."""
        row = {c: _cell(record.get(c)) for c in COLUMNS}
        if not row["key"]:
            raise ValueError("a result needs its run key")
        if row["key"] in self._keys:
            raise ValueError(f"run {row['key']} is already in {self.path}")
        self.folder.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists() or self.path.stat().st_size == 0
        with self.path.open("a", encoding="utf-8", newline="") as f:
            w = csv.writer(f, lineterminator="\n")
            if new:
                w.writerow(COLUMNS)
            w.writerow([row[c] for c in COLUMNS])
            f.flush()
            os.fsync(f.fileno())
        self._rows.append(row)
        self._keys.add(row["key"])

    def rows(self, sweep: str | None = None) -> list[dict[str, Any]]:
        """Every row (of one ``sweep``), typed, in the order they were written."""
        return [typed(r) for r in self._rows if sweep is None or r["sweep"] == sweep]

    def extend(self, records: Iterable[Mapping[str, Any]]) -> None:
        for r in records:
            self.append(r)
