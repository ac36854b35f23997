"""``vidnerf view RUN``: a live web viewer of a trained (or training) run, on viser.

The browser shows the scene in 3D (the training cameras' frustums with their images, the ingest's sparse points
where the dataset has them, the scene box) and, behind it, a render of the browser's own camera. Rendering is
progressive: a preview ``preview_width`` pixels wide as soon as the camera moves, then the full size once it has
rested ``rest_seconds``; a render still running when the camera moves again is dropped between two chunks of
rays. Controls: RGB / depth / opacity, the layer of a decomposition (full, static, dynamic, mask), the time of a
dynamic run (a slider and a play button), the field of view, the full render's width, and "render orbit here"
(``vidnerf render-orbit`` on a circle through the current camera).

During training (``vidnerf train --view``) the viewer renders between steps, under a lock granted in turn
(:class:`FairLock`), keeps its renders to a share of the time (:class:`RenderBudget`, 5 %), and renders a
resting camera again from the latest weights at the width that renders in about 1.5 s (:func:`live_width`).

The browser's camera is viser's: camera-to-world in OpenCV axes with a vertical field of view and no principal
point offset (:func:`geometry.viser_to_c2w`, :func:`geometry.pinhole_from_fov`). Clicking a training frustum
moves the browser's camera onto that training camera.

Nothing leaves the machine: the server binds 127.0.0.1 unless told otherwise (``--allow-remote``).
"""

from __future__ import annotations

import contextlib
import io
import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from geometry import InputError
from models import fused
from pipeline.loaded_run import LoadedRun
from pipeline.pacing import FairLock, RenderBudget, live_width
from pipeline.view_render import (
    OUTPUTS,
    BrowserCamera,
    CameraMoved,
    ViewSettings,
    layer_renderers,
    render_image,
    viewer_layers,
)

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")


def check_address(host: str, port: int, allow_remote: bool) -> int:
    """The port to serve on (``port`` 0: a free one the system picks); InputError for a non-local ``host``
    without ``allow_remote``, or a port already in use."""
    if host not in LOCAL_HOSTS and not allow_remote:
        raise InputError(f"--host {host} would serve the viewer beyond this machine; it shows your scene to anyone "
                         f"who reaches that address: add --allow-remote to mean it, or keep 127.0.0.1 and use "
                         f"ssh -L {port or 8080}:127.0.0.1:{port or 8080} to reach it from elsewhere")
    if not 0 <= port < 65536:
        raise InputError(f"--port must be 0 (any free port) or 1..65535, got {port}")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host, port))
        except OSError as error:
            if port:
                raise InputError(f"--port {port} on {host} is in use ({error.strerror}); choose another --port, or "
                                 f"--port 0 to let the system pick a free one") from None
            raise InputError(f"cannot serve on {host} ({error.strerror}); check --host") from None
        return probe.getsockname()[1]


@dataclass
class _ClientState:
    """One browser tab: its camera, its settings and the version that a newer request bumps."""
    camera: BrowserCamera | None = None
    version: int = 0
    wake: threading.Event = field(default_factory=threading.Event)
    last: dict = field(default_factory=dict)  # the last preview's and full render's sizes and seconds
    shown: tuple[int, str] = (-1, "")  # the version and kind (preview, full) of the image the browser has
    seconds_per_ray: float = 0.0  # of the last render: during training, the full image is sized by it
    images: int = 0  # handed to the browser so far


class Viewer:
    """A viser server over a loaded run (see the module docstring). ``on_orbit``: renders an orbit through a
    camera (None: the button is not offered).

    ``lock``: given when the viewer runs during training (``vidnerf train --view``), held by the trainer around
    each step and by the viewer around each chunk of rays (a :class:`FairLock`, so neither waits long). Then the
    viewer keeps its renders to ``share`` of the time (:class:`RenderBudget`): a camera move's preview goes
    first, at once, and is counted; the full image's chunks wait their turn. A resting camera's image is rendered
    again from the latest weights as the budget allows, at the width that renders in about ``live_seconds``
    (:func:`live_width`: coarse while the young model is slow to render, the full width as it gets faster)."""

    def __init__(self, loaded: LoadedRun, host: str = "127.0.0.1", port: int = 8080, allow_remote: bool = False,
                 lock: FairLock | None = None, rest_seconds: float = 0.3, chunk: int = 8192,
                 on_orbit: Callable[[BrowserCamera, ViewSettings], str] | None = None, share: float = 0.05,
                 live_seconds: float = 1.5):
        import viser

        self.budget = RenderBudget(share) if lock is not None else None
        port = check_address(host, port, allow_remote)
        self.loaded, self.lock, self.rest_seconds, self.chunk, self.on_orbit = loaded, lock, rest_seconds, chunk, on_orbit
        self.live_seconds = live_seconds
        train = loaded.dataset.split("train")
        self.settings = ViewSettings(full_width=int(train.cameras.width[0]))
        self.renderers = layer_renderers(loaded)
        self.clients: dict[int, _ClientState] = {}
        self.stopped = threading.Event()
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: the CLI says where the viewer is
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        if self.server.get_port() != port:
            self.server.stop()
            raise InputError(f"--port {port} on {host} was taken as the viewer started; try again, or --port 0")
        self.port = port
        self._build_scene()
        self._build_gui()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(lambda client: self.clients.pop(client.client_id, None))

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.port}"

    # -- the scene ------------------------------------------------------------------------------------------

    def _build_scene(self) -> None:
        ds, scene = self.loaded.dataset, self.server.scene
        train = ds.split("train")
        step = max(1, len(train) // 100)  # at most about 100 frustums
        extent = float((ds.aabb[1] - ds.aabb[0]).norm())
        self.frustums = []
        for i in range(0, len(train), step):
            camera = BrowserCamera.of_training_camera(train.cameras, i)
            image = train.images[i].numpy()[..., :3]
            thumb = image[:: max(1, image.shape[0] // 96), :: max(1, image.shape[1] // 96)]
            frustum = scene.add_camera_frustum(f"/cameras/{train.names[i]}", fov=camera.fov, aspect=camera.aspect,
                                               scale=0.04 * extent, image=thumb, wxyz=camera.wxyz,
                                               position=camera.position)
            frustum.on_click(lambda event, camera=camera: self._jump(event.client, camera))
            self.frustums.append(frustum)
        low, high = ds.aabb.numpy()
        corners = np.array([[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])])
        edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        scene.add_line_segments("/scene_box", corners[np.array(edges)], (250, 160, 30), thickness=1.5,
                                thickness_units="screen")
        points = _sparse_points(ds.root)
        if points is not None:
            scene.add_point_cloud("/sparse_points", points[0], points[1], point_size=0.004 * extent)

    def _jump(self, client, camera: BrowserCamera) -> None:
        if client is None:
            return
        with client.atomic():
            client.camera.fov = camera.fov
            client.camera.wxyz = camera.wxyz
            client.camera.position = camera.position
        self._camera_moved(client)

    # -- the controls ---------------------------------------------------------------------------------------

    def _build_gui(self) -> None:
        gui, spec = self.server.gui, self.loaded.config.model_config.spec
        self.gui_output = gui.add_dropdown("Output", OUTPUTS, initial_value="rgb")
        self.gui_output.on_update(lambda _: self._setting(output=self.gui_output.value))
        layers = viewer_layers(self.loaded)
        if len(layers) > 1:
            self.gui_layer = gui.add_dropdown("Layer", layers, initial_value="full")
            self.gui_layer.on_update(lambda _: self._setting(layer=self.gui_layer.value))
        if spec.dynamic:
            self.gui_time = gui.add_slider("Time", min=0.0, max=1.0, step=0.01, initial_value=0.0)
            self.gui_time.on_update(lambda _: self._setting(time=float(self.gui_time.value)))
            self.gui_play = gui.add_checkbox("Play", initial_value=False)
            threading.Thread(target=self._play, daemon=True).start()
        width = self.settings.full_width
        self.gui_width = gui.add_slider("Width (px)", min=min(64, width), max=2 * width, step=16, initial_value=width)
        self.gui_width.on_update(lambda _: self._setting(full_width=int(self.gui_width.value)))
        first = BrowserCamera.of_training_camera(self.loaded.dataset.split("train").cameras, 0)
        self.gui_fov = gui.add_slider("Field of view (deg)", min=5.0, max=150.0, step=0.1,
                                      initial_value=round(math.degrees(first.fov), 1))
        self.gui_fov.on_update(lambda _: self._set_fov(math.radians(self.gui_fov.value)))
        if self.on_orbit is not None:
            orbit = gui.add_button("Render orbit here")
            orbit.on_click(lambda event: self._orbit(event.client))
        self.gui_status = gui.add_markdown("waiting for a browser")

    def _setting(self, **changes) -> None:
        self.settings = replace(self.settings, **changes)
        for client in self.server.get_clients().values():
            self._camera_moved(client)

    def _set_fov(self, fov: float) -> None:
        for client in self.server.get_clients().values():
            client.camera.fov = fov

    def _play(self) -> None:
        while not self.stopped.wait(0.25):
            if self.gui_play.value:
                self.gui_time.value = round((float(self.gui_time.value) + 0.02) % 1.0, 2)

    def _orbit(self, client) -> None:
        state = self.clients.get(getattr(client, "client_id", None))
        if state is None or state.camera is None:
            return
        self.gui_status.content = "rendering the orbit..."
        try:
            self.gui_status.content = f"orbit written: {self.on_orbit(state.camera, self.settings)}"
        except InputError as error:
            self.gui_status.content = f"orbit not written: {error}"

    # -- rendering --------------------------------------------------------------------------------------------

    def _connect(self, client) -> None:
        state = self.clients[client.client_id] = _ClientState()
        client.camera.on_update(lambda _: self._camera_moved(client))
        train = self.loaded.dataset.split("train")
        self._jump(client, BrowserCamera.of_training_camera(train.cameras, 0))
        threading.Thread(target=self._render_loop, args=(client, state), daemon=True).start()

    def _camera_moved(self, client) -> None:
        state = self.clients.get(client.client_id)
        if state is None:
            return
        camera = client.camera
        if camera.fov <= 0 or camera.aspect <= 0:
            return  # the browser has not told its viewport yet
        state.camera = BrowserCamera(tuple(camera.wxyz), tuple(camera.position), float(camera.fov),
                                     float(camera.aspect))
        state.version += 1
        state.wake.set()

    def _render_loop(self, client, state: _ClientState) -> None:
        if self.loaded.device.type == "cpu":
            fused.flush_denormals()  # per thread: this one and its pool are new, and denormals cost ~100x
        while not self.stopped.is_set() and client.client_id in self.clients:
            moved = state.wake.wait(0.5)
            if moved:
                state.wake.clear()
            version = state.version

            def check() -> None:
                if state.version != version or self.stopped.is_set():
                    raise CameraMoved

            try:
                if not moved:  # resting: during training, the same camera again from the latest weights
                    if self.budget is not None and self.budget.wait_seconds() == 0:
                        self._show(client, state, check, "full", version)
                    continue
                self._show(client, state, check, "preview", version)
                if self.stopped.wait(self.rest_seconds) or state.version != version:
                    continue
                self._show(client, state, check, "full", version)
            except CameraMoved:
                continue

    def _width(self, state: _ClientState, label: str) -> int:
        settings = self.settings
        if label == "preview":
            return settings.preview_width
        if self.budget is None:
            return settings.full_width
        return live_width(settings.full_width, state.camera.aspect, state.seconds_per_ray, self.live_seconds,
                          settings.preview_width)

    @contextlib.contextmanager
    def _chunk(self, check: Callable[[], None], paced: bool, spent: list[float]):
        """Around one chunk of rays: drop an overtaken render, wait for the budget (``paced``: not a preview),
        hold the trainer's lock; the chunk's seconds are added to ``spent`` and to the budget."""
        check()
        while paced and self.budget is not None and (wait := self.budget.wait_seconds()) > 0:
            self.stopped.wait(min(wait, 0.05))
            check()
        with self.lock or contextlib.nullcontext():
            check()  # the camera may have moved while a training step held the lock
            start = time.perf_counter()
            yield
            seconds = time.perf_counter() - start
        spent.append(seconds)
        if self.budget is not None:
            self.budget.spend(seconds)

    def _show(self, client, state: _ClientState, check, label: str, version: int) -> None:
        if state.camera is None:
            return
        start, spent = time.perf_counter(), []
        settings, width = self.settings, self._width(state, label)
        image = render_image(self.loaded, self.renderers[settings.layer], state.camera, width, settings, self.chunk,
                             lambda: self._chunk(check, label == "full", spent))
        check()  # a render overtaken while its last chunk ran is not shown
        client.scene.set_background_image(image, format="jpeg", jpeg_quality=90)
        seconds = time.perf_counter() - start
        state.seconds_per_ray = sum(spent) / (image.shape[0] * image.shape[1])
        state.last[label] = {"width": image.shape[1], "height": image.shape[0], "seconds": round(seconds, 3)}
        state.shown, state.images = (version, label), state.images + 1
        status = " · ".join(f"{k} {v['width']}x{v['height']} in {v['seconds']:.2f} s" for k, v in state.last.items())
        if self.budget is not None:
            status += f" (training: renders take {self.budget.share:.0%} of the time)"
        self.gui_status.content = status

    def stop(self) -> None:
        self.stopped.set()
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()


def _sparse_points(root: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """The ingest's sparse points (``points3D.ply``, in the dataset's world frame) as ``(xyz [N, 3], rgb [N, 3]
    uint8)``, at most 100k of them; None when the dataset has none."""
    path = Path(root) / "points3D.ply" if Path(root).is_dir() else None
    if path is None or not path.is_file():
        return None
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(path))
    xyz = np.asarray(cloud.points, dtype=np.float32)
    if len(xyz) == 0:
        return None
    rgb = (np.asarray(cloud.colors) * 255).astype(np.uint8) if cloud.has_colors() else np.full_like(xyz, 200, np.uint8)
    keep = np.random.default_rng(0).permutation(len(xyz))[:100_000]
    return xyz[keep], rgb[keep]


def orbit_here(run: Path, loaded: LoadedRun, device: str, chunk: int, frames: int = 120
               ) -> Callable[[BrowserCamera, ViewSettings], str]:
    """The "render orbit here" action of a viewer of ``run``: ``vidnerf render-orbit`` on the full circle around
    the training cameras' centre that passes through the browser's camera, starting there, at the shown time and
    layer; returns the video's path."""
    from geometry import orbit_from_cameras, orbit_through
    from pipeline.render import OrbitConfig, render_orbit

    spec = orbit_from_cameras(loaded.dataset.split("train").cameras.c2w)

    def render(camera: BrowserCamera, settings: ViewSettings) -> str:
        through, azimuth = orbit_through(spec, torch.tensor(camera.position, dtype=torch.float64))
        layer = "full" if settings.layer == "mask" else settings.layer
        dynamic = loaded.config.model_config.spec.dynamic
        config = OrbitConfig(frames=frames, radius=through.radius, elevation_deg=through.elevation_deg,
                             time=float(settings.time) if dynamic else None, full_circle=True,
                             start_azimuth_deg=azimuth, layer=layer)
        return render_orbit(run, config, device, chunk, show_progress=False)["orbit"]

    return render


def open_viewer(run: Path, host: str = "127.0.0.1", port: int = 8080, allow_remote: bool = False,
                device: str = "auto", chunk: int = 8192) -> Viewer:
    """A viewer of the trained run in ``run`` (InputError for a folder that is not a run or has no checkpoint,
    a non-local host without ``allow_remote``, a port in use)."""
    from pipeline.loaded_run import load_run, require_run
    from pipeline.train_config import resolve_device

    if chunk < 1:
        raise InputError(f"--chunk must be at least 1 ray, got {chunk}")
    check_address(host, port, allow_remote)  # before the run is loaded: a wrong address says so at once
    resolve_device(device)
    require_run(Path(run))
    loaded = load_run(Path(run), device)
    return Viewer(loaded, host, port, allow_remote, chunk=chunk, on_orbit=orbit_here(Path(run), loaded, device, chunk))


def serve_until_stopped(viewer: Viewer) -> None:
    """Serve until Ctrl-C or SIGTERM (which the CLI turns into KeyboardInterrupt); stops the server either way."""
    try:
        while not viewer.stopped.wait(1.0):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
