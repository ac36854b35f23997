"""The study commands' bookkeeping (not their numbers): what --only trains and what the report then needs."""

from __future__ import annotations

import json
from pathlib import Path

import pipeline.static_study as study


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
