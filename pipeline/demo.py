"""``vidnerf demo``: the most complete real flow that exists, on data the project makes itself.

Today: render the synthetic dynamic monocular video with its ground-truth cameras. Each later stage
(ingest -> train -> render-orbit) joins here as it lands.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.synthetic import SyntheticConfig, make_synthetic_dataset


def run_demo(out: Path, show_progress: bool = True) -> str:
    out = Path(out)
    video_path = make_synthetic_dataset(SyntheticConfig(), out / "video", overwrite=True, show_progress=show_progress)
    return f"demo video: {video_path}\nground-truth cameras: {out / 'video' / 'transforms.json'}"
