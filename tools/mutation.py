"""Mutation testing of the safety modules: does each module's own test set
notice when its code is changed?

Every mutant is one small change to one module's syntax tree (``ast``):

- ``relop``: a comparison moved across its boundary or negated
  (``<`` -> ``<=``, ``==`` -> ``!=``, ``is`` -> ``is not``, ``in`` -> ``not in``);
- ``boolop``: ``and`` <-> ``or``; ``not x`` -> ``x``;
- ``arith``: ``+`` <-> ``-``, ``*`` <-> ``/``, ``//`` -> ``/``, ``%`` -> ``//``,
  ``**`` -> ``*``, bit operators swapped, a unary minus dropped;
- ``const``: an int ``n`` -> ``n + 1``, a float ``x`` -> ``x + 1`` (``0.0`` ->
  ``1.0``), ``True`` <-> ``False``;
- ``remove``: a statement of a function body replaced by ``pass``;
- ``negate``: the condition of an ``if``, ``while`` or conditional expression negated;
- ``clamp``: ``min(a, b)`` / ``max(a, b)`` replaced by one of its arguments
  (a clamp side dropped), ``abs(x)`` by ``x``.

Not mutated: docstrings, strings, logging calls (``log.*(...)``), and
statements outside functions (a removed import or class attribute only breaks
the import).

Each mutant runs in a fresh interpreter: ``pytest -x -q`` over the module's own
tests (:data:`MODULES`, the one mapping), with the mutant put in place by an
import hook, so the source tree is never written. A mutant is *killed* when the
tests fail (or time out), *survives* when they pass. Mutants listed in
``tools/mutation_equivalent.txt`` (file, line, mutation, why) are equivalent:
no test can tell them from the original; they are left out of the score.

Usage::

    python tools/mutation.py                       # every module
    python tools/mutation.py hil/supervisor/controller.py     # one module
    python tools/mutation.py --list hil/control/qp.py      # the mutants, without running them

Exit status 1 if the score is below ``--threshold`` (95 %), 2 on a usage error.
"""

from __future__ import annotations

import argparse
import ast
import copy
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: Each safety module and the tests that are its own: a mutant of the module is
#: killed when one of these fails. The one place this mapping is kept.
MODULES: dict[str, tuple[str, ...]] = {
    "hil/control/limits.py": ("tests/test_limits.py",),
    "hil/wire/e2e.py": ("tests/test_e2e.py", "tests/test_safety_codec.py", "tests/test_codec.py"),
    "hil/wire/codec.py": ("tests/test_safety_codec.py", "tests/test_codec.py"),
    "hil/wire/receive.py": ("tests/test_safety_validity.py", "tests/test_validity.py"),
    "hil/inputs/validity.py": (
        "tests/test_safety_validity.py",
        "tests/test_validity.py",
        "tests/test_config_bounds.py",
        "tests/test_safety_controller.py",
        "tests/test_safety_inputs.py",
    ),
    "hil/control/mpc.py": ("tests/test_mpc.py", "tests/test_safety_mpc.py", "tests/test_config_bounds.py"),
    "hil/control/shaping.py": ("tests/test_shaping.py",),
    "hil/supervisor/controller.py": (
        "tests/test_safety_controller.py",
        "tests/test_controller.py",
        "tests/test_safety_inputs.py",
    ),
    "hil/supervisor/states.py": ("tests/test_safety_controller.py", "tests/test_controller.py"),
    "hil/supervisor/output.py": ("tests/test_safety_controller.py", "tests/test_safety_inputs.py"),
    "hil/supervisor/requests.py": ("tests/test_safety_controller.py", "tests/test_safety_inputs.py"),
    "hil/supervisor/lockstep.py": ("tests/test_safety_inputs.py", "tests/test_safety_controller.py"),
    "hil/control/qp.py": ("tests/test_safety_qp.py", "tests/test_mpc.py", "tests/test_config_bounds.py"),
}

EQUIVALENT_FILE = ROOT / "tools" / "mutation_equivalent.txt"

_RELOP = {
    ast.Lt: ast.LtE,
    ast.LtE: ast.Lt,
    ast.Gt: ast.GtE,
    ast.GtE: ast.Gt,
    ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq,
    ast.Is: ast.IsNot,
    ast.IsNot: ast.Is,
    ast.In: ast.NotIn,
    ast.NotIn: ast.In,
}
_BINOP = {
    ast.Add: ast.Sub,
    ast.Sub: ast.Add,
    ast.Mult: ast.Div,
    ast.Div: ast.Mult,
    ast.FloorDiv: ast.Div,
    ast.Mod: ast.FloorDiv,
    ast.Pow: ast.Mult,
    ast.BitAnd: ast.BitOr,
    ast.BitOr: ast.BitAnd,
    ast.BitXor: ast.BitOr,
    ast.LShift: ast.RShift,
    ast.RShift: ast.LShift,
}
_REMOVABLE = (ast.Assign, ast.AugAssign, ast.AnnAssign, ast.Expr, ast.Return, ast.Raise, ast.If, ast.For, ast.While)


@dataclass(frozen=True)
class Mutant:
    index: int  #: position in the module's list (stable for one source text)
    line: int
    kind: str
    description: str  #: ``before -> after``, as source


def _is_log_call(node: ast.AST) -> bool:
    return (
        isinstance(node, ast.Call)
        and isinstance(node.func, ast.Attribute)
        and isinstance(node.func.value, ast.Name)
        and node.func.value.id in ("log", "logger", "logging")
    )


def _is_docstring(node: ast.AST) -> bool:
    return isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)


def _skipped_nodes(tree: ast.AST) -> set[int]:
    """ids of every node inside a docstring, a logging call or an f-string."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        if _is_docstring(node) or _is_log_call(node) or isinstance(node, ast.JoinedStr):
            skip.update(id(n) for n in ast.walk(node))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            for decorator in node.decorator_list:  # @dataclass(frozen=True) is not behaviour
                skip.update(id(n) for n in ast.walk(decorator))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.AnnAssign, ast.arg)):
            for ann in (getattr(node, "returns", None), getattr(node, "annotation", None)):
                if ann is not None:
                    skip.update(id(n) for n in ast.walk(ann))
    return skip


def _function_statements(tree: ast.AST) -> set[int]:
    """ids of the statements inside function bodies (candidates for removal)."""
    inside: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for sub in ast.walk(node):
                if isinstance(sub, ast.stmt) and sub is not node:
                    inside.add(id(sub))
    return inside


def _candidates(tree: ast.AST) -> list[tuple[int, tuple, str]]:
    """Every mutation of ``tree``, in source order (line, column)."""
    nodes = list(ast.walk(tree))
    found = list(_walk_candidates(tree))
    return sorted(found, key=lambda c: (getattr(nodes[c[0]], "lineno", 0), getattr(nodes[c[0]], "col_offset", 0)))


def _walk_candidates(tree: ast.AST):
    """Yield ``(node_number, variant, kind)`` for every mutation of ``tree``.

    ``node_number`` is the node's position in ``ast.walk`` order, so the same
    mutation can be applied to a fresh parse of the same source."""
    skip = _skipped_nodes(tree)
    in_function = _function_statements(tree)
    for number, node in enumerate(ast.walk(tree)):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Compare):
            for i, op in enumerate(node.ops):
                if type(op) in _RELOP:
                    yield number, ("relop", i), "relop"
        elif isinstance(node, ast.BoolOp):
            yield number, ("boolop",), "boolop"
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.Not, ast.USub)):
            yield number, ("unary",), "boolop" if isinstance(node.op, ast.Not) else "arith"
        elif isinstance(node, (ast.BinOp, ast.AugAssign)) and type(node.op) in _BINOP:
            yield number, ("binop",), "arith"
        elif isinstance(node, ast.Constant) and type(node.value) in (int, float, bool):
            yield number, ("const",), "const"
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and not node.keywords:
            if node.func.id in ("min", "max") and len(node.args) == 2:
                yield number, ("clamp", 0), "clamp"
                yield number, ("clamp", 1), "clamp"
            elif node.func.id == "abs" and len(node.args) == 1:
                yield number, ("clamp", 0), "clamp"
        if isinstance(node, (ast.If, ast.While, ast.IfExp)) and not (
            isinstance(node.test, ast.UnaryOp) and isinstance(node.test.op, ast.Not)
        ):  # negating "not x" is the boolop mutant "not x -> x"
            yield number, ("negate",), "negate"
        if isinstance(node, _REMOVABLE) and id(node) in in_function and not _is_docstring(node):
            if not (isinstance(node, ast.Expr) and _is_log_call(node.value)):
                yield number, ("remove",), "remove"


def _parents(tree: ast.AST) -> dict[int, tuple[ast.AST, str, int | None]]:
    out = {}
    for parent in ast.walk(tree):
        for field, value in ast.iter_fields(parent):
            if isinstance(value, list):
                for i, child in enumerate(value):
                    if isinstance(child, ast.AST):
                        out[id(child)] = (parent, field, i)
            elif isinstance(value, ast.AST):
                out[id(value)] = (parent, field, None)
    return out


def _replace(tree: ast.AST, node: ast.AST, new: ast.AST) -> None:
    parent, field, i = _parents(tree)[id(node)]
    if i is None:
        setattr(parent, field, new)
    else:
        getattr(parent, field)[i] = new


def _default_shown(arguments: ast.arguments, default: ast.AST) -> str:
    """``name=value`` of the parameter whose default is ``default``."""
    positional = arguments.posonlyargs + arguments.args
    pairs = list(zip(positional[len(positional) - len(arguments.defaults) :], arguments.defaults))
    pairs += [(a, d) for a, d in zip(arguments.kwonlyargs, arguments.kw_defaults) if d is not None]
    arg = next(a for a, d in pairs if d is default)
    return f"{arg.arg}={ast.unparse(default)}"


def _apply(tree: ast.AST, number: int, variant: tuple) -> tuple[str, str]:
    """Mutate ``tree`` in place; returns the changed code ``(before, after)``."""
    node = next(n for k, n in enumerate(ast.walk(tree)) if k == number)
    op = variant[0]
    shown = node.test if op == "negate" else node
    before = ast.unparse(shown) if op != "remove" else ast.unparse(node).splitlines()[0]
    if op == "relop":
        node.ops[variant[1]] = _RELOP[type(node.ops[variant[1]])]()
    elif op == "boolop":
        node.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
    elif op == "unary":
        _replace(tree, node, node.operand)
        return before, ast.unparse(node.operand)
    elif op == "binop":
        node.op = _BINOP[type(node.op)]()
    elif op == "const":  # shown with its parent, so that two constants of one line differ
        parent = _parents(tree)[id(node)][0]
        show = (
            (lambda: _default_shown(parent, node))
            if isinstance(parent, ast.arguments)
            else (lambda: ast.unparse(parent).splitlines()[0])
        )
        before = show()
        v = node.value
        node.value = (not v) if isinstance(v, bool) else v + 1
        return before, show()
    elif op == "clamp":
        arg = node.args[variant[1]]
        _replace(tree, node, arg)
        return before, ast.unparse(arg)
    elif op == "negate":
        node.test = ast.UnaryOp(ast.Not(), node.test)
        return before, ast.unparse(node.test)
    elif op == "remove":
        _replace(tree, node, ast.Pass())
        return before, "pass"
    return before, ast.unparse(node)


def mutants(path: Path) -> list[tuple[Mutant, tuple[int, tuple]]]:
    source = path.read_text()
    tree = ast.parse(source)
    nodes = list(ast.walk(tree))
    out = []
    for k, (number, variant, kind) in enumerate(_candidates(tree)):
        before, after = _apply(copy.deepcopy(tree), number, variant)
        line = getattr(nodes[number], "lineno", 0)
        out.append((Mutant(k, line, kind, f"{before} -> {after}"), (number, variant)))
    return out


def mutated_source(path: Path, index: int) -> str:
    tree = ast.parse(path.read_text())
    number, variant, _ = _candidates(tree)[index]
    _apply(tree, number, variant)
    return ast.unparse(ast.fix_missing_locations(tree))


# -- the equivalent mutants -----------------------------------------------------


@dataclass(frozen=True)
class Equivalent:
    file: str
    line: int
    mutation: str
    why: str


def read_equivalent(path: Path = EQUIVALENT_FILE) -> list[Equivalent]:
    """``file:line | mutation | why`` per line; ``#`` starts a comment line."""
    out = []
    if not path.exists():
        return out
    for number, raw in enumerate(path.read_text().splitlines(), 1):
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        parts = [p.strip() for p in raw.split(" | ")]
        if len(parts) != 3 or ":" not in parts[0]:
            raise SystemExit(f"{path}:{number}: expected 'file:line | mutation | why', got {raw!r}")
        file, line = parts[0].rsplit(":", 1)
        out.append(Equivalent(file, int(line), parts[1], parts[2]))
    return out


def match_equivalent(file: str, found: list[Mutant], listed: list[Equivalent]) -> tuple[set[int], list[Equivalent]]:
    """Indexes of the listed equivalent mutants of ``file``, and the stale entries.

    An entry matches its mutation on its line; if the line has moved (the
    module was edited), the same mutation text anywhere in the file, if it is
    there exactly once."""
    hits, stale = set(), []
    for entry in (e for e in listed if e.file == file):
        exact = [m.index for m in found if m.line == entry.line and m.description == entry.mutation]
        moved = [m.index for m in found if m.description == entry.mutation]
        if exact:
            hits.update(exact)
        elif len(moved) == 1:
            hits.update(moved)
        else:
            stale.append(entry)
    return hits, stale


# -- running ------------------------------------------------------------------------


def _child(file: str, index: int, pytest_args: list[str]) -> int:
    """In the fresh interpreter: put the mutant in place of ``file``'s module, run pytest."""
    import importlib.abc
    import importlib.util

    path = ROOT / file
    name = file.removesuffix(".py").replace("/", ".")
    code = compile(mutated_source(path, index), str(path), "exec")

    class Loader(importlib.abc.Loader):
        def create_module(self, spec):
            return None

        def exec_module(self, module):
            exec(code, module.__dict__)

    class Finder(importlib.abc.MetaPathFinder):
        def find_spec(self, fullname, target_path=None, target=None):
            if fullname != name:
                return None
            return importlib.util.spec_from_loader(fullname, Loader(), origin=str(path))

    sys.meta_path.insert(0, Finder())
    import pytest

    return int(pytest.main(pytest_args))


def _tests(file: str) -> list[str]:
    """The module's test files that exist (a mapped file may not be written yet)."""
    return [t for t in MODULES[file] if (ROOT / t).exists()]


def _pytest_args(file: str) -> list[str]:
    return ["-x", "-q", "-p", "no:cacheprovider", "-m", "not vcan and not long", *_tests(file)]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    return env


def _run(file: str, index: int | None, timeout_s: float) -> tuple[str, float]:
    """``("killed" | "survived" | "timeout", seconds)``; index None runs the original."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", file, str(-1 if index is None else index)]
    start = time.monotonic()
    try:
        proc = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return "timeout", time.monotonic() - start
    elapsed = time.monotonic() - start
    if index is None and proc.returncode != 0:
        sys.stdout.write(proc.stdout.decode(errors="replace")[-3000:])
        raise SystemExit(f"{file}: its tests fail without a mutant; fix them first")
    return ("survived" if proc.returncode == 0 else "killed"), elapsed


def run_module(file: str, listed: list[Equivalent], only: set[int] | None, verbose: bool) -> dict:
    found = [m for m, _ in mutants(ROOT / file)]
    equivalent, stale = match_equivalent(file, found, listed)
    _, base_s = _run(file, None, timeout_s=600)
    timeout_s = max(10.0 * base_s, base_s + 20.0)
    print(f"{file}: {len(found)} mutants, tests {base_s:.1f} s unmutated ({', '.join(_tests(file))})", flush=True)
    results = {}
    start = time.monotonic()
    for m in found:
        if only is not None and m.index not in only:
            continue
        outcome, _ = _run(file, m.index, timeout_s)
        results[m.index] = outcome
        if verbose or (outcome == "survived" and m.index not in equivalent):
            flag = " (equivalent)" if m.index in equivalent else ""
            print(f"  {outcome:8s} {file}:{m.line} #{m.index} {m.kind}: {m.description}{flag}", flush=True)
    survived = [m for m in found if results.get(m.index) == "survived" and m.index not in equivalent]
    ran = [m for m in found if m.index in results]
    eq_ran = [m for m in ran if m.index in equivalent]
    killed = [m for m in ran if results[m.index] != "survived"]
    eq_killed = [m for m in eq_ran if results[m.index] != "survived"]
    for m in eq_killed:
        print(f"  note: {file}:{m.line} #{m.index} is listed as equivalent but was killed: {m.description}")
    for entry in stale:
        print(f"  note: stale equivalent entry {entry.file}:{entry.line} | {entry.mutation}")
    counted = len(ran) - len(eq_ran) + len(eq_killed)
    return {
        "file": file,
        "mutants": len(ran),
        "killed": len(killed),
        "survived": len(survived),
        "equivalent": len(eq_ran) - len(eq_killed),
        "counted": counted,
        "seconds": round(time.monotonic() - start + base_s, 1),
        "survivors": [f"{file}:{m.line} {m.kind}: {m.description}" for m in survived],
    }


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        index = int(argv[2])
        if index < 0:  # the unmutated baseline
            import pytest

            return int(pytest.main(_pytest_args(argv[1])))
        return _child(argv[1], index, _pytest_args(argv[1]))
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("modules", nargs="*", help="module files (default: all of MODULES)")
    parser.add_argument("--list", action="store_true", help="list the mutants, run nothing")
    parser.add_argument("--only", help="comma-separated mutant numbers (#N) to run")
    parser.add_argument("--threshold", type=float, default=95.0, help="lowest acceptable score, %% (95)")
    parser.add_argument("--json", help="write the results to this file")
    parser.add_argument("-v", "--verbose", action="store_true", help="print every mutant's outcome")
    args = parser.parse_args(argv)
    files = [str(Path(f)) for f in args.modules] or list(MODULES)
    unknown = [f for f in files if f not in MODULES]
    if unknown:
        parser.error(f"not a mapped module: {', '.join(unknown)} (known: {', '.join(MODULES)})")
    listed = read_equivalent()
    if args.list:
        for file in files:
            found = [m for m, _ in mutants(ROOT / file)]
            equivalent, _ = match_equivalent(file, found, listed)
            for m in found:
                flag = " (equivalent)" if m.index in equivalent else ""
                print(f"{file}:{m.line} #{m.index} {m.kind}: {m.description}{flag}")
        return 0
    only = {int(x.lstrip("#")) for x in args.only.split(",")} if args.only else None
    start = time.monotonic()
    rows = [run_module(f, listed, only, args.verbose) for f in files]
    print(f"\n{'module':22s} {'mutants':>8s} {'killed':>7s} {'survived':>9s} {'equiv.':>7s} {'score':>7s} {'time':>7s}")
    for r in rows:
        score = 100.0 * r["killed"] / r["counted"] if r["counted"] else 100.0
        print(
            f"{r['file']:22s} {r['mutants']:8d} {r['killed']:7d} {r['survived']:9d} {r['equivalent']:7d}"
            f" {score:6.1f}% {r['seconds']:6.0f}s"
        )
    killed = sum(r["killed"] for r in rows)
    counted = sum(r["counted"] for r in rows)
    total = 100.0 * killed / counted if counted else 100.0
    print(
        f"{'total':22s} {sum(r['mutants'] for r in rows):8d} {killed:7d} {sum(r['survived'] for r in rows):9d}"
        f" {sum(r['equivalent'] for r in rows):7d} {total:6.1f}% {time.monotonic() - start:6.0f}s"
    )
    survivors = [s for r in rows for s in r["survivors"]]
    if survivors:
        print("\nsurvivors:")
        for s in survivors:
            print(f"  {s}")
    if args.json:
        Path(args.json).write_text(json.dumps({"score": total, "modules": rows}, indent=2))
    return 0 if total >= args.threshold else 1


if __name__ == "__main__":
    sys.exit(main())
