"""This machine's speed factors against the reference machine (``fite.machine``), and its CPU flags.

Every benchmark table and the demo report print the same line, so numbers from different machines can
be compared. ``--json`` prints the seconds and factors as JSON.

    python benchmarks/machine.py [--json]
"""

from __future__ import annotations

import argparse
import json

from fite import runtime
from fite.machine import measure


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON instead of one line")
    args = ap.parse_args()
    runtime.setup()
    speed = measure()
    print(json.dumps(speed.as_dict(), indent=1) if args.json else speed.line())


if __name__ == "__main__":
    main()
