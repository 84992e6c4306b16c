"""Rendering (worker/walk_record.py, render.py, picture.py): records reproduce the stored trial, frames
show the robot from the side, files are right."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from demewalk.common.deme_tests import ladder
from demewalk.common.schedule import Schedule
from demewalk.master.export import demes_with_best, pick_best, pick_run
from demewalk.worker import picture
from demewalk.worker.picture import Camera, FilmRow, RenderError, write_animation
from demewalk.worker.render import (
    Scene,
    animation_frames,
    annotate,
    filmstrip,
    filmstrip_size,
    frame_indices,
    wrap_text,
)
from demewalk.worker.trial import TrialRunner
from demewalk.worker.walk_record import network_label, record_walk
from tests import viz_fixtures as vf
from tests.viz_fixtures import assert_clean_failure, changed_mask, pixel_std, run_cli

tiny_db, tiny_store = vf.tiny_db, vf.tiny_store
CAM = Camera(160, 120)


@pytest.fixture(scope="module")
def bests(tiny_store):
    run = pick_run(tiny_store, None)
    return [pick_best(tiny_store, run, d) for d in demes_with_best(tiny_store, run)]


@pytest.fixture(scope="module")
def runner(bests):
    with TrialRunner(bests[0].config) as r:
        yield r


@pytest.fixture(scope="module")
def records(runner, bests):
    return [record_walk(runner, b.genome, b.evaluation.deme, b.first_seed) for b in bests]


@pytest.fixture(scope="module")
def scene(bests):
    with Scene(bests[0].config.world.urdf) as s:
        yield s


def test_a_record_reproduces_the_stored_trial(bests, records):
    for b, rec in zip(bests, records, strict=True):
        stored = b.evaluation.trials[0]
        assert rec.result.total == stored.total and rec.result.time_survived_s == stored.time_survived_s
        # The score shown on the last walking frame is the trial's total.
        walking = [p for p in rec.poses if p.network not in ("fallen", "fell before the walk")]
        if walking:
            assert walking[-1].score == pytest.approx(stored.total, rel=1e-9, abs=1e-9)
            # One pose per 10 ms tick from the walk's start to its end or fall.
            assert len(walking) == round(stored.time_survived_s / rec.control_dt_s) + 1
            assert walking[0].time_s == 0.0
        if stored.fell:
            assert rec.poses[-1].network in ("fallen", "fell before the walk")


def test_recording_does_not_disturb_the_trial(runner, bests):
    b = bests[-1]
    test = runner.tests[b.evaluation.deme]
    plain = runner.run_trial(b.genome, test, b.first_seed)
    recorded = record_walk(runner, b.genome, b.evaluation.deme, b.first_seed).result
    assert plain == recorded


def test_network_labels_follow_the_schedule(bests):
    cfg = bests[0].config
    sched, tests = Schedule(cfg.trajectory), ladder(cfg)
    last = tests[-1]  # a balance deme: never inhibited
    assert network_label(sched, last, -0.1) == "balance"
    assert network_label(sched, last, 0.05) == "step-off 0"
    assert network_label(sched, last, 0.45) == "walk-right 4"
    assert network_label(sched, last, 1.05) == "walk-left 10"
    assert network_label(sched, last, 1.65) == "walk-right 10"
    assert network_label(sched, last, 3.35) == "walk-right 21"
    assert network_label(sched, last, 3.5) == "balance"
    assert network_label(sched, tests[0], 0.35) == "step-off 3"
    assert network_label(sched, tests[0], tests[0].control_end_s) == "inhibited"


def test_frames_are_sized_and_show_the_robot_from_the_side(scene, records):
    pose = records[-1].poses[0]
    frame = scene.frame(CAM, pose)
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    assert pixel_std(frame) > 10.0
    away = replace(pose, base_pos=(pose.base_pos[0] + 100.0, pose.base_pos[1], pose.base_pos[2]))
    scene.set_pose(away)
    empty = scene.image(CAM, pose.base_pos[0])  # same camera, robot gone
    mask = changed_mask(frame, empty)
    rows, cols = np.nonzero(mask)
    assert mask.sum() > 0.02 * mask.size, "the robot covers a visible part of the frame"
    # The robot stands in the middle of the frame and is seen whole: tall, narrow (a side view).
    assert abs(cols.mean() - 80) < 16
    assert rows.max() - rows.min() > 0.45 * 120
    assert rows.max() - rows.min() > 1.5 * (cols.max() - cols.min())
    # Outside the middle nothing changed.
    assert not mask[:, :30].any() and not mask[:, -30:].any()


def test_the_camera_follows_the_torso(scene, records):
    pose = records[-1].poses[0]
    for dx in (0.0, 1.5):
        moved = replace(pose, base_pos=(pose.base_pos[0] + dx, pose.base_pos[1], pose.base_pos[2]))
        frame = scene.frame(CAM, moved)
        scene.set_pose(replace(moved, base_pos=(moved.base_pos[0] + 100.0, 0.0, moved.base_pos[2])))
        cols = np.nonzero(changed_mask(frame, scene.image(CAM, moved.base_pos[0])))[1]
        assert abs(cols.mean() - 80) < 16, dx


def test_frame_indices_cover_the_record():
    assert frame_indices(101, 5) == [0, 25, 50, 75, 100]
    assert frame_indices(3, 1) == [2]
    assert frame_indices(1, 3) == [0, 0, 0]
    with pytest.raises(RenderError):
        frame_indices(10, 0)


def test_wrapped_text_keeps_every_word_in_rows_that_fit():
    assert wrap_text("aa bb cc dd", len, 5) == ["aa bb", "cc dd"]
    assert wrap_text("aaaaaaa bb", len, 5) == ["aaaaaaa", "bb"]  # a word wider than the row keeps one
    assert wrap_text("  ", len, 5) == [""]


def test_a_footer_longer_than_the_frame_wraps_instead_of_being_cut():
    blank = np.full((120, 160, 3), 255, np.uint8)
    short = np.asarray(annotate(blank, [], footer="walker.json"))
    long = np.asarray(annotate(blank, [], footer="walker.json on deme 18 (whole task) [run ladder-r6, "
                                                 "generation 433, archive ladder-r6.dwa]"))

    def band_rows(px: np.ndarray) -> int:  # rows darkened by the footer's band, from the bottom up
        dark = (px[:, :, 0] < 200).any(axis=1)
        return int(np.argmin(dark[::-1]))

    assert 0 < band_rows(short) < band_rows(long) < 120
    assert band_rows(long) >= 3 * band_rows(short) - 4, "the long footer takes three rows or more"


def test_filmstrip_has_a_labelled_row_per_walk(records):
    rows = [FilmRow(r, f"deme {r.deme}") for r in records[-2:]]
    calls: list[tuple[int, int]] = []
    sheet = filmstrip(rows, CAM, 3, progress=lambda d, t: calls.append((d, t)))
    assert sheet.size == filmstrip_size(CAM, 2, 3) == (3 * 160 + 2 * 2, 2 * (14 + 120) + 2)
    assert calls[-1] == (6, 6) and len(calls) == 6
    px = np.asarray(sheet)
    for r in range(2):
        y0 = r * (14 + 120 + 2)
        band = px[y0: y0 + 14, :200]
        assert (band < 100).any(), "the label is written in dark text"
        for k in range(3):
            tile = px[y0 + 14: y0 + 134, k * 162: k * 162 + 160]
            assert pixel_std(tile) > 10.0


def test_animation_plays_at_real_speed_with_its_overlay(records, scene, tmp_path: Path):
    rec = records[-1]
    frames, ms = animation_frames(rec, CAM, 0.04, title="deme x")
    assert ms == 40 and len(frames) == math.ceil(len(rec.poses) / 4)
    raw = scene.frame(CAM, rec.poses[0])
    shown = np.asarray(frames[0])
    assert changed_mask(shown[:20, :80], raw[:20, :80]).any(), "time, network and score are on the frame"
    out = write_animation(frames, tmp_path / "walk.gif", ms)
    gif = Image.open(out)
    assert gif.n_frames == len(frames) and gif.size == (160, 120)
    durations = []
    for i in range(gif.n_frames):
        gif.seek(i)
        durations.append(gif.info["duration"])
    assert durations[:-1] == [40] * (len(frames) - 1) and durations[-1] == picture.HOLD_LAST_MS
    assert animation_frames(rec, CAM, 0.05)[1] == 50


def test_mp4_without_an_encoder_says_to_use_gif(monkeypatch, tmp_path: Path):
    monkeypatch.setattr(picture, "mp4_encoder", lambda: None)
    with pytest.raises(RenderError, match=r"\.gif"):
        picture.check_animation_path(tmp_path / "walk.mp4")
    with pytest.raises(RenderError, match=r"\.gif"):
        picture.check_animation_path(tmp_path / "walk.avi")


def test_cli_filmstrip_and_its_errors(tiny_db, tiny_store, tmp_path: Path):
    run = pick_run(tiny_store, None)
    have = demes_with_best(tiny_store, run)
    out = tmp_path / "strip.png"
    res = run_cli("filmstrip", tiny_db, "--deme", have[0], "--deme", have[-1], "--frames", 2,
                  "--width", 160, "--height", 120, "--out", out)
    assert res.code == 0, res.err
    assert Image.open(out).size == filmstrip_size(CAM, 2, 2)
    assert "filmstrip: frames 4/4" in res.err
    nobody = run.config().evolution.n_demes - 1
    assert nobody not in have
    assert_clean_failure(run_cli("filmstrip", tiny_db, "--deme", nobody, "--out", out),
                         f"deme {nobody} has no stored best; demes with a best: {have[0]}-{have[-1]}")
    assert_clean_failure(run_cli("filmstrip", tiny_db, "--out", tmp_path / "strip.bmp"), ".png")


def test_cli_animate_and_its_errors(tiny_db, tiny_store, tmp_path: Path, monkeypatch):
    run = pick_run(tiny_store, None)
    deme = demes_with_best(tiny_store, run)[-1]
    out = tmp_path / "walk.gif"
    res = run_cli("animate", tiny_db, "--deme", deme, "--width", 160, "--height", 120, "--out", out)
    assert res.code == 0, res.err
    assert Image.open(out).size == (160, 120) and "animation: frames" in res.err
    monkeypatch.setattr(picture, "mp4_encoder", lambda: None)
    assert_clean_failure(run_cli("animate", tiny_db, "--deme", deme, "--out", tmp_path / "w.mp4"),
                         "ffmpeg", "w.gif")
    assert_clean_failure(run_cli("animate", tiny_db, "--deme", deme, "--generation", 99, "--out", out),
                         "no stored best in generation 99")


def test_cli_replay_without_a_display_points_to_animate(tiny_db, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    assert_clean_failure(run_cli("replay", tiny_db, "--deme", 0), "no display", "demewalk animate")


def test_a_walk_that_differs_from_the_store_is_reported(bests, records):
    from demewalk.master.report import differences

    assert differences(bests, records) == []
    off = replace(records[0], result=records[0].result.model_copy(update={"total": records[0].result.total + 1}))
    (line,) = differences(bests[:1], [off])
    assert line.startswith(f"deme {bests[0].evaluation.deme}: this walk scored")
