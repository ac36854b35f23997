"""Posed-image datasets behind one interface (:class:`Dataset`: the splits a format reader gives,
:mod:`pipeline.data.readers`, with the near/far bounds, the scene box and the background), and the training
batches drawn from them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import torch
from torch import Tensor

from geometry import InputError, RayBundle, rays_from_pixels
from geometry.rays import sample_patches, sample_pixels
from pipeline.data.images import composite_over
from pipeline.data.readers import Split, detect_format, read_splits

BACKGROUNDS = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0)}
# "auto": what the literature composites Blender RGBA over, and what the tiny npz has baked into its RGB.
AUTO_BACKGROUND = {"blender": "white", "nerfstudio": "white", "npz": "black"}


@dataclass
class Dataset:
    format: str
    root: Path
    splits: dict[str, Split]
    near: float
    far: float
    aabb: Tensor  # [2, 3] min and max corner of the scene box in world space
    background: Tensor  # [3]

    def split(self, name: str) -> Split:
        if name not in self.splits:
            raise InputError(f"{self.root} has no '{name}' split; it has: {', '.join(self.splits)}")
        return self.splits[name]

    @property
    def has_times(self) -> bool:
        return self.splits["train"].times is not None


def whole_batch(num_rays: int, unit: int) -> int:
    """``num_rays`` rounded down to a multiple of ``unit`` (whole patches, whole shares), at least one ``unit``."""
    return max(num_rays // unit, 1) * unit


def sample_batch(split: Split, dataset: Dataset, num_rays: int, generator: torch.Generator,
                 background: Tensor | None = None, patch: int = 1, pixels: tuple[Tensor, Tensor] | None = None
                 ) -> tuple[RayBundle, Tensor]:
    """Random rays ``[R]`` across all images of the split, each with its march jitter, and their target colours
    ``[R, 3]``; with ``patch`` > 1 in ``patch x patch`` squares of pixels (``R = whole_batch(num_rays, patch^2)``,
    each square's rays consecutive, see :func:`geometry.sample_patches`). ``pixels``: the rays' ``(camera
    indices [R], (x, y) [R, 2])`` already drawn (an error map's batch), instead of uniform ones."""
    if pixels is not None:
        camera_idx, pixels = pixels
    elif patch > 1:
        camera_idx, pixels = sample_patches(split.cameras, whole_batch(num_rays, patch * patch) // patch ** 2, patch,
                                            generator)
    else:
        camera_idx, pixels = sample_pixels(split.cameras, num_rays, generator)
    values = split.images[camera_idx, pixels[:, 1], pixels[:, 0]].float() / 255.0
    colors = composite_over(values, dataset.background if background is None else background)
    times = None if split.times is None else split.times[camera_idx][:, None]
    rays = rays_from_pixels(split.cameras, camera_idx, pixels.float() + 0.5, dataset.near, dataset.far, times)
    return replace(rays, jitter=torch.rand(rays.shape[0], 1, generator=generator)), colors


def jitter_times(times: Tensor, amount: float, generator: torch.Generator) -> Tensor:
    """``[R, 1]`` times in [0, 1], each moved by a uniform draw from ``[-amount, amount]`` and reflected back into
    [0, 1] at the clip's ends (so the ends get as many jittered rays as any other time, none piled on them).

    Training on jittered times lets each frame's rays also fit the times beside its own: a time is then fitted
    by the cameras of every frame within ``amount`` of it, which matters most at the clip's ends, where only
    the frames on one side exist. ``amount`` in [0, 1] (TrainConfig.validate checks ``time_jitter``)."""
    if amount == 0:
        return times
    moved = times + (torch.rand(times.shape, generator=generator) * 2 - 1).to(times) * amount
    moved = moved.abs()  # reflect below 0 ...
    return torch.where(moved > 1, 2 - moved, moved)  # ... and above 1


HELD_OUT_TIMES = "heldout_times"


def hold_out_times(splits: dict[str, Split], every: int, ends: bool = False) -> dict[str, Split]:
    """Move every ``every``-th training frame, in time order, to a ``heldout_times`` split: the
    time-interpolation check (train on the other times, score the model on these unseen ones). ``ends``: the
    first and the last training frame go there too, the check of times beyond the trained ones (a video's last
    frame is a test frame by the LLFF convention, one frame past the last trained time); ``every`` 0 with
    ``ends``: those two only."""
    train = splits["train"]
    if train.times is None:
        raise InputError("--holdout-times and --holdout-ends need a dynamic dataset (frames with a 'time'); "
                         "this one has none")
    if (every or not ends) and (every < 2 or len(train) < 2 * every):
        raise InputError(f"--holdout-times must be at least 2 and leave frames to train on; got {every} for "
                         f"{len(train)} training frames")
    if ends and len(train) < 4:
        raise InputError(f"--holdout-ends needs at least 4 training frames, got {len(train)}")
    order = torch.argsort(train.times, stable=True)
    position = torch.arange(len(order))
    held = position % every == every // 2 if every else torch.zeros(len(order), dtype=torch.bool)  # inner times
    if ends:
        held |= (position == 0) | (position == len(order) - 1)
    pick = lambda idx: Split(train.cameras[idx], train.images[idx], train.times[idx],  # noqa: E731
                             [train.names[i] for i in idx.tolist()])
    return {**splits, "train": pick(order[~held]), HELD_OUT_TIMES: pick(order[held])}


def load_dataset(path: Path, downscale: int = 1, background: str = "auto", holdout_times: int = 0,
                 holdout_ends: bool = False) -> Dataset:
    """Load any supported dataset; ``downscale`` is an integer factor, ``background`` auto, white or black;
    ``holdout_times`` > 0 moves every such training frame (in time order) to a ``heldout_times`` split, and
    ``holdout_ends`` the first and last training frames (see :func:`hold_out_times`)."""
    if downscale < 1 or int(downscale) != downscale:
        raise InputError(f"--downscale must be a whole number >= 1, got {downscale}")
    if background not in BACKGROUNDS and background != "auto":
        raise InputError(f"background must be auto, white or black, got {background!r}")
    kind, root = detect_format(path)
    background = AUTO_BACKGROUND[kind] if background == "auto" else background
    splits, near, far, aabb = read_splits(kind, root, int(downscale))
    if not near < far:
        raise InputError(f"{root}: near ({near}) must be below far ({far})")
    if holdout_times or holdout_ends:
        splits = hold_out_times(splits, int(holdout_times), bool(holdout_ends))
    return Dataset(kind, Path(path), splits, near, far, aabb, torch.tensor(BACKGROUNDS[background]))
