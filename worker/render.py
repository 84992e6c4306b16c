"""Drawing a recorded walk: frames from a side camera that follows the torso, a filmstrip, an animation, the GUI.

Frames are drawn from a walk's recorded poses (worker/walk_record.py) in a separate render-only
scene (its own DIRECT BulletClient, never stepped) with PyBullet's TinyRenderer, so drawing cannot
disturb the scored simulation and any frame can be drawn in any order. The camera
(worker/picture.py) looks along +y from the robot's right side (so the walk goes left to right),
at a fixed height and distance, its target following the torso's x. Writing the frames to a file
is worker/picture.py's.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt
from PIL import Image, ImageDraw, ImageFont

from demewalk.common.cstdout import quiet_c_output
from demewalk.worker.bullet import BulletClient, pb, pybullet_data
from demewalk.worker.picture import Camera, FilmRow, RenderError
from demewalk.worker.walk_record import JOINTS, Pose, WalkRecord

Rgb = npt.NDArray[np.uint8]
#: Called as progress(frames done, frames in all) while frames are drawn.
Progress = Callable[[int, int], None]

#: Animation frame period (s) asked for by default: 25 frames a second.
DEFAULT_FRAME_S: Final = 0.04


# --------------------------------------------------------------------------------------------
# Drawing frames


class Scene:
    """A render-only world (own client, DIRECT unless gui, never stepped): the plane and a robot to pose."""

    def __init__(self, urdf: str | Path, gui: bool = False) -> None:
        with quiet_c_output():  # BulletClient's connect prints "argv[0]=" to the C stdout
            self.client = BulletClient(connection_mode=pb.GUI if gui else pb.DIRECT)
        c = self.client
        c.setAdditionalSearchPath(pybullet_data.getDataPath())
        self.plane = c.loadURDF("plane.urdf")
        self.robot = c.loadURDF(str(urdf), [0.0, 0.0, 1.0], flags=pb.URDF_USE_INERTIA_FROM_FILE)

    def close(self) -> None:
        with contextlib.suppress(pb.error):
            self.client.disconnect()

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def set_pose(self, pose: Pose) -> None:
        """Put the robot where the record says."""
        c = self.client
        c.resetBasePositionAndOrientation(self.robot, pose.base_pos, pose.base_orn)
        # One call for all joints: each call is a round trip to the GUI's thread when there is one.
        c.resetJointStatesMultiDof(self.robot, JOINTS, [[a] for a in pose.q])

    def image(self, camera: Camera, x_m: float) -> Rgb:
        """(height, width, 3) uint8 picture from the camera aimed at x_m (m)."""
        _, _, rgba, _, _ = self.client.getCameraImage(
            camera.width_px, camera.height_px, camera.view(x_m), camera.projection(),
            shadow=0, lightDirection=[0.4, -1.0, 1.5], renderer=pb.ER_TINY_RENDERER,
        )
        pixels = np.asarray(rgba, dtype=np.uint8).reshape(camera.height_px, camera.width_px, 4)
        return np.ascontiguousarray(pixels[:, :, :3])

    def frame(self, camera: Camera, pose: Pose) -> Rgb:
        """The robot in this pose, seen by the camera following its torso."""
        self.set_pose(pose)
        return self.image(camera, pose.base_pos[0])


def _font(size_px: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=size_px)


def annotate(image: Rgb, lines: Sequence[str], footer: str = "") -> Image.Image:
    """The frame with lines of white text on a dark band at its top left, and a footer band."""
    img = Image.fromarray(image)
    size = max(9, image.shape[0] // 16)
    font = _font(size)
    draw = ImageDraw.Draw(img, "RGBA")
    pad = max(2, size // 4)
    width = max((draw.textlength(s, font=font) for s in lines), default=0.0)
    draw.rectangle([0, 0, int(width) + 2 * pad, len(lines) * (size + pad) + pad], fill=(0, 0, 0, 150))
    for i, s in enumerate(lines):
        draw.text((pad, pad + i * (size + pad)), s, fill=(255, 255, 255), font=font)
    if footer:
        rows = wrap_text(footer, lambda t: draw.textlength(t, font=font), image.shape[1] - 2 * pad)
        width = max(draw.textlength(r, font=font) for r in rows)
        y = image.shape[0] - len(rows) * (size + pad) - pad
        draw.rectangle([0, y, int(width) + 2 * pad, image.shape[0]], fill=(0, 0, 0, 150))
        for i, r in enumerate(rows):
            draw.text((pad, y + pad + i * (size + pad)), r, fill=(255, 255, 255), font=font)
    return img


def wrap_text(text: str, width_of: Callable[[str], float], max_width_px: float) -> list[str]:
    """The text in rows of whole words, each as wide as max_width_px at most (px, as width_of measures).

    A frame is narrow and a label (file, deme, run, generation) long: a footer cut at the frame's
    edge would lose the part that says where the controller came from. A single word wider than
    the frame keeps a row of its own.
    """
    rows: list[str] = []
    for word in text.split():
        if rows and width_of(f"{rows[-1]} {word}") <= max_width_px:
            rows[-1] = f"{rows[-1]} {word}"
        else:
            rows.append(word)
    return rows or [""]


def overlay_lines(pose: Pose) -> list[str]:
    """What an animation frame says: walk time, network in control, running score."""
    return [f"t {pose.time_s:4.2f} s  {pose.network}", f"score {pose.score:.2f}"]


def frame_indices(n_poses: int, n_frames: int) -> list[int]:
    """n_frames pose indices spread evenly over a record of n_poses, first and last included."""
    if n_frames < 1:
        raise RenderError(f"need at least one frame, got {n_frames}")
    if n_poses < 1:
        raise RenderError("the record holds no pose to draw")
    if n_frames == 1:
        return [n_poses - 1]
    return [round(v) for v in np.linspace(0, n_poses - 1, n_frames)]


# --------------------------------------------------------------------------------------------
# Filmstrip (paper Figure 7) and animation


def filmstrip_size(camera: Camera, n_rows: int, n_frames: int) -> tuple[int, int]:
    """(width, height) px of a filmstrip: rows of frames under label bands, 2 px gaps."""
    return (n_frames * camera.width_px + (n_frames - 1) * _GAP_PX,
            n_rows * (_label_h(camera) + camera.height_px) + (n_rows - 1) * _GAP_PX)


_GAP_PX: Final = 2


def _label_h(camera: Camera) -> int:
    return max(14, camera.height_px // 10)


def filmstrip(
    rows: Sequence[FilmRow], camera: Camera, n_frames: int = 8, progress: Progress | None = None
) -> Image.Image:
    """A row of n_frames frames per walk, spread over its record, each row under its label."""
    if not rows:
        raise RenderError("a filmstrip needs at least one row")
    label_h = _label_h(camera)
    font = _font(label_h - 4)
    sheet = Image.new("RGB", filmstrip_size(camera, len(rows), n_frames), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    total, done = len(rows) * n_frames, 0
    with Scene(rows[0].record.urdf) as scene:
        for r, row in enumerate(rows):
            y0 = r * (label_h + camera.height_px + _GAP_PX)
            draw.text((2, y0 + 1), row.label, fill=(0, 0, 0), font=font)
            for k, i in enumerate(frame_indices(len(row.record.poses), n_frames)):
                pose = row.record.poses[i]
                tile = annotate(scene.frame(camera, pose), [f"{pose.time_s:.2f} s"])
                sheet.paste(tile, (k * (camera.width_px + _GAP_PX), y0 + label_h))
                done += 1
                if progress is not None:
                    progress(done, total)
    return sheet


def animation_frames(
    record: WalkRecord,
    camera: Camera,
    frame_s: float = DEFAULT_FRAME_S,
    title: str = "",
    progress: Progress | None = None,
) -> tuple[list[Image.Image], int]:
    """Frames every frame_s (rounded to whole control ticks) with time, network and score; and
    the frame period in ms that plays them at real speed."""
    every = max(1, round(frame_s / record.control_dt_s))
    indices = list(range(0, len(record.poses), every))
    frame_ms = round(every * record.control_dt_s * 1000)
    frames: list[Image.Image] = []
    with Scene(record.urdf) as scene:
        for n, i in enumerate(indices, 1):
            pose = record.poses[i]
            frames.append(annotate(scene.frame(camera, pose), overlay_lines(pose), footer=title))
            if progress is not None:
                progress(n, len(indices))
    return frames, frame_ms


# --------------------------------------------------------------------------------------------
# Live replay in PyBullet's GUI


def has_display() -> bool:
    """Whether a GUI window can open: on Linux PyBullet's GUI needs an X display (DISPLAY)."""
    return not sys.platform.startswith("linux") or bool(os.environ.get("DISPLAY"))


def require_display(instead: str = "demewalk animate DB --deme K --out walk.gif") -> None:
    """Raise RenderError, naming what to run instead, if no GUI window can open."""
    if not has_display():
        raise RenderError("no display (DISPLAY is not set), so the PyBullet GUI cannot open; make an "
                          f"animation instead: {instead}")


def replay_gui(record: WalkRecord, speed: float = 1.0, hold_s: float = 3.0) -> None:
    """Play a recorded walk in PyBullet's GUI at speed x real time, the camera target on the torso.

    The trial was simulated beforehand (in DIRECT mode, as scored); the GUI only shows its poses,
    so the pace does not depend on how fast the GUI draws. The mouse still turns and zooms the view.
    """
    require_display()
    if speed <= 0:
        raise RenderError(f"speed must be positive, got {speed}")
    with Scene(record.urdf, gui=True) as scene:
        c = scene.client
        c.configureDebugVisualizer(pb.COV_ENABLE_GUI, 0)
        cam = Camera()
        c.resetDebugVisualizerCamera(math.hypot(cam.distance_m, cam.eye_above_target_m), 0.0,
                                     -math.degrees(math.atan2(cam.eye_above_target_m, cam.distance_m)),
                                     [record.poses[0].base_pos[0], 0.0, cam.target_height_m])
        text, first = -1, record.poses[0].time_s
        t0 = time.perf_counter()
        i = 0
        while i < len(record.poses):
            pose = record.poses[i]
            scene.set_pose(pose)
            x = pose.base_pos[0]
            yaw, pitch, dist = c.getDebugVisualizerCamera()[8:11]  # keep what the user set with the mouse
            c.resetDebugVisualizerCamera(dist, yaw, pitch, [x, 0.0, cam.target_height_m])
            text = c.addUserDebugText("   ".join(overlay_lines(pose)), [x - 0.6, 0.0, 1.6], [0, 0, 0], 1.4,
                                      replaceItemUniqueId=text)
            # Real speed whatever the GUI's frame rate: wait for the next pose, or skip the ones missed.
            now = first + (time.perf_counter() - t0) * speed
            nxt = i + 1
            while nxt < len(record.poses) and record.poses[nxt].time_s <= now:
                nxt += 1
            if nxt < len(record.poses):
                wait = (record.poses[nxt].time_s - now) / speed
                if wait > 0:
                    time.sleep(wait)  # pacing the picture to the clock, not synchronising anything
            i = nxt
        time.sleep(hold_s)
