"""The study commands' bookkeeping (not their numbers): what --only trains and what the report then needs."""

from __future__ import annotations

import json
from pathlib import Path

import studies.static_nerf.study as study


def test_study_static_only_trains_the_subset_and_says_what_the_report_still_needs(tmp_path, monkeypatch):
    trained = []

    def fake_train(config, run, **kwargs):
        trained.append(Path(run).name)
        Path(run).mkdir(parents=True, exist_ok=True)

    def fake_evaluate(run, split, every, **kwargs):
        out = Path(run) / "eval" / split
        out.mkdir(parents=True)
        (out / "metrics.json").write_text(json.dumps({"psnr": 20.0}))

    monkeypatch.setattr(study, "train", fake_train)
    monkeypatch.setattr(study, "evaluate", fake_evaluate)
    first, second = study.ABLATIONS[0].name, study.ABLATIONS[1].name
    message = study.run_study(tmp_path / "lego", tmp_path / "out", {"nerf": 1.0, "fast": 1.0}, 4, 8, only=[first],
                              show_progress=False)
    assert trained == [first]
    assert f"trained {first}" in message and "still missing" in message and second in message
    assert not (tmp_path / "out" / "README.md").exists()


ROOT = Path(__file__).resolve().parents[1]


def _regenerated(report: str, write) -> tuple[str, str]:
    """The committed ``reports/<report>/README.md`` and the one its generator writes from a copy of the folder."""
    import shutil
    import tempfile

    committed = ROOT / "reports" / report
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / report
        shutil.copytree(committed, copy)
        text = write(copy).read_text()
    return (committed / "README.md").read_text(), text


def test_the_committed_static_report_regenerates_from_its_records_unchanged():
    from studies.static_nerf.report import ANALYSIS, write_report

    committed, regenerated = _regenerated("static_nerf", lambda out: write_report(out, ROOT))
    assert regenerated == committed
    assert ANALYSIS.read_text().strip() in regenerated  # the hand-written analysis, as it is


def test_the_committed_dynamic_report_regenerates_from_its_records_unchanged():
    from studies.dynamic.report import write_report

    committed, regenerated = _regenerated("dynamic", lambda out: write_report(out, ROOT))
    assert regenerated == committed


def test_the_committed_image_fit_report_regenerates_from_its_runs_unchanged():
    from studies.image_fit.report import write_report

    committed, regenerated = _regenerated("image_fit", lambda out: write_report(["skimage:astronaut", "skimage:text"],
                                                                                out))
    # the header names the --out it was generated into: the copy's, here
    assert regenerated.split("\n", 3)[3] == committed.split("\n", 3)[3]


def test_the_committed_decomposition_report_regenerates_from_its_records_unchanged():
    from studies.decomposition.report import ANALYSIS, write_report

    committed, regenerated = _regenerated("decomposition", lambda out: write_report(out, ROOT))
    assert regenerated == committed
    assert ANALYSIS.read_text().strip() in regenerated


def test_a_screens_tag_is_what_its_record_name_adds_after_setting_video_seed_and_budget():
    from studies.decomposition.report import screen_tag, static_field_label

    assert screen_tag("screen_base_seed1_2.5min_s31", {"setting": "base", "seed": 1, "minutes": 2.5}) == "s31"
    assert screen_tag("screen_robust_until_0.25_cat_5min_s30",
                      {"setting": "robust_until_0.25", "video": "cat", "seed": 0, "minutes": 5}) == "s30"
    assert screen_tag("screen_base_chamfer", {"setting": "base", "seed": 0, "minutes": None}) == "-"
    assert screen_tag("screen_base", {"setting": "base", "seed": 0}) == "-"
    assert screen_tag("screen_base_2.5min_dec18", {"setting": "base", "seed": 0, "minutes": 2.5}) == "dec18"
    assert static_field_label({"field": {"resolutions": [32, 64, 128], "channels": 16}}) == "32/64/128 x 16"
    assert static_field_label({}) == "-"
