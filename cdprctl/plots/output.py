"""Where reports, plots and comparisons write their files: the one place their outputs go through.

Every text (``report.md``, ``compare.md``) and figure (PNG) the reporting
commands write is written by :func:`write_text` or :func:`save_figure`, so a
policy about what may be replaced (``--force``) or where outputs go applies
to all of them at once.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from ..durable import writing
from ..outputs import replacing, write_file

__all__ = ["save_figure", "write_text"]


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns ``path``.

    An existing file is replaced only when cdprctl wrote it (an earlier report's), never a file of the
    user's (:func:`cdprctl.outputs.write_file`).
    """
    return write_file(path, text, force=True)


def save_figure(fig: Any, path: Path) -> Path:
    """Render a matplotlib figure to PNG bytes and write them to ``path`` atomically; close the figure."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    try:
        with writing(path):
            fig.savefig(buf, format="png")
    finally:
        plt.close(fig)
    with replacing(path, force=True) as target:  # an earlier report's figure, never a file of the user's
        target.write_bytes(buf.getvalue())
    return path
