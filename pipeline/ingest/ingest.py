"""``vidnerf ingest``: a video (or an image folder) -> a posed dataset that ``vidnerf train`` reads.

Frames are chosen (sharp, distinct, spread in time) and resized for SfM; pycolmap recovers one shared camera
and the poses; the scene is normalised into [-1, 1]^3 with z up; the result is written as a nerfstudio
``transforms.json`` with per-frame ``time`` and source frame number, the COLMAP model, a point cloud and an
honest report. The camera's distortion is kept (``camera_model: OPENCV`` with ``k1 k2 p1 p2``) rather than
resampling the images: rays are generated exactly through it (``geometry.rays.undistort_pixels``), so no pixel
is lost or blurred. Everything is built in a staging folder and moved to ``--out`` only when complete.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from geometry import (
    InputError,
    RunError,
    compare_trajectories,
    opencv_to_opengl_c2w,
    opengl_to_opencv_c2w,
    rigid3d_to_c2w,
)
from geometry.normalization import SceneNormalization, normalize_scene
from pipeline.data.images import index_by_frame
from pipeline.ingest.frames import (
    VIDEO_SUFFIXES,
    decode_outcome,
    iter_frames,
    list_images,
    resize_long_side,
    scan_frames,
    select_frames,
    video_fps,
)
from pipeline.ingest.sfm import SfmConfig, SfmResult, run_sfm
from pipeline.io import atomic_write_json, write_ply
from pipeline.outputs import check_output, staged_output
from pipeline.progress import progress

REPORT_NAME = "ingest_report.json"


@dataclass(frozen=True)
class IngestConfig:
    max_frames: int = 150
    fps: float | None = None  # videos: consider at most this many frames per second of footage
    max_size: int = 1024  # long side of the SfM (and dataset) images
    # Mean grey difference (0..255) of 64-px thumbnails below which a frame repeats the last kept one: a paused
    # camera. Low on purpose: a slowly moving camera's frames still add views (apple.mp4's slowest step is 0.49).
    duplicate_threshold: float = 0.3
    masks: str | None = None  # folder of per-frame masks; non-zero pixels are excluded from SfM (moving objects)
    warn_fraction: float = 0.8
    fail_fraction: float = 0.4
    jpeg_quality: int = 95
    sfm: SfmConfig = field(default_factory=SfmConfig)

    def validate(self) -> None:
        if self.max_frames < 2:
            raise InputError(f"--max-frames must be at least 2, got {self.max_frames}")
        if self.fps is not None and self.fps <= 0:
            raise InputError(f"--fps must be positive, got {self.fps}")
        if self.max_size < 64:
            raise InputError(f"--max-size must be at least 64 pixels, got {self.max_size}")
        if not 0 <= self.fail_fraction <= self.warn_fraction <= 1:
            raise InputError("registration thresholds must satisfy 0 <= fail <= warn <= 1")
        self.sfm.validate()


REGISTRATION_HINTS = ("the scene may lack texture, the camera may move too little between frames (no parallax), or "
                      "moving objects may dominate the view; try a video that walks around the subject, --max-frames "
                      "higher for more overlap, --masks to hide moving objects, or --matcher exhaustive")


# ------------------------------------------------------------------------------------------------ conversions


def colmap_camera_fields(camera) -> dict:
    """A pycolmap camera -> nerfstudio intrinsics (``camera_model: OPENCV`` with k1 k2 p1 p2, or PINHOLE)."""
    p = [float(v) for v in camera.params]
    model = camera.model.name
    if model == "OPENCV":
        fx, fy, cx, cy, k1, k2, p1, p2 = p
    elif model == "SIMPLE_RADIAL":
        (f, cx, cy, k1), (k2, p1, p2) = p, (0.0, 0.0, 0.0)
        fx = fy = f
    elif model == "PINHOLE":
        (fx, fy, cx, cy), (k1, k2, p1, p2) = p, (0.0,) * 4
    elif model == "SIMPLE_PINHOLE":
        (f, cx, cy), (k1, k2, p1, p2) = p, (0.0,) * 4
        fx = fy = f
    else:
        raise RunError(f"camera model {model} is not supported by the dataset writer")
    fields = {"camera_model": "OPENCV" if any((k1, k2, p1, p2)) else "PINHOLE",
              "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": int(camera.width), "h": int(camera.height)}
    if fields["camera_model"] == "OPENCV":
        fields.update(k1=k1, k2=k2, p1=p1, p2=p2)
    return fields


def registered_poses(reconstruction) -> tuple[list[str], torch.Tensor]:
    """Names (sorted) and OpenCV ``c2w [N, 4, 4]`` (float64) of the registered images."""
    images = sorted((im for im in reconstruction.images.values() if im.has_pose), key=lambda im: im.name)
    return [im.name for im in images], torch.stack([rigid3d_to_c2w(im.cam_from_world()) for im in images])


def sparse_points(reconstruction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sparse points ``[P, 3]`` float64, their colours ``[P, 3]`` uint8 and track lengths ``[P]``."""
    points = list(reconstruction.points3D.values())
    xyz = np.array([p.xyz for p in points], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in points], dtype=np.uint8).reshape(-1, 3)
    tracks = np.array([p.track.length() for p in points], dtype=np.int64)
    return xyz, rgb, tracks


# ------------------------------------------------------------------------------------------------------ masks


def write_colmap_mask(mask_path: Path, out: Path, width: int, height: int) -> None:
    """COLMAP's mask for one image: 0 where the user's mask is non-zero (excluded), 255 elsewhere."""
    import cv2

    from pipeline.data.images import read_image

    mask = read_image(mask_path, "mask")
    mask = mask.max(axis=-1) if mask.ndim == 3 else mask
    mask = cv2.resize((mask > 0).astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST)
    cv2.imwrite(str(out), np.where(mask > 0, 0, 255).astype(np.uint8))


# ----------------------------------------------------------------------------------------------------- ingest


@dataclass(frozen=True)
class ChosenFrame:
    name: str  # image file name in the dataset
    source_index: int  # frame number in the video (or position in the folder)
    time: float  # in [0, 1] over the clip
    timestamp: float | None  # seconds into the video


def _choose_frames(source: Path, config: IngestConfig, show_progress: bool) -> tuple[list[ChosenFrame], dict]:
    is_video = source.is_file()
    if not is_video and config.fps is not None:
        raise InputError("--fps applies to videos; an image folder is used frame by frame")
    stride = 1
    if is_video and config.fps is not None:
        stride = max(1, round(video_fps(source) / config.fps))
    scan = scan_frames(source, stride, show_progress)
    warnings = decode_outcome(scan.num_source_frames, scan.container_frames, source)
    if scan.num_source_frames < 2:
        raise InputError(f"{source} has only {scan.num_source_frames} frame; ingestion needs a clip of a moving "
                         f"camera (at least 2 frames, ideally 30 or more)")
    positions = select_frames(scan.scores, scan.thumbs, config.max_frames, config.duplicate_threshold)
    if len(positions) < 2:
        raise InputError(f"all {len(scan.indices)} frames of {source} look the same: the camera did not move; "
                         f"film the scene while moving around it")
    span = max(1, scan.num_source_frames - 1)
    frames = [ChosenFrame(name=f"frame_{scan.indices[p]:05d}.jpg", source_index=scan.indices[p],
                          time=scan.indices[p] / span,
                          timestamp=None if scan.fps is None else scan.indices[p] / scan.fps)
              for p in positions]
    info = {"source_frames": scan.num_source_frames, "source_fps": scan.fps, "stride": stride,
            "source_size": [scan.width, scan.height], "candidates": len(scan.indices),
            "container_frames": scan.container_frames, "decode_warnings": warnings}
    return frames, info


def _write_images(source: Path, frames: list[ChosenFrame], images_dir: Path, max_size: int, quality: int,
                  show_progress: bool) -> tuple[int, int]:
    """Decode the chosen frames, resize, write JPEGs; returns the written (width, height)."""
    import imageio.v3 as iio

    by_index = {f.source_index: f for f in frames}
    size = None
    decoded = iter_frames(source, set(by_index))
    for index, image in progress(decoded, "frames: write", enabled=show_progress, total=len(frames)):
        image = resize_long_side(image, max_size)
        size = (image.shape[1], image.shape[0])
        iio.imwrite(images_dir / by_index[index].name, image, quality=quality)
    return size


def _write_masks(mask_folder: Path, source: Path, frames: list[ChosenFrame], out: Path, size: tuple[int, int]) -> list[str]:
    """COLMAP masks for the frames that have one; warnings for those that do not."""
    if not Path(mask_folder).is_dir():
        raise InputError(f"--masks {mask_folder} is not a folder")
    index = index_by_frame(mask_folder)
    source_stems = None
    if source.is_dir():
        source_stems = [p.stem for p in list_images(source)]
    out.mkdir(parents=True, exist_ok=True)
    missing = []
    for frame in frames:
        keys = ([source_stems[frame.source_index]] if source_stems else []) + [f"#{frame.source_index}"]
        match = next((index[k] for k in keys if k in index), None)
        if match is None:
            missing.append(frame.name)
            continue
        write_colmap_mask(match, out / f"{frame.name}.png", *size)
    if len(missing) == len(frames):
        raise InputError(f"--masks {mask_folder}: no mask matches any chosen frame; name masks by frame number "
                         f"(e.g. 00012.png for frame 12) or by the source image's name")
    return [f"{len(missing)} of {len(frames)} frames have no mask and are used unmasked"] if missing else []


def registration_outcome(sfm: SfmResult, num_frames: int, config: IngestConfig) -> list[str]:
    """Warnings for a weak registration; RunError (nothing written) for a failed one."""
    registered = 0 if sfm.reconstruction is None else sfm.reconstruction.num_reg_images()
    fraction = registered / num_frames
    if sfm.reconstruction is None or registered < 2:
        raise RunError(f"structure from motion found no model for the {num_frames} frames: {REGISTRATION_HINTS}")
    if fraction < config.fail_fraction:
        raise RunError(f"only {registered} of {num_frames} frames ({fraction:.0%}) registered, below "
                       f"{config.fail_fraction:.0%}: {REGISTRATION_HINTS}")
    warnings = []
    if fraction < config.warn_fraction:
        warnings.append(f"only {registered} of {num_frames} frames ({fraction:.0%}) registered: {REGISTRATION_HINTS}")
    if sfm.num_models > 1:
        warnings.append(f"the frames split into {sfm.num_models} models; the largest is kept")
    return warnings


def transforms_payload(camera, names: list[str], c2w: torch.Tensor, frames: list[ChosenFrame],
                       norm: SceneNormalization) -> dict:
    """The nerfstudio ``transforms.json`` payload of the registered frames ``names`` with OpenCV ``c2w
    [N, 4, 4]`` from COLMAP, in the normalised world."""
    c2w_gl = opencv_to_opengl_c2w(norm.transform.apply_c2w(c2w))
    by_name = {f.name: f for f in frames}
    payload = colmap_camera_fields(camera)
    payload.update(
        aabb=norm.aabb.tolist(), near=norm.near, far=norm.far,
        normalization={"matrix": norm.matrix().tolist(), "scale": norm.transform.scale,
                       "meaning": "x_dataset = matrix @ [x_colmap, 1]: COLMAP's world (sparse/0) -> this file's world "
                                  "(z up, scene in [-1, 1]^3); camera axes are OpenGL here, OpenCV in sparse/0"},
        frames=[{"file_path": f"images/{name}", "transform_matrix": c2w_gl[i].tolist(),
                 "time": by_name[name].time, "frame_index": by_name[name].source_index,
                 **({"timestamp": by_name[name].timestamp} if by_name[name].timestamp is not None else {})}
                for i, name in enumerate(names)],
    )
    return payload


def pose_accuracy(dataset: Path, reference_json: Path, by_name: bool = False) -> dict:
    """An ingested ``dataset`` against a ``transforms.json`` of the same capture (ground truth, or another
    tool's poses): frames matched by source frame number, or with ``by_name`` by the source image's file name
    (for image folders); rotation / position errors after a Sim(3) alignment and the focal length's relative
    error (ours rescaled to the source resolution)."""
    ours = json.loads((Path(dataset) / "transforms.json").read_text())
    theirs = json.loads(Path(reference_json).read_text())
    report = json.loads((Path(dataset) / REPORT_NAME).read_text())
    if by_name:
        names = [p.name for p in list_images(Path(report["source"]))]
        reference = {Path(f["file_path"]).name: f for f in theirs["frames"]}
        key = lambda frame: names[frame["frame_index"]]  # noqa: E731
    else:
        reference = {f["frame_index"]: f for f in theirs["frames"]}
        key = lambda frame: frame["frame_index"]  # noqa: E731
    pairs = [(f["transform_matrix"], reference[key(f)]["transform_matrix"]) for f in ours["frames"]
             if key(f) in reference]
    if len(pairs) < 3:
        raise InputError(f"{reference_json} shares fewer than 3 frames with {dataset}; nothing to compare")
    estimated, truth = (opengl_to_opencv_c2w(torch.tensor(list(m), dtype=torch.float64)) for m in zip(*pairs))
    scale = report["source_size"][0] / ours["w"]
    ours_focal = 0.5 * (ours["fl_x"] + ours["fl_y"]) * scale
    their_focal = 0.5 * (theirs["fl_x"] + theirs.get("fl_y", theirs["fl_x"]))
    return {**compare_trajectories(estimated, truth).summary(),
            "focal": {"ours": ours_focal, "reference": their_focal, "relative_error": abs(ours_focal / their_focal - 1)}}


def ingest(source: Path, out: Path, config: IngestConfig = IngestConfig(), overwrite: bool = False,
           show_progress: bool = True) -> dict:
    """Build the dataset at ``out`` from ``source`` (video file or image folder); returns the report."""
    config.validate()
    source, out = Path(source), Path(out)
    if not source.exists():
        raise InputError(f"{source} does not exist; give a video file ({', '.join(VIDEO_SUFFIXES)}) or an image folder")
    inputs = [source] + ([config.masks] if config.masks else [])
    check_output(out, overwrite, inputs)  # fail before the work, not after
    seconds, start = {}, time.perf_counter()
    frames, source_info = _choose_frames(source, config, show_progress)
    with staged_output(out, "ingest", overwrite, inputs) as tmp:
        images_dir = tmp / "images"
        images_dir.mkdir()
        size = _write_images(source, frames, images_dir, config.max_size, config.jpeg_quality, show_progress)
        seconds["frames"] = time.perf_counter() - start
        work = tmp / ".colmap"
        warnings, mask_dir = list(source_info["decode_warnings"]), None
        if config.masks is not None:
            mask_dir = work / "masks"
            warnings += _write_masks(Path(config.masks), source, frames, mask_dir, size)
        sfm = run_sfm(images_dir, work, config.sfm, is_video=source.is_file(), mask_dir=mask_dir,
                      show_progress=show_progress)
        seconds.update(sfm.seconds)
        warnings += registration_outcome(sfm, len(frames), config)

        start_write = time.perf_counter()
        rec = sfm.reconstruction
        camera = rec.cameras[next(iter(rec.cameras))]  # the one shared camera
        names, c2w = registered_poses(rec)
        xyz, rgb, tracks = sparse_points(rec)
        norm = normalize_scene(c2w, torch.from_numpy(xyz))
        atomic_write_json(tmp / "transforms.json", transforms_payload(camera, names, c2w, frames, norm))
        (tmp / "sparse" / "0").mkdir(parents=True)
        rec.write(str(tmp / "sparse" / "0"))
        write_ply(tmp / "points3D.ply", norm.transform.apply_points(torch.from_numpy(xyz)).numpy(), rgb)
        unregistered = sorted({f.name for f in frames} - set(names))
        for name in unregistered:  # the dataset lists only posed frames; their images would be orphans
            (images_dir / name).unlink()
        shutil.rmtree(work)
        seconds["write"] = time.perf_counter() - start_write
        seconds["total"] = time.perf_counter() - start
        report = ingest_report(source, source_info, frames, names, sfm, tracks, size, seconds, warnings, unregistered,
                               config)
        atomic_write_json(tmp / REPORT_NAME, report)
    return report


def ingest_report(source: Path, source_info: dict, frames: list[ChosenFrame], names: list[str], sfm: SfmResult,
                  tracks: np.ndarray, size: tuple[int, int], seconds: dict, warnings: list[str],
                  unregistered: list[str], config: IngestConfig) -> dict:
    """What ``ingest_report.json`` records: the frames, the registration's quality, the time of each stage."""
    import pycolmap

    rec = sfm.reconstruction
    camera = rec.cameras[next(iter(rec.cameras))]
    return {
        "source": str(source), **source_info,
        "frames_extracted": len(frames), "frames_registered": len(names),
        "registered_fraction": len(names) / len(frames),
        "mean_reprojection_error": float(rec.compute_mean_reprojection_error()),
        "mean_track_length": float(tracks.mean()) if len(tracks) else 0.0,
        "num_points3D": int(rec.num_points3D()),
        "num_models": sfm.num_models, "matcher": sfm.matcher, "mapper": config.sfm.mapper,
        "image_size": list(size),
        "camera": {"model": camera.model.name, "params": [float(v) for v in camera.params]},
        "undistortion": "kept: rays are generated through the OPENCV distortion; images are not resampled",
        "seconds": {k: round(v, 3) for k, v in seconds.items()},
        "warnings": warnings, "unregistered": unregistered,
        "pycolmap": pycolmap.__version__, "config": asdict(config),
    }
