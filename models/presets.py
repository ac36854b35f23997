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
FAST = {
    "default": dict(field=dict(resolutions=(32, 64, 128, 256, 512), channels=8, hidden=64), grid_resolution=64,
                    steps_per_cell=4.0, update_every=16, probe_fraction=1.0, tv_weight=0.0, occupancy=True,
                    early_stop=1e-4, time_bins=1, skip_factor=4,
                    lr=2e-2, lr_final=2e-3, batch_rays=4096, target_samples=2**17, adam_betas=(0.9, 0.999),
                    adam_eps=1e-8, random_background=True),
    "small": dict(field=dict(resolutions=(64, 128), channels=8, hidden=32), grid_resolution=32,
                  steps_per_cell=4.0, update_every=16, probe_fraction=1.0, tv_weight=1e-4, occupancy=True,
                  early_stop=1e-4, time_bins=1, skip_factor=4,
                  lr=1e-2, lr_final=1e-3, batch_rays=2048, target_samples=2**15, adam_betas=(0.9, 0.999),
                  adam_eps=1e-8, random_background=True),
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
    # fastdyn: fast + K-Planes' space-time planes (time cells ~ a quarter of a D-NeRF scene's frames) and
    # temporal smoothness. One occupancy grid, the union over time: with a grid per eighth of the clip, each
    # refreshed an eighth as often, stale early densities lingered and rays took 2-3x the samples (bouncingballs,
    # 1 minute: batches of 644-805 rays against 1,101-2,945); time_bins stays a setting to tune.
    # Steps of 2^15 samples, not 2^17: at a 15-minute budget the number of steps is what limits it (standup,
    # 4 minutes, test PSNR on 5 views: 21.13 dB at 2^17, 24.53 at 2^16, 25.05 at 2^15).
    # default: two steps per occupancy cell, not four: half the samples a ray, so twice the rays a step (standup,
    # 4 minutes, 5 test views: 27.41 dB against 24.58; with lr 3e-2 and instant-ngp's Adam on top 26.72, within
    # the spread; 15 minutes on the six scenes: 27.44 dB average against 26.89, 1.6-2.8x the rays/s). small (the
    # demo's) keeps four: not measured there.
    # default: temporal smoothness 1e-2, not 1e-3 (4 minutes, 5 test views: hellwarrior 22.23 dB against 21.55,
    # jumpingjacks 26.66 against 26.63; 1e-1 gave 21.82 on hellwarrior, and K-Planes' L1 pull towards static
    # planes 21.89 at 1e-3 and 21.50 at 1e-4, so it stays off). 15 minutes on the six scenes: 27.67 dB average
    # against 27.44 (hellwarrior +0.75, hook +0.48, bouncingballs +0.37, jumpingjacks -0.37), with 11-31 % fewer
    # steps on all six (1,903-2,180 against 2,219-2,885): the machine, not the code: resumed a session later from
    # the standup run's checkpoint, its late steps took about 300 ms against 450-550 ms in that run's own log. The
    # same 4-minute hellwarrior run a session later scored 21.77 dB (751 steps) against 22.23 (783): single
    # 4-minute runs differ by about 0.5 dB, so only larger differences steer the preset.
    # default: four plane levels, 32 to 256 cells, not five to 512 (hellwarrior, 4 minutes, 5 test views: 23.34 dB
    # against 21.77, 1,306 steps against 751 and 2.7x the rays/s: the 512 level held 6.7 of the 9.2 million
    # parameters, and its gradient and Adam step were half of a late step's time). 15 minutes on the six scenes:
    # 28.81 dB average against 27.67, every scene up (bouncingballs +1.81, hellwarrior +0.74, hook +1.26,
    # jumpingjacks +0.91, lego +0.64, standup +1.46), 4,620-5,509 steps against 1,903-2,180.
    # Time cells stay corner-aligned (t = 0 and 1 on the first and last cell). In the six 15-minute runs the test
    # views at t = 0 and 1 scored 0.5-5.6 dB below the others while the training frames there fitted about as
    # well as any, and an end cell is trained by half the cameras an inner cell sees; cell-centred cells
    # (TimePlanes' centred, `time_centred`) did not close that gap: ends +1.1 dB on bouncingballs and on
    # hellwarrior (same day, both runs losing their colour), -0.8 dB on jumpingjacks, overall within the spread.
    # Nor did smoothness at the end cells (`time_smooth_ends`, mirrored ghost cells): jumpingjacks, 15 minutes,
    # ends 5.13 dB below the rest against 5.36 the same day without it (30.18 dB at 3,405 steps); it stays off.
    # default: a widened sigmoid for colour (color_padding 1e-3, Mip-NeRF's). Two 15-minute hellwarrior runs lost
    # all colour (every dense point below 1e-12, 22.3 and 22.4 dB); with it, the same day, 24.30 dB and live
    # colours; hook 26.27 dB at 3,351 steps (the headline's 26.90 took 4,751 steps on a faster day).
    # default: and a slope beyond the live logits (color_leak 1e-2): widening alone did not keep them out of the
    # tail, the next six-scene rerun's hellwarrior lost its colour again (its dense points' logits -100 to -24,
    # 22.26 dB, bench/colour_health.py); with the leak, the same day, 24.52 dB with live colours (logits -3.5 to
    # -0.2). It changes nothing inside +-10, where the other five scenes' logits sat (0.1 % beyond, on
    # bouncingballs). 15 minutes on the six scenes with it: 28.53 dB average against 28.19 the day before
    # (hellwarrior 24.56 against 22.26, colours alive; the other five within 0.62 dB: bouncingballs -0.62, hook
    # +0.08, jumpingjacks -0.22, lego +0.50, standup -0.01), at 4,080-4,793 steps against 3,757-5,065.
    # time_resolution stays 32: jumpingjacks (the largest gap to the published T-NeRF), 15 minutes, the same day:
    # 16 cells 29.48 dB (3,807 steps, lower on 19 of 20 views), 64 cells 30.28 (4,095) against 30.29 (4,136).
    # At 15 minutes the steps no longer limit it: jumpingjacks with steps of 2^14 samples, not 2^15, took 6,432
    # steps (of half the rays) and scored 30.24 dB, every view within 0.7 dB of the preset's 30.29 (4,136); so
    # target_samples stays 2^15. Space-time planes capped at 64 cells in space (`time_max_resolution`: fine
    # detail static, moving only as coarse cells) gave 30.22 (3,854 steps), every view within 1.0 dB: it stays off.
    # Nor did a Lambertian colour (30.07, lower on 13 views) or four marching steps a cell, whose finer samples
    # cost half the rays a step (29.89 dB, lower on 17 of 20 views, 29.6 million rays seen against 49.5).
    # A tighter tie between times, smoothness 1e-1, scored 29.83 (lower on 18 of 20 views), a looser one, 1e-3,
    # 30.39 (4,011 steps, lower on 8), within the spread of single runs: 1e-2 stays. Without
    # early termination (no first pass without gradients; +0.76 dB in the 2-minute ablation) 30.23 dB at 4,481
    # steps, lower on 14 of 20 views: it stays on.
    # The fused plane kernel and flushed denormals (models/fused.py: the same numbers a step) gave this preset
    # 1.34-1.57x the steps at 15 minutes (5,663-6,788 against 4,080-4,793) and 28.81 dB on the six scenes against
    # 28.53 (bouncingballs +1.00, hellwarrior +0.22, hook +0.14, jumpingjacks +0.33, lego -0.47, standup +0.44).
    # At that speed 16 channels a plane, not 8, scored 31.12 dB on jumpingjacks (30.62; higher on 17 of 20 views)
    # and 23.49 on lego (21.88; all 11 views higher) at 0.77x the steps, so the default has 16 channels. The six
    # scenes with them, 15 minutes: 29.27 dB against 28.81 with 8 (bouncingballs -0.08, hellwarrior -0.01, hook
    # +0.44, jumpingjacks +0.30, lego +1.69, standup +0.45; 79 of 111 views higher) at 0.65-0.77x the steps
    # (4,113-5,015 against 5,663-6,788); the 8-channel runs are kept as the `ch8` records in bench/results/dynamic.
    "fastdyn": {name: _with(preset, {"time_resolution": 32,
                                     **({"resolutions": (32, 64, 128, 256), "channels": 16,
                                         "color_padding": 1e-3, "color_leak": 1e-2}
                                        if name == "default" else {})},
                            time_smoothness_weight=1e-2 if name == "default" else 1e-3,
                            time_staticness_weight=0.0,
                            target_samples=min(preset["target_samples"], 2**15),
                            steps_per_cell=2.0 if name == "default" else preset["steps_per_cell"])
                for name, preset in FAST.items()},
    # fastdef: the static fast field (canonical) seen through a grid deformation, at fastdyn's sampling and
    # smoothness (on the deformation's time planes).
    "fastdef": {name: _with(preset, deformation=dict(resolutions=(32, 64, 128), channels=8, time_resolution=32,
                                                      hidden=64),
                            time_smoothness_weight=1e-3, time_staticness_weight=0.0,
                            target_samples=min(preset["target_samples"], 2**15),
                            steps_per_cell=2.0 if name == "default" else preset["steps_per_cell"])
                for name, preset in FAST.items()},
}
