"""A video's exposure and white balance, as they drift over the clip: one affine colour change per time.

A phone's camera adjusts exposure and white balance as it moves (cat.mp4's plain wall brightens by 3 % over its
middle frames and darkens again). A space-time field (fastdyn) takes that drift into its time planes, a static
field cannot: it averages the frames and misses each by the drift, on every pixel. The correction gives each
time a gain and an offset per colour channel, ``rgb * exp(g(t)) + b(t)``, applied to a render's colours before
the background; ``g`` and ``b`` are linearly interpolated between ``cells`` values from t = 0 to t = 1 (a
clip's drift is slow) and have zero mean over them, so the field keeps the clip's average colours and the
correction only what departs from them. A gain and an offset the same over the whole image cannot show or hide
an object, so a decomposition's layers keep their meaning (nerfstudio's appearance embedding and NeRF-W's are a
latent code per image for the same drift; a per-image code has nothing to give a held-out frame, a time grid
interpolates one).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from geometry.errors import InputError


class TimeExposure(nn.Module):
    def __init__(self, cells: int):
        super().__init__()
        if cells < 2:
            raise InputError(f"exposure_cells must be 0 (off) or at least 2 time cells, got {cells}")
        self.log_gain = nn.Parameter(torch.zeros(cells, 3))
        self.offset = nn.Parameter(torch.zeros(cells, 3))

    def at(self, times: Tensor) -> tuple[Tensor, Tensor]:
        """The gain and the offset ``[R, 3]`` at ``times [R, 1]`` in [0, 1] (clamped)."""
        cells = self.log_gain.shape[0]
        position = times[:, 0].float().clamp(0, 1) * (cells - 1)
        low = position.floor().long().clamp(max=cells - 2)
        share = (position - low)[:, None]
        values = torch.cat([self.log_gain - self.log_gain.mean(0), self.offset - self.offset.mean(0)], dim=1)
        mixed = values[low] * (1 - share) + values[low + 1] * share  # [R, 6]
        return mixed[:, :3].exp(), mixed[:, 3:]

    def forward(self, rgb: Tensor, times: Tensor, opacity: Tensor | None = None) -> Tensor:
        """``rgb [R, 3]``, a composite before the background, as the camera saw it at ``times [R, 1]``: the
        offset is the scene's light, so it counts as much as the pixel's ``opacity [R, 1]`` (None: 1); a
        background added after it is not the camera's."""
        gain, offset = self.at(times)
        offset = offset if opacity is None else offset * opacity
        return rgb * gain.to(rgb) + offset.to(rgb)
