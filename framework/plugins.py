"""The plugin registry: node kinds found through the ``irmap.nodes`` entry points.

A kind is a module that defines ``NODE``, a :class:`framework.node.Node`
subclass with a pydantic ``Config``. A manifest's ``kind:`` is the entry-point
name. Kinds are checked against that contract when they are loaded, not at
their first message, so a broken plugin is refused with its name and what it
lacks (pluggy's habit).
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from types import ModuleType

import pydantic

from irmap.framework.errors import PluginError
from irmap.framework.node import Node

GROUP = "irmap.nodes"


def known_kinds() -> dict[str, str]:
    """Entry-point name -> module path, for every installed kind."""
    return {ep.name: ep.value for ep in entry_points(group=GROUP)}


def _check(kind: str, module: ModuleType) -> type[Node]:
    node = getattr(module, "NODE", None)
    where = f"node kind {kind!r} ({module.__name__})"
    if node is None:
        raise PluginError(f"{where}: the module defines no NODE", ["set NODE = <your Node subclass> at module level"])
    if not (isinstance(node, type) and issubclass(node, Node)):
        raise PluginError(f"{where}: NODE is not a framework.node.Node subclass")
    cfg = getattr(node, "Config", None)
    if not (isinstance(cfg, type) and issubclass(cfg, pydantic.BaseModel)):
        raise PluginError(f"{where}: {node.__name__}.Config is not a pydantic model")
    if cfg.model_config.get("extra") != "forbid":
        raise PluginError(
            f"{where}: {node.__name__}.Config must refuse unknown keys",
            ["add model_config = ConfigDict(extra='forbid')"],
        )
    return node


def load_kind(kind: str) -> type[Node]:
    """The Node class of ``kind``; :class:`PluginError` listing known kinds if unknown."""
    kinds = known_kinds()
    target = kinds.get(kind)
    if target is None:
        raise PluginError(
            f"unknown node kind {kind!r}",
            [f"known kinds: {', '.join(sorted(kinds)) or '(none installed)'}",
             f"a package adds one with an entry point in the group {GROUP!r}"],
        )
    module_name = target.split(":", 1)[0]
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:
        raise PluginError(f"node kind {kind!r}: cannot import {module_name}", [f"{type(exc).__name__}: {exc}"]) from None
    return _check(kind, module)
