"""The dynamic benchmark's records: the result files of ``bench/dynamic.py`` and ``bench/colour_health.py``,
read as they are, and the few facts the tables need from them.

- ``bench/results/dynamic/<model>_<scene>[_<tag>].json``: no tag, the headline runs; ``interp``: time
  interpolation; ``abl-*``/``tune-*``: ablations and tuning runs; ``ab-*``/``tune15-*``: 15-minute single changes;
  the tags of ``HEADLINE_COPIES``: earlier headline runs kept when the preset, the kernel or the day moved on;
- ``bench/results/colour_health/<run>.json``: where a run's colour logits sit.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from geometry.errors import InputError
from models.registry import dynamic_models

# Pumarola et al. 2021, Table 1 (400x400): PSNR of T-NeRF and of D-NeRF
PUBLISHED = {"bouncingballs": (37.81, 38.93), "hellwarrior": (23.19, 25.02), "hook": (27.21, 29.25),
             "jumpingjacks": (32.01, 32.80), "lego": (23.82, 21.64), "standup": (31.24, 32.79)}
MODELS = dynamic_models()  # the registry's dynamic models, in its order: the headline table's columns
PAPER_MODELS = ("tnerf", "dnerf")  # the published models, run here at the same budget
SCENES = tuple(PUBLISHED)  # the published table's scenes, in its order: the headline table's rows
NEW_MODEL = "fastdyn"
# The preset's earlier headline runs, kept under these tags when the headline moved on, newest first, each with
# what it was (the 15-minute comparisons' caption names them with these words)
HEADLINE_COPIES = {
    "rescored-s45": "session 44's runs scored again at 3 steps a cell (`render_steps_per_cell` 3), before the "
                    "preset's fresh runs of session 45",
    "merge-s44": "the runs of session 44, with `time_bins_merge` 0.875, rendered at training's 2 steps a cell "
                 "before `render_steps_per_cell` 3",
    "ch32-s41": "the runs of session 41, with 32 channels a plane and a grid per eighth of the clip, before "
                "`time_bins_merge` 0.875, on a slow day",
    "ch16-s39": "the runs of session 39, with 16 channels a plane, before `channels` 32, on a faster day",
    "one-grid-s35": "the runs of session 35, through one occupancy grid for the whole clip, before `time_bins` 8",
    "no-distortion-s28": "the runs of session 28, before the distortion loss, on a faster day",
    "level-ramp-s27": "the preset's runs of session 27, on a slower day and before the compiled passes without "
                      "gradients",
    "weighted": "the runs with every plane level trained from the first step, before `level_ramp`",
    "every-sample": "the runs that trained on every sample a ray marched, before `train_min_weight`",
    "ch8": "the fused kernel's runs with 8 channels a plane",
    "grid-sample": "the runs before the fused kernel",
}
DEAD_SHARE = 0.5  # a run whose dense points' colour logits are mostly beyond the live range has lost its colour


def _read_records(folder: Path, writer: str) -> list[tuple[Path, dict]]:
    """Every ``*.json`` in ``folder`` (name order) and its record; one line naming ``writer`` for a broken one."""
    records = []
    for path in sorted(folder.glob("*.json")):
        try:
            records.append((path, json.loads(path.read_text())))
        except (OSError, json.JSONDecodeError) as error:
            raise InputError(f"cannot read {path} ({error}); rerun {writer}") from None
    return records


def load_results(root: Path) -> list[dict]:
    """``bench/results/dynamic/*.json``, each with ``file``: its path in the repository."""
    return [{**record, "file": path.relative_to(root).as_posix()}
            for path, record in _read_records(root / "bench" / "results" / "dynamic", "the benchmark that wrote it")]


def pick(results: list[dict], model: str, scene: str, tag: str = "") -> dict | None:
    return next((r for r in results if r["model"] == model and r["scene"] == scene and r.get("tag", "") == tag), None)


def pooled_psnr(record: dict) -> float:
    """The PSNR of the MSE pooled over a record's evaluation images (D-NeRF's and TiNeuVox's protocol, the one the
    published numbers use): from each image's ``mse``, or from its PSNR in records that kept no MSE (every image
    of a split has the same size, so pooling pixels is averaging the images' MSEs)."""
    errors = [e["mse"] if "mse" in e else 10 ** (-e["psnr"] / 10) for e in record["per_image"]]
    return float(-10 * np.log10(np.mean(errors)))


def plane_kernel(record: dict) -> str:
    """The plane kernel that trained a run (records from before the fused kernel name none: grid_sample)."""
    return record.get("plane_kernel", "grid_sample")


def end_gap(record: dict) -> float | None:
    """Mean PSNR of a run's evaluation views at other times minus that of the views at its first and last time
    (positive: the clip's ends score lower); None without times."""
    timed = [(e["time"], e["psnr"]) for e in record["per_image"] if "time" in e]
    if len(timed) < 3:
        return None
    first, last = min(t for t, _ in timed), max(t for t, _ in timed)
    ends = [p for t, p in timed if t in (first, last)]
    inner = [p for t, p in timed if t not in (first, last)]
    return float(np.mean(inner) - np.mean(ends))


def load_colour_health(root: Path) -> dict[str, dict]:
    """``bench/results/colour_health/*.json`` (``bench/colour_health.py``) by the run folder they looked into."""
    folder = root / "bench" / "results" / "colour_health"
    return {record["run"]: record for _, record in _read_records(folder, "bench/colour_health.py on its run")}


def checked(record: dict, health: dict[str, dict]) -> bool:
    """Whether ``health`` looked into this record's run as it ended (a folder can be reused by a later run)."""
    return record.get("run") in health and health[record["run"]].get("step") == record["steps"]
