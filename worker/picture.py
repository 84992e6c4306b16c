"""What a picture of a walk is, before anything is simulated: the camera, a filmstrip row, the files.

These are the parts of drawing a walk that need neither PyBullet nor a recorded trial: the side
camera's settings (checked when it is made, so a bad size stops before a walk is simulated), the
row of a filmstrip, and writing frames to a GIF or an MP4. The master's commands make and check
them first, through worker/simulate.py, at no import cost; worker/render.py draws the frames and
worker/walk_record.py records the walk they show.
"""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Final

if TYPE_CHECKING:
    from PIL import Image

    from demewalk.worker.walk_record import WalkRecord

#: The last animation frame is held this long (ms) before a GIF loops.
HOLD_LAST_MS: Final = 1000
ANIMATION_SUFFIXES: Final = (".gif", ".mp4")


class RenderError(ValueError):
    """A picture that cannot be made as asked: bad size, unknown format, no encoder, no display."""


@dataclass(frozen=True, slots=True)
class Camera:
    """A side view following the torso's x: from distance_m along -y, aimed target_height_m up (m)."""

    width_px: int = 320
    height_px: int = 240
    distance_m: float = 3.0
    target_height_m: float = 0.7
    eye_above_target_m: float = 0.3
    fov_deg: float = 40.0  # vertical

    def __post_init__(self) -> None:
        if not (16 <= self.width_px <= 4096 and 16 <= self.height_px <= 4096):
            raise RenderError(f"frame size {self.width_px}x{self.height_px} px is outside 16..4096 px")

    def eye(self, x_m: float) -> tuple[float, float, float]:
        """Camera position (m) when the torso is at x_m."""
        return (x_m, -self.distance_m, self.target_height_m + self.eye_above_target_m)

    def view(self, x_m: float) -> list[float]:
        """View matrix for a torso at x_m (m)."""
        from demewalk.worker.bullet import pb  # only when a frame is drawn: a camera is made before any walk

        return list(pb.computeViewMatrix(self.eye(x_m), [x_m, 0.0, self.target_height_m], [0.0, 0.0, 1.0]))

    def projection(self) -> list[float]:
        """Projection matrix (near 0.1 m, far 50 m)."""
        from demewalk.worker.bullet import pb

        return list(pb.computeProjectionMatrixFOV(self.fov_deg, self.width_px / self.height_px, 0.1, 50.0))


@dataclass(frozen=True, slots=True)
class FilmRow:
    """One row of a filmstrip: a recorded walk and its label (deme, generation, score)."""

    record: WalkRecord
    label: str


def mp4_encoder() -> str | None:
    """Path of an ffmpeg that can write MP4 (on PATH, or imageio-ffmpeg's), or None."""
    found = shutil.which("ffmpeg")
    if found:
        return found
    try:
        import imageio_ffmpeg  # type: ignore[import-not-found]
    except ImportError:
        return None
    return str(imageio_ffmpeg.get_ffmpeg_exe())


def check_animation_path(path: Path) -> None:
    """Refuse, before any simulation, an animation file that cannot be written."""
    suffix = path.suffix.lower()
    if suffix not in ANIMATION_SUFFIXES:
        raise RenderError(f"cannot write an animation as {path.name!r}: use a .gif (or .mp4) file name")
    if suffix == ".mp4" and mp4_encoder() is None:
        raise RenderError("writing MP4 needs an ffmpeg encoder and none is installed (no ffmpeg on PATH, "
                          f"no imageio-ffmpeg); write a GIF instead, e.g. --out {path.with_suffix('.gif')}")


def write_animation(frames: Sequence[Image.Image], path: Path, frame_ms: int) -> Path:
    """Write frames played every frame_ms (ms) as a looping GIF (the last frame held) or an MP4."""
    check_animation_path(path)
    if not frames:
        raise RenderError("an animation needs at least one frame")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        durations = [frame_ms] * (len(frames) - 1) + [max(frame_ms, HOLD_LAST_MS)]
        frames[0].save(path, save_all=True, append_images=list(frames[1:]), duration=durations, loop=0)
        return path
    ffmpeg = mp4_encoder()
    assert ffmpeg is not None  # checked above
    w, h = frames[0].size
    cmd = [ffmpeg, "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}",
           "-framerate", f"{1000.0 / frame_ms:g}", "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2",
           "-pix_fmt", "yuv420p", "-c:v", "libx264", str(path)]
    data = b"".join(f.convert("RGB").tobytes() for f in frames)
    proc = subprocess.run(cmd, input=data, capture_output=True, check=False)
    if proc.returncode != 0:
        raise RenderError(f"ffmpeg failed writing {str(path)!r}: {proc.stderr.decode(errors='replace').strip()}")
    return path
