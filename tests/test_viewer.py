"""The web viewer (pipeline.viewer): the browser camera <-> our cameras, a render at a training camera's browser
pose is that camera's image, the address checks, the server's life, and one real browser (slow; skipped without
Chromium)."""

from __future__ import annotations

import os
import shutil
import socket
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from cli.main import main
from geometry import InputError
from pipeline.evaluate import evaluate
from pipeline.loaded_run import load_run
from pipeline.metrics import mse, mse_to_psnr
from pipeline.train import TrainConfig, train

viser = pytest.importorskip("viser", reason="the viewer needs viser (pip install viser; make venv installs it)")

from pipeline.pacing import FairLock, RenderBudget, live_width  # noqa: E402
from pipeline.view_render import BrowserCamera, ViewSettings, layer_renderers, render_image, viewer_layers  # noqa: E402
from pipeline.viewer import Viewer, _ClientState, check_address, open_viewer  # noqa: E402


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


def _resting_camera(viewer, loaded):
    """A client whose camera rests at the first training camera, and the real render loop started for it."""
    import threading

    client = _FakeClient()
    state = viewer.clients[client.client_id] = _ClientState()
    state.camera = BrowserCamera.of_training_camera(loaded.dataset.split("train").cameras, 0)
    state.version = 1
    state.wake.set()
    loop = threading.Thread(target=viewer._render_loop, args=(client, state), daemon=True)
    loop.start()
    return client, state, loop


class _CountingBudget(RenderBudget):
    """A render budget that also adds up the lock-held seconds of every chunk, as the trainer sees them."""

    def __init__(self, share: float, burst: float):
        super().__init__(share, burst)
        self.spent = 0.0

    def spend(self, seconds: float) -> None:
        self.spent += seconds
        super().spend(seconds)


def _train_beside_the_viewer(loaded, budget: _CountingBudget, seconds: float, step_seconds: float = 0.02) -> dict:
    """The real render loop of a resting camera beside a stand-in trainer that holds the lock for
    ``step_seconds`` at a time, as ``train --view`` does, for ``seconds``; what each side got."""
    lock = FairLock()
    viewer = Viewer(loaded, port=0, lock=lock, share=budget.share)
    viewer.budget, viewer.chunk = budget, 256  # several chunks an image: the budget is kept between them
    viewer.settings = replace(viewer.settings, preview_width=16)
    steps, start = 0, time.perf_counter()
    client, state, loop = _resting_camera(viewer, loaded)
    try:
        while time.perf_counter() - start < seconds:
            with lock:
                time.sleep(step_seconds)
            steps += 1
        elapsed = time.perf_counter() - start
    finally:
        viewer.stop()
        loop.join(timeout=5)
    return {"elapsed": elapsed, "steps": steps, "render_seconds": budget.spent, "images": len(client.images),
            "widths": [image.shape[1] for image in client.images]}


def test_during_training_the_viewer_keeps_to_its_share_and_renders_the_resting_camera_again(trained):
    """Beside a trainer that holds the lock almost all the time, the viewer's renders (the preview, the full
    image, then the resting camera again from the latest weights) take at most share T + burst + one chunk of
    the trainer's T seconds, and still come: the fair lock lets a chunk in between two steps."""
    budget = _CountingBudget(0.25, burst=0.3)
    got = _train_beside_the_viewer(load_run(trained), budget, seconds=5.0)
    assert got["render_seconds"] <= budget.share * got["elapsed"] + budget.burst + 0.2, got
    assert got["images"] >= 3, got  # preview, full, and at least one refresh
    assert got["steps"] >= 0.5 * got["elapsed"] / 0.02, got


def test_a_finished_runs_viewer_renders_a_resting_camera_once(trained):
    loaded = load_run(trained)
    viewer = Viewer(loaded, port=0)
    client, state, loop = _resting_camera(viewer, loaded)
    try:
        deadline = time.monotonic() + 30
        while state.shown != (1, "full"):
            assert time.monotonic() < deadline, "no full render within 30 s"
            time.sleep(0.01)
        time.sleep(1.5)
        assert len(client.images) == 2  # the preview and the full image, then nothing while the camera rests
        assert client.images[1].shape[1] == viewer.settings.full_width
    finally:
        viewer.stop()
        loop.join(timeout=5)


def test_the_render_budget_earns_share_of_the_clock_up_to_its_burst():
    now = [0.0]
    budget = RenderBudget(0.1, burst=2.0, clock=lambda: now[0])
    assert budget.wait_seconds() == 0  # starts with the burst saved
    budget.spend(3.0)  # one second in debt
    assert budget.wait_seconds() == pytest.approx(10.0)
    now[0] = 4.0
    assert budget.wait_seconds() == pytest.approx(6.0)
    now[0] = 1000.0  # a long rest saves no more than the burst
    assert budget.wait_seconds() == 0
    budget.spend(2.0)
    assert budget.wait_seconds() == 0
    budget.spend(0.5)
    assert budget.wait_seconds() == pytest.approx(5.0)
    # paced chunks of 0.3 s over 100 s of clock: at most share * 100 + burst + one chunk
    now[0] = spent = 0.0
    budget = RenderBudget(0.1, burst=2.0, clock=lambda: now[0])
    while now[0] < 100:
        wait = budget.wait_seconds()
        if wait > 0:
            now[0] += wait
            continue
        budget.spend(0.3)
        spent += 0.3
        now[0] += 0.3
    assert 0.1 * 100 <= spent <= 0.1 * 100 + 2.0 + 0.3
    with pytest.raises(ValueError, match="share"):
        RenderBudget(0.0)


def test_the_fair_lock_hands_a_waiter_the_lock_before_a_holder_that_asks_again():
    """A thread that releases and at once asks again (the training loop) does not keep a waiter out: the waiter
    gets the lock at the next release. threading.Lock gives it back to the holder most of the time."""
    import threading

    def waited_steps(lock) -> int:
        holding, stop, steps, got = threading.Event(), threading.Event(), [0], []

        def trainer():
            while not stop.is_set():
                with lock:
                    holding.set()
                    time.sleep(0.01)
                steps[0] += 1

        thread = threading.Thread(target=trainer, daemon=True)
        thread.start()
        holding.wait()
        asked = steps[0]
        with lock:
            got.append(steps[0] - asked)
        stop.set()
        thread.join()
        return got[0]

    assert max(waited_steps(FairLock()) for _ in range(5)) <= 1


def test_the_live_width_renders_in_about_the_asked_seconds():
    # 1e-5 s a ray and 1.5 s: 150k rays; at aspect 1 that is 387 px, rounded down to 384
    assert live_width(800, 1.0, 1e-5, 1.5, 64) == 384
    assert live_width(800, 2.0, 1e-5, 1.5, 64) == 544  # sqrt(150k * 2) = 547 -> 544, 272 px high
    assert live_width(400, 1.0, 1e-7, 1.5, 64) == 400  # fast enough: the full width
    assert live_width(400, 1.0, 1e-2, 1.5, 64) == 64  # never below the preview's
    assert live_width(400, 1.0, 0.0, 1.5, 64) == 400  # not measured yet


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
