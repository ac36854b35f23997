"""Screening of decomposition settings on a validation split (docs/TUNING.md's rule: presets are chosen on
validation, never on the test frames) -> bench/results/decomposition/screen_<name>.json.

Each setting trains ``decomp`` for ``--steps`` steps (a step count, not a time budget, so that runs sharing the
CPU with other work still compare; ``--minutes`` trains for a time budget instead, for settings that change a
step's cost) on the demo's synthetic video (bench/decomposition.py's, 160x120) with every
7th training frame held out (``--holdout-times 7``), and is scored on those held-out frames: mask IoU against
``masks/``, the static layer against ``static/``, the full render. ``--video cat``: the same on cat.mp4 (as
ingested for bench/decomposition.py, full size; no masks or static frames, so the full render only), where the
setting ``fastdyn`` (the fastdyn model) is the bar's reference.

    .venv/bin/python bench/decomposition_screen.py --settings base release_0.5 release_0.25
    .venv/bin/python bench/decomposition_screen.py --video cat --minutes 5 --eval-every 3 --settings base fastdyn

``--rescore TAG`` trains nothing: it scores the runs of the records of ``TAG`` (the same ``--settings``,
``--seed``, ``--minutes``, ``--video``) again, with ``--render-steps-per-cell S`` for a render setting (docs/
TUNING.md: a render setting is screened on the same weights), into records tagged ``--tag``:

    .venv/bin/python bench/decomposition_screen.py --minutes 2.5 --seed 1 --settings base --rescore s46 \
        --render-steps-per-cell 3 --tag s46-render-3
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.cpu import cpu_record  # noqa: E402
from bench.decomposition import DOWNSCALE, RESULTS, WORK, cat_video, static_mesh_chamfer, synthetic_video  # noqa: E402
from models.presets import DECOMP_DYNAMIC, PRESETS  # noqa: E402
from pipeline.evaluate import evaluate  # noqa: E402
from pipeline.io import atomic_write_json  # noqa: E402
from pipeline.train import TrainConfig, train  # noqa: E402
from pipeline.train_config import read_run_config  # noqa: E402
from studies.decomposition.report import screen_suffix  # noqa: E402

HOLDOUT = 7
STATIC_FASTDYN_SHAPE = {"resolutions": (32, 64, 128), "channels": 16}  # the static field's planes as fastdyn's
# name -> decomp model overrides of the preset as it is when run (each record holds the settings it resolved to:
# the results before robust_final 1 became the default ran with a constant trim)
SETTINGS = {
    "base": {},
    "trim_constant": {"robust_final": 0.0},  # the trim at 0.9 throughout (the preset before robust_final 1)
    "release_0.5": {"robust_release": 0.5},  # the trim for the first half, then the mask-weighted static loss
    "release_0.25": {"robust_release": 0.25},
    "area_3e-3": {"dynamic_area_weight": 3e-3},  # the penalty on the dynamic field's opacity (default 1e-2)
    "area_3e-2": {"dynamic_area_weight": 3e-2},
    "persistence_0": {"persistence_weight": 0.0},  # no dynamic lookup at a second time (a cheaper step)
    "skew_1": {"entropy_skew": 1.0},  # the entropy's peak at a share of 1/2 rather than 0.71
    "final_0.97": {"robust_final": 0.97},  # the trim's quantile rising from 0.9 to 0.97 over training
    "final_0.99": {"robust_final": 0.99},
    "final_1": {"robust_final": 1.0},  # nothing trimmed by the end
    "final_0.99_persistence_0": {"robust_final": 0.99, "persistence_weight": 0.0},  # no second dynamic lookup
    # a share of each batch drawn by the static layer's error (pipeline.data.error_map)
    "errors_0.1": {"error_sampling": 0.1},
    "errors_0.25": {"error_sampling": 0.25},
    "errors_0.5": {"error_sampling": 0.5},
    # the dynamic field as fastdef's: a canonical object through a grid deformation (one shape for every time)
    "deformed": {"dynamic_deformation": PRESETS["decomp"]["deformed"]["dynamic_deformation"]},
    # mip-NeRF 360's distortion loss on each field's weights (models.rendering.LossConfig.distortion)
    "distortion_1e-3": {"distortion_weight": 1e-3},
    "distortion_1e-2": {"distortion_weight": 1e-2},
    # a rigid motion prior (models.dynamic.TrackDeformation): the dynamic field moved along a path of 8 knots,
    # alone (one shape for every time) or with its time planes for what the path does not explain
    "track_8": {"dynamic_track": 8, "dynamic": {**DECOMP_DYNAMIC, "time_resolution": None}},
    "track_8_residual": {"dynamic_track": 8},
    # the dynamic field looked up only in its own occupancy grid's cells (DecomposedField.dynamic_grid): from the
    # start, or after a quarter of training (until then everywhere); cheaper steps, so screened at equal time
    "dynamic_grid": {"dynamic_occupancy": True},
    "dynamic_grid_from_0.25": {"dynamic_occupancy": True, "dynamic_sparse_from": 0.25},
    # its cells empty below an opacity of 1e-2 a step, never lowered to the mean (the grid may empty)
    "dynamic_grid_absolute": {"dynamic_occupancy": True, "dynamic_threshold": 1e-2},
    "dynamic_grid_absolute_from_0.25": {"dynamic_occupancy": True, "dynamic_threshold": 1e-2,
                                        "dynamic_sparse_from": 0.25},
    # the dynamic grid in use from a tenth of training, not a quarter: a step before it costs 1.3-1.4x one after
    # (cat.mp4, s34: 178-184 ms over the first quarter, 124-138 after)
    "dynamic_sparse_from_0.1": {"dynamic_sparse_from": 0.1},
    # the dynamic field's area penalty a tenth of the preset's (cat.mp4: the dynamic layer stayed nearly empty)
    "area_1e-3": {"dynamic_area_weight": 1e-3},
    # the static field as wide as fastdyn's (16 channels a plane, not 8)
    "static_channels_16": {"channels": 16},
    # both fields learn from the full render over the last half (the static field's own trimmed loss before)
    "robust_until_0.5": {"robust_until": 0.5},
    "robust_until_0.25": {"robust_until": 0.25},  # a robust phase of a quarter of training (cat.mp4: the trim costs)
    # the static field shaped like fastdyn's (three levels to 128 at 16 channels, not four to 256 at 8), alone and
    # with the shorter robust phase
    "static_fastdyn_shape": STATIC_FASTDYN_SHAPE,
    "robust_until_0.25_static_fastdyn_shape": {"robust_until": 0.25, **STATIC_FASTDYN_SHAPE},
    # gradients only for the samples that carry weight (fastdyn's train_min_weight): cheaper steps
    "min_weight_1e-4": {"train_min_weight": 1e-4},
    # with the static field's levels faded in coarse to fine (fastdyn's level_ramp)
    "min_weight_1e-4_ramp_0.3": {"train_min_weight": 1e-4, "level_ramp": 0.3},
    # with the dynamic field as wide as fastdyn's (16 channels a plane, a 64-wide MLP)
    "min_weight_1e-4_dynamic_wide": {"train_min_weight": 1e-4,
                                     "dynamic": {**DECOMP_DYNAMIC, "channels": 16, "hidden": 64}},
    "min_weight_1e-4_area_1e-3": {"train_min_weight": 1e-4, "dynamic_area_weight": 1e-3},
    # a video's exposure drift corrected per time (models.exposure, 16 time cells), with the area penalty at 1e-3
    "min_weight_1e-4_exposure_16": {"train_min_weight": 1e-4, "exposure_cells": 16},
    "min_weight_1e-4_area_1e-3_exposure_16": {"train_min_weight": 1e-4, "dynamic_area_weight": 1e-3,
                                              "exposure_cells": 16},
    # the dynamic field looked up everywhere (no grid of its own), the rest as min_weight_1e-4
    "min_weight_1e-4_no_dynamic_grid": {"train_min_weight": 1e-4, "dynamic_occupancy": False},
    # the two fields plainly summed: no decomposition losses, no robust static field, no dynamic grid (what the
    # decomposition's machinery costs the full render)
    "plain_sum": {"train_min_weight": 1e-4, "dynamic_area_weight": 0.0, "entropy_weight": 0.0,
                  "mask_entropy_weight": 0.0, "robust_static": 0.0, "dynamic_occupancy": False},
    # no decomposition losses at all: how far the composed fields' full render gets without them
    "min_weight_1e-4_no_losses": {"train_min_weight": 1e-4, "dynamic_area_weight": 0.0, "entropy_weight": 0.0,
                                  "mask_entropy_weight": 0.0},
    # steps of 2^14 samples, not 2^15: twice the steps of half the rays (lego `fast` at 10 minutes gained 1.2 dB
    # on val from 2^16 against 2^17, session 32)
    "samples_2e14": {"target_samples": 2**14},
    # a fourth static level, 256 cells at 16 channels: a sharper silhouette where the sphere ends the clip as a
    # crescent 2-4 pixels wide along a static sphere's edge (session 32)
    "static_256": {"resolutions": (32, 64, 128, 256), "channels": 16},
    # fewer time cells in the dynamic field (the preset's 32 for the synthetic video's 48 frames give a cell to
    # about every frame and a half, each seen by one or two cameras; 16 and 8 tie three and six frames' cameras to
    # a cell, the sphere moving a half and a whole diameter a cell)
    "dynamic_time_16": {"dynamic": {**DECOMP_DYNAMIC, "time_resolution": 16}},
    "dynamic_time_8": {"dynamic": {**DECOMP_DYNAMIC, "time_resolution": 8}},
    "dynamic_time_12": {"dynamic": {**DECOMP_DYNAMIC, "time_resolution": 12}},
    "dynamic_time_24": {"dynamic": {**DECOMP_DYNAMIC, "time_resolution": 24}},
    # gradients only for the samples that carry weight (fastdyn's train_min_weight 1e-4), now also those the
    # static field's own render weighs while it learns from it (behind what moves): s30's 1e-4 screen dropped them
    # (IoU -0.17/-0.09)
    "min_weight_1e-4_static_alone": {"train_min_weight": 1e-4},
    # the pixel mask's entropy with its peak at 1/2 (the sample entropy keeps k = 2): a pixel the dynamic field
    # holds at 0.6-0.7, under a static haze, is pushed to 1, not to 0
    "mask_skew_1": {"mask_entropy_skew": 1.0},
    # the mask entropy's peak at a quarter (k = 1/2): a pixel the dynamic layer covers by more is pushed to 1,
    # against the colour-opacity trade (a darker, fainter sphere over the bright sky fits the same blend and the
    # area term prefers it: validation frame 3's mask has a median of 0.49-0.68 inside the sphere, s47)
    "mask_skew_0.5": {"mask_entropy_skew": 0.5},
    # random background colours for the video's opaque frames too (TrainConfig.opaque_random_background): a field
    # that lets the background through is then wrong by a random colour (s47)
    "opaque": {"opaque_random_background": True},
    "fastdyn_opaque": {"opaque_random_background": True},  # the same for fastdyn (OTHER_MODELS)
    # the static haze in front of what the dynamic field shows (DecompositionLoss.veil)
    "veil_1e-2": {"veil_weight": 1e-2},
    # the dynamic field's grid per stretch of the clip (OccupancyGrid time bins): at a time, the dynamic field only
    # near where it was in that stretch, not anywhere the sphere passes over the clip
    "dynamic_bins_8": {"dynamic_time_bins": 8},
    "dynamic_bins_16": {"dynamic_time_bins": 16},
    # the renderer's grid per eighth of the clip (fastdyn's time bins, session 38): fewer samples where the sphere
    # is at other times
    "bins_8": {"time_bins": 8},
    "veil_1e-1": {"veil_weight": 1e-1},
    # the veil from the second half on (DecompositionLoss.veil_from), once the dynamic field has found its place
    "veil_1e-1_from_0.5": {"veil_weight": 1e-1, "veil_from": 0.5},
    # the dynamic field reads the static field's space planes (K-Planes' product of space and time planes, as
    # fastdyn's one field is): summed plainly, two fields with their own space planes fitted cat.mp4's frames as
    # well as fastdyn and scored 1.4 dB lower on new views (s30, plain_sum); 16 channels, the static field's
    "shared_space": {"dynamic_shares_space": True, "dynamic": {**DECOMP_DYNAMIC, "channels": 16}},
    "shared_space_plain_sum": {"dynamic_shares_space": True, "dynamic": {**DECOMP_DYNAMIC, "channels": 16},
                               "train_min_weight": 1e-4, "dynamic_area_weight": 0.0, "entropy_weight": 0.0,
                               "mask_entropy_weight": 0.0, "robust_static": 0.0, "dynamic_occupancy": False},
    # a Lambertian static field (colour without the view direction): a static edge of density that shows the
    # moving sphere to the clip's last cameras must then show the same colour to every camera that sees it
    "static_lambertian": {"direction_frequencies": None},
    # a fourth dynamic level of 256 cells (at 128 a cell is about 1.6 pixels of the 160x120 frames at the sphere)
    "dynamic_256": {"dynamic": {**DECOMP_DYNAMIC, "resolutions": (32, 64, 128, 256)}},
    # the area penalty over the first half of training only: once the sphere is the dynamic field's (the robust
    # static field ends then too), nothing pushes the dynamic field to give its edge at the clip's end to the static one
    "area_until_0.5": {"dynamic_area_until": 0.5},
    # the area term's log form (models.decomposition_losses.saturated_area): a haze pays as before (or twice), a pixel the
    # dynamic layer wholly covers 1 + 1/s times less (s46)
    "area_log_0.3": {"dynamic_area_saturation": 0.3},
    "area_2e-2_log_0.3": {"dynamic_area_weight": 2e-2, "dynamic_area_saturation": 0.3},
    # the dynamic field at fastdyn's width (32 channels a plane, a 64-wide MLP; the preset's is 8 and 32): on
    # cat.mp4 the dynamic layer is what fixes the static field's misfit even where nothing moves (s47)
    "dynamic_fastdyn_width": {"dynamic": {**DECOMP_DYNAMIC, "channels": 32, "hidden": 64}},
    "dynamic_32": {"dynamic": {**DECOMP_DYNAMIC, "channels": 32}},
    # what the decomposition's three losses cost the full render with today's preset (s30's no_losses row had
    # train_min_weight 1e-4 and the static field of then)
    "no_losses": {"dynamic_area_weight": 0.0, "entropy_weight": 0.0, "mask_entropy_weight": 0.0},
    # the dynamic layer's own colour smooth between neighbouring pixels (models.decomposition_losses.
    # patch_colour_smoothness), so the silhouette's edge pixels keep the opacity their blend needs; it needs rays
    # in 2x2 patches, whose trim is the plain one at robust_share 0 (patch_2 alone: what the patches cost, s47)
    "patch_2": {"robust_patch": 2, "robust_share": 0.0},
    "colour_smooth_0.3": {"robust_patch": 2, "robust_share": 0.0, "dynamic_colour_smoothness": 0.3},
    "colour_smooth_1": {"robust_patch": 2, "robust_share": 0.0, "dynamic_colour_smoothness": 1.0},
    # the same smoothness in space instead, without patches: the dynamic colour at each weighted sample against
    # its colour a finest cell away (models.decomposition.DecompositionRenderer.colour_jitter, s47)
    "colour_jitter_0.1": {"dynamic_colour_jitter": 0.1},
    "colour_jitter_1": {"dynamic_colour_jitter": 1.0},
    # the dynamic layer's own colour against the pixel's where it covers it (models.decomposition_losses.
    # own_colour_error): the opaque object rather than a fainter, darker layer over the bright sky (s48)
    "own_colour_0.1": {"dynamic_own_colour": 0.1},
    "own_colour_1": {"dynamic_own_colour": 1.0},
    # weighted by the mask's fourth power rather than its square: a faint correction of the static layer keeps a
    # colour of its own (at m^2 the term turned them opaque: frames 35 and 43 spilled onto the static spheres, s48)
    "own_colour_1_power_2": {"dynamic_own_colour": 1.0, "dynamic_own_colour_power": 2.0},
    "own_colour_3_power_2": {"dynamic_own_colour": 3.0, "dynamic_own_colour_power": 2.0},
    # from halfway on only, once the static field has learnt what few frames see (those spills start early)
    "own_colour_1_from_0.5": {"dynamic_own_colour": 1.0, "dynamic_own_colour_from": 0.5},
    # the static field's levels faded in coarse to fine as fastdyn's are (its static field of then: +0.5 dB on
    # cat.mp4's validation frames, s30; not screened at the present shape)
    "level_ramp_0.3": {"level_ramp": 0.3},
    # the own colour asked only of a dynamic layer in front of what the static field shows behind it (beyond 8
    # grid cells), not of one lying at a static surface, a correction of it (the spills of own_colour_*, s48)
    "own_colour_1_occluding_8": {"dynamic_own_colour": 1.0, "dynamic_own_colour_margin": 8.0},
    "own_colour_0.3_occluding_8": {"dynamic_own_colour": 0.3, "dynamic_own_colour_margin": 8.0},
    # with the persistence term back: an opaque patch of a static surface that few frames see is there at other
    # times too (nothing there says otherwise), the moving sphere's place of a time is seen empty at others
    "own_colour_0.1_persistence_3e-3": {"dynamic_own_colour": 0.1, "persistence_weight": 3e-3},
    "own_colour_0.1_persistence_1e-2": {"dynamic_own_colour": 0.1, "persistence_weight": 1e-2},
    "persistence_3e-3": {"persistence_weight": 3e-3},  # the persistence term alone, with the present preset
}
# settings that train another model than decomp, as a reference on the same split (fast: a static field alone)
OTHER_MODELS = {"fastdyn": "fastdyn", "fast": "fast", "fastdyn_opaque": "fastdyn"}
# video -> (its folder, made on first use; the downscale it is trained and scored at)
VIDEOS = {"synthetic": (synthetic_video, DOWNSCALE), "cat": (cat_video, 1)}
KEPT = ("mask_iou", "mask_f1", "static_psnr", "static_psnr_pooled", "psnr", "psnr_pooled", "num_images",
        "render_steps_per_cell")
# of each frame's scores, what a record keeps (where the mask is lost: bench/mask_edges.py reads the images)
PER_IMAGE = ("name", "time", "psnr", "static_psnr", "mask_iou", "mask_true_pixels", "mask_predicted_pixels",
             "mask_both_pixels")


def kept_metrics(metrics: dict) -> dict:
    """What a screen's record keeps of eval's ``metrics.json``: the pooled scores and, per frame, PER_IMAGE."""
    per_image = [{k: image[k] for k in PER_IMAGE if k in image} for image in metrics.get("per_image", [])]
    return {**{k: metrics[k] for k in KEPT if k in metrics}, "per_image": per_image}


def screen(name: str, steps: int, seed: int, minutes: float | None = None, tag: str = "", chamfer: bool = False,
           video: str = "synthetic", eval_every: int = 1) -> dict:
    """One setting; ``minutes``: a time budget instead of ``steps`` (then nothing else may run meanwhile);
    ``chamfer``: also the static mesh's Chamfer distance (exported from the training cameras); ``eval_every``:
    score every such held-out frame."""
    make_data, downscale = VIDEOS[video]
    data, run = make_data(), WORK / f"screen_{name}{tag}"
    model, overrides = OTHER_MODELS.get(name, "decomp"), SETTINGS.get(name, {})
    start = time.perf_counter()
    budget = dict(steps=steps) if minutes is None else dict(steps=10**6, max_minutes=minutes)
    summary = train(TrainConfig(data=str(data), model=model, model_overrides=overrides, downscale=downscale,
                                holdout_times=HOLDOUT, seed=seed, **budget), run, overwrite=True,
                    show_progress=False)
    seconds = time.perf_counter() - start
    metrics = evaluate(run, "heldout_times", eval_every, show_progress=False)
    resolved = read_run_config(run).model_config.resolved()
    extra = {}
    if chamfer:
        score = static_mesh_chamfer(run, WORK / f"screen_{name}{tag}_export")
        extra = {"chamfer_fraction_of_extent": score["chamfer_fraction_of_extent"], "chamfer": score["chamfer"]}
    return {"setting": name, "video": video, "model": model, "overrides": overrides, "resolved": resolved,
            "steps": summary["step"], "minutes": minutes, "seed": seed, "eval_every": eval_every,
            "split": "heldout_times", "holdout_times": HOLDOUT, "train_wall_seconds": round(seconds, 1), "train": summary,
            "metrics": {**kept_metrics(metrics), **extra}}


def rescore(name: str, source_tag: str, render_steps_per_cell: float | None, eval_every: int | None) -> dict:
    """The run of record ``screen_<name><source_tag>`` scored again on its split (no training): its training
    figures with new scores, at ``render_steps_per_cell`` steps a grid cell where given (eval's in-place output of
    the run is replaced; the source record keeps its scores)."""
    source_path = RESULTS / f"screen_{name}{source_tag}.json"
    if not source_path.exists():
        raise SystemExit(f"error: no record {source_path.relative_to(ROOT)} to rescore")
    source = json.loads(source_path.read_text())
    run = WORK / f"screen_{name}{source_tag}"
    if not (run / "checkpoint.pt").exists():
        raise SystemExit(f"error: the run {run.relative_to(ROOT)} of {source_path.name} is gone; nothing to rescore")
    every = source["eval_every"] if eval_every is None else eval_every
    start = time.perf_counter()
    metrics = evaluate(run, source["split"], every, show_progress=False, render_steps_per_cell=render_steps_per_cell)
    return {**source, "eval_every": every, "rescored_from": source_path.stem,
            "rescore_seconds": round(time.perf_counter() - start, 1),
            "metrics": {**kept_metrics(metrics), **{k: v for k, v in source["metrics"].items() if k.startswith("chamfer")}}}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--settings", nargs="+", choices=sorted(set(SETTINGS) | set(OTHER_MODELS)),
                        default=sorted(SETTINGS))
    parser.add_argument("--video", choices=sorted(VIDEOS), default="synthetic")
    parser.add_argument("--eval-every", type=int, default=None,
                        help="score every such held-out frame (default 1; with --rescore, the record's)")
    parser.add_argument("--steps", type=int, default=700)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--minutes", type=float, default=None,
                        help="train each setting this long instead of --steps (run nothing else meanwhile)")
    parser.add_argument("--chamfer", action="store_true", help="also export and score the static mesh")
    parser.add_argument("--tag", default="", help="a suffix of the record's name (a rerun beside earlier ones)")
    parser.add_argument("--rescore", default=None, metavar="TAG",
                        help="train nothing: score the runs of the TAG records of these settings again")
    parser.add_argument("--render-steps-per-cell", type=float, default=None, metavar="S",
                        help="with --rescore: render at S steps a grid cell instead of the runs' setting")
    args = parser.parse_args()
    if args.render_steps_per_cell is not None and args.rescore is None:
        parser.error("--render-steps-per-cell is for --rescore (a new run renders at its preset's setting)")
    if args.rescore is not None and args.rescore == args.tag:
        parser.error("--rescore needs another --tag than the records it scores again")
    suffix = screen_suffix(args.video, args.seed, args.minutes, args.chamfer)

    def tagged(tag: str) -> str:  # what a record's name adds to its setting's: the run's suffix, then its --tag
        return suffix + (f"_{tag}" if tag else "")

    tag = tagged(args.tag)
    for name in args.settings:
        if args.rescore is not None:
            record = {**rescore(name, tagged(args.rescore), args.render_steps_per_cell, args.eval_every),
                      "cpu": cpu_record()}
        else:
            every = 1 if args.eval_every is None else args.eval_every
            record = {"cpu": cpu_record(), **screen(name, args.steps, args.seed, args.minutes, tag, args.chamfer,
                                                    args.video, every)}
        atomic_write_json(RESULTS / f"screen_{name}{tag}.json", record)
        print(json.dumps({"setting": name, **{k: v for k, v in record["metrics"].items() if k != "per_image"}}),
              flush=True)


if __name__ == "__main__":
    main()
