"""The package's layout (docs/design.md, Layout): rooms by purpose, each importing only the rooms below it;
one name per module; no module of the policy or data rooms over 500 lines without a reason at its top."""

import ast
from collections import Counter
from pathlib import Path

import lerobot_gstvla

PACKAGE = Path(lerobot_gstvla.__file__).parent

# rank of each room: a module may import its own room and rooms of a lower rank, never a higher one
RANKS = {
    "keys": 0,
    "dacot": 0,
    "model": 1,
    "data": 2,
    "policy": 3,
    "envs": 4,
    "robot": 4,
    "analysis": 5,
    "scripts": 6,
    "bench": 6,
    "experiments": 6,
    "tools": 6,
}
LINE_LIMIT = 500
LIMITED_ROOMS = ("policy", "data")


def modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def room_of(path: Path) -> str | None:
    """The room of a module file; None for the package's own ``__init__.py``."""
    parts = path.relative_to(PACKAGE).with_suffix("").parts
    return None if parts == ("__init__",) else parts[0]


def imported_rooms(path: Path) -> set[str]:
    """Every room of the package that ``path`` imports, at any depth of its code."""
    rooms = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: relative import (the package uses absolute ones)"
            if node.module == "lerobot_gstvla":  # from lerobot_gstvla import envs
                rooms |= {a.name for a in node.names if a.name in RANKS}
            elif node.module and node.module.startswith("lerobot_gstvla."):
                rooms.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            rooms |= {a.name.split(".")[1] for a in node.names if a.name.startswith("lerobot_gstvla.")}
    return rooms


def test_every_room_is_ranked():
    rooms = {room_of(p) for p in modules()} - {None}
    assert {r.removesuffix(".py") for r in rooms} == set(RANKS)


def test_no_room_imports_a_higher_one():
    violations = []
    for path in modules():
        room = room_of(path)
        if room is None:
            continue
        room = room.removesuffix(".py")
        for target in imported_rooms(path):
            assert target in RANKS, f"{path}: imports lerobot_gstvla.{target}, which is no room"
            if RANKS[target] > RANKS[room]:
                violations.append(f"{path.relative_to(PACKAGE)} ({room}) imports {target}")
    assert violations == []


def test_the_rule_catches_an_upward_import(tmp_path):
    """The checker itself: an import of a higher room at function level is seen."""
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy\n")
    assert imported_rooms(module) == {"policy"}
    module.write_text("from lerobot_gstvla import envs, __version__\nimport lerobot_gstvla.analysis.tables\n")
    assert imported_rooms(module) == {"envs", "analysis"}


def test_one_name_per_module():
    names = Counter(p.stem for p in modules() if p.stem not in ("__init__", "__main__"))
    assert [n for n, c in names.items() if c > 1] == []


def test_policy_and_data_modules_are_short_or_say_why():
    long = []
    for room in LIMITED_ROOMS:
        for path in sorted((PACKAGE / room).rglob("*.py")):
            text = path.read_text()
            n = text.count("\n")
            if n > LINE_LIMIT and f"over {LINE_LIMIT} lines" not in text[:2000]:
                long.append(f"{path.relative_to(PACKAGE)}: {n} lines")
    assert long == []


def test_the_package_root_holds_only_the_contract():
    assert sorted(p.name for p in PACKAGE.glob("*.py")) == ["__init__.py", "keys.py"]


def test_every_module_says_what_it_holds():
    bare = [str(p.relative_to(PACKAGE)) for p in modules() if not ast.get_docstring(ast.parse(p.read_text()))]
    assert bare == []
