"""Scenario study of the mismatch monitor (SPEC section 5): the scenario matrix over several seeds.

Prints per scenario, seed and part the alarm rate before the change and after it has settled, and the delay to
the first alarm. Usage: ``python benches/study_scenarios.py [--seeds 0 1 2] [--json out.json]``
(the same as ``cdmpm study``). About 3.5 s per scenario and seed on the 2-core development machine
(21 runs, seeds 0-2: 74 s).
"""

import sys

from cdmpm.cli import main

if __name__ == "__main__":
    sys.exit(main(["study", *sys.argv[1:]]))
