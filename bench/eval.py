"""Prints the figures of `demewalk bench eval --json` (the last line is one JSON object)."""

import sys

from demewalk.master.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "eval", "--json", *sys.argv[1:]]))
