"""Griffe extension for the site: the docstrings' Sphinx roles become cross-references, bare doctests code.

The library's docstrings use Sphinx roles (``:class:`~torchrl_sorl.modules.ShortcutNet```, ``:meth:`steps```),
which mkdocstrings does not read. Roles naming an object of this package become autorefs links to its API entry
(resolved from the docstring's own scope, so ``--strict`` fails on a name that does not exist); others become
inline code. A ``>>>`` block outside an ``Examples:`` section is fenced as Python so that it is not read as a
Markdown quote, and ``# doctest:`` directives are dropped from what is shown. The source files are not changed.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

PACKAGE = "torchrl_sorl"
ROLE = re.compile(r":(?:class|func|meth|mod|attr|obj|exc|data):`(~?)([\w.]+)`")
DIRECTIVE = re.compile(r"\s*# doctest: [+-][A-Z_, +-]+$", re.MULTILINE)  # for the test runner, not the reader


def _canonical(obj: griffe.Object, name: str) -> str | None:
    """The canonical path of ``name`` as seen from ``obj``'s scope, or None outside this package."""
    try:
        path = name if name.startswith(f"{PACKAGE}.") or name == PACKAGE else obj.resolve(name)
    except griffe.NameResolutionError:
        path = None
        for owner in (obj, *obj.parents) if hasattr(obj, "parents") else (obj,):
            if name in owner.members:
                path = owner.members[name].path
                break
    if path is None or not (path == PACKAGE or path.startswith(f"{PACKAGE}.")):
        return None
    try:
        target = obj.modules_collection.get_member(path)
    except (KeyError, ValueError, AttributeError):
        return path
    return target.final_target.path if isinstance(target, griffe.Alias) else target.path


def _role(obj: griffe.Object, match: re.Match[str]) -> str:
    short, name = match.group(1) == "~", match.group(2)
    label = name.rsplit(".", 1)[-1] if short else name
    path = _canonical(obj, name)
    if path is None:  # an outside object (torch, torchrl): no inventory is fetched, so plain code
        return f"`{label}`"
    return f"[`{label}`][{path}]"


def _fence_bare_doctests(text: str) -> str:
    lines, out, i = text.split("\n"), [], 0
    while i < len(lines):
        if lines[i].startswith(">>>"):
            block = []
            while i < len(lines) and lines[i].strip():
                block.append(lines[i])
                i += 1
            out += ["```python", *block, "```"]
        else:
            out.append(lines[i])
            i += 1
    return "\n".join(out)


class SphinxRoles(griffe.Extension):
    """Rewrite every docstring of the package once it is loaded."""

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        self._rewrite(pkg, seen=set())

    def _rewrite(self, obj: griffe.Object, seen: set[str]) -> None:
        if obj.path in seen:
            return
        seen.add(obj.path)
        if obj.docstring is not None:
            value = ROLE.sub(lambda m: _role(obj, m), obj.docstring.value)
            obj.docstring.value = _fence_bare_doctests(DIRECTIVE.sub("", value))
        for member in obj.members.values():
            if not isinstance(member, griffe.Alias):
                self._rewrite(member, seen)
