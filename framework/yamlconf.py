"""YAML files validated by pydantic, with errors that name file, line and field.

PyYAML's composed node tree carries a line mark for every key; pydantic's
errors carry a location tuple. :class:`SourceMap` joins the two so that an
error reads ``deploy/demo.yaml:14 nodes.sim.config.rate_hz: must be > 0``.
``--set`` overrides are recorded in the same map, so an error in an override
names the override instead of a line.

Used by the manifest and by world files alike.

Hostile files are refused before they cost anything: a file over
:data:`MAX_BYTES`, more than :data:`MAX_NODES` values, nesting deeper than
:data:`MAX_DEPTH`, and YAML aliases (``*name``, so also merge keys ``<<: *name``)
are errors naming file:line. Aliases are refused outright rather than bounded:
no irmap document needs them, and a few hundred bytes of nested aliases
("billion laughs") expand to billions of values in any walk of the data. Every
number must be finite: ``.inf``/``.nan``, and strings that pydantic would read
as one (``inf``, ``nan``, ``1e999``), are refused at their field, in the file
and in ``--set`` overrides alike.
"""

from __future__ import annotations

import math
import typing
from pathlib import Path
from typing import Any, TypeVar

import pydantic
import yaml

from irmap.framework.errors import ManifestError

M = TypeVar("M", bound=pydantic.BaseModel)
Loc = tuple[Any, ...]

#: Largest file read (bytes). The largest world within the limits of
#: docs/worlds.md is about 100 KB; the shipped manifests are under 3 KB.
MAX_BYTES = 1 << 20
#: Most values (scalars, lists, mappings) in one document: bounds the time to
#: read it (~0.5 s here) whatever the file holds. The largest world within the
#: limits of docs/worlds.md has about 15,000.
MAX_NODES = 20_000
#: Deepest nesting of lists and mappings: the composer and the walks below recurse.
MAX_DEPTH = 50


class SourceMap:
    """Where each value of a loaded document came from."""

    def __init__(self, file: str):
        self.file = file
        self.lines: dict[Loc, int] = {(): 1}
        self.overrides: dict[Loc, str] = {}

    def where(self, loc: Loc) -> str:
        """The origin of the value at ``loc`` (or of its closest parent)."""
        loc = tuple(loc)
        for n in range(len(loc), -1, -1):
            prefix = loc[:n]
            if prefix in self.overrides:
                return self.overrides[prefix]
            if prefix in self.lines:
                return f"{self.file}:{self.lines[prefix]}"
        return self.file


def format_loc(loc: Loc) -> str:
    return ".".join(str(p) for p in loc) or "(top level)"


class _Refused(yaml.MarkedYAMLError):
    """A document that parses but that irmap will not read (see the module docstring)."""

    def __init__(self, problem: str, mark: yaml.Mark):
        super().__init__(problem=problem, problem_mark=mark)


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, counting as it composes: it stops at the first alias or limit.

    Composing is on demand, so a refusal costs only what was read up to it.
    """

    def __init__(self, stream: str):
        super().__init__(stream)
        self._nodes = 0
        self._depth = 0

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node:
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            raise _Refused(f"YAML aliases (*{event.anchor[:40]}) are not supported, nor merge keys (<<) that use them: "
                           "write the value out in full", event.start_mark)
        self._nodes += 1
        if self._nodes > MAX_NODES:
            raise _Refused(f"more than {MAX_NODES} values in one document: irmap documents are far smaller "
                           "(is this the right file?)", event.start_mark)
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise _Refused(f"nested more than {MAX_DEPTH} levels deep", event.start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep)
        except (ValueError, OverflowError) as exc:  # e.g. an integer of 5000 digits, a date 2024-13-45
            problem = str(exc).split(";")[0].split(": use ")[0]
            raise _Refused(f"cannot read this value ({problem})", node.start_mark) from None


def _load_text(text: str) -> tuple[yaml.Node | None, Any]:
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        return node, (loader.construct_document(node) if node is not None else None)
    finally:
        loader.dispose()


def _not_finite(value: Any) -> str | None:
    """Why ``value`` is not an acceptable number, or None.

    Pydantic reads the strings ``inf``, ``nan``, ``1e999`` as floats, and YAML
    leaves them strings (only ``.inf`` and ``.nan`` are YAML floats), so a
    string that Python's ``float`` reads as non-finite is refused as well.
    """
    if isinstance(value, float) and not math.isfinite(value):
        return "must be a finite number"
    if isinstance(value, str):
        try:
            number = float(value)
        except ValueError:
            return None
        if not math.isfinite(number):
            return f"must be a finite number ({value!r} reads as {number})"
    return None


def _finite_problems(data: Any, loc: Loc, where, problems: list[str]) -> None:
    why = _not_finite(data)
    if why:
        problems.append(f"{where(loc)} {format_loc(loc)}: {why}")
    elif isinstance(data, dict):
        for key, value in data.items():
            _finite_problems(value, loc + (key,), where, problems)
    elif isinstance(data, list):
        for i, value in enumerate(data):
            _finite_problems(value, loc + (i,), where, problems)


def _walk(node: yaml.Node, loc: Loc, smap: SourceMap, problems: list[str]) -> None:
    smap.lines.setdefault(loc, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        seen: set[Any] = set()
        for key_node, value_node in node.value:
            key = key_node.value
            if key in seen:
                problems.append(
                    f"{smap.file}:{key_node.start_mark.line + 1} {format_loc(loc + (key,))}: "
                    "duplicate key (remove one of the two)"
                )
            seen.add(key)
            smap.lines[loc + (key,)] = key_node.start_mark.line + 1
            _walk(value_node, loc + (key,), smap, problems)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            smap.lines[loc + (i,)] = item.start_mark.line + 1
            _walk(item, loc + (i,), smap, problems)


def load_yaml(path: str | Path, display: str | None = None) -> tuple[Any, SourceMap]:
    """Read a YAML file into plain data plus its :class:`SourceMap`."""
    shown = display or str(path)
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_BYTES + 1)  # never more: the path may be /dev/zero
    except OSError as exc:
        raise ManifestError(f"{shown}: cannot read file", [exc.strerror or str(exc)]) from None
    if len(raw) > MAX_BYTES:
        raise ManifestError(f"{shown}: file too large", [f"irmap reads YAML files of at most {MAX_BYTES} bytes "
                                                         "(is this the right file?)"])
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ManifestError(f"{shown}:{line}: not UTF-8 text", [str(exc)]) from None
    return parse_yaml(text, shown)


def parse_yaml(text: str, file: str) -> tuple[Any, SourceMap]:
    """Parse ``text`` (named ``file`` in errors) within the limits of this module."""
    if len(text) > MAX_BYTES:
        raise ManifestError(f"{file}: too large", [f"irmap reads YAML documents of at most {MAX_BYTES} bytes"])
    smap = SourceMap(file)
    try:
        node, data = _load_text(text)
    except _Refused as exc:
        raise ManifestError(f"{file}: invalid", [f"{file}:{exc.problem_mark.line + 1}: {exc.problem}"]) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark else 1
        raise ManifestError(f"{file}:{line}: not valid YAML", [str(exc.problem or exc)]) from None
    except yaml.YAMLError as exc:
        raise ManifestError(f"{file}: not valid YAML", [str(exc)]) from None
    problems: list[str] = []
    if node is not None:
        _walk(node, (), smap, problems)
    _finite_problems(data, (), smap.where, problems)
    if problems:
        raise ManifestError(f"{file}: invalid", problems)
    return data, smap


def apply_override(data: dict, smap: SourceMap, loc: Loc, raw_value: str, label: str) -> None:
    """Set ``data[loc]`` to the YAML-parsed ``raw_value``, creating mappings on the way.

    The value is read with the same limits as a file. One that YAML cannot
    read, or that those limits refuse (an alias, say), stays the literal
    string; a non-finite number is an error naming the override.
    """
    try:
        value = _load_text(raw_value)[1] if raw_value != "" else ""
    except yaml.YAMLError:
        value = raw_value
    problems: list[str] = []
    _finite_problems(value, tuple(loc), lambda _loc: label, problems)
    if problems:
        raise ManifestError(f"{label}: invalid", problems)
    cur = data
    for i, key in enumerate(loc[:-1]):
        nxt = cur.get(key) if isinstance(cur, dict) else None
        if nxt is None:
            nxt = {}
            cur[key] = nxt
        if not isinstance(nxt, dict):
            raise ManifestError(f"{label}: cannot set", [f"{format_loc(loc[: i + 1])} is not a mapping"])
        cur = nxt
    cur[loc[-1]] = value
    smap.overrides[tuple(loc)] = label


def _unwrap(annotation: Any) -> Any:
    """Strip Optional/Annotated so the walk below can see the container type."""
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _unwrap(typing.get_args(annotation)[0])
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return _unwrap(args[0]) if len(args) == 1 else annotation
    return annotation


def allowed_keys(model: type[pydantic.BaseModel], loc: Loc) -> list[str] | None:
    """The field names of the model that owns ``loc``'s last key, if it can be found."""
    cur: Any = model
    for part in loc[:-1]:
        cur = _unwrap(cur)
        if isinstance(cur, type) and issubclass(cur, pydantic.BaseModel):
            field = cur.model_fields.get(part)
            if field is None:
                return None
            cur = field.annotation
            continue
        origin = typing.get_origin(cur)
        args = typing.get_args(cur)
        if origin is dict and len(args) == 2:
            cur = args[1]
        elif origin in (list, tuple) and args:
            cur = args[0]
        else:
            return None
    cur = _unwrap(cur)
    if isinstance(cur, type) and issubclass(cur, pydantic.BaseModel):
        return sorted(cur.model_fields)
    return None


def _message(err: dict, model: type[pydantic.BaseModel], loc: Loc) -> str:
    kind = err.get("type", "")
    ctx = err.get("ctx") or {}
    if kind == "extra_forbidden":
        keys = allowed_keys(model, loc)
        return "unknown key" + (f" (allowed: {', '.join(keys)})" if keys else "")
    if kind == "missing":
        return "required key is missing"
    if kind == "finite_number":
        return "must be a finite number"
    if kind == "greater_than":
        return f"must be > {ctx.get('gt')}"
    if kind == "greater_than_equal":
        return f"must be >= {ctx.get('ge')}"
    if kind == "less_than":
        return f"must be < {ctx.get('lt')}"
    if kind == "less_than_equal":
        return f"must be <= {ctx.get('le')}"
    msg = str(err.get("msg", "invalid"))
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    return msg[:1].lower() + msg[1:]


def problems_from(
    exc: pydantic.ValidationError, model: type[pydantic.BaseModel], smap: SourceMap, prefix: Loc = ()
) -> list[str]:
    """Turn a pydantic error into ``file:line field.path: message`` lines."""
    out = []
    for err in exc.errors():
        # pydantic appends the tag of tagged unions / function validators to
        # the location; keep only the parts that exist in the document.
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
        full = prefix + loc
        out.append(f"{smap.where(full)} {format_loc(full)}: {_message(err, model, loc)}")
    return out


def validate(model: type[M], data: Any, smap: SourceMap, prefix: Loc = (), what: str | None = None,
             context: dict | None = None) -> M:
    """Validate ``data`` as ``model``; raise :class:`ManifestError` naming every problem.

    ``context`` is pydantic's validation context (``{"base_dir": ...}``:
    relative paths resolve from the file's folder, framework/paths.py)."""
    try:
        return model.model_validate(data, context=context)
    except pydantic.ValidationError as exc:
        raise ManifestError(what or f"{smap.file}: invalid", problems_from(exc, model, smap, prefix)) from None


def load_model(path: str | Path, model: type[M], display: str | None = None) -> M:
    """Load and validate a YAML file as ``model`` in one call."""
    data, smap = load_yaml(path, display)
    return validate(model, data, smap)
