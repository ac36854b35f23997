"""``vidnerf report-dynamic``: every table of the README comes from the result files it reads, and its analysis is
the hand-written ``studies/dynamic/analysis.md``, included as it is."""

from __future__ import annotations

import json

from studies.dynamic.records import SCENES, pooled_psnr
from studies.dynamic.report import ANALYSIS, write_report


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


def _views(inner: float, ends: float) -> list[dict]:
    return [{"name": f"r_{i:03d}", "psnr": ends if i in (0, 4) else inner, "ssim": 0.9, "time": i / 4}
            for i in range(5)]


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
                        overrides={"time_smoothness_weight": 0.01, "resolutions": [32, 64, 128, 256]}),
                # a 15-minute single change: its views at the clip's ends (t = 0, 1) 28.7 dB, the inner ones 29.2
                _result("fastdyn", "hook", 29.0, "ab-centred-time", per_image=_views(29.2, 28.7),
                        field={"time_resolution": 32, "time_centred": True})]
    _write_results(results, records)
    text = write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()
    # the headline table: each scene's cell and the average of the six (26 + 27 + ... + 31) / 6 = 28.5
    # pooled: the views' PSNRs are 28 +- 0.5 and +- 1 dB, so their MSEs average to 10^(-2.7943): 27.94 dB
    assert "| hook (test) | 28.00 / 27.94 / 0.900 | 20.00 / 19.94 / 0.900 | 27.21 / 29.25 |" in text
    assert "| **average of the six** | 28.50 / **28.44** | (not all scenes) | 29.21 / 30.07 |" in text
    assert "Cells of `tnerf` (every 4th view) average only those views" in text
    assert "| no-smoothness (`fastdyn`) | standup 400x400 | `time_smoothness_weight=0.0` | 1000 | 10,000 | 24.00 |" in text
    assert "| ab-centred-time | hook | - | centred | grid_sample | 1000 | 10,000 | 29.00 | 0.900 | 0.50 dB |" in text
    assert "## Tuning runs of `fastdyn`" in text and "| lr-3e-2 (`fastdyn`) | standup 400x400 | `lr=0.03` |" in text
    # the analysis is the hand-written file, verbatim; no sentence is generated from the records
    assert ANALYSIS.read_text().strip() in text
    assert "costs -1.00 dB" not in text and "short of the 29 dB bar" not in text
    not_measured = text[text.index("## Not measured yet"):]
    assert "`dnerf`" in not_measured and "the real video" in not_measured and "`tnerf`" not in not_measured
    assert (tmp_path / "reports" / "dynamic" / "psnr_vs_time.png").stat().st_size > 0


def test_a_renders_figure_of_older_runs_is_neither_built_nor_kept(tmp_path):
    from studies.dynamic.figures import current_renders, renders_figure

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
    # a check of the folder at another step (a later run in the same folder) is not this run's
    stale = records[-1]["run"].rsplit("/", 1)[1]
    (health_dir / f"{stale}.json").write_text(json.dumps({**json.loads((health_dir / f"{stale}.json").read_text()),
                                                          "step": 7}))
    assert "| collapse-leak-s0 |" not in write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()
    # without any check, no section
    for path in health_dir.glob("*.json"):
        path.unlink()
    assert "## Colour collapse" not in write_report(tmp_path / "reports" / "dynamic", tmp_path).read_text()


def test_pooled_psnr_is_that_of_the_mean_mse_not_the_mean_of_psnrs():
    """Two images of MSE 1e-2 (20 dB) and 1e-4 (40 dB): the mean PSNR is 30 dB, the pooled one
    -10 log10(0.00505) = 22.97 dB; a record without MSEs gets the same from the PSNRs."""
    with_mse = {"per_image": [{"psnr": 20.0, "mse": 1e-2}, {"psnr": 40.0, "mse": 1e-4}]}
    assert abs(pooled_psnr(with_mse) - 22.9671) < 1e-4
    assert abs(pooled_psnr({"per_image": [{"psnr": 20.0}, {"psnr": 40.0}]}) - 22.9671) < 1e-4
