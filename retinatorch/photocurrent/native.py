r"""A C++ kernel for the exponential scheme on the CPU, built at first use (``PhotocurrentODE(compile=True)``).

The step is the one of :func:`retinatorch.photocurrent.solvers._advance` (the same equations, constants and
PDE-change check); what differs is the loop: each call takes a block of 256 cones through every time step
with the state in L1-sized arrays, so no intermediate goes to memory (the ``torch.compile`` d chunk stores
and reloads about fifteen full-length intermediates every 8 steps), and each step of a block runs as four
short vectorised loops (the source's header says why). On the 2-core CPU this project is measured on, whole
``forward`` calls on 50,000 cones × 1 s take 1.6–2.4× less time than with the compiled chunk and 5.5–10×
less than eager, float32 and float64 (``benchmarks/photocurrent.py --speed-only``).
Differences from the torch path: a cone whose PDE activity changes too fast within a step has that step
redone with its own substep count (the torch path redoes the step of every cone with the largest count), so
each cone's result is independent of the others; exp is our own (a table and a polynomial on AVX2, 1.3 ulp;
a polynomial elsewhere, 2.2 ulp). Results agree with the torch path to within 1e-9 pA in float64 (measured
4e-13 pA; tested, for the AVX2 and the portable build).

It serves inference only (no autograd: a gradient runs the torch path) on CPU tensors in float32 or float64
with one substep per input step and integer Hill exponents. The source (``exponential_kernel.cpp``, no
torch headers) is compiled once per source, flags and exponents with the system C++ compiler (``$CXX``, or
``c++``/``g++``/``clang++`` on the PATH) into ``$RETINATORCH_CACHE_DIR`` (default
``~/.cache/retinatorch``; a per-user temporary folder where that is not writable) and loaded with
:mod:`ctypes`; calls release the GIL, so cones are split over ``torch.get_num_threads()`` Python threads.
Where no compiler is found or the build fails, :func:`load_exponential_kernel` warns and returns None, and
the layer runs its torch path.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

import torch

__all__ = ["ExponentialKernel", "load_exponential_kernel", "kernel_cache_dir"]

_SOURCE = Path(__file__).with_name("exponential_kernel.cpp")
_VERSION = 4
_N_CONSTANTS = 20
_MIN_CONES_PER_THREAD = 2048   # below this one thread is faster than starting more


def kernel_cache_dir() -> Path:
    """Where built kernels are kept: ``$RETINATORCH_CACHE_DIR``, else ``$XDG_CACHE_HOME/retinatorch``, else
    ``~/.cache/retinatorch``."""
    if os.environ.get("RETINATORCH_CACHE_DIR"):
        return Path(os.environ["RETINATORCH_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "retinatorch"


def _compiler() -> str | None:
    cxx = os.environ.get("CXX")
    if cxx:
        return shutil.which(cxx) or cxx
    for name in ("c++", "g++", "clang++"):
        found = shutil.which(name)
        if found:
            return found
    return None


def _flags(h_exp: int, n_exp: int) -> list:
    flags = ["-O3", "-std=c++17", "-ffp-contract=fast", "-fno-trapping-math", "-fPIC", "-shared",
             f"-DHILL_H={h_exp}", f"-DHILL_N={n_exp}"]
    # -fno-trapping-math lets the compiler if-convert the selects (the loop is branch-free and vectorises);
    # nothing here reads floating-point exception flags. AVX2/FMA only where torch found them on this CPU.
    if platform.machine().lower() in ("x86_64", "amd64") and \
            torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512"):
        flags += ["-mavx2", "-mfma"]
    return flags


def _build(compiler: str, flags: list, target: Path) -> None:
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        proc = subprocess.run([compiler, *flags, str(_SOURCE), "-o", tmp], capture_output=True, text=True,
                              timeout=300)
        if proc.returncode != 0:
            raise RuntimeError(f"{compiler} exited with {proc.returncode}: {proc.stderr.strip()[-2000:]}")
        os.replace(tmp, target)        # atomic: concurrent builds of the same key are harmless
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


class ExponentialKernel:
    """The loaded kernel for one pair of Hill exponents; call it through :meth:`integrate`."""

    def __init__(self, path: Path):
        self.path = Path(path)
        lib = ctypes.CDLL(str(self.path))
        if lib.retinatorch_kernel_version() != _VERSION:
            raise RuntimeError(f"{self.path} is kernel version {lib.retinatorch_kernel_version()}, "
                               f"expected {_VERSION}")
        i64, ptr, f64 = ctypes.c_int64, ctypes.c_void_p, ctypes.c_double
        self._fns = {}
        for dtype, name in ((torch.float64, "retinatorch_exponential_f64"),
                            (torch.float32, "retinatorch_exponential_f32")):
            fn = getattr(lib, name)
            fn.argtypes = [i64, i64, ptr, i64, ptr, i64, ptr, i64, ptr, i64, ptr, i64, f64]
            fn.restype = ctypes.c_int64
            self._fns[dtype] = fn
        self._lib = lib

    def supports(self, rate: torch.Tensor) -> bool:
        return rate.device.type == "cpu" and rate.dtype in self._fns

    def integrate(self, state: torch.Tensor, rate_t: torch.Tensor, out: torch.Tensor, table: torch.Tensor,
                  max_change: float | None, threads: int | None = None) -> int:
        """Advance ``state (6, N)`` (r, P, Ca, Ca_slow, g, u; updated in place) through the ``T - 1`` steps of
        ``rate_t (T, N)`` (row ``k`` holds on step ``k``), writing the currents after each step to
        ``out[1:] (T, N)``; ``table (M, 20)`` float64 holds the step constants for 1 .. M substeps
        (:data:`retinatorch.photocurrent.solvers._CONSTANTS` order). Every tensor must be contiguous in
        its rows and of one dtype (``table`` float64); ``max_change`` None disables the substep check.
        Returns 0 where every rate it read (rows ``0 .. T-2``) is finite and non-negative, else a positive
        count (of threads that may have read one; a rate so large that the opsin state overflows counts too):
        the kernel checks the rates in its loop, so the caller need not scan the input first, and checks them
        itself only where this is non-zero."""
        fn = self._fns[rate_t.dtype]
        T, n = rate_t.shape
        for name, t, shape in (("state", state, (6, n)), ("out", out, (T, n))):
            if tuple(t.shape) != shape or t.dtype != rate_t.dtype or t.stride(-1) != 1:
                raise ValueError(f"{name} must be a {shape} {rate_t.dtype} tensor with unit column stride, got "
                                 f"{tuple(t.shape)} {t.dtype} strides {t.stride()}")
        if rate_t.stride(-1) != 1 and n > 1:
            raise ValueError(f"rate_t must have unit column stride, got strides {rate_t.stride()}")
        if table.dtype != torch.float64 or not table.is_contiguous() or table.shape[-1] != _N_CONSTANTS:
            raise ValueError(f"table must be a contiguous (M, {_N_CONSTANTS}) float64 tensor, got "
                             f"{tuple(table.shape)} {table.dtype}")
        if T < 2 or n == 0:
            return 0
        mc = -1.0 if max_change is None else float(max_change)
        args = (T - 1, rate_t.data_ptr(), rate_t.stride(0), out.data_ptr(), out.stride(0), state.data_ptr(),
                state.stride(0), table.data_ptr(), table.shape[0], mc)
        workers = max(1, min(threads or torch.get_num_threads(), n // _MIN_CONES_PER_THREAD))
        if workers == 1:
            return int(fn(0, n, None, *args))
        # the threads take blocks of 256 cones from a shared counter (a thread on a busy core takes fewer)
        next_block = ctypes.c_int64(0)
        errors, invalid = [], []

        def work():
            try:
                invalid.append(int(fn(0, n, ctypes.byref(next_block), *args)))   # ctypes releases the GIL
            except BaseException as e:  # pragma: no cover - ctypes raises only on argument conversion
                errors.append(e)

        pool = [threading.Thread(target=work) for _ in range(1, workers)]
        for t in pool:
            t.start()
        work()
        for t in pool:
            t.join()
        if errors:
            raise errors[0]
        return sum(invalid)


def load_exponential_kernel(h_exp: float, n_exp: float, *, warn: bool = True) -> ExponentialKernel | None:
    """Build (once per cache directory) and load the kernel for Hill exponents ``h_exp`` and ``n_exp``.

    Returns None (with a warning unless ``warn=False``) where the exponents are not small positive integers,
    no C++ compiler is found, or the build fails; the caller then runs the torch path.
    """
    def fail(why):
        if warn:
            warnings.warn(f"the native photocurrent kernel is unavailable ({why}); using the torch path",
                          RuntimeWarning, stacklevel=3)
        return None

    if not (float(h_exp).is_integer() and float(n_exp).is_integer() and 1 <= h_exp <= 8 and 1 <= n_exp <= 8):
        return fail(f"the Hill exponents must be integers in 1..8, got h={h_exp}, n={n_exp}")
    compiler = _compiler()
    if compiler is None:
        return fail("no C++ compiler: set CXX or install g++ or clang++")
    flags = _flags(int(h_exp), int(n_exp))
    key = hashlib.sha256("\0".join([_SOURCE.read_text(), compiler, *flags]).encode()).hexdigest()[:20]
    name = f"photocurrent_exponential_{key}.so"
    user = getattr(os, "getuid", lambda: "user")()
    # the cache directory, else (read-only home, say) a per-user folder in the system's temporary directory
    folders = (kernel_cache_dir(), Path(tempfile.gettempdir()) / f"retinatorch-{user}")
    for folder in folders:
        target = folder / name
        try:
            if not target.exists():
                try:
                    folder.mkdir(parents=True, exist_ok=True)
                except OSError:
                    continue
                if not os.access(folder, os.W_OK):
                    continue
                _build(compiler, flags, target)
            return ExponentialKernel(target)
        except (OSError, RuntimeError, subprocess.SubprocessError) as e:
            return fail(f"{type(e).__name__}: {e}")
    return fail(f"none of {[str(f) for f in folders]} is writable")
