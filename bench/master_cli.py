"""Prints the figures of `demewalk bench master --json` (the last line is one JSON object)."""

import sys

from common.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "master", "--json", *sys.argv[1:]]))
