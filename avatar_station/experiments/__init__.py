"""The paper's experiments on our scenes (``mmt-experiment``): sweeps, runs, results, figures, report.

Modules, one job each: :mod:`.sweeps` (what runs: :class:`RunSpec`, the reduced and full sizes),
:mod:`.runner` (running a spec on the farm, in process, and resuming a sweep), :mod:`.results` (the
appendable, resumable ``results.csv``), :mod:`.progress` (the progress bar), :mod:`.pictures` (grasp
strips of selected runs), :mod:`.figures` (the paper-style PNGs), :mod:`.report` (``report.md`` beside
the paper's statements) and :mod:`.cli` (the command line).
"""
