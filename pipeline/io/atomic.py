"""Atomic file writes: write under a temporary name beside the target, rename on success."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path


def inside(root: Path, path: Path) -> Path:
    """``path``, after checking that it resolves inside the folder ``root`` (links followed).

    Raises ValueError naming both otherwise: every file the pipeline writes is checked this
    way, so that no name from a config can place a file outside the output folder.
    """
    root_r, path_r = Path(root).resolve(), Path(path).resolve()
    if not path_r.is_relative_to(root_r) or path_r == root_r:
        raise ValueError(f"refusing to write {path}: it is not inside the output folder {root}")
    return Path(path)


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
