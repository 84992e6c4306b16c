"""The dashboard's walk animation: a fetched best genome simulated and drawn as a GIF.

This runs in the dashboard's own renderer process (one spawned process, so the simulation and the
drawing neither hold the web server's interpreter nor touch the master): the genome is walked on
the first trial it was scored on, with the run's config as the master serves it.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Final

import numpy as np

from demewalk.common.config import RunConfig
from demewalk.worker import simulate

#: The animation's size (px): small enough to draw a long deme's walk in seconds.
ANIMATION_WIDTH_PX: Final = 320
ANIMATION_HEIGHT_PX: Final = 240


def render_walk_gif(config_json: str, genome: bytes, deme: int, seed: int, title: str,
                    width_px: int = ANIMATION_WIDTH_PX, height_px: int = ANIMATION_HEIGHT_PX) -> bytes:
    """The GIF (bytes) of genome (raw little-endian float32) walking deme's test on trial `seed`."""
    cfg = RunConfig.from_stored(config_json, "the run's config")
    with simulate.trial_runner(cfg) as runner:
        record = simulate.record_walk(runner, np.frombuffer(genome, dtype="<f4").copy(), deme, seed)
    frames, frame_ms = simulate.animation_frames(record, simulate.Camera(width_px, height_px), title=title)
    with tempfile.TemporaryDirectory(prefix="demewalk-dashboard-") as tmp:
        path = simulate.write_animation(frames, Path(tmp) / "walk.gif", frame_ms)
        return path.read_bytes()
