"""The package's layering (docs/ARCHITECTURE.md), checked statically with ``ast``.

Every module of ``sibcl_fg`` lives on a floor; a module may import from its own floor and from
the floors below, never from a floor above. Imports inside functions count as well: a lazy
import still ties the lower layer to the upper one. Only static imports are seen
(``importlib.import_module`` with a computed name is not).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = "sibcl_fg"
PACKAGE_DIR = Path(__file__).resolve().parents[1] / PACKAGE

TOP = 5
"""The floor of the package's commands (cli, evaluate, train, demo, any module not in FLOORS)."""

FLOORS = {
    "sibcl_fg.errors": 0,
    "sibcl_fg.io": 0,
    "sibcl_fg.config": 0,
    "sibcl_fg.geometry": 1,
    "sibcl_fg.data": 2,
    "sibcl_fg.solver": 2,
    "sibcl_fg.odometry": 2,
    "sibcl_fg.models": 3,
    "sibcl_fg.fusion": 3,
    "sibcl_fg.eval": 3,
    "sibcl_fg.synth": 3,
    "sibcl_fg.checkpoint": 4,
    "sibcl_fg.runtime": 4,
    "sibcl_fg.sequential": 4,
    "sibcl_fg.training": 4,
}
"""Floor of each bottom module and sub-package (and everything inside it); any other module is
a top module on floor ``TOP``."""

THIRD_PARTY_OWNERS = {"gtsam": "sibcl_fg.fusion", "kiss_icp": "sibcl_fg.odometry"}
"""Optional heavy dependencies and the only sub-package allowed to import each."""

# Upward imports that exist today, as (file relative to the repository, imported module). The
# refactoring empties this set: remove an entry together with the import (a stale entry fails
# ``test_known_upward_imports_still_exist``); never add one.
KNOWN_UPWARD: set[tuple[str, str]] = set()


# ------------------------------------------------------------------------------ the scanner
def floor_of(module: str) -> int:
    """Floor of a ``sibcl_fg`` module name (the longest matching prefix in FLOORS)."""
    best, best_len = TOP, -1
    for prefix, floor in FLOORS.items():
        if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_len:
            best, best_len = floor, len(prefix)
    return best


def package_modules(root: Path = PACKAGE_DIR) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` file of the package."""
    modules = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        modules[".".join(parts)] = path
    return modules


def imports_of(
    module: str, source: str, is_package: bool, known: set[str] | frozenset[str] = frozenset()
) -> list[tuple[int, str]]:
    """(line, imported module) of every import statement in ``source``, relative ones resolved.

    ``from a import b`` gives ``a.b`` when that is a module in ``known``, else ``a`` (once per
    statement).
    """
    package = module if is_package else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = (f"{target}.{alias.name}" for alias in node.names)
            resolved = dict.fromkeys(sub if sub in known else target for sub in names)
            found += [(node.lineno, name) for name in resolved]
    return found


def _is_internal(name: str) -> bool:
    return name == PACKAGE or name.startswith(PACKAGE + ".")


def _rel(path: Path) -> str:
    return path.relative_to(PACKAGE_DIR.parent).as_posix()


def all_imports() -> list[tuple[str, str, int, str]]:
    """(file, importing module, line, imported module) over the whole package."""
    modules = package_modules()
    known = set(modules)
    out = []
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        for line, target in imports_of(name, path.read_text(), is_package, known):
            out.append((_rel(path), name, line, target))
    return out


def upward_imports() -> dict[tuple[str, str], list[str]]:
    """(file, imported module) -> descriptions, for every import that runs up a floor."""
    found: dict[tuple[str, str], list[str]] = {}
    for file, name, line, target in all_imports():
        if not _is_internal(target) or target == PACKAGE:
            continue
        if floor_of(target) > floor_of(name):
            text = f"{file}:{line}: {name} (floor {floor_of(name)}) imports {target} "
            text += f"(floor {floor_of(target)})"
            found.setdefault((file, target), []).append(text)
    return found


# ------------------------------------------------------------------------------ the rules
def test_no_new_upward_import():
    new = {key: lines for key, lines in upward_imports().items() if key not in KNOWN_UPWARD}
    assert not new, "imports running up a floor (see docs/ARCHITECTURE.md):\n" + "\n".join(
        line for lines in new.values() for line in lines
    )


def test_known_upward_imports_still_exist():
    stale = KNOWN_UPWARD - set(upward_imports())
    assert not stale, f"fixed upward imports, remove them from KNOWN_UPWARD: {sorted(stale)}"


def test_third_party_owners():
    wrong = []
    for file, name, line, target in all_imports():
        top = target.split(".")[0]
        owner = THIRD_PARTY_OWNERS.get(top)
        if owner and not (name == owner or name.startswith(owner + ".")):
            wrong.append(f"{file}:{line}: {target} (only {owner} may import {top})")
    assert not wrong, "\n".join(wrong)


def test_every_subpackage_has_a_floor():
    """A new sub-package must be placed on a floor explicitly, not land on the top by default."""
    subpackages = {f"{PACKAGE}.{p.parent.name}" for p in PACKAGE_DIR.glob("*/__init__.py")}
    assert subpackages, "no sub-packages found: wrong PACKAGE_DIR?"
    assert subpackages <= set(FLOORS), sorted(subpackages - set(FLOORS))


def test_package_root_imports_nothing_internal():
    """``sibcl_fg/__init__.py`` runs before every module, so it must not pull any layer in."""
    init = PACKAGE_DIR / "__init__.py"
    targets = [t for _, t in imports_of(PACKAGE, init.read_text(), True) if _is_internal(t)]
    assert not targets, targets


# ------------------------------------------------------------------------ the scanner itself
def test_floors():
    assert floor_of("sibcl_fg.errors") == floor_of("sibcl_fg.config") == 0
    assert floor_of("sibcl_fg.geometry.pose") == 1
    assert floor_of("sibcl_fg.data.kitti") == 2
    assert floor_of("sibcl_fg.synth.town") == 3
    assert floor_of("sibcl_fg.fusion.config") == 3  # not sibcl_fg.config
    assert floor_of("sibcl_fg.configuration") == TOP  # prefixes match whole name parts
    assert floor_of("sibcl_fg.pipeline") == floor_of("sibcl_fg.cli") == TOP


@pytest.mark.parametrize(
    ("module", "is_package", "source", "expected"),
    [
        ("sibcl_fg.geometry.camera", False, "from .pose import Pose", "sibcl_fg.geometry.pose"),
        ("sibcl_fg.geometry", True, "from .pose import Pose", "sibcl_fg.geometry.pose"),
        ("sibcl_fg.synth.town", False, "from ..data.oxts import X", "sibcl_fg.data.oxts"),
        ("sibcl_fg.data.kitti", False, "from . import calib", "sibcl_fg.data.calib"),
        ("sibcl_fg.data.kitti", False, "from sibcl_fg import outputs", "sibcl_fg.outputs"),
        ("sibcl_fg.data.kitti", False, "import sibcl_fg.models.vgg as v", "sibcl_fg.models.vgg"),
        (
            "sibcl_fg.eval.runs",
            False,
            "def f():\n    from sibcl_fg.pipeline import g",
            "sibcl_fg.pipeline",
        ),
    ],
)
def test_imports_are_resolved(module, is_package, source, expected):
    known = {"sibcl_fg.geometry.pose", "sibcl_fg.data.calib", "sibcl_fg.outputs"}
    assert [t for _, t in imports_of(module, source, is_package, known)] == [expected]


def test_scanner_sees_the_package():
    imports = all_imports()
    assert len({file for file, *_ in imports}) > 50
    assert ("sibcl_fg.geometry.camera", "sibcl_fg.geometry.pose") in {
        (name, target) for _, name, _, target in imports
    }
