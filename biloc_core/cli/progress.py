"""Progress bars of the long subcommands (tqdm on stderr).

On a terminal a bar redraws itself in place; when stderr is a file or a pipe (a log, CI, ``nohup``) each redraw
would become one more line, so there the bar redraws at most every :data:`LOG_INTERVAL_S` seconds (plus its final
line). ``--no-progress`` turns bars off altogether.
"""

from __future__ import annotations

import sys
from typing import Any

LOG_INTERVAL_S = 60.0


def progress_bar(no_progress: bool = False, **kwargs: Any) -> Any:
    """A tqdm bar on stderr: disabled with ``no_progress``, throttled when stderr is not a terminal."""
    from tqdm import tqdm

    stream = sys.stderr
    interactive = hasattr(stream, "isatty") and stream.isatty()
    kwargs.setdefault("dynamic_ncols", interactive)
    if not interactive:
        kwargs.setdefault("mininterval", LOG_INTERVAL_S)
        kwargs.setdefault("maxinterval", LOG_INTERVAL_S * 10)
    return tqdm(file=stream, disable=no_progress, **kwargs)
