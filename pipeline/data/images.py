"""Reading images for fitting: paths or images that ship inside scikit-image (``skimage:NAME``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from geometry.errors import InputError

SKIMAGE_PREFIX = "skimage:"


def resolve_image(spec: str) -> Path:
    """A path, or ``skimage:NAME`` for a photograph shipped in scikit-image's data folder (never downloaded)."""
    if spec.startswith(SKIMAGE_PREFIX):
        import skimage.data

        name = spec[len(SKIMAGE_PREFIX):]
        folder = Path(skimage.data.__file__).parent
        matches = sorted(p for p in folder.glob(f"{name}.*") if p.suffix.lower() in {".png", ".jpg", ".jpeg"})
        if not matches:
            shipped = sorted(p.stem for p in folder.iterdir() if p.suffix.lower() in {".png", ".jpg"})
            raise InputError(f"scikit-image ships no image named {name!r}; choose one of: {', '.join(shipped)}")
        return matches[0]
    path = Path(spec)
    if not path.exists():
        raise InputError(f"image {spec} does not exist")
    if not path.is_file():
        raise InputError(f"image {spec} is not a file")
    return path


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def index_by_frame(folder: Path) -> dict[str, Path]:
    """Image files of ``folder`` by stem and by the frame number in their name (``12``, ``00012``,
    ``frame_00012`` all -> ``#12``)."""
    import re

    index = {}
    for path in sorted(Path(folder).iterdir()):
        if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
            index[path.stem] = path
            digits = re.findall(r"\d+", path.stem)
            if digits:
                index.setdefault(f"#{int(digits[-1])}", path)
    return index


def frame_keys(name: str) -> list[str]:
    """The keys of :func:`index_by_frame` an image named ``name`` (a stem) is found under, best first."""
    import re

    digits = re.findall(r"\d+", name)
    return [name] + ([f"#{int(digits[-1])}"] if digits else [])


def read_image(path: Path, label: str) -> np.ndarray:
    """Decode an image file as stored (any dtype, 2-D or with channels); ``label`` names it in errors."""
    import imageio.v3 as iio

    if not Path(path).exists():
        raise InputError(f"{label}: image {path} does not exist")
    try:
        return np.asarray(iio.imread(path))
    except Exception as error:  # imageio raises many types for undecodable files
        raise InputError(f"{label}: {path} is not a readable image ({type(error).__name__}); use a PNG or JPEG") from None


def read_rgb8(path: Path) -> np.ndarray:
    """An image file as 8-bit RGB ``[H, W, 3]``: grey is repeated, 16-bit is scaled, alpha is dropped."""
    image = read_image(path, "image")
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    if image.dtype == np.uint16:
        image = (image // 257).astype(np.uint8)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] not in (3, 4):
        raise InputError(f"{path} must be an 8-bit or 16-bit grey, RGB or RGBA image, got {image.dtype} {image.shape}")
    return np.ascontiguousarray(image[..., :3])


def load_rgb(spec: str, size: int | None = None) -> Tensor:
    """Image as float ``[H, W, 3]`` in [0, 1]; grey becomes RGB, alpha is composited on white; resized so the
    longer side is ``size`` pixels (area filter when shrinking, cubic when enlarging)."""
    import cv2

    image = read_image(resolve_image(spec), spec)
    if image.ndim == 4 and image.shape[0] == 1:  # a one-page stack (some readers give [1, H, W, C])
        image = image[0]
    if image.ndim not in (2, 3) or image.size == 0:
        raise InputError(f"{spec} has shape {image.shape}; expected a single H x W or H x W x C image")
    scale = float(np.iinfo(image.dtype).max) if np.issubdtype(image.dtype, np.integer) else 1.0
    image = image.astype(np.float32) / scale
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    if image.shape[-1] == 4:
        image = image[..., :3] * image[..., 3:] + (1 - image[..., 3:])
    elif image.shape[-1] == 2:  # grey + alpha
        image = np.repeat(image[..., :1] * image[..., 1:] + (1 - image[..., 1:]), 3, axis=-1)
    height, width = image.shape[:2]
    if min(height, width) < 2:
        raise InputError(f"{spec} is {width}x{height}; an image to fit needs at least 2x2 pixels")
    if size is not None:
        if size < 2:
            raise InputError(f"--size must be at least 2 pixels, got {size}")
        factor = size / max(height, width)
        new_size = (max(2, round(width * factor)), max(2, round(height * factor)))
        if new_size != (width, height):
            interpolation = cv2.INTER_AREA if factor < 1 else cv2.INTER_CUBIC
            image = cv2.resize(image, new_size, interpolation=interpolation)
    return torch.from_numpy(np.clip(image, 0, 1).copy())


def encode_rgb(image: Tensor, extension: str = ".png") -> bytes:
    """``[H, W, 3]`` in [0, 1] as the bytes of a PNG or JPEG file (``extension``)."""
    import imageio.v3 as iio

    array = (image.detach().clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)
    extension = extension.lower()
    kwargs = {"quality": 85} if extension in (".jpg", ".jpeg") else {}
    return iio.imwrite("<bytes>", array, extension=extension, **kwargs)


def save_rgb(path: Path, image: Tensor) -> None:
    """Write ``[H, W, 3]`` in [0, 1] as PNG or JPEG (by suffix), atomically."""
    from pipeline.io import atomic_write_bytes

    atomic_write_bytes(Path(path), encode_rgb(image, Path(path).suffix))


def read_float_rgb(path: Path) -> Tensor:
    """An 8-bit image file as float ``[H, W, C]`` in [0, 1] (channels as stored)."""
    return torch.from_numpy(read_image(path, "image").astype(np.float32) / 255.0)


def save_montage(path: Path, rows: list[list[Tensor]], tile: int) -> None:
    """Rows of ``[H, W, 3]`` images, each fitted into a ``tile`` x ``tile`` white square, saved as one image."""
    import cv2

    def fit_tile(image: Tensor) -> np.ndarray:
        array = image.numpy()
        h, w = array.shape[:2]
        scale = tile / max(h, w)
        array = cv2.resize(array, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
        canvas = np.ones((tile, tile, 3), dtype=np.float32)
        canvas[: array.shape[0], : array.shape[1]] = array
        return canvas

    grid = np.concatenate([np.concatenate([fit_tile(i) for i in row], axis=1) for row in rows], axis=0)
    save_rgb(path, torch.from_numpy(grid))


def composite_over(rgba: Tensor, background: Tensor) -> Tensor:
    """``[..., 3 or 4]`` in [0, 1] -> ``[..., 3]``: ``rgb * a + background * (1 - a)``."""
    if rgba.shape[-1] == 3:
        return rgba
    alpha = rgba[..., 3:]
    return rgba[..., :3] * alpha + background.to(rgba) * (1 - alpha)
