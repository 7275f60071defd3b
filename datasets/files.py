"""Files written whole: a reader (another process segmenting a finished drive, a re-run
deciding what is done) sees the old file or the new one, never one half written."""

from __future__ import annotations

import os
from pathlib import Path


def write_text_whole(path: Path, text: str) -> None:
    """``text`` into ``path``: written under a name of this process's own beside it, then
    renamed over it."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
