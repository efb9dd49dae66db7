"""Traced programs kept on disk between processes, so a later process skips tracing.

XLA's persistent compilation cache skips *compiling* a program a process has compiled
before, but ``jax.jit`` still *traces and lowers* the Python function on every new
process to find the cache key, and a map solve (optimistix Gauss-Newton with a
matrix-free CG, under one ``jit``) takes a large part of a second to trace per face
size. :func:`cached_call` keeps the lowered program itself (``jax.export``: StableHLO,
serialised) in a folder, keyed by everything the trace depends on:

* the function (module and name) and its static configuration (``repr``);
* the arguments' pytree structure, shapes, dtypes and weak types;
* the source of every module of this package, and the versions of jax, jaxlib, equinox,
  lineax and optimistix, and jax's ``enable_x64`` flag and backend.

A later process deserialises it and calls it; XLA then compiles it (or finds it in its
own cache) as it would the traced program. The result is the same program, so the same
numbers, bit for bit (``tests/test_programs.py``). The cache is off until
:func:`use_program_cache` names a folder (the command line does, beside XLA's cache).

Anything the cache cannot do falls back to calling the function: arguments that are
tracers (the call sits inside a transformation), a program ``jax.export`` refuses, an
unreadable or corrupt file (replaced), an unwritable folder. A program export refuses is
refused again, and so traced twice, in each new process: keep such functions out of it.
A file is written to a temporary name and renamed, so concurrent processes never read
half a program.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import os
import tempfile
from collections.abc import Callable, Hashable
from pathlib import Path
from typing import Any

import jax
import jax.export

_FOLDER: list[str | None] = [None]
# key -> the callable serving it in this process (a loaded program, or the function
# itself where the program could not be exported)
_LOADED: dict[str, Callable] = {}


def use_program_cache(folder: str | os.PathLike | None) -> str | None:
    """Keep traced programs in ``folder`` (created if missing; None: off). Returns the
    folder used before."""
    before = _FOLDER[0]
    if folder is not None:
        os.makedirs(folder, exist_ok=True)
        folder = os.fspath(folder)
    _FOLDER[0] = folder
    _LOADED.clear()
    return before


def program_cache() -> str | None:
    """The folder :func:`cached_call` keeps programs in (None: off)."""
    return _FOLDER[0]


@functools.cache
def _fingerprint() -> str:
    """What every program's trace depends on beyond its arguments: this package's source
    and the versions of the libraries that trace it."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[1]
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    for dist in ("jax", "jaxlib", "equinox", "lineax", "optimistix"):
        try:
            h.update(f"{dist}={importlib.metadata.version(dist)}".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{dist}=?".encode())
    return h.hexdigest()


def program_key(fn: Callable, static: Hashable, args: tuple) -> str:
    """The cache key of ``fn(*args, static)`` (module doc): a hex digest."""
    return _key(fn, static, *jax.tree_util.tree_flatten(args))


def _key(fn: Callable, static: Hashable, leaves: list, tree) -> str:
    avals = tuple(str(jax.typeof(leaf)) for leaf in leaves)
    # (the flags may change within a process; the source and versions do not)
    flags = (jax.config.jax_enable_x64, jax.default_backend())
    text = repr((fn.__module__, fn.__qualname__, repr(static), str(tree), avals, flags, _fingerprint()))
    return hashlib.sha256(text.encode()).hexdigest()


def _load(path: str) -> Callable | None:
    try:
        with open(path, "rb") as f:
            exported = jax.export.deserialize(bytearray(f.read()))
    except Exception:  # missing, unreadable, truncated or from an incompatible jax
        return None
    return jax.jit(exported.call)


def _export(path: str, fn: Callable, static: Hashable, tree, leaves) -> Callable | None:
    def flat(*xs):
        return fn(*jax.tree_util.tree_unflatten(tree, xs), static)

    try:
        exported = jax.export.export(jax.jit(flat))(*leaves)
        blob = exported.serialize()
    except Exception:  # a program export refuses (a host callback, an unregistered output type)
        return None
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), prefix=".tmp-")
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
    except OSError:  # an unwritable folder or a full disk: this process still uses the program
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
    return jax.jit(exported.call)


def cached_call(fn: Callable, static: Hashable, *args: Any):
    """``fn(*args, static)`` through the program cache (module doc).

    Arguments:
        fn: a jitted function taking the arrays ``args`` (any pytree of arrays) and one
            static configuration last; its outputs a pytree of arrays whose node types
            ``jax.export`` can serialise (tuples, lists, dicts, registered named tuples).
        static: the hashable static configuration (its ``repr`` is part of the key).

    Returns:
        what ``fn(*args, static)`` returns.
    """
    folder = _FOLDER[0]
    leaves, tree = jax.tree_util.tree_flatten(args)
    if folder is None or any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
        return fn(*args, static)
    key = _key(fn, static, leaves, tree)
    program = _LOADED.get(key)
    if program is None:
        path = os.path.join(folder, key + ".jaxexport")
        program = _load(path) or _export(path, fn, static, tree, leaves)
        if program is None:
            program = lambda *xs: fn(*jax.tree_util.tree_unflatten(tree, xs), static)  # noqa: E731
        _LOADED[key] = program
    # Arguments committed to one device, always: a jitted call compiles anew when the same
    # shapes arrive once uncommitted (made on the host) and once committed (a program's
    # output), and a loaded program has no trace to share between the two.
    return program(*jax.device_put(leaves, jax.devices()[0]))
