"""The house rules, checked by walking every module's imports with ``ast`` (lazy and ``TYPE_CHECKING`` imports included).

- no import circle between the project's modules;
- no module imports another's underscore-private name;
- ``pam_envs`` never imports ``controllers`` (the scripts pass ``controllers.make_policy`` into the evaluator);
- no module reaches into another object's private attributes (``other._name``), but for the one
  isolated fast path into OSQP's extension object;
- every module states its contract in ``__all__``, and what other modules import from it is in it.
"""

import ast
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("pam_envs", "controllers", "training", "pam_cli")
SCRIPTS = ("evaluate.py", "train.py", "fit_koopman.py")
PRIVATE_ATTRIBUTE_ALLOWED = {("controllers.mpc.solvers", "_solver")}
"""OSQP's Python wrapper rebuilds an info namespace per call; the solver adapter calls its extension object instead."""


def module_name(path):
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_modules():
    files = [p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))]
    files += [ROOT / script for script in SCRIPTS] + sorted((ROOT / "bench").glob("*.py"))
    return {module_name(p): p for p in files}


MODULES = project_modules()
TREES = {name: ast.parse(path.read_text(), filename=str(path)) for name, path in MODULES.items()}


def package_of(name):
    """The package a module's relative imports start from."""
    return name if MODULES[name].name == "__init__.py" else name.rpartition(".")[0]


def imports(name):
    """``(target module, imported name or None)`` for every import in the module; targets outside the project are skipped."""
    out = []
    for node in ast.walk(TREES[name]):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = alias.name
                while target and target not in MODULES:
                    target = target.rpartition(".")[0]
                if target:
                    out.append((target, None))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package_of(name).split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in node.names:
                if f"{base}.{alias.name}" in MODULES:
                    out.append((f"{base}.{alias.name}", None))
                elif base in MODULES:
                    out.append((base, alias.name))
    return out


GRAPH = {name: sorted({target for target, _ in imports(name) if target != name}) for name in MODULES}


def strongly_connected(graph):
    """Tarjan's algorithm: the components with more than one module are the circles."""
    index, low, stack, on_stack, components, counter = {}, {}, [], set(), [], [0]

    def visit(node):
        index[node] = low[node] = counter[0]
        counter[0] += 1
        stack.append(node)
        on_stack.add(node)
        for successor in graph[node]:
            if successor not in index:
                visit(successor)
                low[node] = min(low[node], low[successor])
            elif successor in on_stack:
                low[node] = min(low[node], index[successor])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            components.append(sorted(component))

    for node in graph:
        if node not in index:
            visit(node)
    return [c for c in components if len(c) > 1]


def test_the_walk_sees_the_modules_and_their_imports():
    assert {
        "pam_envs.tracking",
        "pam_envs.evaluation.sweep",
        "controllers.mpc.linear",
        "controllers.registry",
        "evaluate",
    } <= set(MODULES)
    assert "controllers.mpc.qp" in GRAPH["controllers.mpc.linear"] and "pam_envs._render" in GRAPH["pam_envs.tracking"]


def test_there_is_no_import_circle():
    assert strongly_connected(GRAPH) == []


def test_the_circle_finder_finds_a_circle():
    assert strongly_connected({"a": ["b"], "b": ["c"], "c": ["a"], "d": ["a"]}) == [["a", "b", "c"]]


def test_pam_envs_never_imports_controllers():
    offenders = {
        name: targets
        for name, targets in GRAPH.items()
        if name.startswith("pam_envs") and any(t.startswith("controllers") for t in targets)
    }
    assert offenders == {}


def test_the_env_core_never_imports_the_evaluator():
    # The envs, signals and EMG are the ground floor: the evaluator builds on them, never the other way.
    offenders = {
        name: [t for t in targets if t.startswith("pam_envs.evaluation")]
        for name, targets in GRAPH.items()
        if name.startswith("pam_envs") and not name.startswith("pam_envs.evaluation")
    }
    assert {name: targets for name, targets in offenders.items() if targets} == {}


def test_controllers_never_import_the_evaluator():
    # The scripts pass the controllers into the evaluator; controllers read an env only through its attributes.
    offenders = {name: targets for name, targets in GRAPH.items() if name.startswith("controllers")}
    assert {
        n: [t for t in ts if t.startswith("pam_envs.evaluation")]
        for n, ts in offenders.items()
        if any(t.startswith("pam_envs.evaluation") for t in ts)
    } == {}


def test_neither_package_imports_training():
    offenders = {
        name: [t for t in targets if t.startswith("training")]
        for name, targets in GRAPH.items()
        if name.startswith(("pam_envs", "controllers"))
    }
    assert {name: targets for name, targets in offenders.items() if targets} == {}


def test_no_package_imports_the_command_lines():
    offenders = {
        name: [t for t in targets if t.startswith("pam_cli")]
        for name, targets in GRAPH.items()
        if name.startswith(("pam_envs", "controllers", "training"))
    }
    assert {name: targets for name, targets in offenders.items() if targets} == {}
    assert {"pam_cli.evaluate", "pam_cli.train", "pam_cli.fit_koopman"} <= set(MODULES)


def test_no_module_imports_a_private_name_of_another():
    offenders = [
        (name, target, imported)
        for name in MODULES
        for target, imported in imports(name)
        if imported and imported.startswith("_") and not imported.startswith("__")
    ]
    assert offenders == []


def test_private_modules_are_imported_only_inside_their_package():
    offenders = []
    for name in MODULES:
        for target, _ in imports(name):
            parts = target.split(".")
            private = [i for i, part in enumerate(parts) if part.startswith("_") and not part.startswith("__")]
            if not private:
                continue
            package = ".".join(parts[: private[0]])
            if not (name == package or name.startswith(package + ".")):
                offenders.append((name, target))
    assert offenders == []


def test_no_module_reaches_into_another_objects_private_attributes():
    offenders = []
    for name, tree in TREES.items():
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                owner = node.value
                if isinstance(owner, ast.Name) and owner.id in ("self", "cls"):
                    continue
                if (name, node.attr) not in PRIVATE_ATTRIBUTE_ALLOWED:
                    offenders.append((name, node.lineno, ast.unparse(node)))
    assert offenders == []


def declared_all(tree):
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets):
            return set(ast.literal_eval(node.value))
    return None


@pytest.mark.parametrize("name", sorted(n for n in MODULES if n.startswith(PACKAGES) and not n.endswith("__main__")))
def test_every_module_declares_its_contract_and_defines_it(name):
    names = declared_all(TREES[name])
    assert names is not None, f"{name} has no __all__"
    defined = set()
    for node in ast.walk(TREES[name]):
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            defined.add(node.name)
        elif isinstance(node, ast.Assign):
            defined |= {t.id for t in node.targets if isinstance(t, ast.Name)}
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            defined.add(node.target.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            defined |= {(a.asname or a.name).split(".")[0] for a in node.names}
    assert names <= defined, f"{name}.__all__ names what it does not define: {sorted(names - defined)}"


def test_what_other_modules_import_is_in_the_contract():
    users = defaultdict(set)
    tests = {module_name(p): p for p in sorted((ROOT / "tests").glob("*.py"))}
    trees = {**TREES, **{f"tests.{n}": ast.parse(p.read_text()) for n, p in tests.items()}}
    for name, tree in trees.items():
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module in MODULES and node.module != name and not node.level:
                for alias in node.names:
                    if f"{node.module}.{alias.name}" not in MODULES:
                        users[node.module].add(alias.name)
    missing = {}
    for module, names in users.items():
        contract = declared_all(TREES[module])
        if contract is not None and names - contract:
            missing[module] = sorted(names - contract)
    assert missing == {}
