"""The import graph of sarm_jax/, read from the source (ast): each subpackage or top-level module
(a "room") stands on a floor, imports only from its own floor or lower ones, and no rooms import
each other in a circle.  Imports inside functions count: a lazy import is still a dependency.
The same source walk keeps every function of sarm_jax/, configs/ and experiments/ within
`MAX_FUNCTION_LINES`."""

import ast
from pathlib import Path
from typing import Iterator

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "sarm_jax"

# Lowest first.  A room may import from its own floor and the floors below it.
FLOORS = (
    # Foundations: atomic writes, configs and their range checks, statistics, device sharding,
    # plots, profiling and the training loops' cadence (`loop`).
    ("fileio", "configlib", "config_checks", "stats", "parallel", "plotting", "profiling", "loop"),
    # Runs the job a config names by a string (`config.job`), so it imports no job; jobs that run
    # stages of their own run them through it.
    ("launcher",),
    ("data",),
    ("models", "checkpoints"),
    ("envs",),
    ("reward",),
    ("policy",),
    ("rl",),
    ("jobs",),
)
FLOOR = {room: level for level, rooms in enumerate(FLOORS) for room in rooms}
# Top-level names of the repository outside the package: sarm_jax is installed without them.
OUTSIDE = ("configs", "experiments", "tests", "launch")
# A longer function is split into named steps; lines run from `def` to the end, docstring included.
MAX_FUNCTION_LINES = 80


def module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported(tree: ast.AST, module: str, is_package: bool) -> list[tuple[str, int]]:
    """(module imported, line) for every import statement in `tree`, wherever it stands."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolved against this module's package
                base = module.split(".")[: len(module.split(".")) - node.level + is_package]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            # `from sarm_jax import stats` imports the room `stats`.
            out += [(f"{target}.{a.name}", node.lineno) for a in node.names] if target == "sarm_jax" else \
                [(target, node.lineno)]
    return out


def room(module: str) -> str | None:
    """The subpackage or top-level module of sarm_jax that `module` lies in (None: sarm_jax itself)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def parsed(top: Path) -> Iterator[tuple[Path, ast.AST]]:
    """(path, syntax tree) of every module under `top`."""
    for path in sorted(top.rglob("*.py")):
        yield path, ast.parse(path.read_text(), str(path))


def imports() -> list[tuple[str, int, str]]:
    """(importing module, line, imported module) for every import of every module of sarm_jax."""
    out = []
    for path, tree in parsed(PACKAGE):
        module = module_name(path)
        out += [(module, line, target) for target, line in imported(tree, module, path.name == "__init__.py")]
    return out


def room_arrows() -> dict[tuple[str, str], list[str]]:
    """(room, room it imports) -> the places ("module:line") that import it."""
    arrows: dict[tuple[str, str], list[str]] = {}
    for module, line, target in imports():
        a, b = room(module), room(target)
        if target.split(".")[0] == "sarm_jax" and a and b and a != b:
            arrows.setdefault((a, b), []).append(f"{module}:{line}")
    return arrows


def test_every_room_stands_on_one_floor():
    rooms = {room(module_name(p)) for p in PACKAGE.rglob("*.py")} - {None}
    assert sorted(rooms - set(FLOOR)) == [], "a new room of sarm_jax: give it a floor in FLOORS"
    assert sorted(set(FLOOR) - rooms) == [], "FLOORS names a room that no longer exists"
    assert len(FLOOR) == sum(len(f) for f in FLOORS), "a room stands on two floors"


def test_no_import_runs_up_a_floor():
    up = [f"{where} ({a}, floor {FLOOR[a]}) imports {b} (floor {FLOOR[b]})"
          for (a, b), places in sorted(room_arrows().items()) if FLOOR.get(b, -1) > FLOOR.get(a, -1)
          for where in places]
    assert up == []


def test_no_rooms_import_each_other_in_a_circle():
    graph: dict[str, set[str]] = {}
    for a, b in room_arrows():
        graph.setdefault(a, set()).add(b)
    circles, done = [], set()

    def visit(node: str, path: list[str]) -> None:
        if node in path:
            circles.append(" -> ".join(path[path.index(node):] + [node]))
            return
        if node in done:
            return
        for nxt in sorted(graph.get(node, ())):
            visit(nxt, path + [node])
        done.add(node)

    for start in sorted(graph):
        visit(start, [])
    assert circles == []


def test_the_package_imports_nothing_of_the_repository_around_it():
    outside = [f"{module}:{line} imports {target}" for module, line, target in imports()
               if target.split(".")[0] in OUTSIDE]
    assert outside == []


def test_no_function_is_longer_than_the_limit():
    long = [f"{path.relative_to(REPO)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)"
            for top in ("sarm_jax", "configs", "experiments") for path, tree in parsed(REPO / top)
            for node in ast.walk(tree) if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES]
    assert long == [], f"functions over {MAX_FUNCTION_LINES} lines; split them into named steps: {long}"
