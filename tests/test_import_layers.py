"""Imports run one way, over the whole source tree (``src/``), imports inside functions
included: no module imports another that imports it back, by any path, and each part of the
project imports only the parts in the layers below it (:data:`LAYERS`).  Read statically from
the source, so an import that only runs in a function is seen too."""

import ast
from pathlib import Path

from lerobot_imagine.cli import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
COMMANDS_PACKAGE = "lerobot_imagine.commands"

#: The project's parts, top to bottom.  A part may import its own modules and the parts of
#: lower layers, never one of its own layer or above.  A part is a subpackage or top-level
#: module of ``lerobot_imagine``; ``lerobot_imagine`` itself is the package whose import
#: registers every type.
LAYERS = (
    ("lerobot_policy_imagine",),
    ("cli", "commands"),
    ("experiments",),
    ("analysis", "serving"),
    ("rl",),
    ("lerobot_imagine", "recording", "world_model"),
    ("piper_real_env", "plots"),
    ("teleoperators", "policies"),
    ("robots", "frozen_bases"),
    ("envs", "lerobot_runs"),
    ("configs", "config_parsing", "confidence_intervals", "dataset_keys", "signals"),
)


def part_of(module: str) -> str:
    """The part of :data:`LAYERS` a module belongs to."""
    parts = module.split(".")
    return parts[1] if parts[0] == "lerobot_imagine" and len(parts) > 1 else parts[0]


def layer_of(part: str) -> int:
    return next(i for i, layer in enumerate(LAYERS) if part in layer)


def project_modules(src: Path = SRC) -> dict[str, Path]:
    """Every module under ``src``, by its import name."""
    modules = {}
    for path in src.rglob("*.py"):
        parts = list(path.relative_to(src).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path
    return modules


def imported_modules(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules ``name`` imports, at module level or inside a function (packages
    on the way included; the module's own parent packages are already being imported, so
    not counted)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    targets = []
    for statement in ast.walk(ast.parse(path.read_text())):
        if isinstance(statement, ast.Import):
            targets += [alias.name for alias in statement.names]
        elif isinstance(statement, ast.ImportFrom):
            base = package
            for _ in range(statement.level - 1):
                base = base.rpartition(".")[0]
            module = (f"{base}.{statement.module}" if statement.module else base) if statement.level \
                else statement.module
            targets += [module] + [f"{module}.{alias.name}" for alias in statement.names]
    found = set()
    for target in targets:
        parts = target.split(".")
        for i in range(1, len(parts) + 1):
            prefix = ".".join(parts[:i])
            if prefix in modules and prefix != name and not name.startswith(prefix + "."):
                found.add(prefix)
    return found


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def import_graph(src: Path = SRC) -> dict[str, set[str]]:
    modules = project_modules(src)
    return {name: imported_modules(name, path, modules) for name, path in modules.items()}


def upward_imports(graph: dict[str, set[str]]) -> dict[str, list[str]]:
    """For each module that imports a part of its own layer or a higher one, those imports."""
    offending = {}
    for name, imports in graph.items():
        here = part_of(name)
        wrong = sorted(dep for dep in imports if part_of(dep) != here and layer_of(part_of(dep)) <= layer_of(here))
        if wrong:
            offending[name] = wrong
    return offending


def test_the_checker_sees_the_whole_tree_and_finds_a_cycle():
    graph = import_graph()
    assert {"lerobot_imagine.rl.online", "lerobot_imagine.envs.piper_env", "lerobot_policy_imagine",
            "lerobot_imagine.policies.imagine_rl.modeling_imagine_rl"} <= set(graph)
    assert "lerobot_imagine.frozen_bases" in graph["lerobot_imagine.policies.imagine_rl.modeling_imagine_rl"]
    # an import inside a function counts: Piper starts its emulator only when asked to
    assert "lerobot_imagine.robots.piper_emulator" in graph["lerobot_imagine.robots.piper"]
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_every_part_of_the_tree_has_a_layer():
    assert {part_of(name) for name in project_modules()} == {part for layer in LAYERS for part in layer}


def test_no_import_cycle_anywhere_in_the_tree():
    assert cycles(import_graph()) == []


def test_every_import_goes_down_the_layers():
    assert upward_imports(import_graph()) == {}


def test_every_command_lives_in_the_commands_package():
    modules = project_modules()
    targets = {target.split(":")[0] for target in COMMANDS.values()}
    assert {target for target in targets
            if not target.startswith(COMMANDS_PACKAGE + ".") or target not in modules} == set()


def test_the_checks_see_an_upward_import_and_a_cycle_made_inside_functions(tmp_path):
    package = tmp_path / "lerobot_imagine"
    (package / "rl").mkdir(parents=True)
    (package / "commands").mkdir()
    for folder in (package, package / "rl", package / "commands"):
        (folder / "__init__.py").write_text("")
    (package / "rl" / "loop.py").write_text("def main():\n    from lerobot_imagine.commands.train import main\n")
    (package / "commands" / "train.py").write_text("from lerobot_imagine.rl.loop import main\n")
    graph = import_graph(tmp_path)
    assert upward_imports(graph) == {"lerobot_imagine.rl.loop": ["lerobot_imagine.commands",
                                                                  "lerobot_imagine.commands.train"]}
    assert cycles(graph) == [["lerobot_imagine.commands.train", "lerobot_imagine.rl.loop"]]
