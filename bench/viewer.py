"""Benchmark: the web viewer on a 400x400 lego ``fast`` run -> bench/results/viewer.json.

1. Latency: for each of ``--views`` test cameras, the time to render the preview (``preview_width`` pixels
   wide) and the full 400x400 image of that camera as the viewer does (``pipeline.view_render.render_image``), and,
   with headless Chromium present, the time from a camera move sent to a connected browser until the viewer has
   handed the preview, then the full image, to the browser (viser's ``set_background_image``).
2. Training cost: the seconds of ``--train-steps`` steps without the viewer, with it and no browser, and
   (with Chromium) with one browser connected and resting, each a fresh run from the same seed, the cases
   taking turns for ``--repeats`` rounds; the browser's own CPU seconds are recorded (headless Chromium draws
   the 3D scene in software, on the cores that train), and how many images it was shown, with the sizes and
   seconds of the last preview and full image (during training the full image is sized to render in about
   ``Viewer.live_seconds``).

    .venv/bin/python bench/static_nerf.py --model fast --minutes 10   # trains runs/bench_lego_fast_10min
    .venv/bin/python bench/viewer.py --run runs/bench_lego_fast_10min
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
LEGO = ROOT / ".." / "shared" / "data" / "nerf_synthetic" / "lego"


def _browser():
    """Headless Chromium (selenium), or None where it is not installed."""
    binary, driver = shutil.which("chromium") or shutil.which("chromium-browser"), shutil.which("chromedriver")
    if binary is None or driver is None:
        return None
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = binary
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=640,480",
                 "--use-gl=swiftshader", "--enable-unsafe-swiftshader"):
        options.add_argument(flag)
    return webdriver.Chrome(service=Service(driver), options=options)


def _wait(condition, timeout: float = 60.0) -> float:
    start = time.perf_counter()
    while not condition():
        if time.perf_counter() - start > timeout:
            raise TimeoutError("the viewer did not answer in time")
        time.sleep(0.005)
    return time.perf_counter() - start


def latency(run: Path, views: int) -> dict:
    from pipeline.loaded_run import load_run
    from pipeline.view_render import BrowserCamera, ViewSettings, layer_renderers, render_image
    from pipeline.viewer import Viewer

    loaded = load_run(run)
    renderer, test = layer_renderers(loaded)["full"], loaded.dataset.split("test")
    settings = ViewSettings(full_width=int(test.cameras.width[0]))
    indices = list(range(0, len(test), max(1, len(test) // views)))[:views]
    direct = {"preview": [], "full": []}
    for i in indices:
        camera = BrowserCamera.of_training_camera(test.cameras, i)
        for label, width in (("preview", settings.preview_width), ("full", settings.full_width)):
            start = time.perf_counter()
            render_image(loaded, renderer, camera, width, settings)
            direct[label].append(time.perf_counter() - start)
    result = {"render_seconds": {k: {"median": round(statistics.median(v), 3), "max": round(max(v), 3)}
                                 for k, v in direct.items()},
              "preview_width": settings.preview_width, "full_width": settings.full_width, "views": len(indices)}
    browser = _browser()
    if browser is None:
        result["browser"] = "no Chromium with chromedriver: only the render times were measured"
        return result
    viewer = Viewer(loaded, port=0)
    try:
        browser.get(viewer.url)
        _wait(lambda: any(s.shown[1] == "full" for s in viewer.clients.values()))
        client = next(iter(viewer.server.get_clients().values()))
        state = viewer.clients[client.client_id]
        moves = {"preview": [], "full": []}
        for i in indices:
            camera = BrowserCamera.of_training_camera(test.cameras, i)
            sent = time.perf_counter()
            viewer._jump(client, camera)  # what a click on a frustum does: the browser's camera moves there
            version = state.version
            _wait(lambda: state.shown[0] >= version)
            moves["preview"].append(time.perf_counter() - sent)
            # the browser answers a jump with its own camera update (a newer version): wait for the full image of
            # whichever camera is the latest
            _wait(lambda: state.shown == (state.version, "full"))
            moves["full"].append(time.perf_counter() - sent)
        result["camera_move_to_image_seconds"] = {k: {"median": round(statistics.median(v), 3),
                                                      "max": round(max(v), 3)} for k, v in moves.items()}
        result["rest_seconds"] = viewer.rest_seconds
    finally:
        browser.quit()
        viewer.stop()
    return result


def _cpu_seconds(browser) -> float | None:
    """CPU seconds used so far by the browser (chromedriver's process tree), None without psutil."""
    try:
        import psutil
    except ImportError:
        return None
    root = psutil.Process(browser.service.process.pid)
    total = 0.0
    for process in [root, *root.children(recursive=True)]:
        try:
            times = process.cpu_times()
            total += times.user + times.system
        except psutil.NoSuchProcess:
            pass
    return total


def training_cost(data: Path, steps: int, repeats: int) -> dict:
    """Seconds for ``steps`` training steps from scratch without the viewer, with it and no browser, and with
    it and one headless Chromium connected on this machine (which draws the 3D scene in software, on the same
    cores as the training). The same steps train on the same rays in every case, so the ratio of the times is
    that of the rays/s; the cases take turns (``repeats`` rounds) so that a drift of the machine's speed is
    shared, and the median round is reported."""
    import threading

    from pipeline.train import TrainConfig, train

    runs = ROOT / "runs" / "bench_viewer"
    cases = [("without_viewer", False, False), ("viewer_no_browser", True, False)]
    if shutil.which("chromedriver"):
        cases.append(("viewer_and_browser", True, True))
    rounds: dict[str, list[dict]] = {name: [] for name, _, _ in cases}
    for _ in range(repeats):
        for name, with_viewer, with_browser in cases:
            browser, announced, used, viewers = None, [], {}, []
            view = {"port": 0, "announce": announced.append, "on_start": viewers.append} if with_viewer else None
            config = TrainConfig(data=str(data), model="fast", steps=steps, seed=0)
            if with_browser:  # the browser connects once the viewer announces itself: from a thread, as it trains

                def connect() -> None:
                    nonlocal browser
                    _wait(lambda: bool(announced), 120)
                    browser = _browser()
                    used["start"] = _cpu_seconds(browser)
                    browser.get(announced[0])
                    _wait(lambda: bool(viewers and viewers[0].clients), 120)
                    used["state"] = next(iter(viewers[0].clients.values()))  # kept: the client leaves at the end

                threading.Thread(target=connect, daemon=True).start()
            summary = train(config, runs / name, overwrite=True, show_progress=False, view=view)
            record = {"seconds": summary["seconds"], "rays_per_second": summary["rays_per_second"]}
            if "state" in used:  # what the browser was shown
                record["browser_images"] = used["state"].images
                record["last_images"] = used["state"].last
            if browser is not None:
                end = _cpu_seconds(browser)
                if end is not None and used.get("start") is not None:
                    record["browser_cpu_seconds"] = round(end - used["start"], 1)
                browser.quit()
            rounds[name].append(record)
    out = {"steps": steps, "rounds": rounds}
    base = statistics.median(r["seconds"] for r in rounds["without_viewer"])
    out["slowdown"] = {name: round(1 - base / statistics.median(r["seconds"] for r in rounds[name]), 4)
                       for name in rounds if name != "without_viewer"}
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--run", type=Path, default=ROOT / "runs" / "bench_lego_fast_10min",
                        help="a 400x400 lego fast run (bench/static_nerf.py trains one)")
    parser.add_argument("--data", type=Path, default=LEGO)
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--train-steps", type=int, default=300, help="training steps from scratch in each case")
    parser.add_argument("--repeats", type=int, default=2, help="rounds of the training cases, taking turns")
    args = parser.parse_args()

    import torch

    from bench.cpu import cpu_record
    from pipeline.io import atomic_write_json

    record = {"cpu": cpu_record(), "torch": torch.__version__, "threads": torch.get_num_threads(),
              "run": str(args.run), "latency": latency(args.run, args.views),
              "training": training_cost(args.data, args.train_steps, args.repeats)}
    out = ROOT / "bench" / "results" / "viewer.json"
    atomic_write_json(out, record)
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
