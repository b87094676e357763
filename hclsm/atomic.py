"""Write a file under a temporary name and rename it into place, so a failed or interrupted write never leaves a
half-written file or replaces a good one (checkpoints, recorded episodes, the dream env's AOTInductor packages)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def written_atomically(path: str | Path, tmp_name: str) -> Iterator[Path]:
    """Yields the temporary path (`tmp_name` beside `path`, whose folder is created) to write to; when the block
    ends without an exception it is renamed to `path`. The temporary file is removed either way."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(tmp_name)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
