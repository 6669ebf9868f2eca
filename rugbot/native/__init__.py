"""Small C kernels the training engine can use, compiled on first use with the system's C compiler.

:func:`library` compiles :data:`SOURCES` (``dropout.c``, ``lstm.c``, ``attention.c``, with the headers
``bf16.h``, ``exp.h``, ``splitmix.h``)
with ``cc -O3 -march=native`` into one shared object in the cache (``RUGBOT_CACHE/native``),
keyed by a hash of the sources, the compiler's version and the CPU's flags, so a changed source
or another machine gets its own build. The shared object is written under a temporary name and
renamed into place (a killed build leaves nothing), built once when several processes ask at
once (an ``flock`` on a lock file beside it), and loaded with :mod:`ctypes`: no torch
headers, no build tools beyond a C compiler.

Who calls them: ``dropout_masks="fused"`` (:mod:`rugbot.engine.dropout`) draws, applies and (in
backward) recomputes each dropout mask in one pass; ``lstm_kernel="fused"``
(:mod:`rugbot.engine.lstm`) runs the LSTM's cells, one time step a call; ``attention="fused"``
(:mod:`rugbot.engine.attention`) runs the attention core, one call a direction. Why each exists and
what it measured: ``docs/engine.md``.
"""
from __future__ import annotations

import ctypes
import fcntl
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path

HERE = Path(__file__).parent
SOURCES = (HERE / "dropout.c", HERE / "lstm.c", HERE / "attention.c")
HEADERS = (HERE / "bf16.h", HERE / "exp.h", HERE / "splitmix.h")


class NativeUnavailable(RuntimeError):
    """The C kernels cannot be built here (no C compiler, or it failed)."""


def _compiler() -> str:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise NativeUnavailable("no C compiler (cc/gcc) on PATH; install one or set train.dropout_masks: packed")
    return cc


def _cpu_flags() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("flags"):
                return line
    except OSError:
        pass
    return platform.processor()


def reset() -> None:
    """Forget the loaded library or the remembered failure (tests change CC / SOURCES / the cache)."""
    _build.cache_clear()


def library() -> ctypes.CDLL:
    """The compiled kernels (built once per source, compiler and CPU; then read from the cache).

    A failure is remembered for the process like a success: the engine asks on every head split
    and dropout call, and a missing or broken compiler must not be run again each time (with a
    ``CC`` that fails, 100 head copies ran the compiler 200 times before, 2 times now)."""
    lib = _build()
    if isinstance(lib, NativeUnavailable):
        raise lib
    return lib


@lru_cache(maxsize=1)
def _build() -> ctypes.CDLL | NativeUnavailable:
    """The loaded library, or the reason it cannot be built (returned, so the cache keeps it)."""
    try:
        return _compile_and_load()
    except NativeUnavailable as e:
        return e


def _compile_and_load() -> ctypes.CDLL:
    from rugbot.cache import cache_dir
    cc = _compiler()
    src = b"".join(f.name.encode() + b"\0" + f.read_bytes() for f in (*SOURCES, *HEADERS) if f.exists())
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError) as e:
        raise NativeUnavailable(f"C compiler {cc}: {e}") from None
    key = hashlib.sha256(src + version.encode() + _cpu_flags().encode()).hexdigest()[:16]
    global _BUILD_KEY
    _BUILD_KEY = key
    out = cache_dir("native") / f"kernels-{key}.so"
    if not out.exists():
        with _build_lock(out):             # processes asking at once: one compiles, the others wait and load
            if not out.exists():
                _compile(cc, out)
    try:
        lib = ctypes.CDLL(str(out))
    except OSError as e:
        raise NativeUnavailable(f"{out.name}: cannot load: {e}") from None
    P, I64, U64, U32, F32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_uint64, ctypes.c_uint32, ctypes.c_float
    for suf in ("f32", "bf16"):
        getattr(lib, f"rb_dropout_{suf}").argtypes = [P, P, I64, U64, U32, F32]
        getattr(lib, f"rb_dropout_add_{suf}").argtypes = [P, P, P, I64, U64, U32, F32]
        getattr(lib, f"rb_relu_dropout_{suf}").argtypes = [P, P, I64, U64, U32, F32]
        getattr(lib, f"rb_relu_dropout_bwd_{suf}").argtypes = [P, P, P, I64, F32]
        getattr(lib, f"rb_lstm_fwd_{suf}").argtypes = [P, P, P, P, P, P, P, I64, I64]
        getattr(lib, f"rb_lstm_bwd_{suf}").argtypes = [P, P, P, P, P, P, P, P, I64, I64]
        for name in ("dropout", "dropout_add", "relu_dropout", "relu_dropout_bwd", "lstm_fwd", "lstm_bwd"):
            getattr(lib, f"rb_{name}_{suf}").restype = None
        layout = [P, P, P, I64, I64, I64, I64]                # q, k, v and their strides
        shape = [I64, I64, I64, I64, I64, F32, U64, U32, F32]  # B, Tq, Tk, H, dh, scale, seed, thresh, dscale
        getattr(lib, f"rb_attn_fwd_{suf}").argtypes = layout + [P, P] + shape
        getattr(lib, f"rb_attn_bwd_{suf}").argtypes = layout + [P, P, P, P, P] + shape
        getattr(lib, f"rb_attn_fwd_{suf}").restype = getattr(lib, f"rb_attn_bwd_{suf}").restype = ctypes.c_int
    lib.rb_keep_mask.argtypes, lib.rb_keep_mask.restype = [P, I64, U64, U32], None
    for name in ("rb_gather_blocks", "rb_scatter_blocks"):
        getattr(lib, name).argtypes, getattr(lib, name).restype = [P, P, P, P, I64], None
    return lib


def _compile(cc: str, out: Path) -> None:
    """Compile :data:`SOURCES` into ``out``, written under a temporary name and renamed into place."""
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=".kernels-", suffix=".so")
    os.close(fd)
    try:
        r = subprocess.run([cc, "-O3", "-march=native", "-shared", "-fPIC", "-o", tmp, *map(str, SOURCES)],
                           capture_output=True, text=True, timeout=120)
        if r.returncode != 0:
            lines = r.stderr.strip().splitlines()
            msg = next((ln for ln in lines if "error" in ln), lines[-1] if lines else "(no message)")
            raise NativeUnavailable(f"{'/'.join(f.name for f in SOURCES)}: {cc} failed: {msg}")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextmanager
def _build_lock(out: Path):
    """An exclusive ``flock`` on ``out``'s lock file while one process builds it. The kernel drops
    the lock when its holder exits, so a killed build never blocks the next one; where the cache's
    file system refuses locks, each process builds on its own as before (the rename keeps that safe)."""
    try:
        f = open(out.with_suffix(".lock"), "a")
    except OSError:
        yield
        return
    with f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX)
        except OSError:
            pass
        yield


_BUILD_KEY: str | None = None


def build_key() -> str | None:
    """The loaded kernels' build key (a hash of the sources, the compiler's version and the CPU's
    flags: the shared object's name), or None when they cannot be built here."""
    return _BUILD_KEY if available() else None


def why_unavailable() -> str | None:
    """None when the kernels build and load on this machine, else the one-line reason."""
    try:
        library()
        return None
    except NativeUnavailable as e:
        return str(e)


def available() -> bool:
    """True when the kernels build and load on this machine."""
    return why_unavailable() is None


def _blocks(view):
    """(sizes, byte strides) of ``view``'s leading dims padded to four, or None when its last dim
    is not contiguous or it has more than four leading dims (then torch copies)."""
    if view.dim() < 2 or view.dim() > 5 or view.stride(-1) != 1:
        return None
    es = view.element_size()
    lead = [(n, st * es) for n, st in zip(view.shape[:-1], view.stride()[:-1])]
    lead = [(1, 0)] * (4 - len(lead)) + lead
    return [n for n, _ in lead], [st for _, st in lead]


def _arr(v):
    return (ctypes.c_int64 * 4)(*v)


def contiguous_copy(view):
    """``view.contiguous()`` as a fresh tensor, block by block in C when the kernels are here
    (the same bytes either way)."""
    import torch
    b = _blocks(view) if view.device.type == "cpu" else None
    if b is None or not available() or view.numel() == 0:
        return view.contiguous() if not view.is_contiguous() else view.clone()
    out = torch.empty(view.shape, dtype=view.dtype)
    library().rb_gather_blocks(view.data_ptr(), out.data_ptr(), _arr(b[0]), _arr(b[1]), view.shape[-1] * view.element_size())
    return out


def copy_into(dst, src) -> None:
    """``dst.copy_(src)`` for a contiguous ``src`` of ``dst``'s shape and dtype, in C when it can."""
    b = _blocks(dst) if dst.device.type == "cpu" else None
    if b is None or not available() or not src.is_contiguous() or src.dtype != dst.dtype or src.shape != dst.shape:
        dst.copy_(src)
        return
    library().rb_scatter_blocks(src.data_ptr(), dst.data_ptr(), _arr(b[0]), _arr(b[1]), dst.shape[-1] * dst.element_size())
