"""Keep numba's on-disk caches of the compiled kernels consistent with their sources.

numba invalidates a cached function when *its own* source file changes, but a kernel in ``core.py``
embeds the compiled code of the ``dynamics.py`` and ``reference.py`` functions it calls: after an edit of
those files alone, a stale cached caller would run the old callee code (with old scratch sizes, which
can corrupt memory). So the kernel caches are tied to a hash of all kernel sources and cleared when it
changes. Applies to caches next to the sources (numba's default); with ``NUMBA_CACHE_DIR`` set, the
user manages the cache.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

KERNEL_SOURCES = ("dynamics.py", "_rk4_fused.py", "core.py", "reference.py")


def invalidate_stale_caches(pkg: Path | None = None) -> None:
    """Clear the numba caches in ``pkg/__pycache__`` (default: this package) unless they were made
    from the current kernel sources."""
    import numba

    if numba.config.CACHE_DIR and pkg is None:
        return
    pkg = Path(__file__).resolve().parent if pkg is None else Path(pkg)
    digest = hashlib.sha256()
    for name in KERNEL_SOURCES:
        digest.update((pkg / name).read_bytes())
    tag = digest.hexdigest()
    cache = pkg / "__pycache__"
    marker = cache / "flexarm_kernels.sha256"
    try:
        if marker.read_text() == tag:
            return
    except OSError:
        pass
    try:
        for path in list(cache.glob("*.nbi")) + list(cache.glob("*.nbc")):
            path.unlink(missing_ok=True)
        cache.mkdir(exist_ok=True)
        marker.write_text(tag)
    except OSError:  # a read-only install: numba then caches elsewhere, per file, as usual
        pass
