"""Where numba keeps the compiled kernels on disk: one directory per version of their sources.

numba's own cache (``@njit(cache=True)``, files next to the source) checks only the source file of each
function: a compiled function inlines the jitted functions it calls from other modules and freezes the
module-level constants it reads, so after an update that changes only ``kernels.py`` the cached controller
step (``step_kernels.py``) would go on running the old braking path. Here every cached kernel lives under a
directory named by a digest of all the kernel modules and of the project modules they import (one level:
what compiled code can read), so any change to any of them compiles everything afresh, once, and an
unchanged checkout loads what it compiled before.

The base directory is ``$NUMBA_CACHE_DIR`` when set, else ``<checkout>/.cache/numba`` when writable, else
``~/.cache/up2speed/numba``. :func:`configure` must run before the kernel modules' decorators (each kernel
module calls it first).
"""

from __future__ import annotations

import ast
import functools
import hashlib
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# The modules that define cached kernels (tests/test_kernel_cache.py checks that no other module does; the
# tests' reference kernels share the directory, and what they call of these is covered by the digest).
KERNEL_MODULES = (
    "services/controller/kernels.py",
    "services/controller/step_kernels.py",
    "services/controller/qp.py",
    "services/controller/qp_kernel.py",
    "services/sim/metrics.py",
)

_PROJECT = ("common", "services")  # the project's top-level packages


def _module_file(root: Path, dotted: str) -> Path | None:
    """The source file of a project module (``a.b`` -> a/b.py or a/b/__init__.py), None when there is none."""
    base = root.joinpath(*dotted.split("."))
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    return None


def kernel_sources(root: Path = ROOT) -> list[Path]:
    """The kernel modules and the project modules they import, sorted (the files the digest covers)."""
    files: set[Path] = set()
    for rel in KERNEL_MODULES:
        path = root / rel
        files.add(path)
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                # the module, and each name that is itself a module (``from common import models``)
                candidates = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            elif isinstance(node, ast.Import):
                candidates = [a.name for a in node.names]
            else:
                continue
            for dotted in candidates:
                f = _module_file(root, dotted) if dotted.split(".")[0] in _PROJECT else None
                if f is not None and f.name != "__init__.py":
                    files.add(f)
    return sorted(files)


@functools.lru_cache(maxsize=8)  # (the sources do not change under a running process)
def sources_digest(root: Path = ROOT) -> str:
    """sha256 over the (relative path, content) of every file of :func:`kernel_sources`, 16 hex digits."""
    h = hashlib.sha256()
    for f in kernel_sources(root):
        h.update(f.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(f.read_bytes())
        h.update(b"\0")
    return h.hexdigest()[:16]


def _writable(d: Path) -> bool:
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(d, os.W_OK)


def cache_dir() -> Path:
    """This version's cache directory (see module docstring), created."""
    env = os.environ.get("NUMBA_CACHE_DIR")
    candidates = [Path(env)] if env else [ROOT / ".cache" / "numba", Path.home() / ".cache" / "up2speed" / "numba"]
    digest = sources_digest()
    for base in candidates:
        d = base / digest
        if _writable(d):
            return d
    return candidates[-1] / digest  # (numba then says it cannot cache, naming the directory)


def configure() -> Path:
    """Point numba's cache at :func:`cache_dir` and return it (the same directory however often it runs: it
    depends only on the environment and the sources)."""
    from numba.core import config

    d = cache_dir()
    config.CACHE_DIR = str(d)  # type: ignore[attr-defined]  # (numba sets its config attributes at import)
    return d
