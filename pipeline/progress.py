"""Progress bars with ETA for everything a user waits on (tqdm on stderr; silent when disabled)."""

from __future__ import annotations

from tqdm.auto import tqdm


def progress(iterable, description: str, enabled: bool = True, total: int | None = None, **kwargs):
    return tqdm(iterable, desc=description, total=total, disable=not enabled, dynamic_ncols=True,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}{postfix}]",
                **kwargs)
