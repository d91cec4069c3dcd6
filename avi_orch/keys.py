"""Job identities, code fingerprints and store keys.

A job has two hashes:

* its **identity**: the stage, the producing config (task content, seed, round, edge, ...) and its
  inputs' identities. Every random stream of the job derives from it (Q16 fix), so a change of code
  that keeps the numerics keeps the numbers;
* its **key** in the store: the identity plus a fingerprint of the code that computes it. Changing
  that code changes the key, so the job runs again (DVC hashes a stage's code dependencies;
  Dagster memoizes on a ``code_version``). Changing code the job does not use (the CLI, figures,
  docs) leaves the key alone.

The fingerprint of a set of modules hashes the tokens (comments, docstrings and blank lines dropped) of every
module of ``avi_orch`` (and of a plug-in's own package) that they import, transitively, found by
reading their ``import`` statements (``if TYPE_CHECKING:`` imports do not run, so they do not count).
Third-party libraries (numpy, torch, MuJoCo) are not part of it.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import io
import json
import tokenize
from functools import cache
from pathlib import Path
from typing import Any

# Part of every identity. Bump it only to change every job's random stream on purpose: the value is
# the package version the streams were first derived with, so stores and numbers stay comparable.
STREAM_VERSION = "0.1.0"


def identity(kind: str, config: dict[str, Any], inputs: dict[str, Any]) -> str:
    """A job's (or companion's) logical identity: what it computes from what, not with which code."""
    blob = json.dumps({"kind": kind, "config": config, "inputs": inputs, "version": STREAM_VERSION},
                      sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def store_key(identity_: str, fingerprint: str) -> str:
    """The store key of a job: its identity under the code that computes it."""
    return hashlib.sha256(f"{identity_}:{fingerprint}".encode()).hexdigest()[:32]


def companion_identity(of: str, kind: str) -> str:
    """The identity (or key) of a job's companion payload of ``kind``, known before the job runs."""
    return identity(kind, {}, {"of": of})


PACKAGE_ROOT = Path(__file__).resolve().parent


def _module_file(name: str) -> Path | None:
    """The source file of a module: ``avi_orch.x.y`` found on disk (nothing imported), a plug-in's
    module through its import spec."""
    parts = name.split(".")
    if parts[0] == "avi_orch":
        base = PACKAGE_ROOT.joinpath(*parts[1:])
        return next((p for p in (base.with_suffix(".py"), base / "__init__.py") if p.is_file()), None)
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    return Path(spec.origin) if spec is not None and spec.origin and spec.origin.endswith(".py") else None


def _runtime_nodes(tree: ast.AST) -> list[ast.AST]:
    """The module's nodes, without ``if TYPE_CHECKING:`` blocks (annotations only, never run)."""
    out, todo = [], [tree]
    while todo:
        node = todo.pop()
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            todo += node.orelse
            continue
        out.append(node)
        todo += ast.iter_child_nodes(node)
    return out


def _imports(tree: ast.AST, roots: set[str]) -> set[str]:
    """The modules of the packages ``roots`` that a module imports (``from a.x import y`` counts a.x.y
    when y is a module). The package ``avi_orch`` itself (``from avi_orch import open_store``) does not
    count: its ``__init__`` only re-exports."""
    found: set[str] = set()
    for node in _runtime_nodes(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            if node.module.split(".")[0] not in roots:
                continue
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                found.add(sub if _module_file(sub) is not None else node.module)
    return {m for m in found if m.split(".")[0] in roots and m != "avi_orch"}


def _docstrings(tree: ast.AST) -> set[tuple[int, int]]:
    """Where the module's, classes' and functions' docstrings start (line, column)."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) \
                    and isinstance(first.value.value, str):
                out.add((first.value.lineno, first.value.col_offset))
    return out


@cache
def _tokens(path: Path) -> str:
    """The module's source as tokens: comments, docstrings and layout do not count, code does (a
    docstring is never run; other strings are values)."""
    skip = {tokenize.COMMENT, tokenize.NL, tokenize.INDENT, tokenize.DEDENT, tokenize.ENCODING}
    source = path.read_bytes()
    docs = _docstrings(ast.parse(source))
    toks = tokenize.tokenize(io.BytesIO(source).readline)
    return " ".join(t.string if t.type != tokenize.NEWLINE else "\n" for t in toks
                    if t.type not in skip and not (t.type == tokenize.STRING and t.start in docs))


@cache
def code_version(path: Path) -> str | None:
    """A module's declared ``code_version = "..."`` (a top-level string), or None. Declared, it stands
    for the module's code in the fingerprint, as Dagster's ``code_version`` does: edits that keep the
    numbers need not recompute, and bumping it recomputes on purpose."""
    for node in ast.parse(path.read_bytes()).body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name) \
                and node.targets[0].id == "code_version" and isinstance(node.value, ast.Constant) \
                and isinstance(node.value.value, str):
            return node.value.value
    return None


@cache
def _file_imports(path: Path, roots: frozenset[str]) -> set[str]:
    return _imports(ast.parse(path.read_bytes()), set(roots))


@cache
def module_closure(name: str) -> frozenset[str]:
    """``name`` and every ``avi_orch`` module it imports, transitively."""
    seen: set[str] = set()
    roots = {"avi_orch", name.split(".")[0]}  # avi_orch, and a plug-in's own package
    todo = [name]
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        path = _module_file(mod)
        if path is None:
            continue
        seen.add(mod)
        todo += sorted(_file_imports(path, frozenset(roots)) - seen)
    return frozenset(seen)


@cache
def fingerprint(*modules: str) -> str:
    """Hash of the code of ``modules`` and everything in ``avi_orch`` they import (a module that
    declares a ``code_version`` counts by that string instead of its code)."""
    names = sorted(set().union(*(module_closure(m) for m in modules)))
    h = hashlib.sha256()
    for mod in names:
        path = _module_file(mod)
        assert path is not None
        version = code_version(path)
        h.update(f"{mod}\n{_tokens(path) if version is None else 'code_version ' + version}\n".encode())
    return h.hexdigest()[:16]
