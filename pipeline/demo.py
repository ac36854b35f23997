"""``vidnerf demo``: the product's main flow end to end, on a video the project makes itself.

Render the synthetic monocular video (a camera sweeping 300 degrees around textured spheres, one of which
moves) -> ``ingest`` it as if it were a real video (frames, pycolmap SfM with the moving sphere masked out,
normalisation) and score the recovered cameras against the generator's exact ones -> train the dynamic
``fastdyn`` model on the ingested dataset (its frames carry their times) -> evaluate the held-out frames (novel
views at novel times) -> render a 360-degree orbit while time runs from the first frame to the last.
"""

from __future__ import annotations

from pathlib import Path

from geometry.errors import InputError
from pipeline.data.synthetic import SyntheticConfig, make_synthetic_dataset
from pipeline.evaluate import evaluate
from pipeline.ingest.ingest import IngestConfig, ingest, pose_accuracy
from pipeline.outputs import check_output, write_marker
from pipeline.render import OrbitConfig, render_orbit
from pipeline.train import TrainConfig, train

DEMO_VIDEO = SyntheticConfig(num_frames=48, width=320, height=240, dynamic=True)
DEMO_MINUTES = 2.0
DEMO_DOWNSCALE = 2  # SfM wants 320x240 for enough SIFT features; the model trains on 160x120


def run_demo(out: Path, show_progress: bool = True, minutes: float = DEMO_MINUTES,
             video_config: SyntheticConfig = DEMO_VIDEO, orbit_frames: int = 60,
             downscale: int = DEMO_DOWNSCALE, overwrite: bool = False) -> str:
    """The whole flow into ``out``, whose ``video/``, ``data/`` and ``run/`` a later demo replaces only with
    ``overwrite`` (and, as every command, only what vidnerf wrote)."""
    out = Path(out)
    if not (isinstance(minutes, (int, float)) and 0 < minutes < float("inf")):
        raise InputError(f"--minutes must be a positive number of training minutes, got {minutes}")
    video_config.validate()
    check_output(out, overwrite)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    if created:
        write_marker(out, "demo")
    video = make_synthetic_dataset(video_config, out / "video", overwrite=True, show_progress=show_progress)
    masks = out / "video" / "masks"
    report = ingest(video, out / "data", IngestConfig(masks=str(masks) if masks.is_dir() else None),
                    overwrite=True, show_progress=show_progress)
    accuracy = pose_accuracy(out / "data", out / "video" / "transforms.json")
    config = TrainConfig(data=str(out / "data"), model="fastdyn", preset="small", steps=3000, max_minutes=minutes,
                         downscale=downscale)
    summary = train(config, out / "run", overwrite=True, show_progress=show_progress)
    metrics = evaluate(out / "run", "test", show_progress=show_progress)
    orbit = render_orbit(out / "run", OrbitConfig(frames=orbit_frames, fps=20, time_sweep=True),
                         show_progress=show_progress)
    return "\n".join([
        f"synthetic video: {video}",
        f"ingested: {out / 'data'} ({report['frames_registered']}/{report['frames_extracted']} frames registered, "
        f"{report['seconds']['total']:.0f} s; against the true cameras: median rotation error "
        f"{accuracy['rotation_median_deg']:.2f} deg, worst position error "
        f"{100 * accuracy['position_max_fraction_of_extent']:.2f} % of the path, focal "
        f"{100 * accuracy['focal']['relative_error']:.2f} % off)",
        f"trained fastdyn model: {out / 'run'} ({summary['step']} steps, {summary['seconds']} s)",
        f"held-out frames: PSNR {metrics['psnr']:.2f} dB, SSIM {metrics['ssim']:.3f}",
        f"orbit video, time running 0 -> 1: {orbit['orbit']} (depth: {orbit['depth']})",
    ])
