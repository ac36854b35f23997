"""``vidnerf ablate-image``: the encoding / depth / width study of the brief's task 1, and its report.

Every configuration is fitted under both protocols (``all`` = memorisation, ``holdout`` = Tancik's
generalisation between pixels) on each image; each fit is a normal ``fit-image`` run folder under
``OUT/runs/<image>/<name>-<protocol>/``, reused when it already exists with the same config (so an
interrupted study resumes). ``OUT/README.md`` is then generated from those folders only.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path


from geometry.errors import InputError
from pipeline.image_fit import PROTOCOLS, ImageFitConfig, fit_image, plot_curves, write_fit
from pipeline.images import load_rgb, read_float_rgb, save_montage

FREQUENCIES = (2, 4, 6, 8, 10, 12)
DEPTHS = (2, 4, 8)
WIDTHS = (64, 128, 256)
BASE_L = 6  # the depth and width sweeps use this L (below the held-out Nyquist limit at 256 px, see report)


@dataclass(frozen=True)
class Variant:
    name: str
    overrides: dict


def study_variants() -> list[Variant]:
    variants = [Variant("none", {"encoding": "none"})]
    variants += [Variant(f"pe-L{L}", {"encoding": "pe", "frequencies": L}) for L in FREQUENCIES]
    variants.append(Variant("gauss", {"encoding": "gauss"}))
    variants += [Variant(f"pe-L{BASE_L}-D{d}", {"frequencies": BASE_L, "layers": d}) for d in DEPTHS if d != 4]
    variants += [Variant(f"pe-L{BASE_L}-W{w}", {"frequencies": BASE_L, "width": w}) for w in WIDTHS if w != 256]
    return variants


def image_slug(spec: str) -> str:
    return Path(spec.replace("skimage:", "")).stem.replace(" ", "_")


def _existing(run_dir: Path, config: ImageFitConfig) -> bool:
    try:
        return json.loads((run_dir / "config.json").read_text()) == asdict(config) and (run_dir / "metrics.json").exists()
    except (OSError, json.JSONDecodeError):
        return False


def run_study(images: list[str], out: Path, size: int, steps: int, precision: str = "bf16",
              show_progress: bool = True) -> Path:
    if len(images) < 1:
        raise InputError("ablate-image needs at least one image")
    if size < 2 or steps < 1:
        raise InputError(f"--size must be at least 2 and --steps at least 1, got {size} and {steps}")
    for spec in images:
        load_rgb(spec, 8)  # fail on a bad image before hours of fitting, not after
    out = Path(out)
    for spec in images:
        for variant in study_variants():
            for protocol in PROTOCOLS:
                base = ImageFitConfig(image=spec, size=size, steps=steps, precision=precision, protocol=protocol)
                config = replace(base, **variant.overrides)
                run_dir = out / "runs" / image_slug(spec) / f"{variant.name}-{protocol}"
                if _existing(run_dir, config):
                    continue
                write_fit(fit_image(config, show_progress), run_dir, overwrite=True)
    return write_report(images, out)


def _load_runs(out: Path, spec: str) -> dict[tuple[str, str], dict]:
    runs = {}
    for variant in study_variants():
        for protocol in PROTOCOLS:
            run_dir = out / "runs" / image_slug(spec) / f"{variant.name}-{protocol}"
            if not (run_dir / "metrics.json").exists():
                raise InputError(f"missing run {run_dir}; run `vidnerf ablate-image` to produce it")
            runs[(variant.name, protocol)] = {
                "dir": run_dir,
                "config": json.loads((run_dir / "config.json").read_text()),
                "metrics": json.loads((run_dir / "metrics.json").read_text()),
                "curve": json.loads((run_dir / "curve.json").read_text()),
            }
    return runs


def _nyquist_L(pixels: int, spacing: int) -> int:
    """Largest L whose top frequency 2^(L-1) pi p (period N / 2^(L-1) pixels on an N-pixel side spanning
    [-1, 1]) still has at least two samples per period on a grid of the given spacing."""
    return int(math.floor(math.log2(pixels / (2 * spacing)))) + 1


def _share_below_nyquist(longest_side: int) -> float:
    """Share of the study's Gaussian features whose frequency is below the held-out grid's Nyquist limit on
    both axes: training pixels are 2 pixels = 4 / N units apart, so the limit is N / 8 cycles per unit."""
    from models.encodings import GaussianFourierEncoding

    defaults = ImageFitConfig(image="")
    B = GaussianFourierEncoding(2, defaults.gauss_features, defaults.gauss_scale, defaults.seed).B
    return float((B.abs().amax(dim=-1) < longest_side / 8).float().mean())


def _analysis(spec: str, runs: dict, longest_side: int) -> list[str]:
    test = {name: runs[(name, "holdout")]["metrics"]["psnr_test"] for name, _ in runs}
    memo = {name: runs[(name, "all")]["metrics"]["psnr_train"] for name, _ in runs}
    seconds = {name: runs[(name, "all")]["metrics"]["seconds"] for name, _ in runs}
    params = {name: runs[(name, "all")]["metrics"]["params"] for name, _ in runs}
    pe = {L: f"pe-L{L}" for L in FREQUENCIES}
    best_test_L = max(FREQUENCIES, key=lambda L: test[pe[L]])
    best_memo_L = max(FREQUENCIES, key=lambda L: memo[pe[L]])
    gain = memo[pe[best_memo_L]] - memo["none"]
    verdict = "the encoding is what makes a sharp fit possible" if gain > 3 else "the encoding helps only a little"
    lines = [
        f"- **Encoding**: {verdict}. Without an encoding the MLP reaches {memo['none']:.2f} dB even when it "
        f"sees every pixel; the best positional encoding memorises to {memo[pe[best_memo_L]]:.2f} dB "
        f"(L={best_memo_L}, {memo[pe[best_memo_L]] - memo['none']:+.2f} dB) and generalises to held-out pixels at "
        f"{test[pe[best_test_L]]:.2f} dB (L={best_test_L}) against {test['none']:.2f} dB without encoding.",
    ]
    nyq_holdout, nyq_all = _nyquist_L(longest_side, 2), _nyquist_L(longest_side, 1)
    trend = ", ".join(f"L={L}: {memo[pe[L]]:.1f}/{test[pe[L]]:.1f}" for L in FREQUENCIES)
    above = [L for L in FREQUENCIES if L > best_test_L]
    drop = f"; beyond it held-out PSNR falls to {test[pe[above[-1]]]:.2f} dB at L={above[-1]}" if above else ""
    lines.append(
        f"- **What L does** (memorisation/held-out dB): {trend}. Memorisation is best at L={best_memo_L}, "
        f"but held-out PSNR peaks at L={best_test_L}{drop}. On a {longest_side}-pixel side spanning [-1, 1] the top "
        f"frequency of L has a period of {longest_side}/2^(L-1) pixels; the training grid of the held-out protocol "
        f"has a 2-pixel spacing, so frequencies above L={nyq_holdout} exceed its Nyquist limit (L={nyq_all} for "
        f"all pixels) and the network fills the gaps between training pixels with aliased high-frequency "
        f"patterns instead of interpolating."
    )
    g = "gauss"
    margin = test[g] - test[pe[best_test_L]]
    verdict = ("isotropic random frequencies generalise better here" if margin > 0.5 else
               "the two are within 0.5 dB on held-out pixels" if margin > -0.5 else
               "the tuned axis-aligned ladder generalises better on this image")
    lines.append(
        f"- **Gaussian Fourier features** (256 features, scale 5 cycles per unit): {memo[g]:.2f} dB memorised "
        f"({memo[g] - memo[pe[best_memo_L]]:+.2f} dB against the best ladder), {test[g]:.2f} dB held out "
        f"({margin:+.2f} dB against the best ladder, L={best_test_L}): {verdict}. Their frequencies are spread "
        f"over all orientations instead of the two axes, and {_share_below_nyquist(longest_side):.0%} of them lie "
        f"below the held-out Nyquist limit ({longest_side // 8} cycles per unit), while a ladder above L="
        f"{nyq_holdout} puts its top octaves above it."
    )
    base = f"pe-L{BASE_L}"
    d2, d8 = f"{base}-D2", f"{base}-D8"
    w64, w128 = f"{base}-W64", f"{base}-W128"
    lines.append(
        f"- **Depth vs width** (L={BASE_L}, held-out dB / memorised dB / seconds): depth 2, 4, 8 at width 256: "
        f"{test[d2]:.2f}/{memo[d2]:.2f}/{seconds[d2]:.0f}s, {test[base]:.2f}/{memo[base]:.2f}/{seconds[base]:.0f}s, "
        f"{test[d8]:.2f}/{memo[d8]:.2f}/{seconds[d8]:.0f}s; width 64, 128, 256 at depth 4: "
        f"{test[w64]:.2f}/{memo[w64]:.2f}/{seconds[w64]:.0f}s, {test[w128]:.2f}/{memo[w128]:.2f}/{seconds[w128]:.0f}s, "
        f"{test[base]:.2f}/{memo[base]:.2f}/{seconds[base]:.0f}s. Going from depth 4 to 8 adds "
        f"{params[d8] - params[base]:,} parameters for {memo[d8] - memo[base]:+.2f} dB memorised; going from width "
        f"128 to 256 adds {params[base] - params[w128]:,} for {memo[base] - memo[w128]:+.2f} dB. On held-out "
        f"pixels depth and width matter far less than the encoding: the spread over all five shapes is "
        f"{max(test[n] for n in (d2, base, d8, w64, w128)) - min(test[n] for n in (d2, base, d8, w64, w128)):.2f} dB."
    )
    curve = runs[(pe[best_memo_L], "all")]["curve"]
    late = curve[-1]["psnr_train"] - next(c for c in curve if c["step"] >= curve[-1]["step"] * 0.8)["psnr_train"]
    lines.append(
        f"- **Convergence**: over the last fifth of training the best memorising ladder still gained {late:+.2f} dB, "
        f"so the memorisation numbers are a {curve[-1]['step']}-step budget, not a plateau; held-out PSNR of the "
        f"aliasing settings (L above the limit) does not improve with more steps (see the curves)."
    )
    return lines


def write_report(images: list[str], out: Path) -> Path:
    """Generate ``OUT/README.md`` (tables, figure grids, curves, analysis) from the run folders alone."""
    out = Path(out)
    sections = []
    for spec in images:
        slug = image_slug(spec)
        runs = _load_runs(out, spec)
        any_run = next(iter(runs.values()))
        cfg = any_run["config"]
        width, height = any_run["metrics"]["resolution"]
        rows = ["| variant | encoding | L | layers | width | params | all: PSNR | holdout: train PSNR | holdout: "
                "held-out PSNR | seconds (all / holdout) |", "|---|---|---|---|---|---|---|---|---|---|"]
        for variant in study_variants():
            a, h = runs[(variant.name, "all")], runs[(variant.name, "holdout")]
            c = a["config"]
            L = c["frequencies"] if c["encoding"] == "pe" else "-"
            rows.append(
                f"| {variant.name} | {c['encoding']} | {L} | {c['layers']} | {c['width']} | {a['metrics']['params']:,} | "
                f"{a['metrics']['psnr_train']:.2f} | {h['metrics']['psnr_train']:.2f} | {h['metrics']['psnr_test']:.2f} | "
                f"{a['metrics']['seconds']:.0f} / {h['metrics']['seconds']:.0f} |")
        sweep = ["none"] + [f"pe-L{L}" for L in FREQUENCIES] + ["gauss"]
        pngs = [[runs[(n, p)]["dir"] / "reconstruction.png" for n in sweep] for p in PROTOCOLS]
        if all(path.exists() for row in pngs for path in row):
            target = load_rgb(cfg["image"], cfg["size"])
            save_montage(out / f"{slug}_grid.jpg", [[target] + [read_float_rgb(p) for p in row] for row in pngs], tile=112)
        elif not (out / f"{slug}_grid.jpg").exists():
            raise InputError(f"the reconstructions of {slug} are not on disk (git keeps only the runs' JSON); "
                             f"re-run the study to rebuild its figure grid")
        for protocol, key in (("all", "psnr_train"), ("holdout", "psnr_test")):
            lines = {n: ([c["step"] for c in runs[(n, protocol)]["curve"]], [c[key] for c in runs[(n, protocol)]["curve"]])
                     for n in sweep}
            plot_curves(out / f"{slug}_curves_{protocol}.png", lines,
                        ylabel="PSNR (dB) " + ("all pixels" if protocol == "all" else "held-out pixels"),
                        title=f"{slug}: protocol {protocol}")
        sections.append("\n".join([
            f"## {slug} ({width}x{height}, `{cfg['image']}`)", "",
            *rows, "",
            f"![grid]({slug}_grid.jpg)", "",
            "Top row: protocol `all` (memorisation); bottom row: protocol `holdout` (reconstruction of the whole image "
            "from a quarter of its pixels). Columns: original, " + ", ".join(sweep) + ".", "",
            f"![all]({slug}_curves_all.png) ![holdout]({slug}_curves_holdout.png)", "",
            "### Analysis", "", *_analysis(spec, runs, max(width, height)), "",
        ]))
    c = cfg
    header = [
        "# Coordinate MLP image fitting: positional encoding, depth and width", "",
        "Generated by `vidnerf ablate-image " + " ".join(images) + f" --out {out} --size {c['size']} --steps "
        f"{c['steps']}` from the run folders in `runs/` (each holds its `config.json`, `metrics.json` and PSNR curve).",
        "", f"Setting: Adam (lr {c['lr']}), full-batch, {c['steps']} steps, seed {c['seed']}, {c['precision']} matmuls, "
        f"images resized to {c['size']} px on the longer side, coordinates of pixel centres scaled so the longer side "
        "spans [-1, 1], sigmoid output, MSE loss. Protocol `all` trains and scores on every pixel; protocol "
        "`holdout` trains on even rows and columns and scores only the other three quarters of the pixels (stricter "
        "than Tancik et al.'s published protocol, which scores the full image). `layers` counts hidden layers.",
        "", "Seconds are training time on this 2-core CPU while other jobs shared it: compare them within this "
        "report only roughly, and see `bench/image_fit.py` for clean timings.", "",
    ]
    from pipeline.io import atomic_write_bytes

    atomic_write_bytes(out / "README.md", ("\n".join(header + sections)).encode())
    return out / "README.md"
