"""The dataset formats vidnerf reads, each into :class:`Split`s of cameras (OpenCV ``c2w``), images and
optional times, detected from the path (:func:`detect_format`):
- ``blender``: NeRF-synthetic / D-NeRF folders with ``transforms_{train,val,test}.json`` (``camera_angle_x``,
  OpenGL ``c2w``, RGBA PNGs; ``time`` per frame for D-NeRF);
- ``nerfstudio``: a folder with ``transforms.json`` (``fl_x, fl_y, cx, cy, w, h``, optional ``k1 k2 p1 p2``,
  per-frame ``transform_matrix`` in OpenGL axes, optional ``time``), also what ``vidnerf ingest`` and
  ``vidnerf synth`` write; optional ``near``/``far``/``aabb`` keys, else they are derived from the cameras;
- ``npz``: the tiny D-NeRF ``.npz`` (``images, poses, times, focal``; optional ``near``/``far``, else Blender's
  2 and 6).

Images are decoded once and held as uint8 ``[N, H, W, C]`` (C = 4 keeps alpha so the background can be
chosen per batch); colours become float only when a batch is drawn.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from geometry import Cameras, InputError, opengl_to_opencv_c2w, orbit_from_cameras
from pipeline.data.images import composite_over, read_image

BLENDER_NEAR_FAR = (2.0, 6.0)  # the NeRF-synthetic / D-NeRF convention
BLENDER_AABB = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
HOLDOUT_EVERY = 8  # datasets without splits (npz, plain transforms.json): every 8th frame is test


@dataclass
class Split:
    cameras: Cameras  # float32, OpenCV c2w
    images: Tensor  # [N, H, W, 3 or 4] uint8
    times: Tensor | None  # [N] in [0, 1]
    names: list[str]

    def __len__(self) -> int:
        return len(self.cameras)

    @property
    def has_alpha(self) -> bool:
        return self.images.shape[-1] == 4

    def colors(self, index: int, background: Tensor) -> Tensor:
        """Float RGB ``[H, W, 3]`` of image ``index`` composited over ``background [3]``."""
        return composite_over(self.images[index].float() / 255.0, background)


def _read_json(path: Path) -> dict:
    """A camera file's top-level object, with ``frames`` checked to be a list of objects."""
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"missing {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise InputError(f"{path} is not valid JSON ({error})") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path} must hold a JSON object with a 'frames' list, got a {type(meta).__name__}")
    frames = meta.get("frames")
    if frames is not None and not isinstance(frames, list):
        raise InputError(f"{path}: 'frames' must be a list of frame objects, got a {type(frames).__name__}")
    for i, frame in enumerate(frames or []):
        if not isinstance(frame, dict):
            raise InputError(f"{path.name} frame {i}: must be an object with file_path and transform_matrix, "
                             f"got {json.dumps(frame)[:40]}")
        if "file_path" in frame and not isinstance(frame["file_path"], str):
            raise InputError(f"{path.name} frame {i}: file_path must be a string, got {frame['file_path']!r}")
    return meta


def number(value, key: str, where: str, positive: bool = False, whole: bool = False) -> float:
    """``value`` as a finite float (``whole``: an integer; ``positive``: > 0); InputError naming ``key`` and
    ``where`` (file and frame) otherwise. JSON strings, nulls and booleans are refused, not coerced."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{where}: '{key}' must be a finite number, got {json.dumps(value)}")
    if whole and int(value) != value:
        raise InputError(f"{where}: '{key}' must be a whole number, got {value}")
    if positive and not value > 0:
        raise InputError(f"{where}: '{key}' must be positive, got {value}")
    return float(value)


def scene_box(value, where: str) -> Tensor:
    """An ``aabb`` entry: ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` with min < max on every axis."""
    shape_ok = isinstance(value, list) and len(value) == 2 and all(isinstance(c, list) and len(c) == 3 for c in value)
    if not shape_ok:
        raise InputError(f"{where}: 'aabb' must be [[xmin, ymin, zmin], [xmax, ymax, zmax]], got {json.dumps(value)}")
    box = torch.tensor([[number(v, "aabb", where) for v in corner] for corner in value], dtype=torch.float32)
    if not (box[0] < box[1]).all():
        raise InputError(f"{where}: 'aabb' needs min < max on every axis, got min {box[0].tolist()} max "
                         f"{box[1].tolist()}")
    return box


def _read_image(path: Path, frame: str) -> np.ndarray:
    image = read_image(path, f"frame {frame}")
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    if image.dtype == np.uint16:
        image = (image // 257).astype(np.uint8)
    if image.dtype != np.uint8 or image.shape[-1] not in (3, 4):
        raise InputError(f"frame {frame}: {path} must be 8-bit RGB or RGBA, got {image.dtype} {image.shape}")
    return image


def _downscale(image: np.ndarray, factor: int) -> np.ndarray:
    """Area-average by an integer ``factor`` (premultiplied by alpha so edges do not bleed the background)."""
    if factor == 1:
        return image
    import cv2

    h, w = image.shape[:2]
    if w // factor < 1 or h // factor < 1:
        raise InputError(f"--downscale {factor} is larger than the {w}x{h} images; use at most {min(w, h)}")
    size = (w // factor, h // factor)
    data = image.astype(np.float32) / 255.0
    if data.shape[-1] == 4:
        data[..., :3] *= data[..., 3:]
        data = cv2.resize(data, size, interpolation=cv2.INTER_AREA)
        data[..., :3] /= np.maximum(data[..., 3:], 1e-6)
    else:
        data = cv2.resize(data, size, interpolation=cv2.INTER_AREA)
    return (np.clip(data, 0, 1) * 255 + 0.5).astype(np.uint8)


def _frame_matrix(frame: dict, where: str) -> Tensor:
    try:
        matrix = torch.tensor(frame["transform_matrix"], dtype=torch.float64)
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{where}: missing or malformed transform_matrix (need a 4x4 list)") from None
    if matrix.shape != (4, 4):
        raise InputError(f"{where}: transform_matrix must be 4x4, got {tuple(matrix.shape)}")
    return matrix


def _frame_times(frames: list[dict], where: str) -> Tensor | None:
    has = ["time" in f for f in frames]
    if not any(has):
        return None
    if not all(has):
        raise InputError(f"{where}: some frames have 'time' and some do not; give every frame a time in [0, 1]")
    times = torch.tensor([number(f["time"], "time", f"{where} frame {i}") for i, f in enumerate(frames)])
    outside = ((times < 0) | (times > 1)).nonzero()
    if len(outside):
        i = int(outside[0])
        raise InputError(f"{where} frame {i}: frame times must lie in [0, 1], got {float(times[i])} "
                         f"({len(outside)} frame(s) outside, range [{float(times.min())}, {float(times.max())}])")
    return times


def _stack_split(images: list[np.ndarray], where: str) -> Tensor:
    shapes = {im.shape for im in images}
    if len(shapes) != 1:
        raise InputError(f"{where}: all images must share one size and channel count, got {sorted(shapes)}")
    return torch.from_numpy(np.stack(images))


def _load_blender(root: Path, downscale: int) -> tuple[dict[str, Split], float, float, Tensor]:
    splits = {}
    for name in ("train", "val", "test"):
        meta_path = root / f"transforms_{name}.json"
        if not meta_path.exists():
            continue
        meta = _read_json(meta_path)
        if "camera_angle_x" not in meta or not meta.get("frames"):
            raise InputError(f"{meta_path} needs 'camera_angle_x' and a non-empty 'frames' list")
        angle = number(meta["camera_angle_x"], "camera_angle_x", str(meta_path), positive=True)
        if not angle < math.pi:
            raise InputError(f"{meta_path}: 'camera_angle_x' is the horizontal field of view in radians, below pi; "
                             f"got {angle}")
        images, c2w, names = [], [], []
        for i, frame in enumerate(meta["frames"]):
            where = f"{meta_path.name} frame {i}"
            rel = frame.get("file_path")
            if rel is None:
                raise InputError(f"{where}: missing file_path")
            path = (root / rel)
            path = path if path.suffix else path.with_suffix(".png")
            images.append(_downscale(_read_image(path, f"{i} ({meta_path.name})"), downscale))
            c2w.append(opengl_to_opencv_c2w(_frame_matrix(frame, where)))
            names.append(Path(rel).stem)
        stack = _stack_split(images, str(meta_path))
        height, width = stack.shape[1:3]
        focal = 0.5 * width / math.tan(0.5 * angle)  # from the (downscaled) width
        cameras = Cameras.from_params(focal, focal, width / 2, height / 2, width, height, torch.stack(c2w).float())
        splits[name] = Split(cameras, stack, _frame_times(meta["frames"], str(meta_path)), names)
    if "train" not in splits:
        raise InputError(f"{root} has no transforms_train.json")
    return splits, *BLENDER_NEAR_FAR, torch.tensor(BLENDER_AABB)


def _bounds_from_cameras(c2w: Tensor) -> tuple[float, float, Tensor]:
    """Near, far and a scene box for cameras orbiting a subject: the box is centred where the optical axes
    meet, sized to the orbit radius."""
    spec = orbit_from_cameras(c2w)
    r = spec.radius
    aabb = torch.stack([spec.center - r, spec.center + r]).float()
    return 0.05 * r, 2.5 * r, aabb


def _load_nerfstudio(root: Path, downscale: int) -> tuple[dict[str, Split], float, float, Tensor]:
    meta_path = root / "transforms.json"
    meta = _read_json(meta_path)
    frames = meta.get("frames")
    if not frames:
        raise InputError(f"{meta_path} has no frames")
    images, c2w, names, intrinsics = [], [], [], []
    for i, frame in enumerate(frames):
        where = f"{meta_path.name} frame {i}"
        intr = {k: frame.get(k, meta.get(k)) for k in ("fl_x", "fl_y", "cx", "cy", "w", "h")}
        missing = [k for k in ("fl_x", "cx", "cy", "w", "h") if intr[k] is None]
        if missing:
            raise InputError(f"{where}: missing camera field(s) {', '.join(missing)} (in the frame or at the top)")
        intr["fl_y"] = intr["fl_y"] if intr["fl_y"] is not None else intr["fl_x"]
        for key in ("fl_x", "fl_y", "w", "h"):
            number(intr[key], key, where, positive=True, whole=key in ("w", "h"))
        for key in ("cx", "cy"):
            number(intr[key], key, where)
        intr["dist"] = [number(frame.get(k, meta.get(k, 0.0)), k, where) for k in ("k1", "k2", "p1", "p2")]
        rel = frame.get("file_path")
        if rel is None:
            raise InputError(f"{where}: missing file_path")
        image = _read_image(root / rel, f"{i} ({rel})")
        if image.shape[:2] != (int(intr["h"]), int(intr["w"])):
            raise InputError(f"{where}: image {rel} is {image.shape[1]}x{image.shape[0]} but the camera says "
                             f"{int(intr['w'])}x{int(intr['h'])}")
        images.append(_downscale(image, downscale))
        c2w.append(opengl_to_opencv_c2w(_frame_matrix(frame, where)))
        names.append(Path(rel).stem)
        intrinsics.append(intr)
    s = 1.0 / downscale
    stack = _stack_split(images, str(meta_path))
    height, width = stack.shape[1:3]
    fx, fy, cx, cy = (torch.tensor([float(d[k]) * s for d in intrinsics]) for k in ("fl_x", "fl_y", "cx", "cy"))
    dist = torch.tensor([d["dist"] for d in intrinsics])
    c2w = torch.stack(c2w)
    cameras = Cameras.from_params(fx, fy, cx, cy, width, height, c2w.float(), dist)
    times = _frame_times(frames, str(meta_path))
    near, far, aabb = _bounds_from_cameras(c2w)
    near, far = (number(meta.get(k, v), k, str(meta_path)) for k, v in (("near", near), ("far", far)))
    if near < 0:
        raise InputError(f"{meta_path}: 'near' must be at least 0, got {near}")
    aabb = scene_box(meta["aabb"], str(meta_path)) if "aabb" in meta else aabb
    splits = _split_by_list(meta, cameras, stack, times, names, meta_path)
    return splits, near, far, aabb


def _split_by_list(meta: dict, cameras: Cameras, images: Tensor, times, names, meta_path: Path) -> dict[str, Split]:
    """Splits from optional ``train_filenames``/``val_filenames``/``test_filenames`` (nerfstudio's keys), else
    every 8th frame is test (the LLFF convention) and the rest train."""
    n = len(cameras)
    lists = {k: meta.get(f"{k}_filenames") for k in ("train", "val", "test")}
    if lists["train"]:
        index = {Path(p).stem: i for i, p in enumerate(names)}
        chosen = {}
        for key, files in lists.items():
            if files:
                unknown = [f for f in files if Path(f).stem not in index]
                if unknown:
                    raise InputError(f"{meta_path}: {key}_filenames lists unknown frame {unknown[0]}")
                chosen[key] = torch.tensor([index[Path(f).stem] for f in files])
    else:
        test = torch.arange(n) % HOLDOUT_EVERY == HOLDOUT_EVERY - 1 if n >= HOLDOUT_EVERY else torch.zeros(n, dtype=bool)
        chosen = {"train": (~test).nonzero()[:, 0]}
        if test.any():
            chosen["test"] = test.nonzero()[:, 0]
    return {k: Split(cameras[idx], images[idx], None if times is None else times[idx], [names[i] for i in idx])
            for k, idx in chosen.items()}


def _load_npz(path: Path, downscale: int) -> tuple[dict[str, Split], float, float, Tensor]:
    try:
        data = np.load(path)
        images, poses, focal = data["images"], data["poses"], float(data["focal"])
        times = torch.from_numpy(np.asarray(data["times"], dtype=np.float32)) if "times" in data else None
        near, far = (float(data[k]) if k in data else v for k, v in zip(("near", "far"), BLENDER_NEAR_FAR))
    except KeyError as error:
        raise InputError(f"{path} lacks array {error}; expected images, poses, focal (and times)") from None
    except (OSError, ValueError) as error:
        raise InputError(f"{path} is not a readable .npz ({error})") from None
    if images.ndim != 4 or poses.shape != (images.shape[0], 4, 4):
        raise InputError(f"{path}: images must be [N, H, W, 3] and poses [N, 4, 4], got {images.shape} and {poses.shape}")
    uint8 = (np.clip(images, 0, 1) * 255 + 0.5).astype(np.uint8) if images.dtype != np.uint8 else images
    uint8 = np.stack([_downscale(im, downscale) for im in uint8])
    height, width = uint8.shape[1:3]
    focal /= downscale
    c2w = opengl_to_opencv_c2w(torch.from_numpy(poses).double()).float()
    cameras = Cameras.from_params(focal, focal, width / 2, height / 2, width, height, c2w)
    names = [f"frame_{i:03d}" for i in range(len(cameras))]
    splits = _split_by_list({}, cameras, torch.from_numpy(uint8), times, names, path)
    return splits, near, far, torch.tensor(BLENDER_AABB)


def detect_format(path: Path) -> tuple[str, Path]:
    path = Path(path)
    if not path.exists():
        raise InputError(f"dataset {path} does not exist")
    if path.is_file() and path.suffix == ".npz":
        return "npz", path
    if path.is_dir():
        if (path / "transforms_train.json").exists():
            return "blender", path
        if (path / "transforms.json").exists():
            return "nerfstudio", path
        npz = sorted(path.glob("*.npz"))
        if len(npz) == 1:
            return "npz", npz[0]
    raise InputError(f"{path} is not a dataset: expected transforms_train.json (Blender), transforms.json "
                     f"(nerfstudio / vidnerf ingest) or a .npz (tiny D-NeRF)")


def read_splits(kind: str, root: Path, downscale: int) -> tuple[dict[str, Split], float, float, Tensor]:
    """The splits of a dataset of format ``kind`` (:func:`detect_format`) at ``root``, its near and far, its box."""
    return {"blender": _load_blender, "nerfstudio": _load_nerfstudio, "npz": _load_npz}[kind](root, downscale)
