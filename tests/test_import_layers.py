"""Imports run one way: no cycle among the project's modules, and no library module imports
a command (a ``lerobot-imagine`` subcommand's module, or ``lerobot_commands``, which runs
LeRobot's console scripts).  Read statically from the source, module-level imports only (an
import inside a function runs later and cannot deadlock the import of a module)."""

import ast
from pathlib import Path

from lerobot_imagine.cli import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
#: Where each installed package's source lives (``[tool.setuptools.package-dir]``).
SOURCES = {"lerobot_imagine": ROOT / "lerobot_imagine", "lerobot_imagine.envs": ROOT / "envs",
           "lerobot_imagine.policies": ROOT / "policies", "lerobot_imagine.configs": ROOT / "configs"}
COMMAND_MODULES = {target.split(":")[0] for target in COMMANDS.values()} | {"lerobot_imagine.lerobot_commands",
                                                                            "lerobot_imagine.cli"}


def project_modules() -> dict[str, Path]:
    modules = {}
    for package, folder in SOURCES.items():
        for path in folder.rglob("*.py"):
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            name = ".".join([package, *parts])
            if not any(name.startswith(other + ".") or name == other
                       for other in SOURCES if other != package and other.startswith(package + ".")):
                modules[name] = path
    return modules


def imported_at_module_level(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules that importing ``name`` imports first (packages on the way
    included; the module's own parent packages are already being imported, so not counted)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    targets = []
    for node in ast.parse(path.read_text()).body:
        for statement in (node.body + node.orelse if isinstance(node, (ast.If, ast.Try)) else [node]):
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


def import_graph() -> dict[str, set[str]]:
    modules = project_modules()
    return {name: imported_at_module_level(name, path, modules) for name, path in modules.items()}


def test_the_checker_sees_the_project_and_finds_a_cycle():
    graph = import_graph()
    assert {"lerobot_imagine.rl.collect", "lerobot_imagine.envs.piper_env",
            "lerobot_imagine.policies.imagine_rl.modeling_imagine_rl"} <= set(graph)
    assert "lerobot_imagine.base_policies" in graph["lerobot_imagine.policies.imagine_rl.modeling_imagine_rl"]
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle_among_the_project_modules():
    assert cycles(import_graph()) == []


def test_no_library_module_imports_a_command():
    graph = import_graph()
    offending = {name: sorted(deps & COMMAND_MODULES) for name, deps in graph.items()
                 if name not in COMMAND_MODULES and deps & COMMAND_MODULES}
    assert offending == {}
