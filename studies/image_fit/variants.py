"""The image-fitting study's variants: the encodings and sizes fitted, and where each fit's run folder lives."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

FREQUENCIES = (2, 4, 6, 8, 10, 12)
DEPTHS = (2, 4, 8)
WIDTHS = (64, 128, 256)
BASE_L = 6  # the depth and width sweeps use this L (below the held-out Nyquist limit at 256 px, see report)


@dataclass(frozen=True)
class Variant:
    name: str
    overrides: dict


def study_variants() -> list[Variant]:
    variants = [Variant("none", {"encoding": "none"})]
    variants += [Variant(f"pe-L{L}", {"encoding": "pe", "frequencies": L}) for L in FREQUENCIES]
    variants.append(Variant("gauss", {"encoding": "gauss"}))
    variants += [Variant(f"pe-L{BASE_L}-D{d}", {"frequencies": BASE_L, "layers": d}) for d in DEPTHS if d != 4]
    variants += [Variant(f"pe-L{BASE_L}-W{w}", {"frequencies": BASE_L, "width": w}) for w in WIDTHS if w != 256]
    return variants


def image_slug(spec: str) -> str:
    return Path(spec.replace("skimage:", "")).stem.replace(" ", "_")
