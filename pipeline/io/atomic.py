"""Atomic file writes: write under a temporary name beside the target, rename on success."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path


def temp_path(final: Path) -> Path:
    """A temporary sibling of ``final`` that keeps its extension (some writers pick the format
    from it) and is unique per process."""
    final = Path(final)
    return final.with_name(f".{final.stem}.{os.getpid()}.tmp{final.suffix}")


@contextlib.contextmanager
def atomic_path(final: Path) -> Iterator[Path]:
    """Yield a temporary path; on normal exit rename it onto ``final``, on error delete it.

    An interrupted or failed write therefore never leaves a file under the final name.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(final)
    try:
        yield tmp
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    os.replace(tmp, final)


def write_bytes_atomic(final: Path, data: bytes) -> None:
    with atomic_path(final) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(final: Path, text: str) -> None:
    write_bytes_atomic(final, text.encode("utf-8"))
