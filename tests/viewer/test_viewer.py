"""``fite view``: the scene's arrays and colours against references, path detection, the viser server
driven from Python, the command on a real tiny run (in process and as a process), and a real headless
Chromium moving the frame slider."""

from __future__ import annotations

import argparse
import io
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch

from fite import testing
from fite.errors import ConfigError, DataError, MissingDependencyError
from fite.viewer.scene import (
    COLOR_MODES,
    MeshTrack,
    ViewerScene,
    frame_camera,
    frame_colors,
    normal_colors,
    scene_colors,
    spread_indices,
    to_uint8,
)

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
ATOL_COLOR = 1e-6  # float32 cast of matplotlib's float64 colours
WAIT_S = 60.0  # a loaded 2-core machine: Chromium's start and first software-GL frame take seconds
MIN_STD = 8.0  # grey levels; a blank or single-colour canvas has std ≈ 0
MIN_COLOURS = 24  # distinct colours in the body's part of the picture
MIN_SATURATED = 60  # pixels of the normal-coloured points (the page itself is white and grey)


def _has_viser() -> bool:
    try:
        import viser  # noqa: F401
    except ImportError:
        return False
    return True


needs_viser = pytest.mark.skipif(not _has_viser(), reason="viser is not installed (pip install 'fite[view]')")


# ----------------------------------------------------------------------------------- a tiny run
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A run trained 1 epoch on one tiny subject with 3 test frames (seconds)."""
    from fite import runtime
    from fite.avatar.commands import train as train_command
    from fite.cli import _common_parser

    root = tmp_path_factory.mktemp("view")
    subject = testing.write_point_subject(root / "data" / "a", testing.smpl_like_body(), num_train=4, num_test=3,
                                          seed=1, offset=0.01)
    p = argparse.ArgumentParser(parents=[_common_parser()])
    train_command.add_arguments(p)
    import numba

    n, m = torch.get_num_threads(), numba.get_num_threads()
    runtime.set_threads(1)  # torch and numba, as tests/avatar do
    try:
        assert train_command.run(p.parse_args([str(root / "runs" / "r"), "--subjects", str(subject), "--config",
                                               testing.config_file("avatar"), "--stand-in", "--no-progress",
                                               "--epochs", "1"])) == 0
    finally:
        torch.set_num_threads(n)
        numba.set_num_threads(m)
    return root / "runs" / "r"


def _view_args(argv: list[str]) -> argparse.Namespace:
    """``fite view ARGV`` parsed by the real ``fite`` parser."""
    from fite.cli import build_parser

    return build_parser(only="view").parse_args(["view", *argv])


def _two_frames(rng) -> ViewerScene:
    """Two frames of 30 points with normals and scans, a base, a template and a one-triangle body."""
    x = rng.normal(size=(2, 30, 3)).astype(np.float32) * 0.2
    n = rng.normal(size=(2, 30, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    scans = [x[t] + rng.normal(scale=0.01, size=(30, 3)).astype(np.float32) for t in range(2)]
    tri = np.array([[0, 1, 2]])
    body = MeshTrack([x[t, :3] for t in range(2)], tri)
    return ViewerScene("two frames", ("a", "b"), 10.0, list(x), list(n), scans, list(x + 0.01), list(n), x[0],
                       body).validate()


# ----------------------------------------------------------------------------------- colours, camera
def test_error_colours_are_the_colormap_of_brute_force_nearest_distances(rng) -> None:
    """"error" colours = viridis(clip(d / 2 cm)) with d the brute-force nearest scan distance."""
    import matplotlib

    pts = rng.uniform(-0.03, 0.03, size=(40, 3)).astype(np.float32)
    scan = rng.uniform(-0.03, 0.03, size=(25, 3)).astype(np.float32)
    d = np.sqrt(((pts[:, None].astype(np.float64) - scan[None]) ** 2).sum(-1)).min(1)
    assert d.min() < 0.02 < d.max() or d.max() < 0.02  # the scale is reached and, typically, clipped
    want = matplotlib.colormaps["viridis"](np.clip(d / 0.02, 0.0, 1.0))[:, :3]
    got = frame_colors(pts, None, scan, "error")
    assert got.shape == (40, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=ATOL_COLOR)
    far = frame_colors(pts + 1.0, None, scan, "error")  # every point beyond 2 cm: the top colour
    np.testing.assert_allclose(far, np.broadcast_to(matplotlib.colormaps["viridis"](1.0)[:3], (40, 3)),
                               atol=ATOL_COLOR)


def test_normal_colours_map_unit_normals_to_rgb() -> None:
    """n * 0.5 + 0.5: +X red-ish, −X cyan-ish, +Y green-ish; uint8 rounds."""
    n = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, 0, -1], [0.6, -0.8, 0]], np.float32)
    want = np.array([[1, .5, .5], [0, .5, .5], [.5, 1, .5], [.5, .5, 0], [.8, .1, .5]], np.float32)
    np.testing.assert_allclose(normal_colors(n), want, atol=1e-7)
    np.testing.assert_allclose(frame_colors(np.zeros((5, 3)), n, None, "normals"), want, atol=1e-7)
    assert to_uint8(want).tolist()[0] == [255, 128, 128]
    flat = frame_colors(np.zeros((5, 3)), None, None, "normals")  # no normals: one grey
    assert flat.shape == (5, 3) and np.ptp(flat, axis=0).max() == 0


def test_scene_colours_cover_every_frame_layer_and_mode(rng) -> None:
    scene = _two_frames(rng)
    assert scene.color_modes == COLOR_MODES
    cols = scene_colors(scene)
    assert set(cols) == {"points", "base"} and set(cols["points"]) == set(COLOR_MODES)
    for t in range(2):
        c = cols["points"]["normals"][t]
        assert c.shape == (30, 3) and c.dtype == np.uint8
        np.testing.assert_array_equal(c, to_uint8(scene.normals[t] * 0.5 + 0.5))
        np.testing.assert_array_equal(cols["base"]["error"][t],
                                      to_uint8(frame_colors(scene.base[t], None, scene.scans[t], "error")))
    no_scan = ViewerScene("p", ("a",), 10.0, [scene.points[0]])
    assert no_scan.color_modes == ("flat",)


def test_camera_frames_the_box_from_the_front_with_y_up() -> None:
    """Look at the box centre from +Z (the body's front); the box's height fits the field of view."""
    box = np.array([[-0.3, 0.0, -0.1], [0.3, 1.8, 0.1]])
    pts = [box, box + [0.1, 0, 0]]
    cam = frame_camera(pts)
    np.testing.assert_allclose(cam.look_at, [0.05, 0.9, 0.0])
    np.testing.assert_allclose(cam.up, [0, 1, 0])
    v = cam.position - cam.look_at
    assert v[2] > 0 and v[2] > abs(v[0])  # in front, a little to the side
    half_angle = np.arctan2(0.9, np.linalg.norm(v) - 0.1)
    assert half_angle < np.deg2rad(75) / 2  # the whole height is in the picture
    assert cam.extent == pytest.approx(1.8)


def test_spread_indices_keep_the_ends() -> None:
    np.testing.assert_array_equal(spread_indices(10, 3), [0, 4, 9])  # linspace 0, 4.5, 9 rounded half to even
    np.testing.assert_array_equal(spread_indices(3, None), [0, 1, 2])
    np.testing.assert_array_equal(spread_indices(3, 8), [0, 1, 2])


def test_scene_refuses_layers_of_another_length(rng) -> None:
    from fite.errors import ShapeError

    x = [np.zeros((4, 3), np.float32)] * 2
    with pytest.raises(ShapeError, match="layer 'scans' has 1 frames; expected 2"):
        ViewerScene("s", ("a", "b"), 10.0, x, scans=[x[0]]).validate()
    with pytest.raises(ShapeError, match="one normal per point"):
        ViewerScene("s", ("a", "b"), 10.0, x, normals=[np.zeros((3, 3))] * 2).validate()


# ----------------------------------------------------------------------------------- sources
def test_path_kind_tells_runs_subjects_and_ply_folders_apart(tmp_path, tiny_run) -> None:
    from fite.avatar.io import write_points_ply
    from fite.viewer.sources import path_kind

    assert path_kind(tiny_run) == "run"
    assert path_kind(tiny_run.parents[1] / "data" / "a") == "subject"
    ply = tmp_path / "ply"
    ply.mkdir()
    write_points_ply(ply / "frame-00000.ply", np.zeros((3, 3)), np.ones((3, 3)))
    assert path_kind(ply) == "ply"
    (tmp_path / "empty").mkdir()
    for bad in (tmp_path / "empty", tmp_path / "missing", ply / "frame-00000.ply"):
        with pytest.raises(DataError, match=str(bad)) as e:
            path_kind(bad)
        assert "\n" not in str(e.value)


def test_run_scene_holds_the_prediction_base_template_and_body(tiny_run) -> None:
    """Every frame equals predict()'s output for the test poses; the scans are the test frames'."""
    from fite.avatar.animate import predict
    from fite.avatar.run import RunFolder, find_subject, load_run, test_motion
    from fite.viewer.sources import run_scene

    scene = run_scene(tiny_run)
    cfg, extra, model, feats, datas = load_run(tiny_run)
    sd, g, subj = find_subject(RunFolder(tiny_run), "a", extra, datas, feats, cfg, model)
    poses, transl, _ = test_motion(subj)
    pred, base = predict(model, g, sd, poses, transl), predict(model, g, sd, poses, transl, base=True)
    assert scene.num_frames == 3 and scene.frame_names == ("test/0000", "test/0001", "test/0002")
    assert scene.color_modes == ("normals", "error", "flat")
    for t in range(3):
        assert scene.points[t].shape == pred.x[t].shape == (cfg.num_points, 3)
        np.testing.assert_allclose(scene.points[t], pred.x[t].numpy(), atol=1e-6)
        np.testing.assert_allclose(scene.normals[t], pred.n[t].numpy(), atol=1e-6)
        np.testing.assert_allclose(scene.base[t], base.x[t].numpy(), atol=1e-6)
        scan = subj.read(split="test", index=t, needs=("scan_pc",)).scan_pc
        np.testing.assert_array_equal(scene.scans[t], scan)
        v = sd.body.posed_vertices(poses[t].double()) + transl[t].double()
        np.testing.assert_allclose(scene.body.vertices[t], v.numpy(), atol=1e-5)
    np.testing.assert_array_equal(scene.template, sd.points.numpy())
    assert scene.body.faces_at(0).shape == tuple(sd.body.faces.shape)
    two = run_scene(tiny_run, frames=2, motion="walk")
    assert two.num_frames == 2 and two.scans is None and "error" not in two.color_modes


def test_subject_and_ply_scenes(tmp_path, tiny_run) -> None:
    """A subject's scans split after split; a PLY folder in name order, Poisson meshes left out."""
    from fite.avatar.io import write_points_ply
    from fite.data import Subject
    from fite.viewer.sources import load_scene

    subj = Subject(tiny_run.parents[1] / "data" / "a")
    scene = load_scene(subj.root)
    assert scene.num_frames == 7 and scene.frame_names[0] == "train/0000" and scene.frame_names[-1] == "test/0002"
    np.testing.assert_array_equal(scene.points[4], subj.read("test", 0, needs=("scan_pc",)).scan_pc)
    assert scene.body.vertices[0].shape == (subj.body.num_vertices, 3) and scene.base is None

    ply = tmp_path / "anim"
    ply.mkdir()
    rng = np.random.default_rng(0)
    clouds = [rng.normal(size=(50 + 10 * t, 3)).astype(np.float32) for t in range(3)]
    for t, x in enumerate(clouds):
        write_points_ply(ply / f"frame-{t:05d}.ply", x, x / np.linalg.norm(x, axis=1, keepdims=True))
    from fite.template.io import save_ply

    save_ply(ply / "frame-00000_poisson.ply", clouds[0][:3].astype(np.float64), np.array([[0, 1, 2]]))
    seq = load_scene(ply)
    assert seq.frame_names == ("frame-00000", "frame-00001", "frame-00002") and seq.surface is None
    for t in range(3):
        np.testing.assert_allclose(seq.points[t], clouds[t], atol=1e-7)
        np.testing.assert_allclose(np.linalg.norm(seq.normals[t], axis=1), 1.0, atol=1e-5)
    with pytest.raises(ConfigError, match="--subject and --motion apply to a run folder"):
        load_scene(ply, subject="a")


def test_missing_viser_is_a_missing_dependency_error(monkeypatch, rng) -> None:
    from fite.viewer.app import ViewerApp

    monkeypatch.setitem(sys.modules, "viser", None)  # import viser now raises ImportError
    with pytest.raises(MissingDependencyError, match="pip install viser"):
        ViewerApp(_two_frames(rng), port=0).start()


# ----------------------------------------------------------------------------------- the server
@needs_viser
def test_server_frames_toggles_and_colour_modes(rng) -> None:
    """Driven from Python: the slider moves every layer, the dropdown recolours, toggles hide,
    play advances and wraps, stop ends the server."""
    from fite.viewer.app import ViewerApp

    scene = _two_frames(rng)
    with ViewerApp(scene, port=0) as app:
        assert app.port > 0 and app.frame == 0
        nodes = app.nodes
        assert set(nodes) == {"points", "scan", "base", "template", "body"}
        np.testing.assert_array_equal(nodes["points"].points, scene.points[0])
        np.testing.assert_array_equal(nodes["points"].colors, app.colors["points"]["normals"][0])
        app.gui["frame"].value = 1  # what the browser's slider does
        assert app.frame == 1
        np.testing.assert_array_equal(nodes["points"].points, scene.points[1])
        np.testing.assert_array_equal(nodes["scan"].points, scene.scans[1])
        np.testing.assert_array_equal(nodes["body"].vertices, scene.body.vertices[1])
        app.gui["color"].value = "error"
        np.testing.assert_array_equal(nodes["points"].colors, app.colors["points"]["error"][1])
        np.testing.assert_array_equal(nodes["base"].colors, app.colors["base"]["error"][1])
        app.gui["color"].value = "flat"
        assert len(np.unique(nodes["points"].colors, axis=0)) == 1
        app.gui["color"].value = "error"
        assert not nodes["scan"].visible
        app.gui["show_scan"].value = True
        assert nodes["scan"].visible
        app.gui["show_points"].value = False
        assert not nodes["points"].visible
        app.gui["fps"].value = 50.0
        app.play()
        seen = set()
        deadline = time.monotonic() + 10
        while len(seen) < 2 and time.monotonic() < deadline:
            seen.add(app.frame)
            time.sleep(0.005)
        app.play(False)
        assert seen == {0, 1} and app.gui["play"].label == "Play"
        server = app.server
    assert app.server is None and server is not None


@needs_viser
def test_fite_view_command_on_a_tiny_run(tiny_run) -> None:
    """``fite view RUN --frames 2``: the command's app serves the run's 400 predicted points."""
    from fite.viewer.commands import build_app

    app = build_app(_view_args([str(tiny_run), "--frames", "2", "--port", "0", "--no-browser"]))
    with app:
        assert app.scene.num_frames == 2 and app.nodes["points"].points.shape == (testing.avatar_config().num_points, 3)
        with urllib.request.urlopen(app.url, timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read().lower()


@pytest.mark.slow  # a fresh process imports torch and loads the run: about 10 s on 2 cores
@needs_viser
def test_fite_view_process_serves_until_interrupted(tiny_run) -> None:
    """The real ``fite view`` process prints its address, serves the page and ends on Ctrl-C with 0."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "fite", "view", str(tiny_run), "--port", "0", "--frames", "1",
                             "--no-browser"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        url, lines = None, []
        deadline = time.monotonic() + WAIT_S
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "fite view:" in line and "open http://" in line:
                url = line.split("open ")[1].split()[0]
        assert url is not None, "".join(lines)
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.status == 200
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, "".join(lines) + out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# ----------------------------------------------------------------------------------- a real browser
def _chrome():
    """A headless Chromium under selenium (software WebGL), or a skip saying what is missing."""
    if not _has_viser():
        pytest.skip("viser is not installed (pip install 'fite[view]')")
    if not (CHROMIUM.is_file() or shutil.which("chromium")) or not (CHROMEDRIVER.is_file()
                                                                     or shutil.which("chromedriver")):
        pytest.skip("chromium and chromedriver are not installed (apt-get install chromium chromium-driver)")
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed (pip install selenium)")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM if CHROMIUM.is_file() else shutil.which("chromium"))
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-gl=angle",
              "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--window-size=1100,750",
              "--hide-scrollbars", "--mute-audio"):
        opts.add_argument(a)
    driver_path = str(CHROMEDRIVER if CHROMEDRIVER.is_file() else shutil.which("chromedriver"))
    return webdriver.Chrome(options=opts, service=Service(driver_path))


def _wait(what: str, check, timeout: float = WAIT_S):
    """Poll ``check()`` until it returns a truthy value; fail naming ``what`` after ``timeout``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = check()
        if got:
            return got
        time.sleep(0.2)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")


def _centre_pixels(driver) -> np.ndarray:
    """(H, W, 3) uint8 of the middle of the page's 3-D canvas, where the camera puts the body."""
    from PIL import Image
    from selenium.webdriver.common.by import By

    canvas = max(driver.find_elements(By.TAG_NAME, "canvas"), key=lambda c: c.size["width"] * c.size["height"])
    img = np.asarray(Image.open(io.BytesIO(canvas.screenshot_as_png)).convert("RGB"))
    h, w = img.shape[:2]
    return img[h // 5: h - h // 5, w // 4: w - w // 4]


def _drawn(driver) -> tuple[np.ndarray] | None:
    """(the canvas's middle,) once the points are drawn there (enough saturated pixels), else None."""
    px = _centre_pixels(driver)
    return (px,) if _picture_stats(px)[2] >= MIN_SATURATED else None


def _picture_stats(px: np.ndarray) -> tuple[float, int, int]:
    """(grey-level std, distinct colours, saturated pixels) of a picture."""
    flat = px.reshape(-1, 3).astype(np.int32)
    saturated = int(((flat.max(1) - flat.min(1)) > 40).sum())
    return float(px.std()), len(np.unique(flat, axis=0)), saturated


def test_browser_moves_the_frame_slider(tiny_run, tmp_path) -> None:
    """Headless Chromium on ``fite view RUN``: it connects, the page shows the 3-frame slider and a
    picture of the points, ArrowRight on the slider moves the server to frame 1 and the points change
    in the scene and on screen."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    from fite.viewer.commands import build_app

    app = build_app(_view_args([str(tiny_run), "--port", "0", "--no-browser"]))
    driver = _chrome()
    try:
        with app:
            n = testing.avatar_config().num_points
            assert app.nodes["points"].points.shape == (n, 3) and app.scene.num_frames == 3
            driver.get(app.url)
            _wait("the browser to connect", lambda: app.server.get_clients())
            slider = _wait("the frame slider", lambda: driver.find_elements(By.CSS_SELECTOR, '[role="slider"]'))[0]
            assert (slider.get_attribute("aria-valuenow"), slider.get_attribute("aria-valuemax")) == ("0", "2")
            assert "test/0000" in driver.find_element(By.TAG_NAME, "body").text
            driver.execute_script(  # the software-GL notice would cover part of the picture
                "document.querySelectorAll('.mantine-Notification-root, .mantine-Notifications-notification')"
                ".forEach(e => e.remove())")
            (before,) = _wait("a picture of the points", lambda: _drawn(driver))
            std, colours, saturated = _picture_stats(before)
            assert std > MIN_STD and colours > MIN_COLOURS, (std, colours, saturated)
            driver.save_screenshot(str(tmp_path / "frame0.png"))

            shown = app.nodes["points"].points.copy()
            driver.execute_script("arguments[0].focus()", slider)
            slider.send_keys(Keys.ARROW_RIGHT)
            _wait("the server to reach frame 1", lambda: app.frame == 1)
            assert slider.get_attribute("aria-valuenow") == "1"
            now = app.nodes["points"].points
            assert now.shape == (n, 3) and not np.allclose(now, shown)
            np.testing.assert_array_equal(now, app.scene.points[1])
            _wait("the frame name on the page", lambda: "test/0001" in driver.find_element(By.TAG_NAME, "body").text)
            _wait("the picture to change", lambda: np.abs(_centre_pixels(driver).astype(int) - before).mean() > 0.5)
            if os.environ.get("FITE_VIEWER_SCREENSHOT"):  # how docs/img/viewer_screenshot.png is made
                app.gui["color"].value = "error"
                app.gui["show_body"].value = True
                time.sleep(3.0)  # software GL redraws in well under a second
                driver.save_screenshot(os.environ["FITE_VIEWER_SCREENSHOT"])
    finally:
        driver.quit()


def test_point_spacing_is_the_mean_nearest_neighbour_distance() -> None:
    """A 1 cm grid: every point's nearest other point is 1 cm away."""
    from fite.viewer.app import point_spacing

    g = np.stack(np.meshgrid(*[np.arange(5) * 0.01] * 3, indexing="ij"), -1).reshape(-1, 3)
    assert point_spacing(g) == pytest.approx(0.01)
    assert point_spacing(g[:1]) == 0.0
