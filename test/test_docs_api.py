"""Every public name that docs/core_api.md lists is importable from where the page says it is.

The page's tables name things in their first column: under a heading ``## `cbc_ros.core.PKG.MODULE` ``
relative to that module (or to its package, ``cholesky.SupernodalCholesky``), in the section whose
heading says "names relative to `cbc_ros.core`" relative to ``cbc_ros.core``.  ``Class.attribute`` must
be an attribute, property or dataclass field of the class.  A function or class must be defined in the
module the page names (not merely imported there), so that the page names each one's home; a name the
page gives as "(also `...`)" is a documented second place to import it from, and need only be there.
Entries that start with a dot (attributes of the row's object) are not names and are skipped.
"""
from __future__ import annotations

import dataclasses
import importlib
import inspect
import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "core_api.md"
CORE = "cbc_ros.core"
_SPAN = re.compile(r"`([A-Za-z_][\w.]*)(?:\(|`)")


def listed_names():
    """``[(context module or None, dotted name, heading, alias)]`` from the first column of every table."""
    out, module, relative_to_core, heading = [], None, False, ""
    for line in DOC.read_text().splitlines():
        if line.startswith("## "):
            heading = line
            m = re.match(r"## `(cbc_ros\.core\.[\w.]+)`", line)
            module = m.group(1) if m else None
            relative_to_core = "names relative to `cbc_ros.core`" in line
            continue
        if not line.startswith("| `") or not (module or relative_to_core):
            continue
        first = line.split(" | ")[0]
        aliases = set(re.findall(r"\(also `([\w.]+)`", first))
        for name in _SPAN.findall(first):
            out.append((None if relative_to_core else module, name, heading, name in aliases))
    return out


def _resolve(base: str, dotted: str, home: bool = True):
    """The object ``base.dotted`` (modules imported on the way), or None."""
    parts = dotted.split(".")
    for k in range(len(parts), -1, -1):
        mod_name = ".".join(([base] if base else []) + parts[:k])
        try:
            obj = importlib.import_module(mod_name)
        except ImportError:
            continue
        for j, attr in enumerate(parts[k:]):
            if hasattr(obj, attr):
                obj = getattr(obj, attr)
                if home and j == 0 and (inspect.isclass(obj) or inspect.isfunction(obj)) and obj.__module__ != mod_name:
                    return None                       # imported there, defined elsewhere
            elif dataclasses.is_dataclass(obj) and attr in {f.name for f in dataclasses.fields(obj)}:
                return obj
            else:
                return None
        return obj
    return None


def resolve(module, dotted: str, home: bool = True):
    if dotted.startswith("cbc_ros."):
        return _resolve("", dotted, home)
    bases = [CORE] if module is None else [module, module.rsplit(".", 1)[0], CORE]
    for base in bases:
        obj = _resolve(base, dotted, home)
        if obj is not None:
            return obj
    return None


def test_the_page_lists_names_under_every_kind_of_heading():
    names = listed_names()
    assert len(names) > 60
    assert {m for m, _, _, _ in names} >= {None, "cbc_ros.core.fem.mesh", "cbc_ros.core.linalg.solve"}


def test_the_resolver_refuses_what_is_not_there():
    assert resolve("cbc_ros.core.fem.mesh", "Mesh") is not None
    assert resolve("cbc_ros.core.fem.mesh", "load_mesh") is None          # it lives in mesh_io
    assert resolve(None, "cbc.roi.rigid_modes") is None                   # it lives in fem.mesh
    assert resolve(None, "scene.frame.face_groups") is not None


def test_every_listed_name_is_importable_from_its_documented_home():
    missing = [f"{heading}: {name}" for module, name, heading, alias in listed_names()
               if resolve(module, name, home=not alias) is None]
    assert missing == []
