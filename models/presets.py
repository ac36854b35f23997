"""The models' named presets (what :mod:`models.registry` builds from).

Each preset is a plain set of values (saved in a run's ``config.json``): the field's configuration, the
sampler's, and the training defaults (learning rates, rays per batch) that suit it.
"""

from __future__ import annotations


def _with(preset: dict, field_values: dict | None = None, **values) -> dict:
    """``preset`` with some field values and some top-level values replaced (presets built from presets)."""
    return {**preset, **values, "field": {**preset["field"], **(field_values or {})}}


# random_background (RGBA data, see TrainConfig): off for the MLPs, as their papers trained them on white; with
# random colours the background pixels pull density down from the first steps and a ReLU field can die (dnerf
# tiny, 15 minutes on hook: zero density at all 20,000 probed points, a white image, 12.6 dB), while softplus
# density got stuck in opaque grey fog (tnerf tiny on hook: training PSNR 11.0 dB over 475 steps).
NERF = {
    # Mildenhall et al. 2020: 8x256, L = 10 / 4, 64 coarse + 128 fine samples, lr 5e-4 -> 5e-5.
    "paper": dict(field=dict(width=256, depth=8, skip=4), num_coarse=64, num_fine=128,
                  lr=5e-4, lr_final=5e-5, batch_rays=1024, random_background=False),
    # CPU budgets: narrower and shallower, fewer samples.
    "small": dict(field=dict(width=128, depth=6, skip=3), num_coarse=48, num_fine=64,
                  lr=5e-4, lr_final=5e-5, batch_rays=1024, random_background=False),
    "tiny": dict(field=dict(width=64, depth=4, skip=2), num_coarse=32, num_fine=32,
                 lr=1e-3, lr_final=1e-4, batch_rays=1024, random_background=False),
}
# fast default, target_samples 2^15: steps of 2^15 samples, not 2^17 (lego at 10 minutes on val, one day: 31.95 dB
# pooled at 4,353 steps against 30.49 at 1,205; 2^16 31.69, 2^14 31.71: at 2^14 a step's fixed cost takes over)
FAST = {
    "default": dict(field=dict(resolutions=(32, 64, 128, 256, 512), channels=8, hidden=64), grid_resolution=64,
                    steps_per_cell=4.0, update_every=16, probe_fraction=1.0, tv_weight=0.0, occupancy=True,
                    early_stop=1e-4, time_bins=1, time_bins_merge=None, skip_factor=4,
                    lr=2e-2, lr_final=2e-3, batch_rays=4096, target_samples=2**15, adam_betas=(0.9, 0.999),
                    adam_eps=1e-8, random_background=True, opaque_random_background=False, error_sampling=0.0,
                    distortion_weight=0.0, train_min_weight=0.0, exposure_cells=0, render_steps_per_cell=None),
    "small": dict(field=dict(resolutions=(64, 128), channels=8, hidden=32), grid_resolution=32,
                  steps_per_cell=4.0, update_every=16, probe_fraction=1.0, tv_weight=1e-4, occupancy=True,
                  early_stop=1e-4, time_bins=1, time_bins_merge=None, skip_factor=4,
                  lr=1e-2, lr_final=1e-3, batch_rays=2048, target_samples=2**15, adam_betas=(0.9, 0.999),
                  adam_eps=1e-8, random_background=True, opaque_random_background=False, error_sampling=0.0,
                  distortion_weight=0.0, train_min_weight=0.0, exposure_cells=0, render_steps_per_cell=None),
}
# D-NeRF's deformation network: 8x256, skip at 4, L = 10 for x and for t (as its canonical network).
DEFORMATION = {"paper": dict(width=256, depth=8, skip=4), "small": dict(width=128, depth=6, skip=3),
               "tiny": dict(width=64, depth=4, skip=2)}

PRESETS = {
    "nerf": NERF,
    # T-NeRF: NeRF's presets with gamma_t(t), L_t = 10 as D-NeRF's time encoding.
    "tnerf": {name: _with(preset, {"time_frequencies": 10}) for name, preset in NERF.items()},
    # D-NeRF: canonical NeRF + deformation network of the same size.
    "dnerf": {name: _with(preset, deformation=DEFORMATION[name]) for name, preset in NERF.items()},
    "fast": FAST,
    # fastdyn: fast + K-Planes' space-time planes and temporal smoothness; the measurements behind each value
    # are in docs/experiments.md.
    # time_resolution 32: time cells ~ a quarter of a D-NeRF scene's frames (16 and 64 scored lower or the same;
    # 8 / 16 / 32 per level, coarse to fine, lower on held-out times)
    # resolutions (32, 64, 128): three levels (on validation at 5 and 15 minutes they led four levels to 256 by
    # 0.03-0.6 dB with 1.35-1.5x the steps; the 512 level cost more steps)
    # channels 32 (K-Planes' count; 16 before): on val at 15 minutes beside the preset the same day, pooled:
    # jumpingjacks +0.71 dB (19 of 20 views higher) at 0.80x the steps, hook +0.23 (15 of 20) at 0.82x (session 40);
    # 48 the same way: jumpingjacks +0.21 at 0.85x, hook -0.16 at 0.77x, level (sessions 41-42)
    # color_padding, color_leak: a widened sigmoid with a slope beyond it, so dark colours cannot die
    # time_smoothness_weight 1e-2 (default): a tie between neighbouring times (1e-1 lower, 1e-3 within the spread)
    # time_staticness_weight 0: K-Planes' pull towards static planes did not help
    # time_tv_weight 0: K-Planes' plane TV on the space-time planes (along space), 1e-4 on held-out times at 15
    # minutes: level on hook and jumpingjacks (+0.03, -0.05 dB)
    # target_samples 2^15: steps of 2^15 samples (steps limit a 15-minute budget more than samples a step)
    # steps_per_cell 2 (default): half the samples a ray, twice the rays a step
    # render_steps_per_cell 3: renders march finer than training (training's jittered samples teach the field the
    # average over where they fall; a finer render integrates closer to it); the same val runs scored again at 3,
    # pooled: jumpingjacks +0.09 dB, hook +0.12, bouncingballs +0.08, lego +0.06 (68 of 71 views higher) at
    # 1.25-1.27x a render's time; 4 a further -0.00 to +0.02 at 1.2x more, at 0.8 s a frame (session 45)
    # level_ramp 0.3: coarse-to-fine levels (the 64 level fades in over the first 15 % of training, the 128 level
    # over the next 15 %); on held-out times at 15 minutes +0.40 dB pooled on jumpingjacks, +0.16 on hook
    # (0.15 and 0.45 on jumpingjacks' val at an equal 3,000 steps: -0.18 dB pooled each, session 44)
    # time_jitter 0: training rays at their own frame's time (pipeline.data.datasets.jitter_times)
    # exposure_cells 0 (every occupancy preset): no per-time exposure correction (models.exposure), screened on decomp
    # train_min_weight 1e-4 (default): gradients only for the samples that carry weight, steps of 2^15 of them
    # (on held-out times at 15 minutes level with every sample to +0.1 dB on jumpingjacks and hook, with 2.0-2.3x
    # the rays a second; at 5 minutes +0.21 dB, and 2^13 samples a step +0.34 there but level at 15 minutes)
    # distortion_weight 1e-3: mip-NeRF 360's distortion loss; on val at 15 minutes beside the preset the same day,
    # pooled: jumpingjacks +0.23 dB, hook +0.02, standup -0.07, bouncingballs +0.74 and +0.05 (two days): +0.14 on
    # average over the four scenes (the six-scene headline with it: docs/experiments.md, session 35)
    # (3e-3 on jumpingjacks' val at an equal 3,000 steps: -0.09 dB pooled, session 44)
    # adam_eps 1e-8 (fast's): instant-ngp's 1e-15, a 2-6x larger step for the planes, on val at 15 minutes beside
    # the preset the same day: jumpingjacks +0.02 dB pooled, hook -0.19 (session 37)
    # adam_betas (0.9, 0.999): beta2 0.99 on jumpingjacks' val at an equal 3,000 steps +0.02 dB pooled (session 44)
    # time_bins 8: the occupancy grid per eighth of the clip (models.occupancy: each bin refreshed as often as the
    # union was, dilated within it); on val at 15 minutes beside the preset the same day, pooled: jumpingjacks
    # +0.57 dB (20 of 20 views higher) at 1.17x the steps, hook +0.04 (10 of 20) at 1.15x, standup -0.12 (10 of 20)
    # at 1.02x: +0.16 on average (session 38); time_bins_merge 0.875: every bin takes the union at a refresh where
    # the bins hold over 0.875 of it (bouncingballs 0.93 at the end, lego 0.89-0.91; every scene early on); on val
    # at an equal 3,000 steps, pooled: bouncingballs +0.63 dB (17 of 20 views higher), hook +0.05 (9 of 20),
    # jumpingjacks +0.04 (12 of 20), lego +0.11 (7 of 11); a late bouncingballs step marches 6 % more samples, its
    # time within the day's noise (sessions 42-43)
    "fastdyn": {name: _with(preset, {"time_resolution": 32,
                                     **({"resolutions": (32, 64, 128), "channels": 32,
                                         "color_padding": 1e-3, "color_leak": 1e-2, "level_ramp": 0.3}
                                        if name == "default" else {})},
                            time_smoothness_weight=1e-2 if name == "default" else 1e-3,
                            time_staticness_weight=0.0, time_tv_weight=0.0,
                            target_samples=2**15,
                            train_min_weight=1e-4 if name == "default" else preset["train_min_weight"],
                            steps_per_cell=2.0 if name == "default" else preset["steps_per_cell"],
                            distortion_weight=1e-3 if name == "default" else preset["distortion_weight"],
                            time_bins=8 if name == "default" else preset["time_bins"],
                            time_bins_merge=0.875 if name == "default" else preset["time_bins_merge"],
                            render_steps_per_cell=3.0 if name == "default" else preset["render_steps_per_cell"],
                            time_jitter=0.0, time_jitter_until=None)
                for name, preset in FAST.items()},
    # fastdef: the static fast field (canonical) seen through a grid deformation, at fastdyn's sampling and
    # smoothness (on the deformation's time planes).
    "fastdef": {name: _with(preset, deformation=dict(resolutions=(32, 64, 128), channels=8, time_resolution=32,
                                                      hidden=64),
                            time_smoothness_weight=1e-3, time_staticness_weight=0.0,
                            target_samples=2**15,
                            steps_per_cell=2.0 if name == "default" else preset["steps_per_cell"])
                for name, preset in FAST.items()},
}

# decomp: D²NeRF-style static + dynamic fields (models.decomposition). "field" is the static field (fast's
# planes, no time), "dynamic" the space-time field's settings; DecompositionLoss holds the loss weights. No
# colour leak in either field: in an additive blend a colour below 0 subtracts the other field's light. The
# screening runs behind each value are in docs/experiments.md.
# robust_static 0.9: the static field learns from its own render, the worst tenth of each batch's rays trimmed
# (validation mask IoU 0.36-0.53 against 0.21 without; 0.8 and 0.99 lower), dynamic_area 1e-2 with it (runs R-W);
# robust_final 1: the trim relaxed to nothing by the end (Z8-Z10: the static layer +1.9 dB at the same IoU);
# robust_until 0.5: both fields learn from the full render over the second half (cat.mp4 validation +1.74 dB;
# synthetic validation, two seeds at 2.5 minutes: the full render +1.08/+1.79 dB, mask IoU +0.02/-0.03 and the
# static layer -0.31/+0.62 dB, within a seed's spread: screen robust_until_0.5_2.5min_s29);
# persistence 0: level at equal steps, better at equal time, its steps cheaper (Z13-Z15, Z17-Z20)
# dynamic_own_colour 0: with persistence 3e-3 ahead at equal steps on the validation frames (IoU 0.792 / 0.770
# against 0.741 / 0.625) but lower at equal time (2.5 minutes, 0.69x / 0.82x the steps: 0.511 / 0.656 against
# 0.763 / 0.713; screen own_colour_0.1_persistence_3e-3_*_s48b), alone lower either way (session 48)
# dynamic_track None: a rigid path for the dynamic field did not find the motion from rest (screen track_8)
# dynamic_occupancy, dynamic_sparse_from 0.25, dynamic_threshold 1e-2: from a quarter of training on, the dynamic
# field is looked up only in its own grid's cells, empty below an opacity of 1e-2 a step (two seeds at 2.5
# minutes: validation IoU 0.603/0.638, static 26.60/24.77 dB against 0.582/0.551, 24.90/22.55 without)
# train_min_weight 0 (fastdyn's 1e-4 not taken): synthetic validation IoU -0.17/-0.09, static layer -1.4/-1.5 dB
# (two seeds at 2.5 minutes), cat.mp4 validation +0.34 dB; exposure_cells 0: level on cat.mp4 (+0.09 dB, s30)
# static field resolutions (32, 64, 128), channels 16 (fastdyn's shape, not four levels to 256 at 8 channels):
# synthetic validation, two seeds at 2.5 minutes, IoU +0.18/+0.04, static layer +4.7/+5.5 dB; cat.mp4 +0.48 dB
# (screen static_fastdyn_shape_*_s31); with robust_until 0.25 as well the static layer fell 1.0/3.1 dB from that
# dynamic_area_weight 1e-2 with that shape: 1e-3 halved the synthetic validation IoU (0.39/0.36 against 0.72/0.70, s31b)
# dynamic_shares_space False: the dynamic field reading the static field's space planes (K-Planes' product, 16
# channels) was mixed on the synthetic video (IoU -0.06/+0.04, static layer +2.6/-1.7 dB, seeds 0/1 at 2.5 minutes)
# and lower on cat.mp4 (-0.32 dB pooled); plainly summed it scored as the separate fields do (s34, shared_space*)
# render_steps_per_cell 3 (training marches 2, as fastdyn's): the validation frames of four screen runs scored again
# from the same weights (two seeds in sessions 45 and 46), full render +0.10/+0.12/+0.13/+0.17 dB pooled, static
# layer +0.08/+0.09/+0.10/+0.16, mask IoU -0.002 to +0.000, at about twice a render's time (2.0-2.3x on those frames)
DECOMP_DYNAMIC = dict(resolutions=(32, 64, 128), channels=8, hidden=32, time_resolution=32, density_bias=-1.0)
PRESETS["decomp"] = {
    "default": _with(FAST["default"], {"resolutions": (32, 64, 128), "channels": 16, "color_padding": 1e-3},
                     dynamic=DECOMP_DYNAMIC, shadow=False, entropy_weight=1e-2, entropy_skew=2.0, entropy_ramp=1e-2,
                     mask_entropy_weight=1e-2, mask_entropy_skew=None, veil_weight=0.0, veil_from=0.0,
                     dynamic_area_weight=1e-2, dynamic_area_until=1.0,
                     dynamic_area_saturation=None, dynamic_colour_smoothness=0.0, dynamic_colour_jitter=0.0,
                     dynamic_own_colour=0.0, dynamic_own_colour_power=0.0, dynamic_own_colour_from=0.0,
                     dynamic_own_colour_margin=0.0,
                     shadow_weight=1e-1, persistence_weight=0.0,
                     static_delay=0.0, robust_static=0.9, robust_until=0.5, robust_patch=1, robust_share=0.5,
                     robust_release=1.0, robust_final=1.0, time_smoothness_weight=1e-2, time_staticness_weight=0.0,
                     target_samples=2**15, steps_per_cell=2.0, dynamic_deformation=None, dynamic_track=None,
                     dynamic_occupancy=True, dynamic_sparse_from=0.25, dynamic_threshold=1e-2, dynamic_time_bins=1,
                     dynamic_shares_space=False, render_steps_per_cell=3.0),
}
# shadow: a shadow darkens the static colour anywhere, so the dynamic field is looked up everywhere beside it
PRESETS["decomp"]["shadow"] = _with(PRESETS["decomp"]["default"], shadow=True, dynamic_occupancy=False)
# deformed: the dynamic field as fastdef's, one canonical object seen through a grid deformation (no time planes
# of its own), for what moves by deforming; on the synthetic video's validation frames it scored below the
# default (mask IoU 0.46 against 0.59, screen "deformed" in docs/experiments.md)
PRESETS["decomp"]["deformed"] = _with(PRESETS["decomp"]["default"], dynamic_deformation=dict(
    resolutions=(32, 64, 128), channels=8, time_resolution=32, hidden=64))
