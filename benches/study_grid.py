"""The condition grid of SPEC section 5 (every condition x scenario-matrix case x seed), scored by the monitor.

    python benches/study_grid.py --n-seeds 20 --jobs 2 --cache .cache/grid --csv grid.csv

The same as ``cdmpm study --grid``; see :mod:`cdmpm.grid` for the two stages (identification, cached; detection,
fast) and :func:`cdmpm.grid.format_summary` for the columns. About 25 s per condition and seed on one core of the
2-core development machine (9 conditions x 20 seeds: about 40 minutes with ``--jobs 2``); scoring the cached grid
takes under a minute, so detection options (``--option name=value``) are compared on the same runs.
"""

import sys

from cdmpm.cli import main

if __name__ == "__main__":
    sys.exit(main(["study", "--grid", *sys.argv[1:]]))
