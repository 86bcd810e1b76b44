"""numba's ``njit`` for the safety layer, with a disk cache that knows the layer's kernels call each other.

numba stamps a cached function with the content of its own source file only, so a kernel that calls a kernel
of another file (every constraint calls :func:`~ippo_ctrl.safety.constraint.approach_bound`) would keep
running the callee it was compiled with after that other file changed. :func:`kernel` compiles as
``njit(cache=True)`` does, in the same cache directories, but stamps every entry with the sources of the whole
``ippo_ctrl/safety`` package: changing any of its files recompiles every kernel of the layer. The layer's
kernels call only numba, numpy and each other.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path
from typing import ClassVar, TypeVar

from numba import njit
from numba.core.caching import (
    CompileResultCacheImpl,
    FunctionCache,
    InTreeCacheLocator,
    UserProvidedCacheLocator,
    UserWideCacheLocator,
)

_PACKAGE = Path(__file__).resolve().parent

F = TypeVar("F", bound=Callable[..., object])


def source_stamp(folder: Path) -> str:
    """SHA-256 over the relative path and content of every ``.py`` file under ``folder``."""
    digest = hashlib.sha256()
    for path in sorted(folder.rglob("*.py")):
        digest.update(path.relative_to(folder).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


@lru_cache(maxsize=1)
def package_stamp() -> str:
    """:func:`source_stamp` of the safety package, computed once per process."""
    return source_stamp(_PACKAGE)


class _PackageStamp:
    """Locator mix-in: the package's stamp in place of the function's own file's."""

    def get_source_stamp(self) -> str:
        return package_stamp()


class _UserProvidedLocator(_PackageStamp, UserProvidedCacheLocator):
    """``NUMBA_CACHE_DIR``, when set."""


class _InTreeLocator(_PackageStamp, InTreeCacheLocator):
    """The ``__pycache__`` folder beside the source, when writable."""


class _UserWideLocator(_PackageStamp, UserWideCacheLocator):
    """The user's numba cache folder otherwise."""


class _CacheImpl(CompileResultCacheImpl):
    _locator_classes: ClassVar[list[type]] = [_UserProvidedLocator, _InTreeLocator, _UserWideLocator]


class _Cache(FunctionCache):
    _impl_class = _CacheImpl


def kernel(fn: F) -> F:
    """``njit`` with the package-stamped disk cache (see the module docstring)."""
    dispatcher = njit(fn)
    dispatcher._cache = _Cache(dispatcher.py_func)
    return dispatcher  # type: ignore[return-value]
