"""The scripts of a checkout's ``benchmarks/`` package, listed and run by ``depthformer benchmark``.

The benchmarks are modules beside the package, not part of it (a wheel does not ship them):
they are found in the ``benchmarks/`` folder of the checkout the package is imported from, or in
``$DEPTHFORMER_BENCHMARKS`` (a checkout's ``benchmarks/`` folder). The user-facing benchmarks sit
at its top level (``benchmarks.synthetic_depth``), the reusable diagnostics in its ``tools/``
subpackage (``benchmarks.tools.true_pose_eval``). A script is a module with an
``if __name__ == "__main__":`` entry point; the helpers they share (``depth_run``,
``tools/probe_common``, …) are not listed. Each runs as ``python -m benchmarks.NAME`` in a child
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
TOOLS = "tools"


def benchmarks_dir() -> Path:
    """The ``benchmarks/`` package folder.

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
    """``{name: first docstring line}`` of every runnable script.

    Names are module paths below the package: ``synthetic_depth`` for a top-level benchmark,
    ``tools.true_pose_eval`` for a diagnostic; top-level ones first, each group sorted.
    """
    folder = folder or benchmarks_dir()
    scripts = {}
    for prefix, sub in (("", folder), (f"{TOOLS}.", folder / TOOLS)):
        for path in sorted(sub.glob("*.py")):
            summary = _summary(path)
            if summary is not None:
                scripts[prefix + path.stem] = summary
    return scripts


def resolve(name: str, folder: Path | None = None) -> str:
    """The listed name of ``name``.

    Accepts ``synthetic_depth``, ``synthetic-depth``, ``synthetic_depth.py``, and for a tool
    ``tools.true_pose_eval``, ``tools/true_pose_eval.py`` or the bare ``true-pose-eval`` (when no
    top-level script has that name).

    Raises:
        InputError: no runnable script of that name (the message lists them).
    """
    folder = folder or benchmarks_dir()
    stem = name.removesuffix(".py").replace("-", "_").replace("/", ".")
    scripts = available(folder)
    for candidate in (stem, f"{TOOLS}.{stem}"):
        if candidate in scripts:
            return candidate
    raise InputError(f"no benchmark script {name!r} in {folder}; available: {', '.join(scripts)}")


def run(name: str, args: list[str], folder: Path | None = None) -> int:
    """Run one script as ``python -m benchmarks.NAME ARGS`` in a child process; its exit status."""
    folder = (folder or benchmarks_dir()).resolve()
    module = f"{folder.name}.{resolve(name, folder)}"
    root = str(folder.parent)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    return subprocess.run([sys.executable, "-m", module, *args], env=env, check=False).returncode
