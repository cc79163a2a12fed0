"""A cached navigation kernel is never stale: numba keys its cache on the kernel's own source file
only, evade.nav.kernel_cache adds the files whose functions the kernel inlines."""

from __future__ import annotations

import subprocess
import sys
import textwrap

from numba.core.registry import CPUDispatcher

from evade.nav import eskf, ins, smoother
from evade.nav.kernel_cache import NAV_KERNEL_SOURCES, _CacheWithSources

HELPER = "from numba import njit\n\n@njit(cache=True)\ndef gain():\n    return {}\n"
KERNEL = textwrap.dedent("""
    from pathlib import Path
    from numba import njit
    from evade.nav.kernel_cache import njit_cached
    import helper

    @njit_cached(Path(__file__).parent / "helper.py")
    def scaled(x):
        return helper.gain() * x

    @njit(cache=True)
    def scaled_plain(x):            # numba's own cache=True, for comparison
        return helper.gain() * x
""")
RUN = "import kernel\nprint(kernel.scaled(2.0), kernel.scaled_plain(2.0), len(kernel.scaled.stats.cache_hits))\n"


def _run(tmp_path) -> list[str]:
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sys.executable, "run.py"], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.split()


def test_editing_an_inlined_helper_recompiles_the_cached_kernel(tmp_path):
    (tmp_path / "helper.py").write_text(HELPER.format("1.0"))
    (tmp_path / "kernel.py").write_text(KERNEL)
    (tmp_path / "run.py").write_text(RUN)
    assert _run(tmp_path) == ["2.0", "2.0", "0"]          # compiled and cached
    assert _run(tmp_path) == ["2.0", "2.0", "1"]          # loaded from the cache
    (tmp_path / "helper.py").write_text(HELPER.format("3.0"))
    # numba's own cache=True still runs the old helper; the kernel with the stamped sources does not
    assert _run(tmp_path) == ["6.0", "2.0", "0"]
    assert _run(tmp_path) == ["6.0", "2.0", "1"]          # and is cached again


def test_every_navigation_kernel_covers_the_modules_it_inlines():
    kernels = [v for m in (ins, eskf, smoother) for v in vars(m).values()
               if isinstance(v, CPUDispatcher) and v.py_func.__module__ == m.__name__]
    assert len(kernels) > 20
    for k in kernels:
        assert isinstance(k._cache, _CacheWithSources), k
        assert set(k._cache.sources) == {str(p) for p in NAV_KERNEL_SOURCES}
