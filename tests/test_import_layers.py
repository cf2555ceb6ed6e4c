"""Imports run one way: no cycle among the project's modules, and no library module imports
a command.  The command layer is ``lerobot_imagine.cli`` and the package
``lerobot_imagine.commands`` (every ``lerobot-imagine`` subcommand's module, and
``lerobot_commands``, which runs LeRobot's console scripts).  Read statically from the
source: the cycle check reads module-level imports only (an import inside a function runs
later and cannot deadlock the import of a module); the layer check reads every import,
inside functions too."""

import ast
from pathlib import Path

from lerobot_imagine.cli import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
#: Where each installed package's source lives (``[tool.setuptools.package-dir]``).
SOURCES = {"lerobot_imagine": ROOT / "lerobot_imagine", "lerobot_imagine.envs": ROOT / "envs",
           "lerobot_imagine.policies": ROOT / "policies", "lerobot_imagine.configs": ROOT / "configs"}
COMMANDS_PACKAGE = "lerobot_imagine.commands"


def is_command(name: str) -> bool:
    return name in (COMMANDS_PACKAGE, "lerobot_imagine.cli") or name.startswith(COMMANDS_PACKAGE + ".")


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


def module_level_statements(tree: ast.Module) -> list[ast.stmt]:
    return [statement for node in tree.body
            for statement in (node.body + node.orelse if isinstance(node, (ast.If, ast.Try)) else [node])]


def imported_modules(name: str, path: Path, modules: dict[str, Path], anywhere: bool = False) -> set[str]:
    """The project modules that importing ``name`` imports first (packages on the way
    included; the module's own parent packages are already being imported, so not counted);
    with ``anywhere``, also those its functions import when they run."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    targets = []
    tree = ast.parse(path.read_text())
    for statement in (ast.walk(tree) if anywhere else module_level_statements(tree)):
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
    return {name: imported_modules(name, path, modules) for name, path in modules.items()}


def test_the_checker_sees_the_project_and_finds_a_cycle():
    graph = import_graph()
    assert {"lerobot_imagine.rl.collect", "lerobot_imagine.envs.piper_env",
            "lerobot_imagine.policies.imagine_rl.modeling_imagine_rl"} <= set(graph)
    assert "lerobot_imagine.base_policies" in graph["lerobot_imagine.policies.imagine_rl.modeling_imagine_rl"]
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle_among_the_project_modules():
    assert cycles(import_graph()) == []


def test_every_command_lives_in_the_commands_package():
    modules = project_modules()
    targets = {target.split(":")[0] for target in COMMANDS.values()}
    assert {target for target in targets if not is_command(target) or target not in modules} == set()
    assert "lerobot_imagine.commands.lerobot_commands" in modules


def test_no_library_module_imports_a_command():
    """Not at module level, and not inside a function either."""
    modules = project_modules()
    offending = {}
    for name, path in modules.items():
        if not is_command(name):
            commands = {dep for dep in imported_modules(name, path, modules, anywhere=True) if is_command(dep)}
            if commands:
                offending[name] = sorted(commands)
    assert offending == {}


def test_the_layer_check_sees_an_import_inside_a_function(tmp_path):
    library = tmp_path / "library.py"
    library.write_text("def main():\n    from lerobot_imagine.commands.train import OnlineTraining\n")
    modules = {**project_modules(), "lerobot_imagine.library": library}
    assert imported_modules("lerobot_imagine.library", library, modules) == set()
    assert "lerobot_imagine.commands.train" in imported_modules("lerobot_imagine.library", library, modules,
                                                                         anywhere=True)
