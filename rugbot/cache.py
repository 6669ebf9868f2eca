"""Where things go: the cache (expensive, content-keyed intermediates) and the output folder.

* cache: ``RUGBOT_CACHE`` or ``<repo>/.cache``. Every entry is keyed by a hash of exactly the
  inputs it depends on, and written atomically (temp file in the same folder, then rename),
  so a killed run never leaves a half-written entry. A relative ``RUGBOT_CACHE`` or
  ``RUGBOT_OUT`` is taken from the repository root (one rule for both); one naming a file is
  refused in one line (:class:`PlaceError`).
* output: ``RUGBOT_OUT`` or ``<repo>/figures`` -- tables and figures. The quick profile and the
  tests write elsewhere, so they never overwrite the committed paper-profile figures.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
import time
from pathlib import Path

from rugbot.errors import RugbotError
from rugbot.params import REPO_ROOT

_UMASK = os.umask(0)
os.umask(_UMASK)


class PlaceError(RugbotError, OSError):
    """The cache or output folder cannot be used (``str()`` is one line naming it)."""


def _env_dir(var: str, default: Path) -> Path:
    """``$var`` as a folder -- relative to the repository root, as both RUGBOT_CACHE and RUGBOT_OUT are -- or ``default``."""
    v = os.environ.get(var)
    if v is None or not v.strip():
        return default
    d = Path(v).expanduser()
    return d if d.is_absolute() else REPO_ROOT / d


def _make(d: Path, what: str) -> Path:
    try:
        d.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise PlaceError(f"{what}: {d} exists and is not a folder") from None
    except OSError as e:
        raise PlaceError(f"{what}: cannot create {d} ({e.strerror or e})") from None
    if not d.is_dir():
        raise PlaceError(f"{what}: {d} exists and is not a folder")
    return d


def cache_dir(*parts: str) -> Path:
    """``RUGBOT_CACHE`` (relative paths from the repository root) or ``<repo>/.cache``, joined with ``parts``."""
    base = _env_dir("RUGBOT_CACHE", REPO_ROOT / ".cache")
    if base.exists() and not base.is_dir():
        raise PlaceError(f"cache (RUGBOT_CACHE): {base} exists and is not a folder")
    return _make(base.joinpath(*parts), "cache (RUGBOT_CACHE)")


def out_dir(profile=None) -> Path:
    """Output folder for tables and figures, for a :class:`rugbot.params.Params` (or a profile name).

    ``RUGBOT_OUT`` wins; otherwise ``params/paper.yaml`` as it stands writes to ``figures/`` and
    anything else to ``out/<run name>/`` (:attr:`rugbot.params.Params.run_name`: the profile, or
    profile-<params hash> for a copied file or overrides), so a quick or tweaked run never
    touches the committed figures.
    """
    if profile is not None and not isinstance(profile, str):
        profile = profile.run_name
    if os.environ.get("RUGBOT_OUT", "").strip():
        d = _env_dir("RUGBOT_OUT", REPO_ROOT / "figures")
    elif profile in (None, "paper"):
        d = REPO_ROOT / "figures"
    else:
        d = REPO_ROOT / "out" / profile
    return _make(d, "output folder (RUGBOT_OUT)" if os.environ.get("RUGBOT_OUT") else "output folder")


def rel(path: str | Path) -> str:
    """``path`` relative to the repository (``figures``, ``../../tmp/x``): what outputs print,
    so no machine's absolute path ends up in a committed notebook or manifest."""
    p = Path(path)
    if not p.is_absolute():
        return str(p)
    try:
        return str(p.resolve().relative_to(REPO_ROOT.resolve()))
    except ValueError:
        return os.path.relpath(p.resolve(), REPO_ROOT.resolve())


def check_output(out: str | Path, *inputs: str | Path | None, what: str = "output") -> Path:
    """``out`` as a Path, refused (ValueError, one line) when it is empty, a folder, or one of
    ``inputs`` -- the same file by path, symlink or hard link -- so no command overwrites what it reads."""
    if out is None or not str(out).strip():
        raise ValueError(f"{what}: empty path; name the file to write")
    out = Path(out)
    if out.is_dir():
        raise ValueError(f"{what}: {out} is a folder; name the file to write")
    for src in inputs:
        if src is None or not isinstance(src, (str, os.PathLike)):
            continue
        src = Path(src)
        same = out.resolve() == src.resolve()
        if not same and out.exists() and src.exists():
            try:
                same = os.path.samefile(out, src)
            except OSError:
                pass
        if same:
            raise ValueError(f"{what}: {out} is one of the inputs ({src}); writing it would destroy that input")
    return out


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path beside ``path``; on success rename it into place, else delete it.

    >>> with atomic_path("table.parquet") as tmp:
    ...     df.to_parquet(tmp)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_UMASK)   # mkstemp makes 0600; give the file the usual permissions
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_text(path: str | Path, text: str) -> Path:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)
    return Path(path)


def write_json(path: str | Path, obj) -> Path:
    return write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


# ------------------------------------------------------------------------------------------
# Data stages: which expensive intermediates a run generated and which it read back
# ------------------------------------------------------------------------------------------
STAGE_LOG_ENV = "RUGBOT_STAGE_LOG"   # set by the paper runner; every kernel it starts inherits it


@contextlib.contextmanager
def data_stage(name: str):
    """Time one data stage (``sim``, ``recordings``, ``vision embeddings``) and log it.

    Yields a dict; set ``["generated"] = True`` when the stage computed something instead of
    reading its cache. When ``RUGBOT_STAGE_LOG`` names a file, one JSON line is appended to it
    (``{"stage", "generated", "seconds"}``); :func:`stage_summary` folds the lines into the
    manifest's ``data`` field. Without it this only times.
    """
    rec = {"generated": False}
    t0 = time.perf_counter()
    yield rec
    path = os.environ.get(STAGE_LOG_ENV)
    if path:
        line = json.dumps({"stage": name, "generated": bool(rec["generated"]),
                           "seconds": round(time.perf_counter() - t0, 2)})
        with open(path, "a") as f:          # one short line per write: appends do not interleave
            f.write(line + "\n")


def stage_summary(path: str | Path, stages=("sim", "recordings", "vision embeddings")) -> tuple[dict, dict]:
    """``({stage: "generated" | "cached" | "not run"}, {stage: seconds})`` from a stage log.

    A stage is "generated" when any section generated it; its seconds are those of the calls
    that generated it (else of the cache reads). A malformed line is skipped, not fatal.
    """
    recs: dict[str, list[dict]] = {s: [] for s in stages}
    try:
        lines = Path(path).read_text().splitlines()
    except OSError:
        lines = []
    for line in lines:
        try:
            r = json.loads(line)
            recs.setdefault(str(r["stage"]), []).append({"generated": bool(r["generated"]), "seconds": float(r["seconds"])})
        except (ValueError, KeyError, TypeError):
            continue
    status, seconds = {}, {}
    for s, rs in recs.items():
        gen = [r for r in rs if r["generated"]]
        status[s] = "generated" if gen else ("cached" if rs else "not run")
        seconds[s] = round(sum(r["seconds"] for r in (gen or rs)), 1)
    return status, seconds


def file_sha256(path: str | Path, n: int | None = None) -> str:
    """SHA-256 of a file's bytes as hex, read in 1 MiB chunks; the first ``n`` hex digits when given.

    The package's one file hasher: seals (the whole digest), the cache keys of videos, boundary
    files and truth sidecars, and a run manifest's code files (16 digits) all come from here.
    """
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:n]


def seal_path(path: str | Path) -> Path:
    p = Path(path)
    return p.with_name(p.name + ".sha256")


def seal(path: str | Path) -> Path:
    """Record what the cache entry at ``path`` is: its name (the key) and the SHA-256 and size of
    its bytes, in ``<path>.sha256`` (written atomically, after the entry)."""
    path = Path(path)
    return write_json(seal_path(path), {"name": path.name, "sha256": file_sha256(path), "bytes": path.stat().st_size})


def check_sealed(path: str | Path, what: str) -> bool:
    """True when ``path`` exists and is what its seal says; a missing, unsealed, altered or
    misplaced entry is moved aside (with its seal) with a one-line warning, and False returned,
    so the caller makes it again -- a broken entry is never used."""
    path = Path(path)
    if not path.exists():
        return False
    why = None
    try:
        s = json.loads(seal_path(path).read_text())
        if s.get("name") != path.name:
            why = f"sealed as {s.get('name')!r} (copied onto another entry's name?)"
        elif s.get("bytes") != path.stat().st_size or s.get("sha256") != file_sha256(path):
            why = "checksum mismatch (changed or cut short after it was written)"
    except FileNotFoundError:
        why = "no seal (written by an older version, or its writer was killed)"
    except (OSError, ValueError, AttributeError) as e:
        why = f"unreadable seal ({type(e).__name__})"
    if why is None:
        return True
    quarantine(path, what, why)
    return False


def quarantine(path: str | Path, what: str, why: str) -> None:
    """Move a bad cache entry (and its seal) aside as ``.bad-<time>`` -- never used again, kept for a
    look -- and say so in one warning line; the caller then makes the entry again."""
    import logging
    path = Path(path)
    stamp = time.strftime("%Y%m%dT%H%M%S")
    for f in (path, seal_path(path)):
        try:
            os.replace(f, f.with_name(f.name + f".bad-{stamp}"))
        except OSError:
            pass
    logging.getLogger("rugbot.cache").warning("%s: %s: %s; moved aside, it is recomputed", what, path, why)


def read_parquet_checked(path: str | Path, what: str):
    """A sealed cached Parquet table, or None when it is missing, unsealed, altered or unreadable
    (then moved aside with a one-line warning, so the caller makes it again)."""
    import pandas as pd
    path = Path(path)
    if not check_sealed(path, what):
        return None
    try:
        return pd.read_parquet(path)
    except Exception as e:  # ArrowInvalid, OSError, ...: the entry is unusable whatever the cause
        quarantine(path, what, f"unreadable ({type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''})")
        return None
