"""The scripts of a checkout's ``benchmarks/`` folder, listed and run by ``depthformer benchmark``.

The benchmarks are scripts beside the package, not part of it (a wheel does not ship them):
they are found in the ``benchmarks/`` folder of the checkout the package is imported from, or in
``$DEPTHFORMER_BENCHMARKS``. A script is one with a ``if __name__ == "__main__":`` entry point;
the helpers they share (``probe_common.py``, …) are not listed. Each runs in a child Python
process with the checkout on ``PYTHONPATH``, so its JSON, logs and exit status are its own.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

from depthformer.errors import InputError

ENV_VAR = "DEPTHFORMER_BENCHMARKS"


def benchmarks_dir() -> Path:
    """The folder of benchmark scripts.

    Raises:
        InputError: neither ``$DEPTHFORMER_BENCHMARKS`` nor the checkout's ``benchmarks/`` exists.
    """
    configured = os.environ.get(ENV_VAR)
    folder = Path(configured) if configured else Path(__file__).resolve().parent.parent / "benchmarks"
    if not folder.is_dir():
        raise InputError(
            f"no benchmarks folder at {folder}: the scripts live in a checkout of the repository "
            f"(set {ENV_VAR} to its benchmarks/ folder when the package is installed elsewhere)"
        )
    return folder


def _summary(path: Path) -> str | None:
    """The first docstring line of a script with a ``__main__`` entry point, else None."""
    try:
        tree = ast.parse(path.read_text(encoding="utf-8"))
    except (SyntaxError, UnicodeDecodeError):
        return None
    entry = any(
        isinstance(node, ast.If) and "__main__" in ast.unparse(node.test) for node in tree.body
    )
    if not entry:
        return None
    doc = ast.get_docstring(tree) or ""
    return doc.strip().split("\n")[0] if doc.strip() else ""


def available(folder: Path | None = None) -> dict[str, str]:
    """``{name: first docstring line}`` of every runnable script, by name (file stem)."""
    folder = folder or benchmarks_dir()
    scripts = {}
    for path in sorted(folder.glob("*.py")):
        summary = _summary(path)
        if summary is not None:
            scripts[path.stem] = summary
    return scripts


def resolve(name: str, folder: Path | None = None) -> Path:
    """The script of ``name`` (``synthetic_depth``, ``synthetic-depth`` or ``synthetic_depth.py``).

    Raises:
        InputError: no runnable script of that name (the message lists them).
    """
    folder = folder or benchmarks_dir()
    stem = name.removesuffix(".py").replace("-", "_")
    scripts = available(folder)
    if stem not in scripts:
        raise InputError(f"no benchmark script {name!r} in {folder}; available: {', '.join(scripts)}")
    return folder / f"{stem}.py"


def run(name: str, args: list[str], folder: Path | None = None) -> int:
    """Run one script with ``args`` in a child process; returns its exit status."""
    script = resolve(name, folder)
    root = str(script.parent.parent)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    return subprocess.run([sys.executable, str(script), *args], env=env, check=False).returncode
