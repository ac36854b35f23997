"""What the web viewer (:mod:`pipeline.viewer`) renders, apart from its server: the browser's camera as one of
ours (:class:`BrowserCamera`; viser's camera-to-world is in OpenCV axes with a vertical field of view, no principal
point offset: :func:`geometry.viser_to_c2w`, :func:`geometry.pinhole_from_fov`), what the browser asked to see
(:class:`ViewSettings`), the renderer of each layer, and one image rendered in chunks, each inside a gate that can
drop a render the camera has overtaken (:class:`CameraMoved`)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from geometry import Cameras, c2w_to_viser, image_rays, pinhole_from_fov, vertical_fov, viser_to_c2w
from models.layers import layer_renderer, layers_of
from pipeline.loaded_run import LoadedRun, colorize_depth

OUTPUTS = ("rgb", "depth", "opacity")


@dataclass(frozen=True)
class BrowserCamera:
    """A browser's viewport camera as viser reports it: ``wxyz``/``position`` (camera-to-world, OpenCV axes),
    vertical field of view ``fov`` (radians) and ``aspect`` (width / height)."""
    wxyz: tuple[float, float, float, float]
    position: tuple[float, float, float]
    fov: float
    aspect: float

    def cameras(self, width: int) -> Cameras:
        """One pinhole camera of ``width`` pixels that sees what the browser shows."""
        fx, fy, cx, cy, width, height = pinhole_from_fov(self.fov, self.aspect, width)
        c2w = viser_to_c2w(torch.tensor(self.wxyz, dtype=torch.float64), torch.tensor(self.position, dtype=torch.float64))
        return Cameras.from_params(fx, fy, cx, cy, width, height, c2w.float()[None])

    @classmethod
    def of_training_camera(cls, cameras: Cameras, index: int) -> "BrowserCamera":
        """The browser camera at training camera ``index`` (its pose, its vertical field of view and aspect)."""
        wxyz, position = c2w_to_viser(cameras.c2w[index].double())
        height, width = int(cameras.height[index]), int(cameras.width[index])
        return cls(tuple(wxyz.tolist()), tuple(position.tolist()), vertical_fov(float(cameras.K[index, 1, 1]), height),
                   width / height)


@dataclass
class ViewSettings:
    """What the browser asked to see."""
    output: str = "rgb"  # rgb | depth | opacity
    layer: str = "full"  # full | static | dynamic | mask (a decomposition), full | static (fastdyn)
    time: float = 0.0
    full_width: int = 400
    preview_width: int = 64


class CameraMoved(Exception):
    """A render was overtaken by a newer camera or setting; dropped between two chunks."""


def layer_renderers(loaded: LoadedRun) -> dict[str, torch.nn.Module]:
    """The renderer of each layer the viewer offers (built once: a space-only layer probes a grid of its own,
    at the same jittered points every time); the mask is the full render's."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        renderers = {layer: layer_renderer(loaded.model, layer) for layer in layers_of(loaded.model)}
    if "mask" in viewer_layers(loaded):
        renderers["mask"] = renderers["full"]
    return renderers


def render_image(loaded: LoadedRun, model: torch.nn.Module, camera: BrowserCamera, width: int,
                 settings: ViewSettings, chunk: int = 8192,
                 gate: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext) -> np.ndarray:
    """``[H, W, 3]`` uint8 of what ``camera`` sees at ``width`` pixels through ``model`` (the renderer of
    ``settings.layer``, see :func:`layer_renderers`): the asked output, or the mask. Each chunk of rays is rendered
    inside ``gate()``: the viewer's (:meth:`Viewer._chunk`) drops an overtaken render (:class:`CameraMoved`),
    keeps to its share of the time and holds the trainer's lock, so that no step changes the weights under it."""
    cameras = camera.cameras(width)
    ds, dynamic = loaded.dataset, loaded.config.model_config.spec.dynamic
    rays = image_rays(cameras, 0, ds.near, ds.far, float(settings.time) if dynamic else None)
    height, width = rays.shape
    flat = rays.reshape(-1).map(lambda t: t.to(loaded.device))
    background = ds.background.to(loaded.device)
    parts: dict[str, list[Tensor]] = {"rgb": [], "depth": [], "opacity": [], "mask": []}
    for start in range(0, flat.shape[0], chunk):
        with gate(), torch.no_grad():
            out = model(flat[start:start + chunk], randomized=False, background=background)
        parts["rgb"].append(out.rgb.cpu())
        parts["depth"].append(out.depth.cpu())
        parts["opacity"].append(out.opacity.cpu())
        if settings.layer == "mask":
            parts["mask"].append(out.layers["mask"].cpu())
    shaped = {k: torch.cat(v).reshape(height, width, -1) for k, v in parts.items() if v}
    if settings.layer == "mask":
        image = shaped["mask"].clamp(0, 1).expand(height, width, 3)
    elif settings.output == "depth":
        image = colorize_depth(shaped["depth"], ds.near, ds.far)
    elif settings.output == "opacity":
        image = shaped["opacity"].expand(height, width, 3)
    else:
        image = shaped["rgb"]
    return (image.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)


def viewer_layers(loaded: LoadedRun) -> tuple[str, ...]:
    """The layers the viewer offers: the model's, and the mask of a decomposition."""
    layers = layers_of(loaded.model)
    return layers + ("mask",) if "dynamic" in layers else layers
