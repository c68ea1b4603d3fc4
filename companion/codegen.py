"""Generated code: CasADi functions compiled to C, cached on disk, and called without copies.

Every compiled piece of the companion (the NMPC's QP data, the L1 law's model, the Kalman
filter's prediction, the bounded allocation) goes through :func:`compiled`: C generated from the
function's graph, compiled once with the system compiler into ``cache_dir()`` under a key of the
graph, the CasADi version and the flags, and loaded on later starts. :class:`FastCall` evaluates
a function on preallocated numpy buffers. Following acados, the description (the CasADi graph,
built by the modules that own the maths) is kept apart from the generated code (here) and from
the solver that runs it (:mod:`companion.control.nmpc`).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import shutil
import subprocess
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import casadi as ca
import numpy as np

__all__ = ["compiled", "compiled_set", "compiled_library", "FastCall", "cache_dir", "compile_watch", "CompileWatch"]

log = logging.getLogger(__name__)

_warned_no_compiler = False

#: bytes of generated C that gcc -O1 compiles per second on the machine that last compiled
#: (kept in the cache folder, so the estimate shown on a first run is this machine's own)
_DEFAULT_COMPILE_RATE = 1.2e5   # measured on a 2-core x86 VM
_RATE_FILE = "compile_rate.txt"

#: called about 4 times a second while a compile runs, with (function name, elapsed s, estimate s)
CompileWatch = Callable[[str, float, float], None]
_watch: CompileWatch | None = None


@contextmanager
def compile_watch(callback: CompileWatch | None):
    """Within the block, ``callback(name, elapsed_s, estimate_s)`` is called while code compiles
    (progress for a person, and a keep-alive for a watchdog)."""
    global _watch
    previous, _watch = _watch, callback
    try:
        yield
    finally:
        _watch = previous


def cache_dir() -> Path:
    """Where compiled controller code lives: ``$ROV_CACHE_DIR`` or ``~/.cache/rov-companion``."""
    env = os.environ.get("ROV_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "rov-companion"


def _compile_rate(d: Path) -> float:
    try:
        rate = float((d / _RATE_FILE).read_text().strip())
    except (OSError, ValueError):
        return _DEFAULT_COMPILE_RATE
    return rate if math.isfinite(rate) and rate > 0 else _DEFAULT_COMPILE_RATE


def _run_compiler(cmd: list[str], name: str, estimate: float) -> None:
    """Run the compiler, calling the compile watch while it works; raise CalledProcessError."""
    t0 = time.perf_counter()
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as proc:
        while True:
            try:
                out, err = proc.communicate(timeout=0.25)
                break
            except subprocess.TimeoutExpired:
                if _watch is not None:
                    _watch(name, time.perf_counter() - t0, estimate)
    if proc.returncode:
        raise subprocess.CalledProcessError(proc.returncode, cmd, out, err)


def _build_into_cache(so: Path, name: str, generate: Callable[[Path, Path], tuple[list[str], int]],
                      *, announce: bool) -> None:
    """Build the shared library ``so`` in a temporary folder of the cache and move it in place
    atomically (a concurrent start sees all or nothing). ``generate(tmp, out)`` writes the C
    sources into ``tmp`` and returns the compiler command that builds ``out`` and the size of
    C it compiles (for the expected time). ``announce``: say a long compile in the log, with its
    expected time, and record the compile rate. Raises OSError / CalledProcessError."""
    d = so.parent
    d.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=d) as tmp:
        out = Path(tmp) / so.name
        cmd, size = generate(Path(tmp), out)
        estimate = size / _compile_rate(d)
        if announce:
            log.log(logging.INFO if estimate >= 0.5 else logging.DEBUG,
                    "compiling the controller for this vehicle (first run, about %.0f s): %s, "
                    "%d kB of C, cached in %s", max(estimate, 1.0), name, size // 1000, d)
        t_cc = time.perf_counter()
        _run_compiler(cmd, name, estimate)
        took = time.perf_counter() - t_cc
        os.replace(out, so)
        if announce and took > 0.05:
            (d / _RATE_FILE).write_text(f"{size / took:.0f}\n")


def compiled(fn: ca.Function, *, flags: tuple[str, ...] = ("-O1",),
             compiler: str | None = None) -> tuple[ca.Function, dict]:
    """``fn`` as C compiled with the system compiler, cached under a key of its serialised
    graph (model + config), the CasADi version and the flags; reused on later starts.

    A compile (a first run for this vehicle and config) is announced with its expected time;
    :func:`compile_watch` follows it. With no compiler (or a failed compile) the interpreted
    ``fn`` is returned and one warning logged. Returns (function, info) with
    info = {"compiled", "cached", "compile_s", "path"}.
    """
    fns, info = compiled_set(fn.name(), [fn], flags=flags, compiler=compiler)
    return fns[fn.name()], info


def compiled_set(name: str, fns: list[ca.Function], *, flags: tuple[str, ...] = ("-O1",),
                 compiler: str | None = None) -> tuple[dict[str, ca.Function], dict]:
    """:func:`compiled` for several functions in one library (one C file: the functions they
    call are generated and compiled once), by name. Returns ({name: function}, info)."""
    global _warned_no_compiler
    cc = compiler or os.environ.get("CC") or "gcc"
    key = hashlib.sha256("\n".join([f.serialize() for f in fns] + [ca.__version__, cc,
                                                                    " ".join(flags)])
                         .encode()).hexdigest()[:20]
    d = cache_dir()
    so = d / f"{name}_{key}.so"
    info = {"compiled": False, "cached": False, "compile_s": 0.0, "path": str(so)}

    def external() -> dict[str, ca.Function]:
        return {f.name(): ca.external(f.name(), str(so)) for f in fns}

    if so.exists():
        info.update(compiled=True, cached=True)
        return external(), info
    if shutil.which(cc) is None:
        if not _warned_no_compiler:
            log.warning("no C compiler %r found: the NMPC runs interpreted (slower); install gcc "
                        "for the compiled fast path", cc)
            _warned_no_compiler = True
        return {f.name(): f for f in fns}, info
    t0 = time.perf_counter()

    def generate(tmp: Path, out: Path) -> tuple[list[str], int]:
        src = f"{name}_{key}.c"
        cg = ca.CodeGenerator(src, {"with_header": False})
        for f in fns:
            cg.add(f)
        cg.generate(str(tmp) + os.sep)
        cmd = [cc, *flags, "-shared", "-fPIC", "-o", str(out), str(tmp / src), "-lm"]
        return cmd, (tmp / src).stat().st_size

    try:
        _build_into_cache(so, name, generate, announce=True)
    except (OSError, subprocess.CalledProcessError) as exc:
        msg = getattr(exc, "stderr", "") or str(exc)
        log.warning("compiling %s failed, running interpreted: %s", name,
                    msg.strip().splitlines()[-1] if msg.strip() else exc)
        return {f.name(): f for f in fns}, info
    info.update(compiled=True, compile_s=time.perf_counter() - t0)
    log.log(logging.INFO if info["compile_s"] >= 0.5 else logging.DEBUG,
            "compiled %s in %.1f s", name, info["compile_s"])
    return external(), info


def compiled_library(name: str, fns: list[ca.Function], source: str, *,
                     include_dirs: list[Path] | tuple = (), library_dirs: list[Path] | tuple = (),
                     libraries: list[str] | tuple = (), flags: tuple[str, ...] = ("-O2",),
                     compiler: str | None = None) -> tuple[Path | None, dict]:
    """A shared library of the generated C of ``fns`` and a hand-written C ``source`` that calls
    them (and other libraries: ``libraries`` found in ``library_dirs``, run path set to them),
    cached like :func:`compiled` under a key of the graphs, the source, the CasADi version, the
    paths and the flags. Returns (path of the library or None when it could not be built, info);
    the caller loads it (``ctypes``)."""
    cc = compiler or os.environ.get("CC") or "gcc"
    parts = [f.serialize() for f in fns] + [source, ca.__version__, cc, " ".join(flags)]
    parts += [str(p) for p in (*include_dirs, *library_dirs)] + list(libraries)
    key = hashlib.sha256("\n".join(parts).encode()).hexdigest()[:20]
    d = cache_dir()
    so = d / f"{name}_{key}.so"
    info = {"compiled": False, "cached": False, "compile_s": 0.0, "path": str(so)}
    if so.exists():
        info.update(compiled=True, cached=True)
        return so, info
    if shutil.which(cc) is None:
        return None, info
    t0 = time.perf_counter()

    def generate(tmp: Path, out: Path) -> tuple[list[str], int]:
        gen = f"{name}_{key}_gen.c"
        cg = ca.CodeGenerator(gen, {"with_header": False})
        for f in fns:
            cg.add(f)
        cg.generate(str(tmp) + os.sep)
        shim = tmp / f"{name}_{key}_shim.c"
        shim.write_text(source)
        cmd = [cc, *flags, "-shared", "-fPIC", "-o", str(out), str(tmp / gen), str(shim)]
        cmd += [f"-I{p}" for p in include_dirs]
        cmd += [f"-L{p}" for p in library_dirs] + [f"-Wl,-rpath,{p}" for p in library_dirs]
        cmd += [f"-l{lib}" for lib in libraries] + ["-lm"]
        return cmd, (tmp / gen).stat().st_size + len(source)

    try:
        _build_into_cache(so, name, generate, announce=False)
    except (OSError, subprocess.CalledProcessError) as exc:
        msg = getattr(exc, "stderr", "") or str(exc)
        log.warning("compiling %s failed: %s", name,
                    msg.strip().splitlines()[-1] if msg.strip() else exc)
        return None, info
    info.update(compiled=True, compile_s=time.perf_counter() - t0)
    return so, info


class FastCall:
    """``fn`` evaluated through ``Function.buffer`` on preallocated numpy arrays, without the
    DM conversions of an ordinary call: fill ``args[i]`` in place (the input's nonzeros,
    column-major), call, read ``res[i]``. ``args`` may be replaced by :meth:`bind_arg` (e.g. by
    another FastCall's result array). Not reentrant: one evaluation at a time per instance.
    """

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        self.args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._buf, self._eval = fn.buffer()
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        # A conic's evaluation consumes its result pointers (CasADi 3.8.2: a second call with
        # the same binding leaves the outputs untouched), so a conic's results are bound per
        # call; any other function's (compiled or not) stay bound, bound once here.
        self._res_views = [(i, memoryview(a)) for i, a in enumerate(self.res)]
        self._rebind = fn.is_a("Conic", True)
        for i, v in self._res_views:
            self._buf.set_res(i, v)

    def bind_arg(self, i: int, a: np.ndarray) -> None:
        """Read input ``i`` from ``a`` (1-D float64, nnz_in(i) long, kept alive by this)."""
        if a.dtype != np.float64 or a.ndim != 1 or a.size != self.fn.nnz_in(i) \
                or not a.flags.c_contiguous:
            raise ValueError(f"{self.fn.name()} input {i}: needs a contiguous float64 vector "
                             f"of {self.fn.nnz_in(i)}")
        self.args[i] = a
        self._buf.set_arg(i, memoryview(a))

    def bind_res(self, i: int, a: np.ndarray) -> None:
        """Write output ``i`` into ``a`` (1-D float64 view or array, nnz_out(i) long)."""
        if a.dtype != np.float64 or a.ndim != 1 or a.size != self.fn.nnz_out(i) \
                or not a.flags.c_contiguous:
            raise ValueError(f"{self.fn.name()} output {i}: needs a contiguous float64 vector "
                             f"of {self.fn.nnz_out(i)}")
        self.res[i] = a
        self._res_views[i] = (i, memoryview(a))
        self._buf.set_res(i, self._res_views[i][1])

    def __call__(self) -> None:
        if self._rebind:
            buf = self._buf
            for i, v in self._res_views:
                buf.set_res(i, v)
        self._eval()

    def stats(self) -> dict:
        return self._buf.stats()
