"""Prints the figures of `demewalk bench cluster --json` (the last line is one JSON object)."""

import sys

from demewalk.master.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "cluster", "--json", *sys.argv[1:]]))
