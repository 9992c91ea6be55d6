"""The package's shape, checked from the source (AST, nothing imported): no import circle, even
through imports inside functions; modules and classes small enough to read."""

import ast
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "occprophet"

#: modules and classes allowed over the size limits (none left: add one only with a reason)
LONG_MODULES: set[str] = set()
LONG_CLASSES: set[str] = set()
MAX_MODULE_LINES, MAX_CLASS_LINES = 450, 200


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """module -> the occprophet modules it imports, at module level or inside any function."""
    paths = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for module, path in paths.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = package
                for _ in range(node.level - 1):
                    base = base.rpartition(".")[0]
                base = f"{base}.{node.module}" if node.level and node.module else (node.module if not node.level else base)
                # "from pkg import name": name may be a submodule of pkg or a name in it
                names = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in paths else base
                         for alias in node.names]
            else:
                continue
            for name in names:
                while name and name not in paths:  # a name inside a module: the module
                    name = name.rpartition(".")[0]
                if name and name != module:
                    targets.add(name)
        graph[module] = targets
    return graph


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for target in graph[node]:
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return circles


def _package_edges(graph):
    """A package's __init__ importing its own submodules is not a circle of the design: drop
    the edges from a package to its submodules and from a submodule to its own package."""
    return {m: {t for t in targets if not t.startswith(m + ".") and not m.startswith(t + ".")}
            for m, targets in graph.items()}


def test_no_import_circle_even_through_function_level_imports():
    assert import_circles(_package_edges(import_graph())) == []


def test_the_scan_sees_function_level_imports():
    graph = import_graph()
    assert "occprophet.train.driver" in graph["occprophet.cli"]  # imported inside cmd_train


def test_modules_and_classes_stay_small():
    long_modules, long_classes = [], []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        text = path.read_text()
        if text.count("\n") > MAX_MODULE_LINES and rel not in LONG_MODULES:
            long_modules.append(f"{rel}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ClassDef) and node.end_lineno - node.lineno + 1 > MAX_CLASS_LINES \
                    and f"{rel}:{node.name}" not in LONG_CLASSES:
                long_classes.append(f"{rel}:{node.name}: {node.end_lineno - node.lineno + 1} lines")
    assert long_modules == [] and long_classes == []


def test_checking_a_sweep_spec_does_not_load_torch():
    import subprocess
    import sys

    probe = ("import sys; from occprophet.sweep import SweepPlan, load_spec; "
             "SweepPlan(spec=load_spec('tune_spaces/components.yaml'), source='-', "
             "preset='cpu-smoke').check(); print(sorted({'torch', 'ray'} & set(sys.modules)))")
    done = subprocess.run([sys.executable, "-c", probe], cwd=PACKAGE.parent, capture_output=True,
                          text=True, timeout=120)
    assert done.stdout.strip() == "[]", done.stderr[-2000:]


def torch_distributed_users() -> dict[str, list[int]]:
    """module -> the lines where it imports or names ``torch.distributed`` (a collective or the
    group's shape), anywhere in the module."""
    users: dict[str, list[int]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        lines = []
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level:
                names = [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
                names = [f"{node.value.id}.{node.attr}"]
            else:
                continue
            if any(n == "torch.distributed" or n.startswith("torch.distributed.") for n in names):
                lines.append(node.lineno)
        if lines:
            users[_module_name(path)] = lines
    return users


def test_every_collective_goes_through_the_collectives_module():
    """A collective elsewhere could hand NCCL a CPU tensor, which no gloo test would notice."""
    users = torch_distributed_users()
    assert set(users) == {"occprophet.collectives"}, (
        f"torch.distributed used outside occprophet/collectives.py: "
        f"{ {m: l for m, l in users.items() if m != 'occprophet.collectives'} }")


def test_the_distributed_scan_sees_every_spelling(tmp_path, monkeypatch):
    """The scan above is only as good as what it recognises: each spelling is found."""
    package = tmp_path / "occprophet"
    package.mkdir()
    spellings = ["import torch.distributed as dist\n", "from torch.distributed import all_reduce\n",
                 "import torch\ndef f(t):\n    torch.distributed.all_reduce(t)\n",
                 "def f():\n    from torch.distributed import nn\n"]
    for i, text in enumerate(spellings):
        (package / f"m{i}.py").write_text(text)
    (package / "clean.py").write_text("import torch\nx = torch.ones(1)\n")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", package)
    assert set(torch_distributed_users()) == {f"occprophet.m{i}" for i in range(len(spellings))}
