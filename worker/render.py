"""Pictures of one trial's walk: a side camera that follows the torso, frames, filmstrip, animation.

A walk is first recorded: during TrialRunner.run_trial a tick hook keeps the robot's pose (base
pose and true joint angles read from the simulation), the network in control and the running
score at every 10 ms control tick. Frames are then drawn from those poses in a separate
render-only scene (its own DIRECT BulletClient, never stepped) with PyBullet's TinyRenderer, so
drawing cannot disturb the scored simulation and any frame can be drawn in any order. The camera
looks along +y from the robot's right side (so the walk goes left to right), at a fixed height
and distance, its target following the torso's x.

Recording and drawing stay in one module: they share one data model (Pose, WalkRecord), and what
is recorded at a tick is exactly what a frame of it draws and labels.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt
import pybullet as pb
import pybullet_data
from PIL import Image, ImageDraw, ImageFont
from pybullet_utils.bullet_client import BulletClient

from demewalk.common.config import RunConfig
from demewalk.common.cstdout import quiet_c_output
from demewalk.common.deme_tests import DemeTest
from demewalk.common.messages import TrialResult
from demewalk.common.robot import N_JOINTS
from demewalk.common.schedule import Schedule
from demewalk.worker.controller import Controller
from demewalk.worker.scoring import ScoreAccumulator
from demewalk.worker.trial import TrialRunner
from demewalk.worker.world import Measurement, World

Rgb = npt.NDArray[np.uint8]
#: Called as progress(frames done, frames in all) while frames are drawn.
Progress = Callable[[int, int], None]

#: Animation frame period (s) asked for by default: 25 frames a second.
DEFAULT_FRAME_S: Final = 0.04
#: After a fall the world is simulated on (last command held) this long (s), so the fall shows.
DEFAULT_TAIL_S: Final = 0.5
#: The last animation frame is held this long (ms) before a GIF loops.
HOLD_LAST_MS: Final = 1000
ANIMATION_SUFFIXES: Final = (".gif", ".mp4")
_JOINTS: Final = list(range(N_JOINTS))


class RenderError(ValueError):
    """A picture that cannot be made as asked: bad size, unknown format, no encoder, no display."""


# --------------------------------------------------------------------------------------------
# Recording a walk


@dataclass(frozen=True, slots=True)
class Pose:
    """The robot at one control tick and what its frame says (m, quaternion xyzw, rad, s)."""

    time_s: float  # walk time
    base_pos: tuple[float, float, float]
    base_orn: tuple[float, float, float, float]
    q: tuple[float, ...]
    network: str  # "step-off 2", "walk-right 7", "balance", "inhibited", "fallen"
    score: float  # the trial's score so far


@dataclass(frozen=True, slots=True)
class WalkRecord:
    """A recorded trial: one pose per 10 ms tick (plus the tail after a fall) and its result."""

    deme: int
    seed: int
    control_dt_s: float
    urdf: str  # the robot drawn
    poses: tuple[Pose, ...]
    result: TrialResult


def network_label(schedule: Schedule, test: DemeTest, t_s: float) -> str:
    """The network in primary control at walk time t_s (s), as people read it: "walk-right 7"."""
    if test.after == "inhibited" and t_s >= test.control_end_s - 1e-9:
        return "inhibited"
    k = schedule.slice_index(t_s)
    if not 0 <= k < schedule.n_slices:
        return "balance"
    chromosome, topology = schedule.slices[k]
    return f"{topology.replace('_', '-')} {chromosome}"


def _pose_of(world: World, t_s: float, network: str, score: float) -> Pose:
    c = world.client
    pos, orn = c.getBasePositionAndOrientation(world.robot)
    q = tuple(float(s[0]) for s in c.getJointStates(world.robot, _JOINTS))
    return Pose(t_s, (pos[0], pos[1], pos[2]), (orn[0], orn[1], orn[2], orn[3]), q, network, score)


class WalkRecorder:
    """The tick hook: keeps a Pose per tick and mirrors the trial's score as it accumulates."""

    def __init__(self, world: World, cfg: RunConfig, test: DemeTest) -> None:
        self.world, self.test = world, test
        self.schedule = Schedule(cfg.trajectory)
        self.score = ScoreAccumulator(cfg.score)
        self.poses: list[Pose] = []
        self._com0: npt.NDArray[np.float64] | None = None

    def __call__(self, t_s: float, m: Measurement, ctrl: Controller) -> None:
        # The same sums as TrialRunner.run_trial: the score shown at tick t covers the ticks before
        # it, so the last frame's score is the trial's total.
        if self._com0 is None:
            self._com0 = m.com - ctrl.walk.com(0.0)
        running = self.score.finish(round(t_s, 9))[1]
        self.poses.append(_pose_of(self.world, t_s, network_label(self.schedule, self.test, t_s), running))
        if not m.fallen and t_s < self.test.end_s - 1e-9:
            self.score.add_tick(m.torso_rpy, m.com, self._com0, ctrl.walk.com(t_s), m.torso_pos, m.feet_centre, m.q,
                                ctrl.walk.joints(t_s))


def record_walk(
    runner: TrialRunner,
    genome: npt.NDArray[np.float32],
    deme: int,
    seed: int,
    tail_s: float = DEFAULT_TAIL_S,
) -> WalkRecord:
    """Run one trial of genome on a deme's test and record it; after a fall, tail_s (s) more."""
    if not 0 <= deme < len(runner.tests):
        raise RenderError(f"deme {deme} is outside the ladder 0..{len(runner.tests) - 1}")
    test = runner.tests[deme]
    rec = WalkRecorder(runner.world, runner.cfg, test)
    result = runner.run_trial(genome, test, seed, on_tick=rec)
    world, dt = runner.world, runner.cfg.world.control_dt_s
    if not rec.poses:
        # It fell before the walk, so no tick was recorded: show where the pre-walk phase ended.
        world.restore_snapshot(runner.prewalk(seed).snapshot)
        rec.poses.append(_pose_of(world, 0.0, "fell before the walk", result.total))
    if result.fell:
        last = rec.poses[-1]
        for k in range(1, round(tail_s / dt) + 1):
            world.step_control()  # the last command stays in force while the robot goes down
            pose = _pose_of(world, round(last.time_s + k * dt, 9), "fallen", result.total)
            if not all(math.isfinite(v) for v in pose.base_pos):
                break
            rec.poses.append(pose)
    return WalkRecord(deme, seed, dt, str(runner.cfg.world.urdf), tuple(rec.poses), result)


# --------------------------------------------------------------------------------------------
# Drawing frames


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
        return list(pb.computeViewMatrix(self.eye(x_m), [x_m, 0.0, self.target_height_m], [0.0, 0.0, 1.0]))

    def projection(self) -> list[float]:
        """Projection matrix (near 0.1 m, far 50 m)."""
        return list(pb.computeProjectionMatrixFOV(self.fov_deg, self.width_px / self.height_px, 0.1, 50.0))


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
        c.resetJointStatesMultiDof(self.robot, _JOINTS, [[a] for a in pose.q])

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


@dataclass(frozen=True, slots=True)
class FilmRow:
    """One row of a filmstrip: a recorded walk and its label (deme, generation, score)."""

    record: WalkRecord
    label: str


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
