"""The web viewer (pipeline.viewer): the browser camera <-> our cameras, a render at a training camera's browser
pose is that camera's image, the address checks, the server's life, and one real browser (slow; skipped without
Chromium)."""

from __future__ import annotations

import os
import shutil
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from cli.main import main
from geometry import InputError
from pipeline.evaluate import evaluate, load_run
from pipeline.metrics import mse, mse_to_psnr
from pipeline.train import TrainConfig, train

viser = pytest.importorskip("viser", reason="the viewer needs viser (pip install viser; make venv installs it)")

from pipeline.viewer import (  # noqa: E402
    BrowserCamera,
    Viewer,
    ViewSettings,
    _ClientState,
    check_address,
    layer_renderers,
    open_viewer,
    render_image,
    viewer_layers,
)


@pytest.fixture(scope="module")
def trained(synthetic_scene, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("view") / "run"
    train(TrainConfig(data=str(synthetic_scene), model="fast", preset="small", steps=30), run, show_progress=False)
    return run


def test_rendering_at_a_training_cameras_browser_pose_gives_that_cameras_image(trained):
    """The test camera -> viser's (pose, vertical fov, aspect) -> our pinhole again: the render scores the PSNR
    that eval scores for that view (8-bit rounding moves it by ~1e-4 dB)."""
    metrics = evaluate(trained, "test", show_progress=False)
    loaded = load_run(trained)
    data = loaded.dataset.split("test")
    for i, entry in enumerate(metrics["per_image"]):
        camera = BrowserCamera.of_training_camera(data.cameras, i)
        image = render_image(loaded, layer_renderers(loaded)["full"], camera, int(data.cameras.width[i]),
                             ViewSettings())
        psnr = mse_to_psnr(mse(torch.from_numpy(image.astype(np.float32) / 255), data.colors(i, loaded.dataset.background)))
        assert psnr == pytest.approx(entry["psnr"], abs=0.01), data.names[i]


def test_the_browser_camera_round_trips_a_training_camera(trained):
    data = load_run(trained).dataset.split("train")
    camera = BrowserCamera.of_training_camera(data.cameras, 3)
    again = camera.cameras(int(data.cameras.width[3]))
    torch.testing.assert_close(again.c2w[0], data.cameras.c2w[3], atol=1e-5, rtol=0)
    torch.testing.assert_close(again.K[0], data.cameras.K[3], atol=1e-4, rtol=0)
    half = camera.cameras(int(data.cameras.width[3]) // 2)  # the preview: the same view, half the pixels
    assert int(half.width[0]) * 2 == int(data.cameras.width[3])
    torch.testing.assert_close(half.K[0, 0, 0] * 2, data.cameras.K[3, 0, 0], atol=1e-3, rtol=0)


def test_the_viewer_binds_this_machine_unless_told_and_refuses_a_busy_port():
    assert check_address("127.0.0.1", 0, False) > 0
    with pytest.raises(InputError, match="--allow-remote"):
        check_address("0.0.0.0", 8080, False)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(InputError, match=f"--port {port} on 127.0.0.1 is in use.*--port 0"):
            check_address("127.0.0.1", port, False)


def test_view_refuses_bad_input_with_one_line(trained, tmp_path, capsys):
    half = tmp_path / "half"
    half.mkdir()
    shutil.copy(trained / "config.json", half / "config.json")  # a run that never saved a checkpoint
    cases = [([str(tmp_path), "--port", "0"], "is not a training run"), ([str(half), "--port", "0"], "has no checkpoint.pt"),
             ([str(trained), "--host", "0.0.0.0"], "--allow-remote"), ([str(trained), "--port", "70000"], "--port")]
    for arguments, message in cases:
        assert main(["view", *arguments]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (arguments, err)


def test_the_viewer_serves_and_stops(trained):
    loaded = load_run(trained)
    viewer = Viewer(loaded, port=0)
    try:
        assert viewer.port > 0 and viewer.url.endswith(f":{viewer.port}")
        with socket.create_connection(("127.0.0.1", viewer.port), timeout=5):
            pass  # something listens there
        assert viewer_layers(loaded) == ("full",)
    finally:
        viewer.stop()


class _FakeClient:
    """What the render loop uses of a viser client: an id and a scene that takes background images."""

    def __init__(self):
        self.client_id, self.images = 1, []
        self.scene = self

    def set_background_image(self, image, **_) -> None:
        self.images.append(image)


def _count_full_renders(loaded, lock, wait: float) -> int:
    """Full renders of a resting camera in ``wait`` seconds after the first, through the real render loop."""
    import threading

    viewer = Viewer(loaded, port=0, lock=lock, refresh_share=0.5)
    client = _FakeClient()
    state = viewer.clients[client.client_id] = _ClientState()
    state.camera = BrowserCamera.of_training_camera(loaded.dataset.split("train").cameras, 0)
    state.version = 1
    state.wake.set()
    loop = threading.Thread(target=viewer._render_loop, args=(client, state), daemon=True)
    loop.start()
    try:
        deadline = time.monotonic() + 30
        while state.shown != (1, "full"):
            assert time.monotonic() < deadline, "no full render within 30 s"
            time.sleep(0.01)
        time.sleep(wait)
        return len(client.images) - 2  # less the preview and the first full render
    finally:
        viewer.stop()
        loop.join(timeout=5)


def test_during_training_a_resting_camera_is_rendered_again_within_its_share(trained):
    """With the trainer's lock (train --view) the image of a camera that does not move is rendered again from the
    latest weights, at most as often as keeps rendering to refresh_share of the time; a finished run's viewer
    renders it once."""
    import threading

    loaded = load_run(trained)
    again = _count_full_renders(loaded, threading.Lock(), wait=3.0)
    # a render of s seconds waits s (1 - share) / share = s before the next; the loop looks every 0.5 s at most
    assert 1 <= again <= 3.0 / 0.5 + 1
    assert _count_full_renders(loaded, None, wait=1.5) == 0


def test_training_with_the_viewer_runs_and_stops_it(synthetic_scene, tmp_path):
    seen = []
    summary = train(TrainConfig(data=str(synthetic_scene), model="fast", preset="small", steps=5), tmp_path / "run",
                    show_progress=False, view={"port": 0, "announce": seen.append})
    assert summary["step"] == 5 and len(seen) == 1 and seen[0].startswith("http://127.0.0.1:")
    port = int(seen[0].rsplit(":", 1)[1])
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", port))  # free again: the viewer stopped with training


# -- a real browser ------------------------------------------------------------------------------------------------

def _browser():
    """Headless Chromium through selenium, or a reason to skip."""
    try:
        from selenium import webdriver
    except ImportError:
        pytest.skip("selenium is not installed (make venv installs it)")
    binary = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if binary is None or driver is None:
        pytest.skip("no Chromium with chromedriver (Debian: apt-get install chromium chromium-driver)")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = binary
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=800,600",
                 "--use-gl=swiftshader", "--enable-unsafe-swiftshader"):
        options.add_argument(flag)
    return webdriver.Chrome(service=Service(driver), options=options)


def _screenshot(browser) -> np.ndarray:
    import imageio.v3 as iio

    return iio.imread(browser.get_screenshot_as_png())[..., :3].astype(np.float32)


@pytest.mark.slow
def test_a_browser_sees_the_render_and_the_time_slider_changes_it(tmp_path):
    from pipeline.data.synthetic import SyntheticConfig, make_synthetic_dataset

    browser = _browser()
    data, run = tmp_path / "video", tmp_path / "run"
    make_synthetic_dataset(SyntheticConfig(num_frames=12, width=64, height=48, supersample=1), data,
                           show_progress=False)
    train(TrainConfig(data=str(data), model="fastdyn", preset="small", steps=60), run, show_progress=False)
    viewer = open_viewer(run, port=0)
    try:
        browser.get(viewer.url)
        deadline = time.monotonic() + 40
        while not any(state.last.get("full") for state in viewer.clients.values()):
            assert time.monotonic() < deadline, "no full render reached the browser within 40 s"
            time.sleep(0.5)
        browser.find_element("tag name", "canvas")
        time.sleep(1.0)  # the background image reaches the canvas
        first = _screenshot(browser)
        assert first.std() > 5, "the page is blank"
        viewer.gui_time.value = 1.0  # what the slider does when dragged
        deadline = time.monotonic() + 40
        while any(state.shown != (state.version, "full") for state in viewer.clients.values()):
            assert time.monotonic() < deadline, "no full render of the new time within 40 s"
            time.sleep(0.5)
        time.sleep(1.0)
        second = _screenshot(browser)
        changed = float((np.abs(second - first).max(-1) > 30).mean())  # the moving sphere moved: some pixels
        assert changed > 1e-3, f"moving the time slider left the picture as it was ({changed:.2%} of pixels changed)"
        if os.environ.get("VIDNERF_KEEP_SCREENSHOTS"):
            import imageio.v3 as iio

            for name, shot in (("first", first), ("second", second)):
                iio.imwrite(Path(os.environ["VIDNERF_KEEP_SCREENSHOTS"]) / f"viewer_{name}.png", shot.astype(np.uint8))
    finally:
        browser.quit()
        viewer.stop()
