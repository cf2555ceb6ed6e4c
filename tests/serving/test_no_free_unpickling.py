"""No code of the project unpickles freely: no ``pickle.loads`` / ``pickle.load`` /
``pickle.Unpickler`` (nor their ``_pickle``, ``dill``, ``cloudpickle``, ``joblib``, ``marshal``,
``shelve`` and ``pandas.read_pickle`` cousins), no ``torch.load`` without ``weights_only=True``,
no ``numpy.load`` with ``allow_pickle`` other than ``False``.  The one exception is the guarded
unpickler itself (:mod:`lerobot_imagine.serving.guarded_pickle`), which subclasses
``pickle.Unpickler`` to admit only the protocol's classes.

Read statically from every Python file of the repository (imports inside functions and aliases
included), so a new one fails this test wherever it appears."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FOLDERS = ("src", "tests", "benchmarks", "scripts")
GUARDED = ROOT / "src" / "lerobot_imagine" / "serving" / "guarded_pickle.py"

#: Names whose use (a call, an alias, a subclass) unpickles freely.
FREE_UNPICKLING = {
    f"{module}.{name}"
    for module in ("pickle", "_pickle", "cPickle", "dill", "cloudpickle")
    for name in ("load", "loads", "Unpickler")
} | {"joblib.load", "marshal.load", "marshal.loads", "shelve.open", "pandas.read_pickle"}
#: Loaders that unpickle unless told not to: the keyword, and the one value that makes them safe.
GUARDED_BY_KEYWORD = {"torch.load": ("weights_only", True), "torch.serialization.load": ("weights_only", True),
                      "numpy.load": ("allow_pickle", False)}


def imported_names(tree: ast.AST) -> dict[str, str]:
    """Each name bound by an import, and the dotted name it stands for."""
    names = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                names[alias.asname or alias.name.split(".")[0]] = alias.name if alias.asname else \
                    alias.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for alias in node.names:
                names[alias.asname or alias.name] = f"{node.module}.{alias.name}"
    return names


def dotted(node: ast.AST, names: dict[str, str]) -> str | None:
    """``np.load`` as "numpy.load", ``loads`` (from pickle) as "pickle.loads"; None for anything
    that is not a chain of attributes on a name."""
    if isinstance(node, ast.Name):
        return names.get(node.id, node.id)
    if isinstance(node, ast.Attribute):
        base = dotted(node.value, names)
        return None if base is None else f"{base}.{node.attr}"
    return None


def keyword_is(call: ast.Call, keyword: str, value) -> bool:
    return any(k.arg == keyword and isinstance(k.value, ast.Constant) and k.value.value is value
               for k in call.keywords)


def free_unpickling(source: str) -> list[tuple[int, str]]:
    """``(line, what)`` for each free unpickling in ``source``."""
    tree = ast.parse(source)
    names = imported_names(tree)
    called = {id(node.func): node for node in ast.walk(tree) if isinstance(node, ast.Call)}
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, (ast.Name, ast.Attribute)) or isinstance(getattr(node, "ctx", None), ast.Store):
            continue
        name = dotted(node, names)
        if name in FREE_UNPICKLING:
            found.append((node.lineno, name))
        elif name in GUARDED_BY_KEYWORD:
            keyword, safe = GUARDED_BY_KEYWORD[name]
            call = called.get(id(node))
            if name == "numpy.load" and call is not None and not any(k.arg == keyword for k in call.keywords):
                continue  # allow_pickle defaults to False
            if call is None or not keyword_is(call, keyword, safe):
                found.append((node.lineno, f"{name} without {keyword}={safe}"))
    return found


def test_the_check_finds_each_kind_of_free_unpickling():
    unsafe = {
        "import pickle\npickle.loads(b'')": "pickle.loads",
        "import pickle as p\np.load(f)": "pickle.load",
        "from pickle import loads\nloads(b'')": "pickle.loads",
        "from pickle import loads as read\nread(b'')": "pickle.loads",
        "import pickle\nclass U(pickle.Unpickler): pass": "pickle.Unpickler",
        "import pickle\nread = pickle.loads": "pickle.loads",
        "def f():\n    import dill\n    dill.loads(b'')": "dill.loads",
        "import torch\ntorch.load(f)": "torch.load without weights_only=True",
        "import torch\ntorch.load(f, weights_only=False)": "torch.load without weights_only=True",
        "from torch import load\nload(f)": "torch.load without weights_only=True",
        "import numpy as np\nnp.load(f, allow_pickle=True)": "numpy.load without allow_pickle=False",
        "import pandas as pd\npd.read_pickle(f)": "pandas.read_pickle",
    }
    for source, what in unsafe.items():
        assert [w for _, w in free_unpickling(source)] == [what], source
    safe = ("import pickle\npickle.dumps(x)", "import torch\ntorch.load(f, weights_only=True)",
            "import numpy as np\nnp.load(f)", "import numpy as np\nnp.load(f, allow_pickle=False)",
            "import json\njson.loads(s)", "def loads(x): pass\nloads(1)")
    for source in safe:
        assert free_unpickling(source) == [], source


def test_no_project_code_unpickles_freely():
    files = [path for folder in FOLDERS for path in sorted((ROOT / folder).rglob("*.py"))] + sorted(ROOT.glob("*.py"))
    assert GUARDED in files and len(files) > 100
    found = [f"{path.relative_to(ROOT)}:{line}: {what}"
             for path in files for line, what in free_unpickling(path.read_text())
             if not (path == GUARDED and what == "pickle.Unpickler")]
    assert found == [], ("free unpickling; read the bytes with lerobot_imagine.serving.wire, or pass "
                         "weights_only=True:\n" + "\n".join(found))
    assert [what for _, what in free_unpickling(GUARDED.read_text())] == ["pickle.Unpickler"]
