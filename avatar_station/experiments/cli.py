"""``mmt-experiment``: the paper's experiments on our scenes, in this process, on the farm, resumable.

::

    mmt-experiment shift|uncertainty|curve|all [--reduced] [--out DIR] [--workers N] [--scene arm|floating]
                   [--seeds N] [--max-updates N] [--render] ...
    mmt-experiment place|tower [--reduced] [--out DIR] [--seeds N] [--max-updates N] [--learners ...]
                   [--errors CM,...] [--axes x,y,yaw] [--render]
    mmt-experiment report [--reduced] [--out DIR]      # figures and report.md from results.csv only
    mmt-experiment belief [--objects ...] [--errors CM,...] [--seeds N] [--modes ...] [--max-attempts N]
                          [--out DIR]                 # re-plan modes against the oracle
                                                      # (avatar_station.experiments.belief)

``place`` and ``tower`` are the task sweeps (``avatar_station.experiments.tasks``): the support (the pad,
or the tower's base cube) moved in x, y and yaw, and perceived with error, every learner; the floating
hand only (``--scene`` does not apply), simulated in this process on ``--workers`` threads (at least 1).
``all`` runs the grasp sweeps (what ``make experiments`` commits); a task sweep is asked for by name.

Each finished run is appended to ``DIR/results.csv`` at once; running the same command again skips the
runs already there, so an interrupted sweep (Ctrl-C, a kill, a reboot) continues where it stopped. After
the runs, the figures (PNG) and ``report.md`` are written from everything in ``results.csv`` that belongs
to the sweep size asked for. ``--reduced`` is what ``make experiments`` runs (under 20 minutes on two
cores); without it the full sweep runs (hours). ``--render`` adds pictures of selected runs' grasps
(``DIR/grasps``; offscreen, ``MUJOCO_GL=egl`` unless set).

Exit status: 0 done, 2 bad arguments, 130 interrupted (the finished runs are kept).
"""

from __future__ import annotations

import os

# Offscreen rendering (--render) needs the GL backend chosen before MuJoCo is imported; EGL works headless.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import datetime
import json
import logging
import math
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from avatar_station.experiments import figures
from avatar_station.experiments.progress import ProgressBar
from avatar_station.experiments.report import build_report
from avatar_station.experiments.results import ResultsStore
from avatar_station.experiments.runner import Runner, execute
from avatar_station.experiments.sweeps import AXES, FULL, REDUCED, SWEEPS, SweepSize, plan
from avatar_station.experiments.tasks import (
    TASK_FULL,
    TASK_REDUCED,
    TASK_SWEEPS,
    TaskSweepSize,
    section_task,
    task_figure,
    task_runs,
)
from common.vocabulary import LEARNERS, OBJECT_KINDS, SCENE_KINDS

log = logging.getLogger(__name__)
MAKE_TARGETS = {
    ("all", "--reduced", "--render", "--out", "docs/results"): "make experiments",
    ("all", "--render", "--out", "out/experiments-full"): "make experiments-full",
}
SCENARIO = "moon"


def _floats(text: str, scale: float = 1.0) -> tuple[float, ...]:
    try:
        values = tuple(round(float(v) * scale, 6) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected comma-separated finite numbers, got {text!r}")
    return values


def _names(known: Sequence[str]) -> Any:
    def parse(text: str) -> tuple[str, ...]:
        names = tuple(n.strip() for n in text.split(",") if n.strip())
        bad = [n for n in names if n not in known]
        if not names or bad:
            raise argparse.ArgumentTypeError(f"choose from {', '.join(known)} (got {text!r})")
        return names

    return parse


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mmt-experiment",
        description="The paper's experiments on our scenes: updates to success against object shifts, "
        "perception uncertainty and learning-cost curves, with figures and a report.",
        epilog="Finished runs are kept in DIR/results.csv; the same command continues an interrupted sweep.",
    )
    p.add_argument(
        "sweep", choices=[*SWEEPS, *TASK_SWEEPS, "all", "report"], help="what to run ('report': only redraw)"
    )
    p.add_argument(
        "--reduced", action="store_true", help="the reduced sweep (make experiments) instead of the full one"
    )
    p.add_argument(
        "--out", type=Path, default=Path("out/experiments"), help="output folder (default out/experiments)"
    )
    p.add_argument(
        "--workers", type=int, default=2, help="farm worker processes (default 2; 0: in this process)"
    )
    p.add_argument(
        "--scene",
        choices=SCENE_KINDS.names(),
        default="arm",
        help="the hand on the arm (default) or floating",
    )
    p.add_argument("--seeds", type=int, help="seeds per condition (reduced 3, full 5)")
    p.add_argument("--max-updates", type=int, help="update cap per run (reduced 30, full 100)")
    p.add_argument("--curve-updates", type=int, help="updates of each learning curve (reduced 25, full 100)")
    p.add_argument("--curve-seeds", type=int, help="seeds per learning curve (reduced 3, full 5)")
    learners, objects = LEARNERS.names(), OBJECT_KINDS.names()
    p.add_argument("--learners", type=_names(learners), help=f"comma-separated, of {','.join(learners)}")
    p.add_argument(
        "--objects",
        type=_names(objects),
        help=f"comma-separated, of {','.join(objects)} (shift sweep; default box,cylinder)",
    )
    p.add_argument("--axes", type=_names(AXES), help=f"comma-separated, of {','.join(AXES)} (shift sweep)")
    p.add_argument("--shifts", type=_floats, metavar="CM,...", help="x and y shifts in cm (shift sweep)")
    p.add_argument("--yaws", type=_floats, metavar="DEG,...", help="rotations in degrees (shift sweep)")
    p.add_argument(
        "--errors", type=_floats, metavar="CM,...", help="perception errors in cm (uncertainty sweep)"
    )
    p.add_argument(
        "--goal-stds", type=_floats, metavar="CM,...", help="goal exploration in cm (uncertainty sweep)"
    )
    p.add_argument(
        "--learn-unreachable",
        action="store_true",
        help="learn also where the DMP alone's grasp is out of the arm's reach (the full sweep does)",
    )
    p.add_argument("--render", action="store_true", help="save grasp pictures of selected runs in DIR/grasps")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def sweep_size(args: argparse.Namespace) -> SweepSize:
    """The preset (reduced or full) with the command line's overrides."""
    base = REDUCED if args.reduced else FULL
    shifts = dict(base.shifts)
    if args.shifts is not None:
        shifts.update(
            x=tuple(round(v / 100, 4) for v in args.shifts), y=tuple(round(v / 100, 4) for v in args.shifts)
        )
    if args.yaws is not None:
        shifts["yaw"] = tuple(round(math.radians(v), 6) for v in args.yaws)
    if args.axes is not None:
        shifts = {a: shifts[a] for a in args.axes}
    return base.with_overrides(
        seeds=args.seeds,
        cap=args.max_updates,
        curve_updates=args.curve_updates,
        curve_seeds=args.curve_seeds,
        learners=args.learners,
        objects=args.objects,
        shifts=shifts,
        errors=None if args.errors is None else tuple(round(v / 100, 4) for v in args.errors),
        goal_stds=None if args.goal_stds is None else tuple(round(v / 100, 4) for v in args.goal_stds),
        skip_unreachable=False if args.learn_unreachable else None,
    )


def task_sweep_size(args: argparse.Namespace) -> TaskSweepSize:
    """The task sweeps' preset (reduced or full) with the command line's overrides (``--axes`` keeps
    those axes of the preset; ``--shifts`` and ``--yaws`` are the grasp sweeps')."""
    base = TASK_REDUCED if args.reduced else TASK_FULL
    shifts = dict(base.shifts)
    if args.axes is not None:
        shifts = {a: shifts[a] for a in args.axes if a in shifts}
    return base.with_overrides(
        seeds=args.seeds,
        cap=args.max_updates,
        learners=args.learners,
        shifts=shifts,
        errors=None if args.errors is None else tuple(round(v / 100, 4) for v in args.errors),
    )


def planned_keys(size: SweepSize, task_size: TaskSweepSize, scene: str) -> set[str]:
    """The keys of every run the sweeps at these sizes plan (what the figures and the report cover)."""
    keys = {s.key for s in plan(list(SWEEPS), size, scene)}
    return keys | {s.key for sweep in TASK_SWEEPS for s in task_runs(sweep, task_size)}


def _meta(folder: Path) -> dict[str, Any]:
    path = folder / "meta.json"
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _save_meta(folder: Path, meta: dict[str, Any]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "meta.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")


def write_outputs(folder: Path, rows: list[dict[str, Any]], meta: dict[str, Any]) -> list[Path]:
    """Figures and ``report.md`` from ``rows``; the paths written."""
    from netem.scenario import load_scenario

    delay = float(load_scenario(SCENARIO).link.delay)
    folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for target in OBJECT_KINDS.names():  # a figure for each object the results hold
        written.append(figures.shift_figure(rows, target, folder / f"shift_{target}.png"))  # type: ignore[arg-type]
    written.append(figures.uncertainty_figure(rows, folder / "uncertainty.png"))  # type: ignore[arg-type]
    written.append(figures.curve_figure(rows, folder / "curve.png"))  # type: ignore[arg-type]
    if any(r["sweep"] not in TASK_SWEEPS for r in rows):  # the grasp sweeps' adaptation times
        written.append(figures.wall_time_figure(rows, delay, folder / "wall_time.png"))  # type: ignore[arg-type]
    for sweep in TASK_SWEEPS:
        written.append(task_figure(rows, sweep, folder / f"{sweep}.png"))  # type: ignore[arg-type]
    made = [p for p in written if p is not None]
    pictures = sorted((folder / "grasps").glob("*.png")) if (folder / "grasps").is_dir() else []
    text = build_report(
        rows,
        meta,
        [p.name for p in made],
        [f"grasps/{p.name}" for p in pictures],
        delay=delay,
        scenario=SCENARIO,
        sections=[line for sweep in TASK_SWEEPS for line in section_task(rows, sweep, meta)],
    )
    (folder / "report.md").write_text(text, encoding="utf-8")
    return [*made, folder / "report.md"]


def main(argv: Sequence[str] | None = None) -> int:
    """The command line (module docstring); returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["belief"]:  # re-planning from the belief, against the oracle: its own options
        from avatar_station.experiments import belief

        return belief.main(argv[1:])
    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        size = sweep_size(args)
        task_size = task_sweep_size(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.workers < 0:
        print("error: --workers must be >= 0", file=sys.stderr)
        return 2
    folder: Path = args.out
    try:
        store = ResultsStore(folder)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.sweep == "report" and not len(store):
        print(f"error: no results in {store.path} to report on", file=sys.stderr)
        return 2
    sweeps = list(SWEEPS) if args.sweep in ("all", "report") else [args.sweep]
    meta = _meta(folder)
    started = time.monotonic()
    status = 0
    if args.sweep in TASK_SWEEPS:
        status = _run_task(args, argv, task_size, args.sweep, store, meta, started)
    elif args.sweep != "report":
        status = _run(args, argv, size, sweeps, store, meta, started)
    if status == 130:
        return status
    keys = planned_keys(size, task_size, args.scene)
    rows = [r for r in store.rows() if r["key"] in keys]
    for path in write_outputs(folder, rows, meta):
        print(path)
    return status


def _run(
    args: argparse.Namespace,
    argv: Sequence[str],
    size: SweepSize,
    sweeps: Sequence[str],
    store: ResultsStore,
    meta: dict[str, Any],
    started: float,
) -> int:
    import mujoco

    folder: Path = args.out
    command = "mmt-experiment " + shlex.join(argv)
    meta.update(
        command=command,
        make=MAKE_TARGETS.get(tuple(argv)),
        size={
            "name": size.name,
            "seeds": size.seeds,
            "cap": size.cap,
            "curve_updates": size.curve_updates,
            "curve_seeds": size.curve_seeds,
            "skip_unreachable": size.skip_unreachable,
        },
        workers=args.workers,
        scene=args.scene,
        cores=os.cpu_count(),
        mujoco=mujoco.__version__,
    )
    invocations = meta.setdefault("invocations", [])
    now = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    record: dict[str, Any] = {"started": now, "seconds": 0.0, "runs": 0}
    invocations.append(record)
    status = 0
    with Runner(args.workers, skip_unreachable=size.skip_unreachable) as runner:
        hook = None
        if args.render:
            from avatar_station.experiments.pictures import GraspPictures

            hook = GraspPictures(folder, size, runner)
        try:
            for sweep in sweeps:
                specs = plan([sweep], size, args.scene)
                bar = ProgressBar(sweep, enabled=not args.quiet)
                record["runs"] += len(execute(specs, store, runner, progress=bar, after_run=hook))
        except KeyboardInterrupt:
            print(
                f"\ninterrupted: {len(store)} runs are kept in {store.path}; the same command continues",
                file=sys.stderr,
            )
            status = 130
        finally:
            record["seconds"] = round(time.monotonic() - started, 1)
            meta["elapsed"] = round(sum(float(i["seconds"]) for i in invocations if i["runs"]), 1)
            _save_meta(folder, meta)
    return status


def _run_task(
    args: argparse.Namespace,
    argv: Sequence[str],
    size: TaskSweepSize,
    sweep: str,
    store: ResultsStore,
    meta: dict[str, Any],
    started: float,
) -> int:
    """Run one task sweep (``place`` or ``tower``) into ``store``; the exit status."""
    import mujoco

    from avatar_station.experiments.tasks import TaskPictures, TaskRunner

    folder: Path = args.out
    tasks = meta.setdefault("tasks", {})
    tasks[sweep] = {
        "command": "mmt-experiment " + shlex.join(argv),
        "size": {"name": size.name, "seeds": size.seeds, "cap": size.cap},
        "threads": max(args.workers, 1),
        "mujoco": mujoco.__version__,
        "cores": os.cpu_count(),
    }
    status = 0
    with TaskRunner(max(args.workers, 1)) as runner:
        hook = TaskPictures(folder, size, runner) if args.render else None
        try:
            bar = ProgressBar(sweep, enabled=not args.quiet)
            execute(task_runs(sweep, size), store, runner, progress=bar, after_run=hook)  # type: ignore[arg-type]
        except KeyboardInterrupt:
            print(
                f"\ninterrupted: {len(store)} runs are kept in {store.path}; the same command continues",
                file=sys.stderr,
            )
            status = 130
        finally:
            previous = float(tasks[sweep].get("elapsed", 0.0))
            tasks[sweep]["elapsed"] = round(previous + time.monotonic() - started, 1)
            _save_meta(folder, meta)
    return status


if __name__ == "__main__":
    sys.exit(main())
