"""Keeping PyBullet's C-level chatter off the screen.

PyBullet's extension writes past Python's sys.stdout and sys.stderr, straight to the C library's
streams: "pybullet build time: ..." to stderr when it is imported, and "argv[0]=" to stdout each
time a client connects with options (as pybullet_utils' BulletClient always does).
`quiet_c_output()` points file descriptors 1 and 2 at /dev/null for the length of its block,
flushing Python's and C's buffers on the way in and out, so that nothing printed before or after
is lost or reordered.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from collections.abc import Iterator


def _flush_c_stdio() -> None:
    with contextlib.suppress(Exception):  # no libc to flush (not POSIX): nothing is buffered there
        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def quiet_c_output() -> Iterator[None]:
    """Discard whatever reaches file descriptors 1 and 2 inside the block: keep the block to the C call."""
    saved: list[tuple[int, int]] = []
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd, stream in ((1, sys.stdout), (2, sys.stderr)):
            try:
                if stream is not None:
                    stream.flush()
                saved.append((fd, os.dup(fd)))
            except (OSError, ValueError):  # that descriptor is closed: nothing to hide there
                continue
        _flush_c_stdio()
        for fd, _ in saved:
            os.dup2(devnull, fd)
        yield
    finally:
        _flush_c_stdio()  # what the block printed goes to /dev/null, not to the terminal later
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)
