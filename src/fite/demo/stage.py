"""``python -m fite.demo.stage ARGV_JSON``: run one demo stage's ``fite`` commands in this process.

The demo starts one such process per stage (memory is returned between stages, and the kernel
measures each stage's peak RSS), instead of one per command: every start imports torch and friends
(~4 s here), which is a third of the ``tiny`` preset's time.
"""

from __future__ import annotations

import json
import sys

from fite.cli import main as fite_main


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m fite.demo.stage '[[\"body\", ...], ...]'", file=sys.stderr)  # noqa: T201
        return 2
    for cmd in json.loads(argv[0]):
        print("$ fite " + " ".join(cmd), flush=True)  # noqa: T201
        rc = fite_main(cmd)
        if rc:
            return rc
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
