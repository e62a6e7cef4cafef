"""A small mutation tester: which single-operator changes to a module do its tests not notice?

mutmut 3 copies the sources into a tree of its own and imports them by their folder names; this
project installs its folders under one namespace (``service/`` is ``dmin.service``, package-dir
mapping), which that tree does not reproduce. This script keeps the layout instead: it copies the
repository once into a scratch folder, links its folders into its ``dmin`` package (first on
``PYTHONPATH``, ahead of the editable install's finder), and for each mutant rewrites one file of
the copy and runs a chosen test selection against it with ``pytest -x``.

Mutants: comparison operators (``<`` to ``<=``, ``==`` to ``!=``...), arithmetic operators
(``+`` to ``-``, ``*`` to ``/``...), ``and``/``or``, a dropped ``not``, ``True``/``False``,
numeric constants (``n`` to ``n + 1``, ``0.0`` to ``1.0``, ``x`` to ``2 x``), and ``if``
conditions negated. Docstrings, annotations and code outside functions are left alone.

    .venv/bin/python scripts/mutation_test.py motion/quat.py --tests tests/test_quat.py \\
        --max 80 --out /tmp/mut-quat.json

Prints one line per mutant and a summary; ``--out`` writes every surviving mutant (file, line,
the original and the mutated source line) as JSON.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import random
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
# Folder -> its name under dmin (pyproject.toml's package-dir).
PACKAGES = {
    "motion": "motion",
    "ik": "ik",
    "service": "service",
    "training": "training",
    "export": "export",
    "evaluation": "evaluation",
}
_SKIP_COPY = {".git", ".venv", ".venv-blender", "data", "node_modules", ".mypy_cache", ".ruff_cache", ".pytest_cache"}

_CMP_SWAP: dict[type, type] = {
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
_BIN_SWAP: dict[type, type] = {
    ast.Add: ast.Sub,
    ast.Sub: ast.Add,
    ast.Mult: ast.Div,
    ast.Div: ast.Mult,
    ast.FloorDiv: ast.Mult,
    ast.Mod: ast.FloorDiv,
    ast.Pow: ast.Mult,
    ast.MatMult: ast.Mult,
}


@dataclass
class Mutant:
    path: str
    line: int
    kind: str
    original: str
    mutated: str
    status: str = ""
    seconds: float = 0.0


def _docstring_nodes(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef | ast.Module):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                out.add(id(body[0].value))
    return out


def _annotation_nodes(tree: ast.AST) -> set[int]:
    out: set[int] = set()
    for node in ast.walk(tree):
        anns = []
        if isinstance(node, ast.arg | ast.AnnAssign) and node.annotation is not None:
            anns.append(node.annotation)
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.returns is not None:
            anns.append(node.returns)
        for a in anns:
            out.update(id(n) for n in ast.walk(a))
    return out


def _in_functions(tree: ast.AST) -> set[int]:
    out: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            for stmt in node.body:
                out.update(id(n) for n in ast.walk(stmt))
    return out


def _variants(node: ast.AST) -> list[tuple[str, ast.AST]]:
    """(kind, mutated copy of ``node``) for each mutation of ``node`` itself."""
    import copy

    out: list[tuple[str, ast.AST]] = []
    m: Any  # the mutated copy, of the node's own type
    if isinstance(node, ast.Compare):
        for i, op in enumerate(node.ops):
            swap = _CMP_SWAP.get(type(op))
            if swap is not None:
                m = copy.deepcopy(node)
                m.ops[i] = swap()
                out.append(("compare", m))
    elif isinstance(node, ast.BinOp):
        swap = _BIN_SWAP.get(type(node.op))
        if swap is not None:
            m = copy.deepcopy(node)
            m.op = swap()
            out.append(("arith", m))
    elif isinstance(node, ast.BoolOp):
        m = copy.deepcopy(node)
        m.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
        out.append(("boolop", m))
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
        out.append(("not", copy.deepcopy(node.operand)))
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        out.append(("negate", copy.deepcopy(node.operand)))
    elif isinstance(node, ast.Constant):
        v = node.value
        if isinstance(v, bool):
            out.append(("bool", ast.Constant(not v)))
        elif isinstance(v, int):
            out.append(("number", ast.Constant(v + 1)))
        elif isinstance(v, float):
            out.append(("number", ast.Constant(1.0 if v == 0.0 else 2.0 * v)))
    elif isinstance(node, ast.If | ast.While):
        m = copy.deepcopy(node.test)
        out.append(("condition", ast.UnaryOp(ast.Not(), m)))
    return out


def mutants_of(path: Path) -> list[tuple[Mutant, tuple[int, int, int, int], str]]:
    """Every mutant of a file: (record, source span to replace, replacement text)."""
    src = path.read_text()
    tree = ast.parse(src)
    docs, anns, inside = _docstring_nodes(tree), _annotation_nodes(tree), _in_functions(tree)
    lines = src.splitlines()
    out = []
    for node in ast.walk(tree):
        if id(node) in docs or id(node) in anns or id(node) not in inside:
            continue
        for kind, new in _variants(node):
            target: Any = node.test if isinstance(node, ast.If | ast.While) else node
            if getattr(target, "end_lineno", None) is None:
                continue
            span = (target.lineno, target.col_offset, target.end_lineno, target.end_col_offset)
            text = "(" + ast.unparse(new) + ")"
            orig_line = lines[target.lineno - 1]
            if span[0] == span[2]:
                mut_line = orig_line[: span[1]] + text + orig_line[span[3] :]
            else:
                mut_line = text + " ..."
            rel = str(path.relative_to(ROOT))
            out.append((Mutant(rel, target.lineno, kind, orig_line.strip(), mut_line.strip()), span, text))
    return out


def apply(src: str, span: tuple[int, int, int, int], text: str) -> str:
    lines = src.splitlines(keepends=True)
    l0, c0, l1, c1 = span
    # ast columns are UTF-8 byte offsets.
    head = lines[l0 - 1].encode()[:c0].decode()
    tail = lines[l1 - 1].encode()[c1:].decode()
    return "".join(lines[: l0 - 1]) + head + text + tail + "".join(lines[l1:])


def scratch_copy(dest: Path) -> None:
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(ROOT, dest, ignore=lambda d, names: [n for n in names if n in _SKIP_COPY or n.endswith(".egg-info")])
    if (ROOT / "data").exists():
        (dest / "data").symlink_to(ROOT / "data")
    # The copy's own dmin/ (found first: pytest runs from the copy) gets the folders as
    # subpackages, so that dmin.motion is the copy's motion/ and not the editable install's.
    pkg = dest / "dmin"
    for folder, name in PACKAGES.items():
        if (dest / folder).exists():
            (pkg / name).symlink_to(dest / folder)


def run_tests(dest: Path, tests: list[str], timeout: float) -> str:
    env = {**os.environ, "PYTHONPATH": str(dest), "PYTHONDONTWRITEBYTECODE": "1"}
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "--no-header", *tests]
    try:
        r = subprocess.run(cmd, cwd=dest, env=env, capture_output=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout"
    return "survived" if r.returncode == 0 else "killed"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+", help="modules to mutate, relative to the repository root")
    ap.add_argument("--tests", nargs="+", required=True, help="test files (or node ids) that should notice")
    ap.add_argument("--max", type=int, default=0, help="at most this many mutants per file, sampled (0: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per mutant's test run")
    ap.add_argument("--scratch", type=Path, default=Path("/tmp/dmin-mutants"))
    ap.add_argument("--out", type=Path, help="JSON file for the results")
    ap.add_argument("--only", type=Path, help="a previous --out: run only the mutants that survived there")
    args = ap.parse_args(argv)
    again = None
    if args.only:
        again = {(m["path"], m["line"], m["kind"], m["mutated"]) for m in json.loads(args.only.read_text()) if m["status"] == "survived"}

    scratch_copy(args.scratch)
    t0 = time.perf_counter()
    base = run_tests(args.scratch, args.tests, args.timeout)
    if base != "survived":
        print(f"the unmutated code fails its tests ({base}); nothing to measure", flush=True)
        return 2
    base_s = time.perf_counter() - t0
    print(f"baseline passes in {base_s:.1f} s", flush=True)
    results: list[Mutant] = []
    rng = random.Random(args.seed)
    for rel in args.files:
        path = ROOT / rel
        found = mutants_of(path)
        if again is not None:
            found = [f for f in found if (f[0].path, f[0].line, f[0].kind, f[0].mutated) in again]
        elif args.max and len(found) > args.max:
            found = sorted(rng.sample(found, args.max), key=lambda f: f[0].line)
        target = args.scratch / rel
        original = target.read_text()
        try:
            for m, span, text in found:
                target.write_text(apply(original, span, text))
                t = time.perf_counter()
                m.status = run_tests(args.scratch, args.tests, max(args.timeout, 5 * base_s))
                m.seconds = round(time.perf_counter() - t, 1)
                results.append(m)
                print(f"{m.status:9s} {m.path}:{m.line} [{m.kind}] {m.mutated}", flush=True)
        finally:
            target.write_text(original)
    survived = [m for m in results if m.status == "survived"]
    print(
        f"{len(results)} mutants: {sum(m.status == 'killed' for m in results)} killed, "
        f"{len(survived)} survived, {sum(m.status == 'timeout' for m in results)} timed out",
        flush=True,
    )
    if args.out:
        args.out.write_text(json.dumps([asdict(m) for m in results], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
