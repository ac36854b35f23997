"""``vidnerf report-dynamic``: every number in the README comes from the result files it reads."""

from __future__ import annotations

import json

import pytest

from models.planes import TimePlanes, TriPlaneEncoding
from pipeline.dynamic_report import SCENES, plane_parameters, write_report


def _result(model: str, scene: str, psnr: float, tag: str = "", rays: float = 10_000.0, **extra) -> dict:
    views = [{"name": f"r_{i:03d}", "psnr": psnr + (i - 2) * 0.5, "ssim": 0.9, "time": i / 4} for i in range(5)]
    return {"model": model, "scene": scene, "tag": tag, "preset": "default", "run": f"runs/{model}_{scene}{tag}",
            "split": "val" if scene == "lego" else "test", "resolution": [400, 400], "train_minutes": 15.0,
            "steps": 1000, "train_rays_per_second": rays, "threads": 2, "render_seconds_per_image": 2.0,
            "peak_memory_gb": 2.0, "psnr": psnr, "ssim": 0.9, "per_image": views, "overrides": {},
            "psnr_curve": [{"seconds": s, "psnr": 20 + s / 100} for s in range(0, 900, 30)], **extra}


def _write_results(results, records: list[dict]) -> None:
    """Each record as ``bench/dynamic.py`` names its result file."""
    for r in records:
        (results / f"{r['model']}_{r['scene']}{'_' + r['tag'] if r['tag'] else ''}.json").write_text(json.dumps(r))


@pytest.mark.slow
def test_the_report_is_computed_from_the_result_files(tmp_path):
    results = tmp_path / "bench" / "results" / "dynamic"
    results.mkdir(parents=True)
    records = [_result("fastdyn", scene, 26.0 + i) for i, scene in enumerate(SCENES)]  # average 28.5
    records += [_result("tnerf", "hook", 20.0, rays=2_500.0, every=4)]
    records += [_result("fastdyn", "standup", 25.0, "abl-base"),
                _result("fastdyn", "standup", 24.0, "abl-no-smoothness", overrides={"time_smoothness_weight": 0.0}),
                _result("fastdyn", "standup", 25.0, "tune-base"),
                _result("fastdyn", "standup", 25.8, "tune-lr-3e-2", rays=12_000.0, overrides={"lr": 0.03}),
                _result("fastdef", "standup", 22.0, "tune-fastdef", rays=5_000.0),
                _result("fastdyn", "hellwarrior", 21.0, "tune-smoothness-1e-2"),
                _result("fastdyn", "hellwarrior", 22.5, "tune-smoothness-1e-2-levels-256", rays=25_000.0,
                        overrides={"time_smoothness_weight": 0.01, "resolutions": [32, 64, 128, 256]})]
    _write_results(results, records)
    text = write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()
    assert "**28.50 dB** average PSNR over the six scenes; it is **0.5 dB short of the 29 dB bar**" in text
    # hook is the third scene (28.0 dB), tnerf 20.0 on the same five views, 10,000 against 2,500 rays/s
    assert "`fastdyn` is +8.00 dB against it on average, training 4x more rays per second" in text
    assert "Cells of `tnerf` (every 4th view) average only those views" in text
    assert "- no temporal smoothness (standup): costs -1.00 dB on the test views" in text
    assert "## Tuning runs of `fastdyn`" in text and "| lr-3e-2 (`fastdyn`) | standup 400x400 | `lr=0.03` |" in text
    assert ("learning rate 3e-2 -> 3e-3 instead of 2e-2 -> 2e-3 (standup): gains +0.80 dB on the test views; 1.20x the "
            "training rays/s") in text
    assert ("After 15 minutes on standup it scores 22.00 dB against `fastdyn`'s 25.00, at 0.50x the training rays/s "
            "(1000 steps against 1000)") in text
    assert ("the 512-cell level held 6.7 of the planes' 9.1 million parameters. Without it, 15 minutes on "
            "hellwarrior score 22.50 dB against 21.00, at 2.5x the training rays/s") in text
    # training curves end at 28.1, 28.4, 28.7 dB (last tenth, mean 28.4); evaluation 26 to 31 dB
    assert ("the training batches score 28.4-28.4 dB, the evaluation views 26.0-31.0; the gap is widest on "
            "bouncingballs (2.4 dB), hellwarrior (1.4 dB)") in text
    not_measured = text[text.index("## Not measured yet"):]
    assert "`dnerf`" in not_measured and "the real video" in not_measured and "`tnerf`" not in not_measured
    assert (tmp_path / "reports" / "dynamic" / "psnr_vs_time.png").stat().st_size > 0


def test_a_renders_figure_of_older_runs_is_neither_built_nor_kept(tmp_path):
    from pipeline.dynamic_report import current_renders, renders_figure

    records = [_result("fastdyn", scene, 26.0 + i) for i, scene in enumerate(SCENES)]
    eval_dir = tmp_path / records[0]["run"] / "eval" / records[0]["split"]
    eval_dir.mkdir(parents=True)
    (eval_dir / "metrics.json").write_text(json.dumps({"psnr": 25.0}))  # an older run left in the folder
    out = tmp_path / "report"
    out.mkdir()
    assert not renders_figure(out, tmp_path, records) and not (out / "renders.jpg").exists()
    (out / "renders.jpg").write_bytes(b"figure")
    (out / "renders.json").write_text(json.dumps({r["scene"]: r["psnr"] for r in records}))
    assert current_renders(out, records)  # the figure shows these results: kept
    records[2] = {**records[2], "psnr": 30.0}  # hook was rerun
    assert not current_renders(out, records)
    assert not (out / "renders.jpg").exists() and not (out / "renders.json").exists()


def test_plane_parameters_counts_what_the_encodings_hold():
    levels, channels, cells = (8, 16, 32), 4, 6
    held = sum(p.numel() for module in (TriPlaneEncoding(levels, channels), TimePlanes(levels, channels, cells))
               for p in module.parameters())
    assert plane_parameters(levels, channels, cells) == held


def _views(inner: float, ends: float) -> list[dict]:
    return [{"name": f"r_{i:03d}", "psnr": ends if i in (0, 4) else inner, "ssim": 0.9, "time": i / 4}
            for i in range(5)]


@pytest.mark.slow
def test_the_clip_ends_sentence_compares_corner_aligned_with_centred_time_cells(tmp_path):
    results = tmp_path / "bench" / "results" / "dynamic"
    results.mkdir(parents=True)
    records = []
    for i, scene in enumerate(SCENES):
        # corner-aligned headline runs: the ends i dB below the three inner views
        records.append(_result("fastdyn", scene, 28.0, per_image=_views(28.0 + 0.4 * i, 28.0 - 0.6 * i),
                               field={"time_resolution": 32}))
    # centred: 0.5 and 1.5 dB; a run scored on every 4th view only, and one without field settings, are left out
    records += [_result("fastdyn", "hook", 29.0, "ab-centred-time", per_image=_views(29.2, 28.7),
                        field={"time_resolution": 32, "time_centred": True}),
                _result("fastdyn", "lego", 29.0, "ab-centred-time", per_image=_views(29.6, 28.1),
                        field={"time_resolution": 32, "time_centred": True}),
                _result("fastdyn", "standup", 20.0, "ab-short", per_image=_views(29.0, 10.0), every=4,
                        field={"time_resolution": 32, "time_centred": True}),
                _result("fastdyn", "standup", 20.0, "tune15-old", per_image=_views(29.0, 10.0))]
    _write_results(results, records)
    text = write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()
    assert "(corner-aligned, 6 runs), the evaluation views at the first and last time scored 2.50 dB below" in text
    assert "(bouncingballs 0.0, hellwarrior 1.0, hook 2.0, jumpingjacks 3.0, lego 4.0, standup 5.0 dB)" in text
    assert "(`time_centred`, 2 runs)" in text
    assert "the gap is 1.00 dB (hook (ab-centred-time) 0.5, lego (ab-centred-time) 1.5 dB)" in text
    assert "## 15-minute comparisons of `fastdyn`" in text
    assert "| ab-centred-time | hook | - | centred | grid_sample | 1000 |" in text
    # without centred runs there is nothing to compare: no sentence
    for name in ("hook_ab-centred-time", "lego_ab-centred-time", "standup_ab-short"):
        (results / f"fastdyn_{name}.json").unlink()
    assert "The clip's ends" not in write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()


@pytest.mark.slow
def test_the_colour_collapse_table_joins_each_checked_run_to_its_result(tmp_path):
    results = tmp_path / "bench" / "results" / "dynamic"
    health_dir = tmp_path / "bench" / "results" / "colour_health"
    results.mkdir(parents=True)
    health_dir.mkdir(parents=True)
    records = [_result("fastdyn", scene, 28.0) for scene in SCENES]
    records += [_result("fastdyn", "hellwarrior", 21.0, f"collapse-base-s{s}", train_minutes=4.0, eval_images=5)
                for s in range(2)]
    records += [_result("fastdyn", "hellwarrior", 23.0, "collapse-leak-s0", train_minutes=4.0, eval_images=5)]
    _write_results(results, records)

    def health(record: dict, leak: float, share: float, quantiles: list[float]) -> None:
        (health_dir / f"{record['run'].rsplit('/', 1)[1]}.json").write_text(json.dumps(
            {"run": record["run"], "step": record["steps"], "field": {"color_leak": leak, "color_padding": 1e-3},
             "share_beyond_live_range": share, "logit_quantiles_1_50_99": quantiles}))

    health(records[1], 0.0, 1.0, [-100.0, -44.1, -24.2])  # the headline hellwarrior run: lost
    health(records[-3], 0.0, 0.9, [-60.0, -30.0, -2.0])  # lost
    health(records[-2], 0.0, 0.001, [-3.0, 1.0, 8.0])  # alive
    health(records[-1], 0.01, 0.0, [-4.0, -1.0, 2.0])  # alive, with the leak
    text = write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()
    assert "## Colour collapse" in text
    assert "| (headline) | hellwarrior | 0 | 15 | 1000 | 28.00 (5) | -100.0 / -44.1 / -24.2 | 100.0% | lost |" in text
    assert "| collapse-leak-s0 | hellwarrior | 0.01 | 4 | 1000 | 23.00 (5) | -4.0 / -1.0 / 2.0 | 0.0% | alive |" in text
    assert "Without the leak: 2 of 3 checked runs lost their colour; with it: 0 of 1 checked runs lost" in text
    # a check of the folder at another step (a later run in the same folder) is not this run's
    stale = records[-1]["run"].rsplit("/", 1)[1]
    (health_dir / f"{stale}.json").write_text(json.dumps({**json.loads((health_dir / f"{stale}.json").read_text()),
                                                          "step": 7}))
    assert "| collapse-leak-s0 |" not in write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()
    # without any check, no section
    for path in health_dir.glob("*.json"):
        path.unlink()
    assert "## Colour collapse" not in write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()


@pytest.mark.slow
def test_the_steps_or_rays_sentence_orders_the_sampling_runs(tmp_path):
    results = tmp_path / "bench" / "results" / "dynamic"
    results.mkdir(parents=True)
    records = [_result("fastdyn", scene, 28.0, train_seconds=900.0) for scene in SCENES]
    # more steps of fewer rays: lower; fewer steps of more rays: higher; a change of another kind is left out
    records += [_result("fastdyn", "hook", 27.5, "ab-small-steps", rays=8_000.0, steps=1500, train_seconds=900.0,
                        overrides={"target_samples": 16384}),
                _result("fastdyn", "hook", 28.4, "ab-big-steps", rays=12_000.0, steps=700, train_seconds=900.0,
                        overrides={"target_samples": 65536, "steps_per_cell": 1.0}),
                _result("fastdyn", "hook", 35.0, "ab-other", overrides={"channels": 16})]
    _write_results(results, records)
    tighter = _result("fastdyn", "hook", 27.25, "ab-smooth", overrides={"time_smoothness_weight": 0.1})
    _write_results(results, [tighter])
    assert ("is what helped there, up to a point (the preset's weight is 0.01): smoothness 0.1 on hook (15 minutes) "
            "scored 27.25 dB against the preset's 28.00.") in write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()
    (results / "fastdyn_hook_ab-smooth.json").unlink()
    text = write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()
    assert ("**Steps or rays** (hook, 15 minutes): the preset took 1,000 steps and traced 9.0 million rays for "
            "28.00 dB; `target_samples=65536`, `steps_per_cell=1.0`: 700 steps, 10.8 million rays, 28.40 dB; "
            "`target_samples=16384`: 1,500 steps, 7.2 million rays, 27.50 dB. The score follows the rays seen, "
            "not the steps taken") in text
    assert text.count("**Steps or rays**") == 1
    assert "is what helped there." in text  # no smoothness A/B: nothing added
    # a run that traced more rays but scored lower: no claim
    (results / "fastdyn_hook_ab-big-steps.json").write_text(json.dumps({**records[-2], "psnr": 27.0}))
    assert "Neither the steps taken nor the rays seen order the scores alone." in \
        write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()


@pytest.mark.slow
def test_runs_before_the_fused_kernel_are_held_against_the_grid_sample_copy_of_the_headline(tmp_path):
    results = tmp_path / "bench" / "results" / "dynamic"
    results.mkdir(parents=True)
    field = {"resolutions": [32, 64, 128, 256], "channels": 8, "time_resolution": 32}
    fused = [_result("fastdyn", scene, 29.0 + 0.1 * i, steps=1500, train_seconds=900.0, field=field,
                     plane_kernel="fused") for i, scene in enumerate(SCENES)]
    before = [_result("fastdyn", scene, 28.5, "grid-sample", steps=1000, train_seconds=900.0, field=field)
              for scene in SCENES]  # records from before the kernel name none: grid_sample
    abs_before = [_result("fastdyn", "hook", 28.25, "ab-smooth", field=field,
                          overrides={"time_smoothness_weight": 0.1}),
                  _result("fastdyn", "hook", 28.75, "ab-small-steps", rays=12_000.0, steps=1800, train_seconds=900.0,
                          field=field, overrides={"target_samples": 16384})]
    _write_results(results, fused + before + abs_before)
    text = write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()
    # bouncingballs +0.50 ... standup +1.00: average +0.75, all six higher, 1.5x the steps
    assert ("**Faster steps, same model**: the fused plane kernel and flushed denormals (the same numbers per step, "
            "`models/fused.py`) gave the preset 1.50x the steps in 15 minutes and +0.75 dB on average over 6 scenes, "
            "higher on 6: bouncingballs +0.50 dB (1,000 -> 1,500 steps);") in text
    # the A/Bs made with grid_sample: against the grid-sample copy (28.50), not the fused headline (29.20 on hook)
    assert "smoothness 0.1 on hook (15 minutes) scored 28.25 dB against the preset's 28.50" in text
    assert ("**Steps or rays** (hook, 15 minutes): the preset (`grid_sample` kernel, as these) took 1,000 steps and "
            "traced 9.0 million rays for 28.50 dB; `target_samples=16384`: 1,800 steps, 10.8 million rays, "
            "28.75 dB.") in text
    assert "| grid-sample | hook | - | corner-aligned | grid_sample | 1000 |" in text
    assert "**Wider planes**" not in text
    wider = _result("fastdyn", "hook", 29.5, "ab-wider", steps=1200, field={**field, "channels": 16},
                    plane_kernel="fused", overrides={"channels": 16})
    _write_results(results, [wider])
    assert ("**Wider planes** (hook, 15 minutes, `fused` kernel): 16 channels a plane, not 8, scored 29.50 dB against "
            "29.20, lower on 0 of 5 views, at 0.80x the steps (1,200 against 1,500).") in \
        write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()
    (results / "fastdyn_hook_ab-wider.json").unlink()
    # a changed field is not the same model: no speed-only claim
    (results / "fastdyn_hook.json").write_text(json.dumps({**fused[2], "field": {**field, "channels": 16}}))
    assert "over 5 scenes" in write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()


@pytest.mark.slow
def test_a_change_of_the_preset_is_held_against_the_kept_copy_of_the_headline_before_it(tmp_path):
    results = tmp_path / "bench" / "results" / "dynamic"
    results.mkdir(parents=True)
    narrow = {"resolutions": [32, 64, 128, 256], "channels": 8, "time_resolution": 32}
    wide = {**narrow, "channels": 16}
    headline = [_result("fastdyn", scene, 29.5 + 0.1 * i, steps=1200, field=wide, plane_kernel="fused")
                for i, scene in enumerate(SCENES)]
    ch8 = [_result("fastdyn", scene, 29.0 + 0.1 * i, "ch8", steps=1500, field=narrow, plane_kernel="fused")
           for i, scene in enumerate(SCENES)]
    before = [_result("fastdyn", scene, 28.5, "grid-sample", steps=1000, field=narrow) for scene in SCENES]
    abs_ = [_result("fastdyn", "hook", 29.5, "ab-wider", steps=1200, field=wide, plane_kernel="fused",
                    overrides={"channels": 16}),
            _result("fastdyn", "hook", 29.0, "ab-smooth", steps=1200, field=wide, plane_kernel="fused",
                    overrides={"time_smoothness_weight": 0.1})]
    _write_results(results, headline + ch8 + before + abs_)
    text = write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()
    assert ("**The preset's last change** (`channels` 8 -> 16; the earlier runs are the `ch8` records): +0.50 dB on "
            "average over 6 scenes at 0.80x the steps, higher on 6 scenes and 30 of 30 views: bouncingballs +0.50 dB "
            "(1,500 -> 1,200 steps);") in text
    # the same field with the other kernel is the kept 8-channel copy, not the 16-channel headline
    assert "gave the preset 1.50x the steps in 15 minutes and +0.75 dB on average over 6 scenes" in text
    # the 16-channel A/B was made against the 8-channel preset (29.20 on hook), not the headline that adopted it
    assert "16 channels a plane, not 8, scored 29.50 dB against 29.20, lower on 0 of 5 views" in text
    # an A/B of the new preset is held against the new headline (29.70 on hook)
    assert "smoothness 0.1 on hook (15 minutes) scored 29.00 dB against the preset's 29.70" in text
    assert "| ch8 | hook | - | corner-aligned | fused | 1500 |" in text
