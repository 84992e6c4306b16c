"""Prints the figures of `demewalk bench sim --json` (the last line is one JSON object)."""

import sys

from demewalk.master.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "sim", "--json", *sys.argv[1:]]))
