"""``vidnerf demo``: the most complete real flow that exists, on data the project makes itself.

Today: render the synthetic monocular video with its exact cameras -> train the ``fast`` model on it (with the
ground-truth cameras, until ingestion lands) -> evaluate the held-out frames -> render a 360-degree orbit.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.evaluate import OrbitConfig, evaluate, render_orbit
from pipeline.synthetic import SyntheticConfig, make_synthetic_dataset
from pipeline.train import TrainConfig, train

DEMO_VIDEO = SyntheticConfig(num_frames=40, width=96, height=72, dynamic=False)
DEMO_MINUTES = 2.0


def run_demo(out: Path, show_progress: bool = True, minutes: float = DEMO_MINUTES,
             video_config: SyntheticConfig = DEMO_VIDEO, orbit_frames: int = 60) -> str:
    out = Path(out)
    video = make_synthetic_dataset(video_config, out / "video", overwrite=True, show_progress=show_progress)
    config = TrainConfig(data=str(out / "video"), model="fast", preset="small", steps=3000, max_minutes=minutes)
    summary = train(config, out / "run", overwrite=True, show_progress=show_progress)
    metrics = evaluate(out / "run", "test", show_progress=show_progress)
    orbit = render_orbit(out / "run", OrbitConfig(frames=orbit_frames, fps=20), show_progress=show_progress)
    return "\n".join([
        f"synthetic video: {video}",
        f"trained fast model: {out / 'run'} ({summary['step']} steps, {summary['seconds']} s)",
        f"held-out frames: PSNR {metrics['psnr']:.2f} dB, SSIM {metrics['ssim']:.3f}",
        f"orbit video: {orbit['orbit']} (depth: {orbit['depth']})",
    ])
