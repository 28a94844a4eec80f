"""Tests of nmm_envs.render: PyBullet camera, top-down frames, episode plots, MP4 videos."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import warnings
from types import SimpleNamespace

import numpy as np
import pytest

from nmm_envs.render import (
    OBSTACLE_COLOR,
    ROBOT_COLORS,
    EpisodeLog,
    FollowCamera,
    TopDownRenderer,
    VideoRecorder,
    plot_episode,
    render_pybullet_rgb,
)
from nmm_envs.task.scenario import example_a, example_b


def _ideal_state(scenario):
    from nmm_envs.sim.ideal_world import IdealWorld

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the start state is adjusted (reach): expected
        world = IdealWorld(scenario.world_config(), scenario.team_init())
    return world, world.state()


def _moved(state, dx, dy=0.0):
    shift = np.array([dx, dy])
    return dataclasses.replace(
        state,
        ee_pos=state.ee_pos + shift,
        base_pos=state.base_pos + shift,
        axle_pos=state.axle_pos + shift,
        object_pose=state.object_pose + np.array([dx, dy, 0.0]),
    )


# -- PyBullet camera ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pb_world():
    from nmm_envs.sim.pybullet_world import PyBulletWorld

    sc = example_a()
    with pytest.warns(UserWarning, match="initial state adjusted"):
        world = PyBulletWorld(sc.world_config(), sc.team_init())
    state = world.step(np.zeros((3, 2)), np.zeros((3, 2)))
    yield world, state
    world.close()


def _robot_bodies(client):
    return [
        b for b in range(client.getNumBodies()) if client.getBodyInfo(b)[1] == b"nmm"
    ]


def test_camera_shape_and_content(pb_world):
    world, state = pb_world
    c = world.client
    target = state.base_pos.mean(axis=0)
    img = render_pybullet_rgb(c, target, width=160, height=120, distance=3.5)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    assert img.std() > 10  # not a blank image
    # the same picture through a raw client id
    raw = render_pybullet_rgb(c._client, target, width=160, height=120, distance=3.5)
    np.testing.assert_array_equal(raw, img)

    # move robot 0 away: the pixels where it stood change
    body = _robot_bodies(c)[0]
    pos, orn = c.getBasePositionAndOrientation(body)
    try:
        c.resetBasePositionAndOrientation(body, [pos[0], pos[1] + 30.0, pos[2]], orn)
        img2 = render_pybullet_rgb(c, target, width=160, height=120, distance=3.5)
    finally:
        c.resetBasePositionAndOrientation(body, pos, orn)
    changed = np.abs(img.astype(int) - img2.astype(int)).sum(axis=2) > 30
    assert changed.mean() > 0.005
    # and the robot's own colour (blue body) is among the changed pixels
    blue = (img[..., 2] > 150) & (img[..., 0] < 90) & (img[..., 1] < 120)
    assert (blue & changed).sum() > 10


def test_camera_rejects_bad_arguments(pb_world):
    world, _ = pb_world
    with pytest.raises(ValueError, match="renderer"):
        render_pybullet_rgb(world.client, [0, 0], 32, 32, renderer="raytracer")
    with pytest.raises(ValueError, match="width"):
        render_pybullet_rgb(world.client, [0, 0], 0, 32)
    with pytest.raises(ValueError, match="target_xy"):
        render_pybullet_rgb(world.client, [0, np.nan], 32, 32)


def test_follow_camera_smoothing(pb_world):
    cam = FollowCamera(64, 48, smoothing=0.5)
    s0 = SimpleNamespace(ee_pos=np.zeros((2, 2)), base_pos=np.zeros((2, 2)))
    s1 = SimpleNamespace(ee_pos=np.full((2, 2), 2.0), base_pos=np.full((2, 2), 2.0))
    np.testing.assert_allclose(cam.update(s1), [2.0, 2.0])  # first update jumps
    np.testing.assert_allclose(cam.update(s0), [1.0, 1.0])  # then half the way
    cam.reset()
    assert cam.target is None
    world, state = pb_world
    img = cam.render(world.client, state)
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8
    with pytest.raises(ValueError, match="smoothing"):
        FollowCamera(smoothing=0.0)


# -- top-down frames ---------------------------------------------------------------------------
def test_topdown_shape_and_motion():
    sc = example_b()
    _, state = _ideal_state(sc)
    r = TopDownRenderer(sc, 320, 240, window=(-1.0, 7.0, -3.0, 3.0), trail=0)
    a = r.render(state)
    assert a.shape == (240, 320, 3) and a.dtype == np.uint8
    b = r.render(_moved(state, 1.0))
    assert b.shape == a.shape
    assert (np.abs(a.astype(int) - b.astype(int)).sum(axis=2) > 0).mean() > 0.01
    again = r.render(state)  # blitting leaves nothing of the previous frame behind
    np.testing.assert_array_equal(again, a)
    with_refs = r.render(state, ee_ref=state.ee_pos + 0.3, base_ref=state.base_pos + 0.3)
    assert not np.array_equal(with_refs, a)
    # the EE disc of robot 0 is drawn in its colour where world_to_pixel says
    row, col = np.round(r.world_to_pixel(state.ee_pos[0])).astype(int)
    np.testing.assert_allclose(a[row, col], np.array(ROBOT_COLORS[0]) * 255, atol=40)
    r.close()


def test_topdown_obstacle_pixels():
    sc = example_b()
    _, state = _ideal_state(sc)
    colour = np.round(np.array(OBSTACLE_COLOR) * 255)
    for window in ((-1.0, 7.0, -3.0, 3.0), None):
        r = TopDownRenderer(sc, 320, 240, window=window)
        frame = r.render(state)
        for ob in sc.obstacles:
            row, col = np.round(r.world_to_pixel(ob.center)).astype(int)
            patch = frame[row - 2 : row + 3, col - 2 : col + 3].reshape(-1, 3)  # a grid line
            np.testing.assert_allclose(np.median(patch, axis=0), colour, atol=2)  # may cross
        row, col = np.round(r.world_to_pixel([3.6, 0.4])).astype(int)  # between them: free
        assert np.abs(frame[row, col] - colour).max() > 50
    # a following view that is centred on the obstacle also shows it
    r = TopDownRenderer(sc, 200, 150, window=4.0, smoothing=1.0)
    on = _moved(state, 3.6 - float(np.concatenate([state.ee_pos, state.base_pos]).mean(0)[0]),
                1.8 - float(np.concatenate([state.ee_pos, state.base_pos]).mean(0)[1]))
    frame = r.render(on)
    assert frame.shape == (150, 200, 3)
    row, col = np.round(r.world_to_pixel(sc.obstacles[0].center + [0.5, 0.0])).astype(int)
    np.testing.assert_allclose(frame[row, col], colour, atol=2)


def test_topdown_follow_and_trails():
    sc = example_a()
    world, state = _ideal_state(sc)
    r = TopDownRenderer(sc, 240, 180, window=5.0, trail=50)
    frames = []
    for _ in range(5):
        state = world.step(np.full((3, 2), [1.0, 0.0]), np.full((3, 2), [1.0, 0.0]))
        frames.append(r.render(state))
    assert all(f.shape == (180, 240, 3) for f in frames)
    assert not np.array_equal(frames[0], frames[-1])
    r.reset()
    with pytest.raises(ValueError, match="robots"):
        r.render(dataclasses.replace(state, ee_pos=np.zeros((2, 2))))
    with pytest.raises(ValueError, match="window"):
        TopDownRenderer(sc, window=-1.0)


# -- episode log and plot ----------------------------------------------------------------------
def test_episode_log_and_plot(tmp_path):
    import matplotlib.image as mpimg

    sc = example_b()
    world, state = _ideal_state(sc)
    log = EpisodeLog()
    log.append(state)
    for k in range(20):
        state = world.step(np.full((3, 2), [0.5, 0.0]), np.full((3, 2), [0.5, 0.0]))
        refs = (state.ee_pos, state.base_pos) if k % 2 else (None, None)
        log.append(state, *refs)
    with pytest.raises(ValueError, match="ee_ref"):
        log.append(state, ee_ref=np.zeros((2, 2)))
    arr = log.as_arrays()
    assert len(arr) == 21
    assert arr.t.shape == (21,) and arr.ee_pos.shape == (21, 3, 2)
    assert arr.object_pose.shape == (21, 3) and arr.heading.shape == (21, 3)
    assert arr.arm_angles.shape == (21, 3, 2) and arr.ee_ref.shape == (21, 3, 2)
    assert np.isnan(arr.ee_ref[0]).all() and np.isfinite(arr.ee_ref[2]).all()
    path = tmp_path / "log.npz"
    arr.save(path)
    back = EpisodeLog.load(path)
    np.testing.assert_array_equal(back.base_pos, arr.base_pos)
    assert back.base_ref is not None
    arr.append(state)  # appending to an array log goes on recording
    assert len(arr.as_arrays()) == 22

    png = plot_episode(log, sc, tmp_path / "episode.png", title="test", snapshots=3)
    assert png.stat().st_size > 10_000
    img = mpimg.imread(png)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 500
    assert img[..., :3].std() > 0.05
    with pytest.raises(ValueError, match="empty"):
        EpisodeLog().as_arrays()


# -- video -------------------------------------------------------------------------------------
def test_video_recorder(tmp_path):
    iio = pytest.importorskip("imageio.v3")
    path = tmp_path / "clip.mp4"
    rng = np.random.default_rng(0)
    with VideoRecorder(path, fps=10) as rec:
        for _ in range(6):
            rec.add_frame(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
        with pytest.raises(ValueError, match="same size"):
            rec.add_frame(np.zeros((50, 64, 3), np.uint8))
        with pytest.raises(ValueError, match="uint8"):
            rec.add_frame(np.zeros((48, 64, 3)))
        with pytest.raises(ValueError, match="shape"):
            rec.add_frame(np.zeros((48, 64), np.uint8))
    rec.close()  # idempotent
    assert rec.closed and rec.frames_written == 6
    with pytest.raises(RuntimeError, match="closed"):
        rec.add_frame(np.zeros((48, 64, 3), np.uint8))
    frames = list(iio.imiter(path, plugin="FFMPEG"))
    assert len(frames) == 6 and frames[0].shape == (48, 64, 3)

    odd = tmp_path / "odd.mp4"  # odd sizes are padded to even ones
    with VideoRecorder(odd, fps=5) as rec:
        for _ in range(3):
            rec.add_frame(np.zeros((33, 45, 4), np.uint8))
    frames = list(iio.imiter(odd, plugin="FFMPEG"))
    assert len(frames) == 3 and frames[0].shape == (34, 46, 3)
    with pytest.raises(ValueError, match="fps"):
        VideoRecorder(tmp_path / "x.mp4", fps=0)


def test_video_needs_imageio(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "imageio", None)
    monkeypatch.setitem(sys.modules, "imageio.v2", None)
    with pytest.raises(ImportError, match=r'pip install "nmm_envs\[video\]"'):
        VideoRecorder(tmp_path / "x.mp4")


def test_import_is_light():
    code = (
        "import sys, nmm_envs; heavy = ('matplotlib', 'imageio', 'pybullet'); "
        "before = {m for m in heavy if m in sys.modules}; import nmm_envs.render; "
        "print(sorted({m for m in heavy if m in sys.modules} - before))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
