"""Run a CasADi function as generated C code through ctypes.

A CasADi ``Function`` call from Python costs 60-70 us, mostly argument
conversion; the DFL law runs at the physics rate, so it is generated to C
once, compiled with the system C compiler into a per-user cache (keyed by the
hash of the source), and called through ctypes on preallocated buffers
(about 1-2 us). Without a C compiler the CasADi function itself is used, with
a warning: same numbers, slower.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import casadi as ca
import numpy as np


def cache_dir() -> Path:
    """Where compiled functions are kept (``$VTOL_MJ_CACHE`` or the XDG cache)."""
    root = os.environ.get("VTOL_MJ_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "vtol_mj"
    )
    return Path(root)


def find_compiler() -> str | None:
    """The C compiler (``$CC``, else ``cc``, else ``gcc``), or None."""
    return shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")


def casadi_source(fn: ca.Function) -> str:
    """The C source CasADi generates for ``fn`` (entry point ``fn.name()``, ``casadi_int`` = long long)."""
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False, "casadi_int": "long long"})
        cg.add(fn)
        cg.generate(str(Path(tmp)) + os.sep)
        return (Path(tmp) / f"{fn.name()}.c").read_text()


def build_library(name: str, source: str, compiler: str, flags: tuple[str, ...] = ()) -> Path:
    """Compile ``source`` into a shared library in :func:`cache_dir`, keyed by the hash of the
    source, compiler and flags (built once; concurrent builders race harmlessly)."""
    digest = hashlib.sha256("\0".join([source, compiler, *flags]).encode()).hexdigest()[:16]
    target = cache_dir() / f"{name}_{digest}.so"
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() as tmp:
            source_path, staging = Path(tmp) / f"{name}.c", Path(tmp) / target.name
            source_path.write_text(source)
            subprocess.run(
                [
                    compiler,
                    "-O2",
                    "-ffp-contract=off",
                    "-shared",
                    "-fPIC",
                    "-o",
                    str(staging),
                    str(source_path),
                    *flags,
                    "-lm",
                ],
                check=True,
                capture_output=True,
            )
            os.replace(shutil.copy(staging, target.with_suffix(".tmp")), target)
    return target


def compile_function(fn: ca.Function) -> Callable[..., np.ndarray]:
    """Return ``call(*inputs) -> output`` evaluating ``fn`` (dense inputs, one dense output).

    The returned array is a buffer reused on every call.
    """

    def call_casadi(*args):
        return np.asarray(fn(*args)).ravel()

    compiler = find_compiler()
    if compiler is None:
        warnings.warn("no C compiler found: the DFL law runs as a CasADi Function (slower)", stacklevel=2)
        return call_casadi
    try:
        lib = ctypes.CDLL(str(build_library(fn.name(), casadi_source(fn), compiler)))
    except (OSError, subprocess.CalledProcessError) as err:  # a full disk, a broken compiler
        lines = (getattr(err, "stderr", None) or b"").decode(errors="replace").splitlines()
        why = next((line.strip() for line in lines if "error" in line), str(err))
        warnings.warn(f"cannot compile {fn.name()} ({why[:160]}): it runs as a CasADi Function (slower)", stacklevel=2)
        return call_casadi
    entry = getattr(lib, fn.name())
    entry.restype = ctypes.c_int
    inputs = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
    output = np.zeros(fn.nnz_out(0))
    iw = np.zeros(max(fn.sz_iw(), 1), dtype=np.int64)
    w = np.zeros(max(fn.sz_w(), 1))
    arg = (ctypes.c_void_p * max(fn.sz_arg(), 1))(*[a.ctypes.data for a in inputs])
    res = (ctypes.c_void_p * max(fn.sz_res(), 1))(output.ctypes.data)
    iw_p, w_p = ctypes.c_void_p(iw.ctypes.data), ctypes.c_void_p(w.ctypes.data)
    keep_alive = (lib, inputs, output, iw, w, arg, res)

    def call(*args):
        for buf, a in zip(inputs, args):
            buf[:] = a
        entry(arg, res, iw_p, w_p, 0)
        return output

    call.keep_alive = keep_alive  # type: ignore[attr-defined]  # buffers must outlive the closure's pointers
    return call
