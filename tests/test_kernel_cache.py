"""The compiled kernels' disk cache is keyed by every source they are compiled from (common.kernel_cache)."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

from common import kernel_cache as KC

REPO = Path(__file__).resolve().parent.parent
# a kernel cached on disk: decorated, or a function compiled by a call (an uncached @njit writes nothing)
_NJIT = re.compile(r"^\s*@njit\(cache=True\)|=\s*njit\(cache=True\)\(", re.M)


def _uses_njit(path: Path) -> bool:
    return _NJIT.search(path.read_text(encoding="utf-8")) is not None


def test_every_module_with_cached_kernels_is_covered_and_configures_the_cache_first():
    found = {
        p.relative_to(REPO).as_posix()
        for d in ("common", "services", "tests", "benchmarks")
        for p in (REPO / d).rglob("*.py")
        if _uses_njit(p)
    }
    assert set(KC.KERNEL_MODULES) <= found
    assert found - set(KC.KERNEL_MODULES) == {"tests/_step_reference.py"}
    for rel in found:
        text = (REPO / rel).read_text(encoding="utf-8")
        first = _NJIT.search(text)
        assert first is not None
        call = text.find("kernel_cache.configure()")
        assert 0 <= call < first.start(), rel


def test_the_digest_covers_the_kernels_and_what_they_import_and_nothing_else(tmp_path):
    for rel in [*KC.KERNEL_MODULES, "common/models.py", "common/track.py", "services/sim/core.py"]:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO / rel, tmp_path / rel)
    covered = {p.relative_to(tmp_path).as_posix() for p in KC.kernel_sources(tmp_path)}
    # kernels.py compiles common.models' functions and reads its constants; metrics reads common.track's.
    assert {"common/models.py", "common/track.py", *KC.KERNEL_MODULES} <= covered
    assert "services/sim/core.py" not in covered  # it calls the kernels but none of them read it
    # however the import is written (parenthesised over lines, aliased)
    k = tmp_path / "services/controller/kernels.py"
    text = k.read_text(encoding="utf-8")
    assert "from common import models as _models\n" in text
    k.write_text(
        text.replace("from common import models as _models\n", "from common import (\n    models as _models,\n)\n")
    )
    assert "common/models.py" in {p.relative_to(tmp_path).as_posix() for p in KC.kernel_sources(tmp_path)}
    k.write_text(text, encoding="utf-8")
    before = KC.sources_digest.__wrapped__(tmp_path)
    for rel in ("common/models.py", "services/controller/kernels.py"):
        p = tmp_path / rel
        text = p.read_text(encoding="utf-8")
        p.write_text(text + "\n# changed\n", encoding="utf-8")
        assert KC.sources_digest.__wrapped__(tmp_path) != before, rel
        p.write_text(text, encoding="utf-8")
        assert KC.sources_digest.__wrapped__(tmp_path) == before
    p = tmp_path / "services/sim/core.py"
    p.write_text(p.read_text(encoding="utf-8") + "\n# changed\n", encoding="utf-8")
    assert KC.sources_digest.__wrapped__(tmp_path) == before


def test_loaded_kernels_live_in_this_versions_directory():
    from services.controller import kernels as K
    from services.controller import step_kernels as SK
    from services.sim import metrics

    d = KC.cache_dir()
    assert d.name == KC.sources_digest()
    for fn in (K.braking_path, SK.step_fast, metrics._observe_geometry):
        assert Path(fn._cache._cache_path).is_relative_to(d), fn
