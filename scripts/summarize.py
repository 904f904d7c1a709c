"""Aggregate a finished sweep again (the multirun callback does it automatically):

python scripts/summarize.py multirun/train/2026-12-13/10-00-00
"""

import sys

from napas_gpt.errors import NapasError
from napas_gpt.report.callbacks import summarize_sweep


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python scripts/summarize.py <multirun sweep directory>", file=sys.stderr)
        return 2
    try:
        for path in summarize_sweep(argv[0]):
            print(path)
    except NapasError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
