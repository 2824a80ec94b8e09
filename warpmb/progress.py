"""Progress bars: on stderr, and only where stderr is a terminal.

Results (tables, JSON summaries) go to stdout; a bar redrawn with carriage returns in a log file or a
pipe would land between them, so where stderr is not a terminal the bars stay off and only the result
lines are written.
"""

from __future__ import annotations

import sys

from tqdm import tqdm


def shows_progress() -> bool:
    """Whether stderr is a terminal (where a bar can redraw itself in place)."""
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # a replaced or closed stream
        return False


def progress_bar(iterable=None, *, enabled: bool = True, **kwargs) -> tqdm:
    """``tqdm(iterable, **kwargs)`` on stderr, disabled unless ``enabled`` and stderr is a terminal."""
    return tqdm(iterable, file=sys.stderr, disable=not (enabled and shows_progress()), **kwargs)
