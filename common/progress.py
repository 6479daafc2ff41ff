"""Progress bars that do not flood logs.

On a terminal, ``progress_bar`` is a normal tqdm bar. Elsewhere (CI, SLURM, nohup, a pipe)
it redraws at most once every ``LOG_INTERVAL_S`` seconds, so a log gets a line every few
seconds instead of one per update.
"""

from __future__ import annotations

import sys
from typing import Any

from tqdm.auto import tqdm

LOG_INTERVAL_S = 10.0


def on_terminal(stream: Any = None) -> bool:
    """Whether ``stream`` (default stderr, where bars go) is an interactive terminal."""
    stream = sys.stderr if stream is None else stream
    return bool(getattr(stream, "isatty", None) and stream.isatty())


def progress_bar(iterable: Any = None, **options: Any) -> tqdm:
    """``tqdm(iterable, **options)``, throttled to one redraw per LOG_INTERVAL_S off a terminal."""
    if not on_terminal(options.get("file")):
        options.setdefault("mininterval", LOG_INTERVAL_S)
        options.setdefault("maxinterval", LOG_INTERVAL_S)
    return tqdm(iterable, **options)
