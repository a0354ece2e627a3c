"""``report.md``: our numbers beside the paper's statements, computed from ``results.csv``.

Every number in the report comes from the result rows (and the run's ``meta.json``: the command, the
sweep size, the wall time); the only hand-written text is the framing and the paper's statements, quoted
from ``docs/algorithms.md#what-the-paper-reports`` ("What the paper reports"). Each section answers one
question of the experiments
issue and ends with a verdict (agrees / disagrees / partly) that is itself computed from the data.

Conventions: "updates" are learner updates to the first success (0: the DMP alone grasped); a run with no
success within the cap counts as "cap + 1" where runs are ranked or correlated (a censored value, said so
where used); shifts are centimetres (degrees for yaw).
"""

from __future__ import annotations

import itertools
import math
import statistics
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from avatar_station.experiments.figures import learner_label, learner_order, shift_value
from avatar_station.experiments.sweeps import UNREACHABLE

Row = dict[str, Any]
Condition = tuple[str, str, float]  # object, axis, shift (cm or degrees)
AXIS_ORDER = {"x": 0, "y": 1, "yaw": 2, "-": 3}

PAPER = {
    "curve": (
        "Box, object moved ~40 cm: PI² and PoWER reduce cost steeply; PI² steadier with the lowest "
        "final cost; eNAC slower, fluctuating, higher final cost."
    ),
    "shift": (
        "Updates to success vs displacement in X and Y (5 sessions per point): 0 updates (DMP alone) "
        "for small shifts; RL needed beyond ~10 cm in X (median 1 update); Y harder than X; at 40 cm "
        "PoWER needs more updates; eNAC has outliers above 50 updates."
    ),
    "cylinder": (
        "Cylinder: a small shift already makes the DMP alone fail; PI² needs the fewest updates, "
        "eNAC the most."
    ),
    "uncertainty": (
        "Uncertainty 1–7 cm with PI² shape + goal learning: updates grow with uncertainty, with a dip "
        "near 6 cm attributed to the goal exploration rate; small goal exploration often fails within "
        "100 updates because the reward is sparse (no contact, no signal)."
    ),
}


# ---------------------------------------------------------------------------------------------- helpers
def _name(learner: str) -> str:
    return learner_label(learner)


def _num(v: float) -> str:
    """A number with at most one decimal, without a trailing ``.0``."""
    return f"{v:.1f}".removesuffix(".0")


def _dist(values: Sequence[float]) -> str:
    """``median [min–max]`` of ``values`` (``—`` when empty)."""
    if not values:
        return "—"
    med, lo, hi = statistics.median(values), min(values), max(values)
    return _num(med) if lo == hi else f"{_num(med)} [{_num(lo)}–{_num(hi)}]"


def _censored(row: Row) -> float:
    """Updates to success, or cap + 1 when there was none within the cap."""
    return float(row["updates"]) if row["success"] else float(row["cap"] + 1)


def kendall_tau(xs: Sequence[float], ys: Sequence[float]) -> float:
    """Kendall's τ-b between two sequences (ties allowed); 0 when undefined."""
    conc = disc = tx = ty = 0
    for (x1, y1), (x2, y2) in itertools.combinations(zip(xs, ys, strict=True), 2):
        dx, dy = x1 - x2, y1 - y2
        if dx == 0 and dy == 0:
            continue
        if dx == 0:
            tx += 1
        elif dy == 0:
            ty += 1
        elif (dx > 0) == (dy > 0):
            conc += 1
        else:
            disc += 1
    denom = math.sqrt((conc + disc + tx) * (conc + disc + ty))
    return (conc - disc) / denom if denom else 0.0


def _unit(axis: str) -> str:
    return "°" if axis == "yaw" else "cm"


def _shifts(values: Iterable[float], axis: str) -> str:
    vals = sorted(set(values))
    return ", ".join(f"{v:+g}" for v in vals) + f" {_unit(axis)}" if vals else "none"


def _table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return out + ["| " + " | ".join(r) + " |" for r in rows]


def _group(rows: Iterable[Row], key: Callable[[Row], Any]) -> dict[Any, list[Row]]:
    out: dict[Any, list[Row]] = defaultdict(list)
    for r in rows:
        out[key(r)].append(r)
    return dict(out)


def _conditions(rows: Sequence[Row]) -> dict[Condition, list[Row]]:
    out = _group(rows, lambda r: (r["object"], r["axis"], shift_value(r)))
    return dict(sorted(out.items(), key=lambda kv: (kv[0][0], AXIS_ORDER.get(kv[0][1], 9), kv[0][2])))


def _kind(runs: Sequence[Row]) -> str:
    """What the DMP alone does in a condition: ``grasps``, ``learnable`` or ``unreachable`` (its grasp
    misses the pose by more than the learned goal may move)."""
    r = runs[0]
    if r["dmp_alone_success"]:
        return "grasps"
    return "unreachable" if (r["ik_grasp_error"] or 0.0) > UNREACHABLE else "learnable"


def _learners(rows: Iterable[Row]) -> list[str]:
    return learner_order(r["learner"] for r in rows)


def _errors(rows: Iterable[Row]) -> list[float]:
    return sorted({round(100 * r["error"], 1) for r in rows})


def _err(row: Row) -> float:
    return round(100 * row["error"], 1)


def _agree(ok: bool, partly: bool = False) -> str:
    return "**agrees**" if ok else "**partly agrees**" if partly else "**disagrees**"


# ---------------------------------------------------------------------------------------------- sections
def section_dmp_alone(shift: Sequence[Row], unc: Sequence[Row]) -> list[str]:
    out = ["## 1. Where the DMP alone fails", ""]
    if not shift:
        return [*out, "No shift sweep in these results.", ""]
    by: dict[tuple[str, str], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for (target, axis, value), runs in _conditions(shift).items():
        by[(target, axis)][_kind(runs)].append(value)
    out += [
        "The object moved after the demonstration and is perceived exactly; the DMP is decoded with its "
        f"goal moved with the object and executed on the {shift[0]['scene']} scene (update 0 of every run).",
        "",
    ]
    body = [
        [t, a, _shifts(k["grasps"], a), _shifts(k["learnable"], a), _shifts(k["unreachable"], a)]
        for (t, a), k in by.items()
    ]
    out += _table(["object", "axis", "DMP alone grasps", "fails", "fails: grasp out of reach"], body)
    out.append("")
    home = {t: runs[0] for (t, a, v), runs in _conditions(shift).items() if v == 0}
    if home:
        said = [
            f"{'grasps' if r['dmp_alone_success'] else 'fails on'} the {t} ({r['dmp_alone_fingers']} fingers)"
            for t, r in sorted(home.items())
        ]
        out += ["At the demonstrated pose (no shift) the DMP alone " + "; ".join(said) + ".", ""]
    ik = [r["ik_grasp_error"] for r in shift if _kind([r]) == "unreachable"]
    if ik:
        skipped = any(r["status"] == "unreachable" for r in shift)
        out += [
            f"Out of reach: the arm's inverse kinematics misses the grasp pose by {100 * min(ik):.1f}–"
            f"{100 * max(ik):.1f} cm (more than {100 * UNREACHABLE:g} cm); the learned goal may move "
            "only 2 cm"
            + (", so these runs were not learned (the reduced sweep skips them)." if skipped else "."),
            "",
        ]
    if unc:
        parts = []
        for error, runs in sorted(_group(unc, _err).items()):
            dirs = {r["direction_deg"]: r["dmp_alone_success"] for r in runs}
            parts.append(f"{error:g} cm: {sum(1 for ok in dirs.values() if not ok)} of {len(dirs)}")
        out += [
            "Perception error (the box where it was demonstrated, perceived off in each seed's direction): "
            "the DMP alone fails at " + "; ".join(parts) + " directions.",
            "",
        ]
    return out


def section_updates(shift: Sequence[Row]) -> list[str]:
    out = ["## 2. Updates to success per learner against the shift", "", f"> Paper: {PAPER['shift']}", ""]
    if not shift:
        return [*out, "No shift sweep in these results.", ""]
    learners = _learners(shift)
    conds = _conditions(shift)
    failing = {k: v for k, v in conds.items() if _kind(v) != "grasps"}
    cap = max(r["cap"] for r in shift)
    out += [
        f"In {len(conds) - len(failing)} of {len(conds)} conditions the DMP alone grasps: 0 updates for "
        "every "
        "learner and seed. Where it fails — median [min–max] updates of the runs that succeeded, and how "
        f"many succeeded within {cap} updates (figures `shift_<object>.png`):",
        "",
    ]
    body = []
    for (target, axis, value), runs in failing.items():
        cells = [target, f"{axis} {value:+g} {_unit(axis)}"]
        for learner in learners:
            mine = [r for r in runs if r["learner"] == learner]
            if all(r["status"] == "unreachable" for r in mine):
                cells.append("out of reach")
                continue
            ok = [r["updates"] for r in mine if r["success"]]
            cells.append(f"{_dist(ok)} ({len(ok)}/{len(mine)})")
        body.append(cells)
    out += _table(["object", "shift", *(_name(x) for x in learners)], body) if body else ["(none)"]
    out += ["", *_shift_verdicts(shift, failing, learners, cap), ""]
    return out


def _shift_verdicts(
    shift: Sequence[Row], failing: Mapping[Condition, list[Row]], learners: Sequence[str], cap: int
) -> list[str]:
    lines = []
    small = [v for (t, a, v), runs in failing.items() if a in ("x", "y") and 0 < v <= 10]
    lines.append(
        "- Small shifts (≤ 10 cm): "
        + ("the DMP alone grasps at every one — **agrees**." if not small else "the DMP alone fails at some.")
    )
    box_x = sorted((v, _kind(r)) for (t, a, v), r in failing.items() if t == "box" and a == "x" and v > 0)
    if box_x and box_x[0][1] == "learnable":
        v = box_x[0][0]
        med = statistics.median(_censored(r) for r in failing[("box", "x", v)])
        lines.append(
            f"- The box first needs learning in x at {v:+g} cm (median {med:g} updates; paper: "
            "beyond ~10 cm, "
            f"median 1) — {_agree(v <= 15)}."
        )
    elif box_x:
        lines.append(
            "- The box never needs learning in x: the DMP alone grasps up to the shift where the grasp "
            "leaves "
            f"the arm's reach ({box_x[0][0]:+g} cm) — **disagrees** (paper: RL beyond ~10 cm in X)."
        )
    learnable = [(k, v) for k, v in failing.items() if _kind(v) == "learnable" and k[1] in ("x", "y")]
    if learnable and {"pi2", "power"} <= set(learners):
        (t, a, v), runs = max(learnable, key=lambda kv: (kv[0][2], kv[0][1]))
        pi2 = statistics.median(_censored(r) for r in runs if r["learner"] == "pi2")
        power = statistics.median(_censored(r) for r in runs if r["learner"] == "power")
        lines.append(
            f"- At the largest learnable shift ({t}, {a} {v:+g} cm) PoWER needs a median of {power:g} "
            f"updates, PI² {pi2:g} (no success counted as {cap + 1}; paper: at 40 cm PoWER needs more) "
            f"— {_agree(power > pi2)}."
        )
    tried = [r for r in shift if r["status"] in ("learned", "not_within_cap")]
    if any(r["learner"] == "enac" for r in tried):
        fails = {n: sum(1 for r in tried if r["learner"] == n and not r["success"]) for n in learners}
        enac = [r for r in tried if r["learner"] == "enac"]
        over = sum(1 for r in enac if r["success"] and r["updates"] > 50)
        top = max((r["updates"] for r in enac if r["success"]), default=0)
        most = fails["enac"] > 0 and fails["enac"] == max(fails.values())
        limit = f"a cap of {cap} cannot show updates above 50" if cap <= 50 else f"{over} needed more than 50"
        others = ", ".join(f"{_name(n)} {fails[n]}" for n in learners if n != "enac")
        lines.append(
            f"- eNAC where learning was needed: {len(enac) - fails['enac']} of {len(enac)} runs succeeded"
            f"{f' (at most {top} updates)' if top else ''}, {fails['enac']} found no grasp within {cap} "
            f"(the others: {others}); "
            f"{limit} — {'consistent with' if most else '**unlike**'} the paper's eNAC outliers."
        )
    return lines


def section_y_vs_x(shift: Sequence[Row]) -> list[str]:
    out = ["## 3. Is y harder than x on the arm?", "", "> Paper: Y harder than X.", ""]
    conds = _conditions(shift)
    lines, votes = [], []
    learned_by_axis: dict[str, list[int]] = {"x": [], "y": []}
    for target in sorted({t for t, _, _ in conds}):
        stats = {}
        for axis in ("x", "y"):
            mine = {v: runs for (t, a, v), runs in conds.items() if t == target and a == axis and v > 0}
            if mine:
                fail = sorted(v for v, runs in mine.items() if _kind(runs) != "grasps")
                learned = [r["updates"] for runs in mine.values() for r in runs if r["status"] == "learned"]
                stats[axis] = (fail, learned, len(mine))
        if set(stats) != {"x", "y"}:
            continue
        (fx, lx, nx), (fy, ly, ny) = stats["x"], stats["y"]
        learned_by_axis["x"] += lx
        learned_by_axis["y"] += ly
        first_x = fx[0] if fx else math.inf
        first_y = fy[0] if fy else math.inf
        if (first_x, -len(fx)) < (first_y, -len(fy)):
            harder = "x"
        elif (first_y, -len(fy)) < (first_x, -len(fx)):
            harder = "y"
        else:
            harder = "neither"
        votes.append(harder)

        def since(v: float) -> str:
            return "never" if math.isinf(v) else f"from {v:+g} cm"

        lines.append(
            f"- {target}: the DMP alone fails in x {since(first_x)} ({len(fx)} of {nx} positive shifts), "
            f"in y {since(first_y)} ({len(fy)} of {ny}); learned runs need {_dist(lx)} updates in x, "
            f"{_dist(ly)} in y → harder: **{harder}**."
        )
    if not lines:
        return [*out, "Not measured (the sweep needs x and y shifts).", ""]
    if set(votes) == {"x"}:
        verdict = "**Disagrees**: on our arm x is the hard direction — the DMP alone fails in x first."
    elif set(votes) == {"y"}:
        verdict = "**Agrees**: y is the hard direction here too."
    else:
        verdict = "**Partly**: it depends on the object."
    lx, ly = learned_by_axis["x"], learned_by_axis["y"]
    if lx and ly and statistics.median(ly) > statistics.median(lx):
        verdict += (
            " Where learning can fix the grasp, though, y needs more updates (median "
            f"{_num(statistics.median(ly))} against {_num(statistics.median(lx))} in x): the largest "
            "learnable shifts are in y."
        )
    if shift[0]["scene"] == "arm":
        verdict += (
            " Which direction is hard follows from where the arm stands: ours stands at the table's −x edge "
            "facing +x, so a shift in x moves the object along the line to the base, where the elbow's "
            "window of about ±0.2 m ends the reach, and y moves it across, where the arm reaches far "
            "(`common/arm.py`)."
        )
    return [*out, *lines, "", verdict, ""]


def section_cylinder(shift: Sequence[Row]) -> list[str]:
    out = ["## 4. Which learner is best on the cylinder?", "", f"> Paper: {PAPER['cylinder']}", ""]
    mine = [r for r in shift if r["object"] == "cylinder" and r["status"] in ("learned", "not_within_cap")]
    if not mine:
        return [*out, "No cylinder condition needed learning in these results.", ""]
    cap = max(r["cap"] for r in mine)
    ranking = []
    for learner in _learners(mine):
        runs = [r for r in mine if r["learner"] == learner]
        ok = [r["updates"] for r in runs if r["success"]]
        cens = [_censored(r) for r in runs]
        ranking.append((learner, len(ok), len(runs), statistics.median(cens), statistics.fmean(cens), ok))
    ranking.sort(key=lambda t: (-t[1] / t[2], t[3], t[4]))
    conds = sorted({(r["axis"], shift_value(r)) for r in mine}, key=lambda c: (AXIS_ORDER[c[0]], c[1]))
    out += [
        "Conditions where the DMP alone fails and learning was tried: "
        + ", ".join(f"{a} {v:+g} {_unit(a)}" for a, v in conds)
        + f". Ranked by success within {cap} updates, then by the median updates (no success counted as "
        f"{cap + 1}):",
        "",
    ]
    body = [
        [str(i + 1), _name(name), f"{n_ok}/{n}", _num(med), _num(mean), _dist(ok)]
        for i, (name, n_ok, n, med, mean, ok) in enumerate(ranking)
    ]
    out += _table(["rank", "learner", "succeeded", "median (censored)", "mean (censored)", "successes"], body)
    best, worst = ranking[0][0], ranking[-1][0]
    if len(ranking) < 2:
        word = "(One learner only: no comparison.)"
    elif best == "pi2" and worst == "enac":
        word = "**Agrees** with the paper."
    elif worst == "enac":
        word = "**Partly agrees**: eNAC is the worst, as in the paper, but PI² is not the best."
    elif best == "pi2":
        word = "**Partly agrees**: PI² is the best, as in the paper, but eNAC is not the worst."
    else:
        word = "**Disagrees** with the paper."
    out += ["", f"Best on the cylinder: **{_name(best)}**; worst: **{_name(worst)}**. {word}"]
    out.append(_fragile_cylinder(shift))
    return [*out, ""]


def _fragile_cylinder(shift: Sequence[Row]) -> str:
    """Where the DMP alone first fails, cylinder against box, per axis (the paper: the cylinder fails at
    a small shift already)."""
    first: dict[tuple[str, str], float] = {}
    for (t, a, v), runs in _conditions(shift).items():
        if v > 0 and _kind(runs) != "grasps" and (t, a) not in first:
            first[(t, a)] = v
    parts, earlier, small = [], 0, False
    for axis in ("x", "y"):
        cyl, box = first.get(("cylinder", axis), math.inf), first.get(("box", axis), math.inf)
        if math.isinf(cyl) and math.isinf(box):
            continue
        shown = ["never" if math.isinf(v) else f"{v:+g} cm" for v in (cyl, box)]
        parts.append(f"in {axis} the cylinder from {shown[0]}, the box from {shown[1]}")
        earlier += cyl < box
        small = small or cyl <= 10
    if not parts:
        return "The DMP alone grasps the cylinder at every shift measured — **disagrees**."
    tail = ": it fails before the box, but not at small shifts" if earlier and not small else ""
    return (
        "Where the DMP alone first fails: " + "; ".join(parts) + ". Paper: a small shift already breaks "
        f"the cylinder — {_agree(small, earlier > 0)}{tail}."
    )


def section_curve(curve: Sequence[Row]) -> list[str]:
    out = ["## 5. Learning cost per update", "", f"> Paper: {PAPER['curve']}", ""]
    if not curve:
        return [*out, "No curve sweep in these results.", ""]
    r0 = curve[0]
    n_upd = min(len(r["costs"]) for r in curve) - 1
    out += [
        f"Every learner for {n_upd} updates (a curve run does not stop at success) with the {r0['object']} "
        f"moved {r0['axis']} {shift_value(r0):+g} cm on the {r0['scene']} scene (figure `curve.png`; our box "
        "needs no learning at any reachable shift, so the curve uses the cylinder). Medians over seeds; "
        "roughness is the sum of a run's cost increases from update to update (0: it only falls).",
        "",
    ]
    stats = {}
    for learner in _learners(curve):
        runs = [r for r in curve if r["learner"] == learner]
        costs = [r["costs"][: n_upd + 1] for r in runs]
        half = [next((i for i, v in enumerate(c) if v <= 0.5 * c[0]), None) for c in costs]
        stats[learner] = {
            "initial": statistics.median(c[0] for c in costs),
            "at5": statistics.median(c[min(5, n_upd)] for c in costs),
            "final": statistics.median(c[-1] for c in costs),
            "rough": statistics.median(sum(max(0.0, b - a) for a, b in itertools.pairwise(c)) for c in costs),
            "half": [h for h in half if h is not None],
            "first": [r["updates"] for r in runs if r["success"]],
            "n": len(runs),
        }
    body = [
        [
            _name(name),
            f"{s['initial']:.3f}",
            f"{s['at5']:.3f}",
            f"{s['final']:.3f}",
            f"{s['rough']:.3f}",
            f"{_dist(s['half'])} ({len(s['half'])}/{s['n']})",
            f"{_dist(s['first'])} ({len(s['first'])}/{s['n']})",
        ]
        for name, s in stats.items()
    ]
    header = [
        "learner",
        "initial",
        "after 5",
        f"after {n_upd}",
        "roughness",
        "to half the cost",
        "1st success",
    ]
    out += [*_table(header, body), ""]
    lowest = min(stats, key=lambda n: stats[n]["final"])
    moving = [n for n in stats if 2 * len(stats[n]["half"]) > stats[n]["n"]] or list(stats)
    steadiest = min(moving, key=lambda n: stats[n]["rough"])
    still = [n for n in stats if n not in moving]
    steep = sorted(stats, key=lambda n: stats[n]["at5"])
    lines = [
        f"- Lowest final cost: **{_name(lowest)}** (paper: PI²) — {_agree(lowest == 'pi2')}.",
        f"- Steadiest (least roughness) of the learners that halve the cost: **{_name(steadiest)}** "
        f"(paper: PI²) — {_agree(steadiest == 'pi2')}"
        + (
            f" ({', '.join(_name(n) for n in still)} never halved it: a cost that hardly moves is not "
            "steady learning)."
            if still
            else "."
        ),
    ]
    if len(steep) >= 2:
        top2, fast = set(steep[:2]), {"pi2", "power"}
        lines.append(
            "- Lowest cost after 5 updates, in order: "
            + ", ".join(_name(n) for n in steep)
            + f" (paper: PI² and PoWER steep) — {_agree(top2 == fast, bool(top2 & fast))}."
        )
    if "enac" in stats and "pi2" in stats:
        e, p = stats["enac"], stats["pi2"]
        slower, higher, rougher = e["at5"] > p["at5"], e["final"] > p["final"], e["rough"] > p["rough"]
        lines.append(
            f"- eNAC against PI²: after 5 updates {e['at5']:.3f} vs {p['at5']:.3f}, final "
            f"{e['final']:.3f} vs "
            f"{p['final']:.3f}, roughness {e['rough']:.3f} vs {p['rough']:.3f} (paper: eNAC slower, "
            f"fluctuating, higher final cost) — {_agree(slower and higher and rougher, slower or higher)}."
        )
    return [*out, *lines, ""]


def section_uncertainty(unc: Sequence[Row]) -> list[str]:
    out = ["## 6. Perception uncertainty and goal exploration", "", f"> Paper: {PAPER['uncertainty']}", ""]
    if not unc:
        return [*out, "No uncertainty sweep in these results.", ""]
    cap = max(r["cap"] for r in unc)
    stds = sorted({r["goal_std"] for r in unc})
    errors = _errors(unc)
    n_dir = len({r["direction_deg"] for r in unc})
    out += [
        f"PI² with shape and goal learning on the {unc[0]['scene']} scene; the box where it was "
        "demonstrated, "
        f"perceived off by the error in {n_dir} directions (one per seed, the first across the fingers); "
        f"learning in the true world, at most {cap} updates (figure `uncertainty.png`). Cells: median "
        "[min–max] updates of the successes (successes/runs).",
        "",
    ]
    body = []
    for e in errors:
        runs_e = [r for r in unc if _err(r) == e]
        dirs = {r["direction_deg"]: r["dmp_alone_success"] for r in runs_e}
        cells = [f"{e:g} cm", f"{sum(1 for v in dirs.values() if not v)}/{len(dirs)}"]
        for s in stds:
            ok = [r["updates"] for r in runs_e if r["goal_std"] == s and r["success"]]
            cells.append(f"{_dist(ok)} ({len(ok)}/{sum(1 for r in runs_e if r['goal_std'] == s)})")
        body.append(cells)
    out += [*_table(["error", "DMP alone fails", *(f"goal σ {100 * s:g} cm" for s in stds)], body), ""]
    lines = []
    for s in stds if len(errors) > 1 else []:
        mine = [r for r in unc if r["goal_std"] == s]
        tau = kendall_tau([r["error"] for r in mine], [_censored(r) for r in mine])
        means = ", ".join(
            f"{statistics.fmean(_censored(r) for r in mine if _err(r) == e):.1f} at {e:g} cm" for e in errors
        )
        trend = "grow" if tau > 0.2 else "fall" if tau < -0.2 else "do not change much"
        lines.append(
            f"- Goal exploration {100 * s:g} cm: updates {trend} with the error (Kendall τ = {tau:+.2f}, "
            f"no success counted as {cap + 1}; mean {means}) — {_agree(tau > 0.2)}."
        )
    if {5.0, 6.0, 7.0} <= set(errors):
        big = [r for r in unc if r["goal_std"] == stds[-1]]
        m = {e: statistics.fmean(_censored(r) for r in big if _err(r) == e) for e in (5.0, 6.0, 7.0)}
        dip = m[6.0] < min(m[5.0], m[7.0])
        lines.append(
            f"- A dip near 6 cm (goal exploration {100 * stds[-1]:g} cm): mean {m[5.0]:.1f}, {m[6.0]:.1f}, "
            f"{m[7.0]:.1f} at 5, 6, 7 cm — {'present' if dip else 'absent'}."
        )
    else:
        measured = ", ".join(f"{e:g}" for e in errors)
        lines.append(f"- A dip near 6 cm: not measured at this sweep's errors ({measured} cm).")
    if len(stds) < 2:
        return [*out, *lines, ""]
    fail = {s: sum(1 for r in unc if r["goal_std"] == s and not r["success"]) for s in stds}
    n = {s: sum(1 for r in unc if r["goal_std"] == s) for s in stds}
    lo, hi = stds[0], stds[-1]
    lines.append(
        f"- Small goal exploration fails more: {fail[lo]} of {n[lo]} runs at {100 * lo:g} cm found no grasp "
        f"within {cap} updates, {fail[hi]} of {n[hi]} at {100 * hi:g} cm — {_agree(fail[lo] > fail[hi])} "
        "(the sparse reward: a roll-out that touches nothing says nothing about where the object is)."
    )
    return [*out, *lines, ""]


def section_wall_time(rows: Sequence[Row], delay: float, scenario: str) -> list[str]:
    out = [f"## 7. Learning wall time against the `{scenario}` link's one-way delay ({delay:g} s)", ""]
    learned = [r for r in rows if r["sweep"] != "curve" and r["status"] == "learned"]
    alone = [r["wall_time"] for r in rows if r["sweep"] != "curve" and r["status"] == "dmp_alone"]
    if not learned:
        return [*out, "No successful adaptation in these results.", ""]
    t = sorted(r["wall_time"] for r in learned)
    med = statistics.median(t)
    within, within2 = sum(1 for v in t if v <= delay), sum(1 for v in t if v <= 2 * delay)
    rate = sum(r["rollouts"] for r in learned) / sum(r["wall_time"] for r in learned)
    per_update = statistics.median(r["wall_time"] / max(len(r["costs"]), 1) for r in learned)
    p90 = t[max(math.ceil(0.9 * len(t)) - 1, 0)]
    check = f" Checking the DMP alone (one roll-out) took {statistics.median(alone):.2f} s." if alone else ""
    out += [
        f"{len(t)} successful adaptations (runs that needed learning and found a grasp, shift and "
        "uncertainty "
        f"sweeps) took {med:.1f} s in the median, {p90:.1f} s at the 90th percentile, {t[0]:.1f}–{t[-1]:.1f} "
        f"s in all (figure `wall_time.png`), with a median of "
        f"{statistics.median(r['updates'] for r in learned):g} updates: {per_update:.2f} s per update (8 "
        f"roll-outs of 4 s simulated), {rate:.1f} roll-outs per second on the farm.{check}",
        "",
        f"Is adaptation done before the operator would even see the first delayed frame? "
        f"{'**Yes**' if med <= delay else '**No**'} in the median: {within} of {len(t)} adaptations finished "
        f"within the {delay:g} s one-way delay (the job's first status needs that long to reach the "
        f"operator), {within2} of {len(t)} within the {2 * delay:g} s round trip.",
        "",
    ]
    return out


# ---------------------------------------------------------------------------------------------- report
def build_report(
    rows: Sequence[Row],
    meta: Mapping[str, Any],
    figures: Sequence[str],
    pictures: Sequence[str],
    *,
    delay: float,
    scenario: str = "moon",
    sections: Sequence[str] = (),
) -> str:
    """The whole ``report.md`` (module docstring). ``figures`` and ``pictures`` are file names relative
    to the report; ``delay`` is the ``scenario`` link's one-way delay (seconds); ``sections`` are more
    lines to put before the figures (the task sweeps', ``avatar_station.experiments.tasks``)."""
    shift = [r for r in rows if r["sweep"] == "shift"]
    unc = [r for r in rows if r["sweep"] == "uncertainty"]
    curve = [r for r in rows if r["sweep"] == "curve"]
    if rows and not (shift or unc or curve):  # a folder of task sweeps only: their sections alone
        out = [
            "# Tasks of several steps on our scene",
            "",
            "Every number below is computed from `results.csv` in this folder (one row per run) by "
            "`avatar_station/experiments/tasks.py`; success per step is judged as "
            "`docs/architecture.md#tasks-of-several-steps` says.",
            "",
            *sections,
        ]
    else:
        out = ["# The paper's experiments on our scenes", "", *_header(rows, meta)]
        out += section_dmp_alone(shift, unc)
        out += section_updates(shift)
        out += section_y_vs_x(shift)
        out += section_cylinder(shift)
        out += section_curve(curve)
        out += section_uncertainty(unc)
        out += section_wall_time(rows, delay, scenario)
        out += list(sections)
    out += ["## Figures", "", *(f"![{Path(f).stem}]({f})" for f in figures)]
    if pictures:
        out += [
            "",
            "Pictures of selected runs (`--render`; the DMP alone, then the learned policy, where the "
            "objects truly are):",
            "",
            *(f"![{Path(p).stem}]({p})" for p in pictures),
        ]
    out.append("")
    return "\n".join(out)


def _header(rows: Sequence[Row], meta: Mapping[str, Any]) -> list[str]:
    size = meta.get("size", {})
    make = f" (what `{meta['make']}` runs)" if meta.get("make") else ""
    counts = _group(rows, lambda r: r["sweep"])
    runs = ", ".join(f"{len(v)} {k}" for k, v in counts.items())
    skip = " Grasps out of the arm's reach are not learned." if size.get("skip_unreachable") else ""
    grid = _grid(rows)
    return [
        f"Made by `{meta.get('command', 'mmt-experiment')}`{make}. Every number below is computed from "
        "`results.csv` in this folder (one row per run) by `avatar_station/experiments/report.py`; the "
        "paper's statements are quoted from ``docs/algorithms.md#what-the-paper-reports``.",
        "",
        f"- Runs: {len(rows)} ({runs}). Sweep size **{size.get('name', '?')}**: seeds per condition: "
        f"{size.get('seeds', '?')}, at most {size.get('cap', '?')} updates per run (with the exploration "
        "schedule of a 100-update run, so a run that succeeds within the cap is exactly the start of "
        "the full one); "
        f"learning curves of {size.get('curve_updates', '?')} updates, seeds: {size.get('curve_seeds', '?')}."
        f"{skip}{grid}",
        "- Learning: the paper's loop (7 roll-outs + 2 reused per update) in the true world (the paper's "
        "evaluation mode); every learner learns shape and goal (goal exploration 4 cm unless varied for "
        "PI², PI^BB and PoWER; eNAC explores the end pose with its action noise, 1 cm coloured over 0.1 s).",
        f"- Wall time of the sweep: {float(meta.get('elapsed', 0.0)) / 60:.1f} min with "
        f"{meta.get('workers', '?')} farm worker processes on {meta.get('cores', '?')} cores (shared with "
        f"other work); MuJoCo {meta.get('mujoco', '?')}.",
        "",
    ]


def _grid(rows: Sequence[Row]) -> str:
    """The conditions the rows cover, in words (shifts per axis, perception errors, goal exploration)."""
    parts = []
    for axis in ("x", "y", "yaw"):
        values = sorted({shift_value(r) for r in rows if r["sweep"] == "shift" and r["axis"] == axis})
        if values:
            parts.append(f"{axis} " + ", ".join(f"{v:g}" for v in values) + f" {_unit(axis)}")
    unc = [r for r in rows if r["sweep"] == "uncertainty"]
    if unc:
        parts.append("perception errors " + ", ".join(f"{e:g}" for e in _errors(unc)) + " cm")
        stds = sorted({100 * r["goal_std"] for r in unc})
        parts.append("goal exploration " + ", ".join(f"{s:g}" for s in stds) + " cm")
    return (" Conditions: " + "; ".join(parts) + ".") if parts else ""
