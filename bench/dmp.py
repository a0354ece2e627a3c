"""DMP speed: our fit, one roll-out and a batch of 7 against movement_primitives on the same demo.

Run: ``python bench/dmp.py`` (``make bench`` installs movement-primitives through the ``bench`` extra).
Prints medians over repeats, side by side, and the ratios. Targets (issue "core"): a batch of 7 roll-outs
≥ 100× faster than seven movement_primitives roll-outs, and our fit no slower than theirs.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np

from common import dmp

try:
    from movement_primitives.dmp import DMP as MpDMP
except ImportError as exc:  # pragma: no cover - bench only
    raise SystemExit("bench/dmp.py needs movement-primitives: pip install -e '.[bench]'") from exc


def demo() -> tuple[np.ndarray, np.ndarray]:
    """The scripted operator's box demonstration (its reach part), as the stations would encode it."""
    from common.scripted_operator import scripted_demo, split_demo

    reach, _timing = split_demo(scripted_demo("box"))
    return reach.times, reach.poses


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return 1e3 * statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--basis", type=int, default=50)
    args = parser.parse_args()

    t, poses = demo()
    duration = float(t[-1] - t[0])
    ours = dmp.fit(t, poses, n_basis=args.basis)
    theirs = MpDMP(n_dims=6, execution_time=duration, dt=ours.dt, n_weights_per_dim=args.basis)
    theirs.imitate(t - t[0], poses)

    rng = np.random.default_rng(0)
    batch = ours.weights[None] + rng.normal(0.0, 10.0, (7, 6, ours.n_basis))
    their_weights = theirs.get_weights()
    their_batch = their_weights[None] + rng.normal(0.0, 10.0, (7, their_weights.size))

    def their_seven() -> None:
        for w in their_batch:
            theirs.set_weights(w)
            theirs.open_loop()
        theirs.set_weights(their_weights)

    rows = [
        (
            "fit (one demo, 6 dims)",
            median_ms(lambda: dmp.fit(t, poses, n_basis=args.basis), args.repeats),
            median_ms(lambda: theirs.imitate(t - t[0], poses), args.repeats),
        ),
        ("one roll-out", median_ms(ours.rollout, args.repeats), median_ms(theirs.open_loop, args.repeats)),
        (
            "batch of 7 roll-outs",
            median_ms(lambda: ours.rollout_batch(batch), args.repeats),
            median_ms(their_seven, max(args.repeats // 5, 5)),
        ),
    ]
    theirs.set_weights(their_weights)
    _, ours_y = ours.rollout()
    _, theirs_y = theirs.open_loop()
    ref = np.stack([np.interp(ours.times(), t - t[0], poses[:, k]) for k in range(6)], axis=1)
    rmse_ours = 1e3 * float(np.sqrt(np.mean((ours_y[:, :3] - ref[:, :3]) ** 2)))
    ref_theirs = np.stack(
        [np.interp(np.linspace(0, duration, len(theirs_y)), t - t[0], poses[:, k]) for k in range(6)], axis=1
    )
    rmse_theirs = 1e3 * float(np.sqrt(np.mean((theirs_y[:, :3] - ref_theirs[:, :3]) ** 2)))

    print(f"demo: {len(t)} samples over {duration:.2f} s, K = {args.basis}, median of {args.repeats} runs")
    print(f"{'operation':<26}{'mmt (ms)':>12}{'movement_primitives (ms)':>27}{'ratio':>10}")
    for name, a, b in rows:
        print(f"{name:<26}{a:>12.3f}{b:>27.3f}{b / a:>9.1f}×")
    print(f"{'reconstruction RMSE (mm)':<26}{rmse_ours:>12.3f}{rmse_theirs:>27.3f}")
    batch_ratio = rows[2][2] / rows[2][1]
    fit_ratio = rows[0][2] / rows[0][1]
    print(
        f"target batch of 7 ≥ 100×: {'met' if batch_ratio >= 100 else 'NOT met'} ({batch_ratio:.0f}×); "
        f"fit no slower: {'met' if fit_ratio >= 1 else 'NOT met'} ({fit_ratio:.2f}×)"
    )


if __name__ == "__main__":
    main()
