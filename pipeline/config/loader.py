"""Reading a shot config: YAML with line numbers, ``--set`` overrides, validation into
``ShotConfig`` and the mapping of every validation error to file, line and key path."""

from __future__ import annotations

import difflib
import hashlib
import json
import math
import re
import types
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Union, get_args, get_origin

import yaml
from pydantic import (
    BaseModel,
    ValidationError,
)

from pipeline.config.errors import ConfigError, ConfigSource, KeyPath
from pipeline.config.schema import _COLLIDER_TYPES, SECTION_MODELS, ShotConfig


# --------------------------------------------------------------------------- YAML + lines
class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``1e-6`` as a float (YAML 1.1 wants ``1.0e-6``)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _index_node(node: yaml.Node, path: KeyPath, lines: dict[KeyPath, int],
                problems: list[tuple[KeyPath, int, str]]) -> None:
    """Record the line of every key path below ``node``; report duplicate mapping keys."""
    lines.setdefault(path, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        first: dict[Any, int] = {}
        for key_node, value_node in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                merged = value_node.value if isinstance(value_node, yaml.SequenceNode) \
                    else [value_node]
                for m in merged:
                    _index_node(m, path, lines, problems)
                continue
            key = key_node.value if isinstance(key_node, yaml.ScalarNode) else id(key_node)
            line = key_node.start_mark.line + 1
            if key in first:
                problems.append((path + (key,), line, f"duplicate key '{key}' (first given on "
                                 f"line {first[key]})"))
                continue
            first[key] = line
            lines[path + (key,)] = line
            _index_node(value_node, path + (key,), lines, problems)
    elif isinstance(node, yaml.SequenceNode):
        for k, item in enumerate(node.value):
            _index_node(item, path + (k,), lines, problems)


# Aliases let a few lines stand for exponentially many values ("billion laughs"); the
# validators walk the expanded tree. A config may expand to at most this many values, or to
# ALIAS_EXPANSION times the nodes it is written with, whichever is larger.
MAX_VALUES = 10_000
ALIAS_EXPANSION = 16


def _expanded_size(root: yaml.Node) -> tuple[int, int]:
    """(values the document expands to with every alias followed, distinct nodes), counting
    each node once per place it is used. Linear in the number of distinct nodes: a shared
    (aliased) node is sized once."""
    size: dict[int, int] = {}
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, done = stack.pop()
        if id(node) in size:
            continue
        children = []
        if isinstance(node, yaml.MappingNode):
            children = [c for pair in node.value for c in pair]
        elif isinstance(node, yaml.SequenceNode):
            children = list(node.value)
        if done:
            size[id(node)] = 1 + sum(size[id(c)] for c in children)
        else:
            stack.append((node, True))
            stack.extend((c, False) for c in children if id(c) not in size)
    return size[id(root)], len(size)


def _parse_yaml(file: str, text: str) -> tuple[Any, ConfigSource]:
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is not None:
            expanded, distinct = _expanded_size(node)
            limit = max(MAX_VALUES, ALIAS_EXPANSION * distinct)
            if expanded > limit:
                raise ConfigError(file, None, "", f"the YAML expands to {expanded} values "
                                  f"through aliases (&anchor / *alias), more than the "
                                  f"{limit} a config may have")
        data = loader.construct_document(node) if node is not None else None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        detail = exc.problem or "invalid YAML"
        if exc.context:
            detail = f"{detail} ({exc.context})"
        raise ConfigError(file, mark.line + 1 if mark else None, "",
                          f"YAML syntax error: {detail}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(file, None, "", f"YAML error: {exc}") from None
    finally:
        loader.dispose()
    lines: dict[KeyPath, int] = {}
    problems: list[tuple[KeyPath, int, str]] = []
    if node is not None:
        _index_node(node, (), lines, problems)
    if problems:
        raise ConfigError.collect([
            ConfigError(file, line, ".".join(map(str, p)), msg) for p, line, msg in problems
        ])
    return data, ConfigSource(file, lines)


# --------------------------------------------------------------------------- overrides
def _apply_override(data: dict, text: str, source: ConfigSource) -> None:
    """Apply one ``key.path=value`` override in place (value parsed as YAML)."""

    def fail(message: str) -> ConfigError:
        return ConfigError(source.file, None, key.strip(), f"bad override '{text}': {message}",
                           from_override=True)

    key, eq, raw = text.partition("=")
    if not eq:
        raise fail("expected key.path=value")
    parts = key.strip().split(".")
    if not key.strip() or any(not p.strip() for p in parts):
        raise fail("empty key in the key path")
    try:
        value = yaml.load(raw, Loader=_Loader)
    except yaml.YAMLError as exc:
        raise fail(f"the value is not valid YAML ({getattr(exc, 'problem', exc)})") from None

    node: Any = data
    path: KeyPath = ()
    for depth, part in enumerate(p.strip() for p in parts):
        if isinstance(node, list):
            if not part.isdigit():
                raise fail(f"'{'.'.join(map(str, path))}' is a list: '{part}' is not an index")
            step: str | int = int(part)
            if step >= len(node):
                raise fail(f"index {step} out of range: "
                           f"'{'.'.join(map(str, path))}' has {len(node)} item(s)")
        elif isinstance(node, dict):
            step = part
        else:
            raise fail(f"'{'.'.join(map(str, path))}' is a {type(node).__name__}, not a "
                       "mapping or list")
        path += (step,)
        if depth == len(parts) - 1:
            node[step] = value
            source.overridden.add(path)
        else:
            if isinstance(node, dict) and node.get(step) is None:
                node[step] = {}  # creating missing mappings is allowed; validation follows
                source.overridden.add(path)
            node = node[step]


# --------------------------------------------------------------------------- error mapping
def _non_finite(data: Any, path: KeyPath = ()) -> list[tuple[KeyPath, float]]:
    if isinstance(data, float) and not math.isfinite(data):
        return [(path, data)]
    if isinstance(data, dict):
        return [hit for k, v in data.items() for hit in _non_finite(v, path + (k,))]
    if isinstance(data, list):
        return [hit for k, v in enumerate(data) for hit in _non_finite(v, path + (k,))]
    return []


def _fields_at(ann: Any, loc: KeyPath) -> list[str] | None:
    """Field names of the model reached by following ``loc`` from annotation ``ann``."""
    origin = get_origin(ann)
    if origin is Annotated:
        return _fields_at(get_args(ann)[0], loc)
    if origin in (Union, types.UnionType):
        for arg in get_args(ann):
            found = _fields_at(arg, loc)
            if found:
                return found
        return None
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        if not loc:
            return list(ann.model_fields)
        field = ann.model_fields.get(loc[0]) if isinstance(loc[0], str) else None
        return _fields_at(field.annotation, loc[1:]) if field is not None else None
    if origin is tuple and loc and isinstance(loc[0], int):
        args = get_args(ann)
        if len(args) == 2 and args[1] is Ellipsis:
            return _fields_at(args[0], loc[1:])
        return _fields_at(args[loc[0]], loc[1:]) if loc[0] < len(args) else None
    return None


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


# Sections that are unions keyed on a tag (colliders on ``type``, the integrator on ``name``):
# top-level key -> (position of the tag in an error location, the models by tag).
_TAGGED = {"colliders": (2, _COLLIDER_TYPES), "integrator": (1, SECTION_MODELS)}


# how pydantic names the member of a plain union that a type error came from (``substeps``
# is an int >= 1 or 'auto': ``substeps.constrained-int``, ``substeps.literal['auto']``;
# ``follow`` 'auto' or a bool: ``follow.bool``): not keys. (Unknown and missing keys, which
# a user may spell ``int``, are left alone: ``_map_errors``.)
_UNION_MEMBER = re.compile(r"^(constrained-[a-z]+|literal\[.*\]|function-[a-z-]+\[.*\]|"
                           r"(lax|strict|json)-.+|(nullable|list|tuple|dict|union|chain|"
                           r"is-instance)\[.*\]|int|float|str|bool|none)$")


def _map_errors(exc: ValidationError, source: ConfigSource) -> list[ConfigError]:
    out: list[ConfigError] = []
    raw = exc.errors(include_url=False)
    for e in raw:
        if e["type"] not in ("extra_forbidden", "missing"):   # those name a key last
            e["loc"] = tuple(k for k in e["loc"]
                             if not (isinstance(k, str) and _UNION_MEMBER.match(k)))
    merged: dict = {}   # the branches of one union, failed on one value: one error
    for e in raw:
        key = (e["loc"], repr(e.get("input")))
        if key in merged and e["type"] not in ("extra_forbidden", "missing"):
            merged[key]["msg"] += f", or {e['msg'][0].lower()}{e['msg'][1:]}"
            e["merged"] = True
        else:
            merged.setdefault(key, e)
    raw = [e for e in raw if not e.get("merged")]
    for e in raw:
        loc: KeyPath = tuple(e["loc"])
        kind = e["type"]
        tagged = tag = None   # a tagged union's tag is not a YAML key: drop it
        depth, models = _TAGGED.get(loc[0], (0, {})) if loc else (0, {})
        if len(loc) > depth and loc[depth] in models:
            tag, tagged = loc[depth], models[loc[depth]]
            loc = loc[:depth] + loc[depth + 1:]
        if kind == "too_short" and any(
            len(o["loc"]) > len(loc) and tuple(o["loc"][: len(loc)]) == loc for o in raw
        ):
            continue  # pydantic re-counts a container whose items failed: noise
        cause = (e.get("ctx") or {}).get("error")
        if isinstance(cause, ValueError) and hasattr(cause, "where"):  # _At or a curve's
            loc += tuple(cause.where)
            message = str(cause)
        elif kind == "value_error" and cause is not None:
            message = str(cause)
        elif kind == "extra_forbidden":
            direct = tagged is not None and len(loc) == depth + 1
            valid = list(tagged.model_fields) if direct else \
                _fields_at(ShotConfig, loc[:-1]) or []
            name = str(loc[-1])
            close = difflib.get_close_matches(name, valid, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else \
                (f" (valid keys: {', '.join(valid)})" if valid else "")
            message = f"unknown key '{name}'{f' for {tag}' if direct else ''}{hint}"
        elif kind == "missing":
            message = f"required key '{loc[-1]}' is missing"
        else:
            message = e["msg"]
            if not isinstance(e.get("input"), dict | list):
                message += f" (got {_short(e.get('input'))})"
        out.append(source.error(loc, message))
    return out


# --------------------------------------------------------------------------- public API
def load_config(path: str | Path, overrides: Sequence[str] = ()) -> ShotConfig:
    """Read, override and validate a shot config.

    Parameters
    ----------
    path : str or Path
        The YAML file. Relative mesh paths inside it resolve against its directory.
    overrides : sequence of str
        ``--set`` style overrides ``"key.path=value"``; the value is parsed as YAML, integer
        path parts index lists (``garments.0.grid.resolution=[65,65]``), missing mapping keys
        are created. Applied in order, before validation.

    Returns
    -------
    ShotConfig
        The frozen, validated config. It keeps where its values came from (``ShotConfig.error``
        names the line), for the problems only the scene builder can find: a mesh file that
        does not load, pins that do not fit a mesh's vertices.

    Raises
    ------
    ConfigError
        For every problem found in the config itself (``ConfigError.errors`` lists them all).
        Mesh files are not read here (only checked to exist and be readable).
    """
    file = str(path)
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(file, None, "", "config file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(file, None, "", f"cannot read config file: {exc}") from None

    data, source = _parse_yaml(file, text)
    if data is None:
        raise ConfigError(file, None, "", "the config file is empty")
    if not isinstance(data, dict):
        raise ConfigError(file, 1, "", f"the top level must be a mapping, not a "
                          f"{type(data).__name__}")
    for text_override in overrides:
        _apply_override(data, text_override, source)

    non_finite = _non_finite(data)
    if non_finite:
        raise ConfigError.collect([
            source.error(p, f"non-finite number {v} is not allowed") for p, v in non_finite
        ])
    try:
        return ShotConfig.model_validate(data, context={"base_dir": path.resolve().parent,
                                                        "source": source})
    except ValidationError as exc:
        raise ConfigError.collect(_map_errors(exc, source)) from None


def config_schema() -> dict:
    """JSON Schema (draft 2020-12) of ``ShotConfig``, for editor completion and checks."""
    schema = ShotConfig.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


def dump_config(cfg: ShotConfig) -> dict:
    """The validated config as a plain JSON-able dict (paths as strings, tuples as lists)."""
    return cfg.model_dump(mode="json")


def _file_digest(path: Path) -> str:
    return f"sha256:{hashlib.sha256(Path(path).read_bytes()).hexdigest()}"


def config_hash(cfg: ShotConfig) -> str:
    """Hex sha256 of a canonical JSON dump of the validated config.

    Garment mesh, pattern, collider mesh and point-cache paths are replaced by the sha256 of
    the file's bytes, so the hash does not depend on where the checkout lives but does change
    when a file's contents change. The ``preview`` section is left out: it changes how a bake
    is drawn, not what it computes, so editing the camera neither invalidates a checkpoint nor
    marks a golden's config as changed.
    """
    data = dump_config(cfg)
    data.pop("preview", None)
    for g_dump, g in zip(data["garments"], cfg.garments, strict=True):
        if g.mesh is not None:
            g_dump["mesh"]["path"] = _file_digest(g.mesh.path)
        if g.pattern is not None:
            g_dump["pattern"]["path"] = _file_digest(g.pattern.path)
    for c_dump, c in zip(data["colliders"], cfg.colliders, strict=True):
        for key in ("path", "cache"):
            if getattr(c, key, None) is not None:
                c_dump[key] = _file_digest(getattr(c, key))
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


__all__ = [
    "config_hash",
    "config_schema",
    "dump_config",
    "load_config",
]
