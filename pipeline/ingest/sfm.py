"""Structure from motion with pycolmap, in-process and headless (CPU SIFT, no Qt, no COLMAP binary).

SIFT features with one shared camera, sequential matching with overlap for video (exhaustive for small
image sets), incremental or global mapping, the largest model kept. Stages report progress with an ETA: the
extraction and matching stages run over slices of the images and pairs, the mapper through its per-image
callback.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from geometry.errors import InputError, RunError, require_choice
from pipeline.progress import progress

CAMERA_MODELS = ("OPENCV", "SIMPLE_RADIAL", "PINHOLE", "SIMPLE_PINHOLE")
MATCHERS = ("auto", "sequential", "exhaustive")
MAPPERS = ("incremental", "global")
EXHAUSTIVE_UP_TO = 40  # image folders this small are matched exhaustively under "auto"
SMALL_IMAGE = 640


@dataclass(frozen=True)
class SfmConfig:
    camera_model: str = "SIMPLE_RADIAL"
    matcher: str = "auto"
    mapper: str = "incremental"
    max_features: int = 4096
    overlap: int = 10  # sequential matching: each frame against the next `overlap` (and 2^k further) frames
    # SIFT's first octave: -1 upsamples 2x first (COLMAP's default), worth it on small images (the synthetic
    # 320x240 video: 0.27 vs 0.60 degrees median rotation error) and ~3x the time on large ones. None: -1 up to
    # SMALL_IMAGE pixels on the long side, else 0.
    first_octave: int | None = None
    fast_bundle_adjustment: bool = True  # COLMAP's video-data settings: global BA after 40 % growth, not 10 %
    num_threads: int = -1
    seed: int = 0
    # Two runs give the same cameras (bit-identical): SIFT on one thread (with several, images get their
    # database ids in finishing order, and the mapper depends on them), a seeded RANSAC in two-view verification
    # (its per-thread generators otherwise differ), the mapper on one thread (several left ~1e-13 on cat.mp4).
    # Measured: no slower on cat.mp4 (66 s against 78 s; mapping 31 against 35-44 s), +1.5 s of extraction on the
    # 36-frame synthetic video. False: every stage on all cores, cameras vary from run to run.
    deterministic: bool = True

    def validate(self) -> None:
        require_choice("--camera-model", self.camera_model, CAMERA_MODELS)
        require_choice("--matcher", self.matcher, MATCHERS)
        require_choice("--mapper", self.mapper, MAPPERS)
        if self.max_features < 256:
            raise InputError(f"--max-features must be at least 256, got {self.max_features}")
        if self.overlap < 1:
            raise InputError(f"--overlap must be at least 1, got {self.overlap}")


@dataclass
class SfmResult:
    reconstruction: object | None  # pycolmap.Reconstruction, the largest model; None when none was found
    num_models: int
    matcher: str
    seconds: dict[str, float] = field(default_factory=dict)


def sequential_pairs(names: list[str], overlap: int) -> list[tuple[str, str]]:
    """COLMAP's sequential pairs with quadratic overlap: each image with the next ``overlap`` images and with
    those 2^k images later (k < overlap), which ties distant parts of a long clip together."""
    offsets = sorted(set(range(1, overlap + 1)) | {2**k for k in range(overlap)})
    return [(names[i], names[i + d]) for i in range(len(names)) for d in offsets if i + d < len(names)]


def exhaustive_pairs(names: list[str]) -> list[tuple[str, str]]:
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]


def chunks(items: list, count: int) -> list[list]:
    """``items`` in about ``count`` consecutive, non-empty pieces."""
    size = max(1, -(-len(items) // max(1, count)))
    return [items[i:i + size] for i in range(0, len(items), size)]


# pycolmap reports no progress from inside a call, and reading its database while it writes is unsafe (two
# SQLite copies in one process corrupt each other's locks: SIGBUS). So extraction and matching run as a
# sequence of calls over slices of the images / pairs, and the bar moves between calls.
PROGRESS_CHUNKS = 5  # each call costs ~0.3-0.8 s of set-up (apple.mp4: 10 slices made matching 6 s -> 11 s)


def image_names(image_dir: Path) -> list[str]:
    names = sorted(p.name for p in Path(image_dir).iterdir() if p.is_file())
    if len(names) < 2:
        raise InputError(f"structure from motion needs at least 2 images, got {len(names)}")
    return names


def extract_features(image_dir: Path, database: Path, config: SfmConfig, mask_dir: Path | None = None,
                     show_progress: bool = True) -> None:
    """SIFT on every image of ``image_dir`` into ``database``, one shared camera of ``config.camera_model``;
    ``mask_dir/<image name>.png`` (COLMAP's convention: 0 = ignore) keeps features off masked pixels."""
    import pycolmap

    pycolmap.logging.minloglevel = 3  # fatal only: COLMAP logs every step, and its errors become our own one-line ones
    names = image_names(image_dir)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = config.camera_model
    if mask_dir is not None:
        reader.mask_path = str(mask_dir)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 1 if config.deterministic else config.num_threads
    extraction.sift.max_num_features = config.max_features
    if config.first_octave is not None:
        extraction.sift.first_octave = config.first_octave
    else:
        from pipeline.data.images import read_image

        long_side = max(read_image(Path(image_dir) / names[0], "image").shape[:2])
        extraction.sift.first_octave = -1 if long_side <= SMALL_IMAGE else 0
    with progress(None, "sfm: extract SIFT", enabled=show_progress, total=len(names)) as bar:
        for i, piece in enumerate(chunks(names, PROGRESS_CHUNKS)):
            if i == 1:
                reader.existing_camera_id = 1  # later slices share the camera the first one created
            pycolmap.extract_features(database, image_dir, image_names=piece, camera_mode=pycolmap.CameraMode.SINGLE,
                                      reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
            bar.update(len(piece))


def match_features(database: Path, work_dir: Path, pairs: list[tuple[str, str]], config: SfmConfig,
                   description: str = "sfm: match", show_progress: bool = True) -> None:
    """Match and geometrically verify the image ``pairs`` (by name) of ``database``."""
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = config.num_threads
    verification = pycolmap.TwoViewGeometryOptions()
    if config.deterministic:
        verification.ransac.random_seed = config.seed
    pairing = pycolmap.ImportedPairingOptions()
    with progress(None, description, enabled=show_progress, total=len(pairs)) as bar:
        for i, piece in enumerate(chunks(pairs, PROGRESS_CHUNKS)):
            pair_list = Path(work_dir) / f"pairs_{i:02d}.txt"
            pair_list.write_text("".join(f"{a} {b}\n" for a, b in piece))
            pairing.match_list_path = str(pair_list)
            pycolmap.match_image_pairs(database, matching_options=matching, pairing_options=pairing,
                                       verification_options=verification, device=pycolmap.Device.cpu)
            bar.update(len(piece))


def run_sfm(image_dir: Path, work_dir: Path, config: SfmConfig, is_video: bool, mask_dir: Path | None = None,
            show_progress: bool = True) -> SfmResult:
    """Reconstruct the images in ``image_dir`` (all one camera); ``work_dir`` receives ``database.db`` and
    the models under ``sparse/``. Raises RunError when pycolmap fails outright."""
    config.validate()
    names = image_names(image_dir)
    database = Path(work_dir) / "database.db"
    sparse = Path(work_dir) / "sparse"
    sparse.mkdir(parents=True, exist_ok=True)
    seconds = {}
    start = time.perf_counter()
    extract_features(image_dir, database, config, mask_dir, show_progress)
    seconds["extract"] = time.perf_counter() - start

    matcher = config.matcher
    if matcher == "auto":
        matcher = "sequential" if is_video or len(names) > EXHAUSTIVE_UP_TO else "exhaustive"
    pairs = sequential_pairs(names, config.overlap) if matcher == "sequential" else exhaustive_pairs(names)
    start = time.perf_counter()
    match_features(database, work_dir, pairs, config, f"sfm: match ({matcher}, {len(pairs)} pairs)", show_progress)
    seconds["match"] = time.perf_counter() - start

    start = time.perf_counter()
    try:
        models = _map(database, image_dir, sparse, config, len(names), show_progress)
    except Exception as error:  # pycolmap raises bare RuntimeErrors / ValueErrors from C++
        raise RunError(f"pycolmap mapping failed: {error}") from error
    seconds["map"] = time.perf_counter() - start
    if not models:
        return SfmResult(None, 0, matcher, seconds)
    largest = max(models.values(), key=lambda r: r.num_reg_images())
    return SfmResult(largest, len(models), matcher, seconds)


def _map(database: Path, image_dir: Path, sparse: Path, config: SfmConfig, num_images: int, show_progress: bool):
    import pycolmap

    if config.mapper == "global":
        options = pycolmap.GlobalPipelineOptions()
        options.random_seed = config.seed
        options.num_threads = config.num_threads
        with progress(None, "sfm: map (global)", enabled=show_progress, total=1) as bar:
            models = pycolmap.global_mapping(database, image_dir, sparse, options)
            bar.update(1)
        return models
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = config.seed
    options.num_threads = 1 if config.deterministic else config.num_threads
    if config.fast_bundle_adjustment:
        options.ba_global_frames_ratio = 1.4
        options.ba_global_points_ratio = 1.4
        options.ba_global_max_num_iterations = 30
        options.ba_local_max_num_iterations = 15
    with progress(None, "sfm: map (incremental)", enabled=show_progress, total=num_images) as bar:
        def registered():
            bar.update(min(1, num_images - bar.n))

        return pycolmap.incremental_mapping(database, image_dir, sparse, options,
                                            initial_image_pair_callback=lambda: bar.update(min(2, num_images - bar.n)),
                                            next_image_callback=registered)
