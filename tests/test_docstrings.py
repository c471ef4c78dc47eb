"""Numpydoc on every public function, method and class of both packages, checked with ``ast``.

A public callable documents each parameter under ``Parameters``, what it
returns under ``Returns`` (or ``Yields``), and each exception it raises under
``Raises``; a class documents its constructor's parameters (or, for records,
its ``Attributes``). Properties and dunder methods need only a docstring.
"""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FILES = [p for package in ("pam_envs", "controllers") for p in sorted((ROOT / package).rglob("*.py"))]


def section(doc, title):
    """The lines under a numpydoc section heading (until the next heading), or None."""
    lines = doc.splitlines()
    for i, line in enumerate(lines[:-1]):
        if line.strip() == title and re.fullmatch(r"-{3,}", lines[i + 1].strip()):
            body = []
            for j in range(i + 2, len(lines)):
                if j + 1 < len(lines) and re.fullmatch(r"-{3,}", lines[j + 1].strip()) and lines[j].strip():
                    break
                body.append(lines[j])
            return body
    return None


def documented_names(body):
    """Names a section's entries declare: ``name : type`` or ``a, b`` at the entry's indentation."""
    names = set()
    indent = min((len(line) - len(line.lstrip()) for line in body if line.strip()), default=0)
    for line in body:
        if line.strip() and len(line) - len(line.lstrip()) == indent:
            head = line.split(" : ")[0]
            names |= {name.strip() for name in head.split(",")}
    return names


def parameters(function):
    args = function.args
    names = [a.arg for a in args.posonlyargs + args.args + args.kwonlyargs if a.arg not in ("self", "cls")]
    names += [f"*{args.vararg.arg}"] if args.vararg else []
    names += [f"**{args.kwarg.arg}"] if args.kwarg else []
    return names


def raised(function):
    """Exception classes raised directly in the function (not in nested functions)."""
    found, stack = set(), list(function.body)
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda, ast.ClassDef)):
            continue
        if isinstance(node, ast.Raise) and node.exc is not None:
            exc = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
            if isinstance(exc, ast.Name):
                found.add(exc.id)
        stack.extend(ast.iter_child_nodes(node))
    return found


def is_property(function):
    return any(isinstance(d, ast.Name) and d.id == "property" for d in function.decorator_list)


def returns_something(function):
    return function.returns is not None and not (isinstance(function.returns, ast.Constant) and function.returns.value is None)


def check_function(function, where):
    doc = ast.get_docstring(function)
    if doc is None:
        return [f"{where}: no docstring"]
    if is_property(function):
        return []
    problems = []
    names = parameters(function)
    if names:
        body = section(doc, "Parameters")
        missing = names if body is None else [n for n in names if n not in documented_names(body)]
        if missing:
            problems.append(f"{where}: parameters {missing} not under Parameters")
    if returns_something(function) and section(doc, "Returns") is None and section(doc, "Yields") is None:
        problems.append(f"{where}: no Returns")
    for exception in sorted(raised(function)):
        body = section(doc, "Raises")
        if body is None or exception not in documented_names(body):
            problems.append(f"{where}: raises {exception}, not under Raises")
    return problems


def gymnasium_arguments(doc):
    """The text of a Gymnasium-style ``## Arguments`` section (env classes document their constructor there)."""
    if "## Arguments" not in doc:
        return None
    return doc.split("## Arguments", 1)[1].split("\n## ", 1)[0]


def check_class(node, where):
    doc = ast.get_docstring(node)
    if doc is None:
        return [f"{where}: no docstring"]
    problems = []
    init = next((n for n in node.body if isinstance(n, ast.FunctionDef) and n.name == "__init__"), None)
    names = parameters(init) if init is not None else []
    is_dataclass = any("dataclass" in ast.unparse(d) for d in node.decorator_list)
    if init is None and is_dataclass:
        fields = [(i, s) for i, s in enumerate(node.body) if isinstance(s, ast.AnnAssign) and isinstance(s.target, ast.Name)]
        for i, statement in fields:
            name, annotation = statement.target.id, ast.unparse(statement.annotation)
            if (
                name.startswith("_")
                or "ClassVar" in annotation
                or "init=False" in ast.unparse(statement.value or ast.Constant(None))
            ):
                continue
            following = node.body[i + 1] if i + 1 < len(node.body) else None
            # A docstring under the field (the CLIs' tyro dataclasses) documents it too.
            if not (
                isinstance(following, ast.Expr)
                and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)
            ):
                names.append(name)
    arguments = gymnasium_arguments(doc)
    if arguments is not None:
        names = [n for n in names if not (f"``{n}``" in arguments or (n.startswith("**") and "TrackingEnv" in arguments))]
    if names:
        body = section(doc, "Parameters") or section(doc, "Attributes")
        missing = names if body is None else [n for n in names if n not in documented_names(body)]
        if missing:
            problems.append(f"{where}: constructor parameters {missing} not under Parameters")
    if init is not None:
        for exception in sorted(raised(init)):
            body = section(doc, "Raises")
            if body is None or exception not in documented_names(body):
                problems.append(f"{where}: raises {exception} in __init__, not under Raises")
    return problems


def public_problems(path):
    tree = ast.parse(path.read_text())
    module = ".".join(path.relative_to(ROOT).with_suffix("").parts)
    problems = [] if ast.get_docstring(tree) else [f"{module}: no module docstring"]
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and not node.name.startswith("_"):
            problems += check_function(node, f"{module}.{node.name}")
        elif isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
            problems += check_class(node, f"{module}.{node.name}")
            for item in node.body:
                if isinstance(item, ast.FunctionDef) and not item.name.startswith("_"):
                    problems += check_function(item, f"{module}.{node.name}.{item.name}")
    return problems


def test_the_checker_sees_a_missing_parameter_return_and_raise():
    source = 'def f(a, b):\n    """Do.\n\n    Parameters\n    ----------\n    a : int\n    """\n    raise ValueError(a)\n'
    problems = check_function(ast.parse(source).body[0], "f")
    assert problems == ["f: parameters ['b'] not under Parameters", "f: raises ValueError, not under Raises"]


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_public_callables_have_numpydoc(path):
    assert public_problems(path) == []
