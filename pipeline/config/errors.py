"""Config errors: every problem names the file, the line and the key path."""

from __future__ import annotations

import difflib
from collections.abc import Sequence

# --------------------------------------------------------------------------- errors
KeyPath = tuple[str | int, ...]


class ConfigError(Exception):
    """An invalid shot config.

    Attributes
    ----------
    file : str
        The config file as given to ``load_config``.
    line : int or None
        1-based line in ``file``, or None when unknown or when the value came from ``--set``.
    key_path : str
        Dotted path of the offending key, e.g. ``garments.0.material.density`` (empty for
        file-level problems such as YAML syntax errors).
    message : str
        What is wrong.
    from_override : bool
        Whether the offending value came from a ``--set`` override.
    errors : list of ConfigError
        All problems found (this error first); ``[self]`` for a single one. ``str()`` shows
        each on its own line as ``<file>:<line>: <key_path>: <message>``.
    """

    def __init__(
        self,
        file: str,
        line: int | None,
        key_path: str,
        message: str,
        *,
        from_override: bool = False,
        errors: Sequence[ConfigError] | None = None,
    ) -> None:
        self.file = str(file)
        self.line = line
        self.key_path = key_path
        self.message = message
        self.from_override = from_override
        self.errors: list[ConfigError] = list(errors) if errors else [self]
        super().__init__(self.file, line, key_path, message)

    def __reduce__(self):  # picklable despite the keyword-only arguments (dask workers)
        state = {"from_override": self.from_override, "errors": self.errors}
        return (type(self), (self.file, self.line, self.key_path, self.message), state)

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)

    def one_line(self) -> str:
        """This error alone, formatted as ``<file>:<line>: <key_path>: <message>``."""
        head = self.file if self.line is None else f"{self.file}:{self.line}"
        text = f"{head}: {self.key_path}: {self.message}" if self.key_path else \
            f"{head}: {self.message}"
        return text + " (from --set)" if self.from_override else text

    def __str__(self) -> str:
        return "\n".join(e.one_line() for e in self.errors)

    @classmethod
    def collect(cls, errors: Sequence[ConfigError]) -> ConfigError:
        """One error carrying all of ``errors`` (sorted by line), headed by the first."""
        errors = sorted(errors, key=lambda e: (e.line is None, e.line or 0))
        first = errors[0]
        return cls(first.file, first.line, first.key_path, first.message,
                   from_override=first.from_override, errors=errors)


class ConfigSource:
    """Where a loaded config's values came from: its file, the YAML line of every key path
    and the key paths that ``--set`` overrides gave.

    ``load_config`` makes one per file and the ``ShotConfig`` it returns keeps it (outside its
    fields: not dumped, hashed or compared), so that problems found later, by the scene
    builder, are reported at the line just as validation errors are.

    Parameters
    ----------
    file : str
        The config file as given to ``load_config``.
    lines : dict
        1-based line of each key path (tuples of keys and list indices).
    """

    def __init__(self, file: str, lines: dict[KeyPath, int]) -> None:
        self.file = file
        self.lines = lines
        self.overridden: set[KeyPath] = set()

    def is_override(self, path: KeyPath) -> bool:
        """Whether ``path`` or a mapping above it was set by an override."""
        return any(path[:k] in self.overridden for k in range(len(path) + 1))

    def line(self, path: KeyPath) -> int | None:
        """The line of ``path``, else of its nearest ancestor that has one, else None."""
        for k in range(len(path), 0, -1):
            if path[:k] in self.lines:
                return self.lines[path[:k]]
        return None

    def error(self, path: KeyPath, message: str) -> ConfigError:
        """A ``ConfigError`` at key path ``path``: its line, or no line if it was overridden."""
        over = self.is_override(path)
        return ConfigError(self.file, None if over else self.line(path),
                           ".".join(str(p) for p in path), message, from_override=over)


class _At(ValueError):
    """A validation failure located ``where`` below the model whose validator raised it."""

    def __init__(self, where: KeyPath, message: str) -> None:
        super().__init__(message)
        self.where = tuple(where)


def _unknown(kind: str, name: str, known: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, list(known), n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else f"; known: {', '.join(sorted(known))}"
    return f"unknown {kind} '{name}'{hint}"
