"""numba kernels with an on-disk cache that knows what they inline.

numba's ``cache=True`` keys a compiled function on its own source file only: the index carries a
stamp of that file, the key adds the function's bytecode and signature (numba/core/caching.py,
``_SourceFileBackedLocatorMixin.get_source_stamp``, ``Cache._index_key``). A kernel that calls a
numba function of another module has that function's machine code compiled into it, so after an
edit of the other module numba would still load the kernel compiled with the old code.

:func:`kernel` is ``njit(cache=True, **options)`` (same files, same place) whose stamp also holds
the SHA-256 of every source file whose numba functions the kernel calls, found by walking the
names its code uses (directly, through a module attribute, and transitively), plus any ``sources``
given by hand (a module whose constants it reads). After an edit of any of them numba's own
index misses and the kernel is recompiled on its first call, then cached again. Nothing is deleted
and nothing runs at import: the walk and the hashes happen when numba first reads or writes the
cache of the kernel (its first call).

Where: evade's user cache directory (:mod:`evade.jitcache`), one folder per kernel module and hash
of the files its stamp covers (seeded from the kernels a wheel was built with,
:func:`evade.jitcache.seed_from_bundle`), so a reinstall, another virtual environment or a fresh checkout of
the same sources finds the kernels compiled before (numba's default, the ``__pycache__`` beside
the source, is lost with every reinstall and every clone). With ``NUMBA_CACHE_DIR`` set, or when
evade's folder cannot be written, numba's own placement is used. Every compilation of a kernel
called from Python is reported to :func:`evade.jitcache.report_compiles`' callback (the CLI's
stderr line), and :data:`KERNELS` lists every kernel built here (for ``evade warmup`` and tests).

Loading: numba stores with each kernel its machine code and, for linking it into kernels compiled
later, its LLVM bitcode, which a load parses (``CPUCodeLibrary._unserialize``). A kernel loaded
from the cache is only ever linked into another when that one compiles; the bitcode (5 MB for the
sample replay's kernels, a third of their loading time) is parsed then, not at load
(:class:`_LinkingOnDemandImpl`), and the symbols numba looks up are stored beside it.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import sys
import types
from pathlib import Path
from typing import Any, Callable, Iterable

import llvmlite.binding as llvm
import numba
from numba import njit
from numba.core import event
from numba.core.caching import CompileResultCacheImpl, FunctionCache, IndexDataCacheFile, _CacheLocator
from numba.core.dispatcher import Dispatcher
from numba.core.runtime import rtsys

from evade import jitcache

KERNELS: list[Dispatcher] = []     # every dispatcher kernel() built, in decoration order
_LINKING_ON_DEMAND = "evade-object, linking bitcode parsed on demand"   # the library's serialization kind
CACHE_FORMAT = 2      # in every entry's stamp: an older evade never reads an entry it cannot rebuild


@functools.lru_cache(maxsize=None)
def _file_hash(path: str, st_mtime: float, st_size: int) -> bytes:
    return hashlib.sha256(Path(path).read_bytes()).digest()


def _code_names(code: types.CodeType) -> set[str]:
    """The global and attribute names a code object and its nested code objects use."""
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _code_names(const)
    return names


def _called_dispatchers(py_func: Callable[..., Any]) -> list[Dispatcher]:
    names = _code_names(py_func.__code__)
    found = []
    for name in names:
        obj = py_func.__globals__.get(name)
        candidates = [getattr(obj, n, None) for n in names] if isinstance(obj, types.ModuleType) else [obj]
        found += [c for c in candidates if isinstance(c, Dispatcher)]
    return found


def inlined_sources(py_func: Callable[..., Any]) -> tuple[str, ...]:
    """The source files of every numba function ``py_func`` calls, transitively, besides its own."""
    own = os.path.realpath(py_func.__code__.co_filename)
    files: set[str] = set()
    seen: set[int] = set()
    stack = [py_func]
    while stack:
        f = stack.pop()
        if id(f) in seen:
            continue
        seen.add(id(f))
        files.add(os.path.realpath(f.__code__.co_filename))
        stack += [d.py_func for d in _called_dispatchers(f)]
    return tuple(sorted(files - {own}))


class _LocatorWithSources(_CacheLocator):
    """numba's locator of the function, with the hashes of further source files in its stamp."""

    def __init__(self, base: _CacheLocator, sources: Callable[[], tuple[str, ...]]) -> None:
        self._base = base
        self._sources = sources
        self.path: str | None = None      # evade's folder, once chosen (else numba's)

    def ensure_cache_path(self) -> None:
        if self.path is None:
            self._base.ensure_cache_path()
        else:
            os.makedirs(self.path, exist_ok=True)

    def get_cache_path(self) -> str:
        return self.path if self.path is not None else self._base.get_cache_path()

    def get_disambiguator(self) -> str:
        return self._base.get_disambiguator()

    def __getattr__(self, name: str) -> Any:
        if name == "_base":                  # not set yet (e.g. while copied): no recursion
            raise AttributeError(name)
        return getattr(self._base, name)     # e.g. _py_file, read by numba's warning of an uncachable kernel

    def get_source_stamp(self):
        stamps = []
        for p in self._sources():
            st = os.stat(p)
            stamps.append(_file_hash(p, st.st_mtime, st.st_size))
        return self._base.get_source_stamp(), tuple(stamps), CACHE_FORMAT

    @classmethod
    def from_function(cls, py_func, py_file):
        return None          # built by _CacheWithSources only, never chosen by numba itself


def _defined_symbols(module: llvm.ModuleRef) -> frozenset[str]:
    """The names numba's JIT engine records as defined when it loads a library from the cache
    (``JitEngine._load_defined_symbols``): every function and global variable with a body."""
    return frozenset(v.name for values in (module.functions, module.global_variables)
                     for v in values if not v.is_declaration)


class _LinkingBitcodeOnDemand:
    """Mixin of numba's JIT code library: the module for linking is parsed from the cached
    bitcode when a kernel compiled later links this library in, not when it is loaded."""

    _linking_bitcode: bytes | None = None

    def _get_module_for_linking(self):
        if self._shared_module is None and self._linking_bitcode is not None:
            self._shared_module = llvm.parse_bitcode(self._linking_bitcode)
            self._linking_bitcode = None
        return super()._get_module_for_linking()


@functools.lru_cache(maxsize=None)
def _library_class(base: type) -> type:
    return type(f"LinkingOnDemand{base.__name__}", (_LinkingBitcodeOnDemand, base), {})


def _unserialize_linking_on_demand(codegen, state):
    """numba's ``CPUCodeLibrary._unserialize`` of an object-code library, but the bitcode for
    linking is kept unparsed and the defined symbols come from the cache entry."""
    name, kind, (object_code, linking_bitcode, symbols) = state
    if not isinstance(getattr(codegen._engine, "_defined_symbols", None), set):   # a numba without it: its own way
        return codegen._library_class._unserialize(codegen, (name, "object", (object_code, linking_bitcode)))
    library = _library_class(codegen._library_class)(codegen, name)
    library.enable_object_caching()
    library._set_compiled_object(object_code)
    library._linking_bitcode = linking_bitcode
    library._finalize_final_module()
    codegen._engine._defined_symbols |= symbols
    return library


def _teach_linking_on_demand(codegen) -> None:
    """Let numba's ``codegen.unserialize_library`` (called by ``CompileResult._rebuild``) rebuild
    evade's kind of library too; every other kind still goes to numba's own. Once per codegen,
    on the instance (numba keeps one per target)."""
    if getattr(codegen, "_evade_linking_on_demand", False):
        return
    numbas = codegen.unserialize_library

    def unserialize_library(state):
        if state[1] == _LINKING_ON_DEMAND:
            return _unserialize_linking_on_demand(codegen, state)
        return numbas(state)

    codegen.unserialize_library = unserialize_library
    codegen._evade_linking_on_demand = True


class _LinkingOnDemandImpl(CompileResultCacheImpl):
    """numba's cache of compile results, whose entries carry the kernel's defined symbols so that
    a load need not parse the linking bitcode (:class:`_LinkingBitcodeOnDemand`). Entries of the
    plain kind (written before) are rebuilt by numba as before."""

    def reduce(self, cres):
        libdata, *rest = cres._reduce()
        name, kind, data = libdata
        if kind != "object":
            return (libdata, *rest)
        object_code, linking_bitcode = data
        symbols = _defined_symbols(cres.library._get_module_for_linking())
        return ((name, _LINKING_ON_DEMAND, (object_code, linking_bitcode, symbols)), *rest)

    def rebuild(self, target_context, payload):
        _teach_linking_on_demand(target_context.codegen())
        return super().rebuild(target_context, payload)


class _CacheWithSources(FunctionCache):
    """numba's FunctionCache whose locator's stamp covers the kernel's inlined sources as well.
    numba computes the stamp when the cache is built, i.e. when the kernel is decorated, before the
    functions it calls need exist; the stamp is therefore taken again, with the inlined sources,
    when the cache is first read or written (the first call), and never at import."""

    def __init__(self, py_func, extra: tuple[str, ...]) -> None:
        self.extra = extra
        self._walked: tuple[str, ...] | None = None
        self._stamped = False              # read by the locator while FunctionCache builds itself
        super().__init__(py_func)

    @property
    def sources(self) -> tuple[str, ...]:
        if self._walked is None:
            self._walked = tuple(sorted(set(inlined_sources(self._py_func)) | set(self.extra)))
        return self._walked

    def _impl_class(self, py_func) -> CompileResultCacheImpl:   # FunctionCache calls it with py_func
        impl = _LinkingOnDemandImpl(py_func)
        impl._locator = _LocatorWithSources(impl.locator, lambda: self.sources if self._stamped else ())
        return impl

    def _stamp_with_sources(self) -> None:
        if self._stamped:
            return
        self._stamped = True
        locator = self._impl.locator
        stamp = locator.get_source_stamp()
        folder = None if jitcache.numba_places_cache() else _content_folder(self._py_func, stamp)
        if folder is not None:
            try:
                os.makedirs(folder, exist_ok=True)
            except OSError:          # not writable: numba's own placement
                folder = None
        if folder is not None:
            try:
                jitcache.seed_from_bundle(folder, self._impl.filename_base)
            except OSError:          # bundle unreadable or user cache full: numba compiles
                pass
            locator.path = folder
            self._cache_path = folder
            self._cache_file = IndexDataCacheFile(folder, self._impl.filename_base, stamp)
        else:
            self._cache_file._source_stamp = stamp

    def load_overload(self, sig, target_context):
        """numba's Cache.load_overload, with :func:`prepare_to_load` instead of its
        ``target_context.refresh()`` where that is known to suffice."""
        self._stamp_with_sources()
        _listen_to_compiles()
        prepare_to_load(target_context)
        try:
            with self._guard_against_spurious_io_errors():
                return self._load_overload(sig, target_context)
        except Exception as exc:       # noqa: BLE001 - a damaged entry: compile the kernel again
            self._forget_damaged_entry(exc)
            return None

    def save_overload(self, sig, data):
        self._stamp_with_sources()
        try:
            return super().save_overload(sig, data)
        except OSError as exc:         # cache full or not writable: the compiled kernel still runs
            _say(f"evade: could not cache the compiled kernel {self._kernel_name()} in {self._cache_path} ({exc}): "
                 "it is compiled again in the next process")

    def _kernel_name(self) -> str:
        return f"{self._py_func.__module__}.{self._py_func.__qualname__}"

    def _forget_damaged_entry(self, exc: Exception) -> None:
        """A cache entry numba cannot read (cut short by a full disk or a killed process, written by
        something else): say which, and remove its index when that is the unreadable part, so that
        the kernel compiles and its new entry replaces the old one (numba's save re-reads the index)."""
        index = self._cache_file._index_path
        try:
            self._cache_file._load_index()
        except Exception:              # noqa: BLE001 - the index itself is damaged
            try:
                os.remove(index)
            except OSError:
                pass
        _say(f"evade: the cached kernel {self._kernel_name()} in {self._cache_path} could not be read "
             f"({type(exc).__name__}: {exc}): compiling it again")


# numba versions whose target_context.refresh() was read for prepare_to_load (numba/core/cpu.py,
# CPUContext.load_additional_registries): the LLVM symbols it defines are the NRT's and the hash
# secrets'; elsewhere the full refresh runs
LIGHT_LOAD_NUMBA = ((0, 68),)


def light_load() -> bool:
    """Whether cached kernels are loaded after :func:`prepare_to_load`'s two steps only (a numba
    whose version does not start with major.minor, e.g. "0+untagged" from a source build, gets
    the full refresh)."""
    found = re.match(r"(\d+)\.(\d+)", numba.__version__)
    return found is not None and (int(found[1]), int(found[2])) in LIGHT_LOAD_NUMBA


def prepare_to_load(target_context: Any) -> None:
    """What a cached kernel needs of numba's target context before its object code is linked.

    numba's Cache.load_overload refreshes the whole context first: it imports and installs every
    lowering registry (arrays, linalg, random generators, strings, typed containers, jitclass,
    ...) and refreshes the typing context. Only a compilation reads those, and numba's compiler
    refreshes the context itself before it compiles (CompilerBase.__init__,
    BaseContext.get_function). Linking cached code needs the LLVM symbols the refresh defines:
    the NRT's functions (rtsys.initialize) and the hash secrets numba.cpython.hashing registers
    when it is imported. The sample replay's 31 kernel loads ran the refresh 282 times: its
    stages took 0.60-0.87 s (median 0.71) with it and 0.57-0.77 s (median 0.60) without
    (docs/performance.md, nineteenth session); the modules themselves are still imported where
    a cached kernel's environment names them. On a numba not in LIGHT_LOAD_NUMBA the full
    refresh runs, as numba does it."""
    if not light_load():
        target_context.refresh()
        return
    rtsys.initialize(target_context)
    import numba.cpython.hashing  # noqa: F401  (its import adds the _numba_hashsecret_* symbols)


def _say(message: str) -> None:
    """One line on stderr (the CLI's compile report goes there too)."""
    print(message, file=sys.stderr, flush=True)


def _content_folder(py_func: Callable[..., Any], stamp: Any) -> str:
    """evade's cache folder of a kernel: its module, then the hash of the content of its own file,
    of the stamp's inlined sources and its :data:`CACHE_FORMAT` (numba before 0.6x stamped its own
    file by mtime and size: the folder follows the content all the same), below the folder of this
    Python and numba."""
    own = os.path.realpath(py_func.__code__.co_filename)
    st = os.stat(own)
    content = (_file_hash(own, st.st_mtime, st.st_size), *stamp[1:])
    digest = hashlib.sha256(repr(content).encode()).hexdigest()[:16]
    return str(jitcache.kernel_cache_dir() / py_func.__module__ / digest)


class _CompileListener(event.Listener):
    """Forwards numba's compile events of evade's kernels to the CLI's compile report."""

    def on_start(self, ev: event.Event) -> None:
        report = jitcache.current_report()
        if report is not None:
            f = ev.data["dispatcher"].py_func
            report.started(f.__module__, f.__qualname__)

    def on_end(self, ev: event.Event) -> None:
        report = jitcache.current_report()
        if report is not None:
            report.finished()


_LISTENING = False


def _listen_to_compiles() -> None:
    """Register the listener once, when the first kernel is looked up in the cache (not at import)."""
    global _LISTENING
    if not _LISTENING:
        _LISTENING = True
        event.register("numba:compile", _CompileListener())


def compiled_from_source() -> int:
    """How many kernel signatures this process compiled instead of loading them from the cache."""
    return sum(sum(d.stats.cache_misses.values()) for d in KERNELS)


def kernel(func: Callable[..., Any] | None = None, *, sources: Iterable[str | os.PathLike] = (),
           refcounted: bool | None = None, **options: Any):
    """``@kernel`` or ``@kernel(inline="always", sources=(path,))``: ``numba.njit(**options)`` with
    an on-disk cache invalidated when the kernel's file, any file whose numba functions it calls,
    or any of ``sources`` changes.

    ``refcounted=False``: compiled without numba's reference counting of arrays (njit's ``_nrt=False``;
    the kernels it calls inherit that unless they say ``refcounted=True`` or were compiled before
    with it). For a kernel that allocates nothing (numba refuses to compile an allocation then:
    "NRT required but not enabled", also for an array assigned to a slice, which may copy) and
    returns no array; it only writes into the arrays it is given. Every array variable and
    NamedTuple field read otherwise costs an atomic increment and decrement
    (NRT_incref/NRT_decref). ``refcounted=True``: always with reference counting (njit's
    ``_nrt=True``), also when called from a kernel without: for a kernel that allocates its own
    temporaries and returns no array, called on a rare branch of such a loop. The default (None)
    inherits the caller's."""
    extra = tuple(os.path.realpath(s) for s in sources)
    if refcounted is not None:
        options["_nrt"] = bool(refcounted)

    def decorate(f: Callable[..., Any]) -> Dispatcher:
        dispatcher = njit(**options)(f)
        if not isinstance(dispatcher, Dispatcher):     # NUMBA_DISABLE_JIT=1: the plain function
            return dispatcher
        dispatcher._cache = _CacheWithSources(dispatcher.py_func, extra)   # what enable_caching does
        KERNELS.append(dispatcher)
        return dispatcher
    return decorate(func) if func is not None else decorate
