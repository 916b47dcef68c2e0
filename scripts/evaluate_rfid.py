"""Reproduce the structure of Figs. 3.6 and 3.8 on simulated data: bootstrapping on the office log (tag error
and KL per iteration for the combined, detection-only and RSSI-only models), negative information, and MCL on
the supermarket test logs with the combined, detection-only, RSSI-only, GP-point and GP-pose models. Writes CSV
tables, plots and evaluation.md into --out; the same as ``spatialzoo rfid evaluate``.

    .venv/bin/python scripts/evaluate_rfid.py --out rfid_eval [--scale 1.0] [--iterations 25] [--repeats 1]
"""

import sys

from spatialzoo import cli

if __name__ == "__main__":
    sys.exit(cli.main(["rfid", "evaluate"] + sys.argv[1:]))
