"""Line plots for the commands and the reports (matplotlib, no screen), written atomically as PNG."""

from __future__ import annotations

from pathlib import Path


def plot_curves(path: Path, lines: dict[str, tuple[list, list]], ylabel: str = "PSNR (dB)", title: str = "",
                xlabel: str = "step") -> None:
    """One line per ``name: (steps, values)``, written atomically as PNG."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pipeline.io import atomic_write_bytes

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    for name, (xs, ys) in lines.items():
        ax.plot(xs, ys, label=name, linewidth=1.2)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())
