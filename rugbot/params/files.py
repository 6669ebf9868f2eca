"""Params files as text: strict YAML, ``base:`` files merged underneath, dotted-key overrides, and
the one-line reason a file does not validate."""
from __future__ import annotations

import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any, get_args, get_origin

import yaml
from pydantic import ValidationError

from rugbot.params.base import PARAMS_DIR, PROFILES, REPO_ROOT, ParamsError


_BRANCH = re.compile(r"literal\[.*\]|constrained-\w+|int|str|float|bool|none")   # pydantic's tags of a union's branches


def _one_line(path: str, err: ValidationError, root) -> str:
    """One line: the file, the key path, what is wrong; an unknown key lists the keys its section allows
    (``root``: the top-level model the key path starts from)."""
    errors = err.errors()
    e = errors[0]
    # a value of a union (``cycle`` or an integer) fails once per branch, each loc ending in the branch's tag
    branch = lambda loc: tuple(str(p) for p in loc if not _BRANCH.fullmatch(str(p)))   # noqa: E731
    same = [x for x in errors if branch(x["loc"]) == branch(e["loc"])]
    loc = ".".join(branch(e["loc"])) or "(top level)"
    msg = e["msg"].removeprefix("Value error, ")
    if len(same) > 1 and len(branch(e["loc"])) < len(e["loc"]):
        msg = "; or ".join(x["msg"].removeprefix("Value error, ") for x in same)
        errors = [e] + [x for x in errors if x not in same]
    if e["type"] == "extra_forbidden":
        parent = e["loc"][:-1]
        model, entry = root, False
        for p in parent:
            if entry:                                         # the name of a mapping's entry: its model stays
                entry = False
                continue
            f = model.model_fields.get(str(p))
            ann = f.annotation if f is not None else None
            if get_origin(ann) is dict:                       # a mapping of named entries (sensitivity.variants)
                ann, entry = get_args(ann)[1], True
            model = ann if isinstance(ann, type) else None
            if model is None:
                break
        allowed = ", ".join(model.model_fields) if model is not None else "see rugbot/params/"
        msg = f"unknown key (allowed: {allowed})"
    elif e["type"] == "missing":
        msg = "required key is missing"
    else:
        got = e.get("input")
        if not isinstance(got, (dict, list)) and "got" not in msg:
            msg = f"{msg} (got {got!r})"
    extra = f" ({len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"{path}: {loc}: {msg}{extra}"


def apply_overrides(raw: dict, overrides: Mapping[str, Any]) -> dict:
    """``raw`` (a params mapping) with dotted keys set: ``{"windows.width": 7, "train.epochs": 4}``."""
    if not isinstance(overrides, Mapping):
        raise ParamsError(f"overrides: must be a mapping of dotted keys to values (got {type(overrides).__name__})")
    out = json.loads(json.dumps(raw, default=str))
    for key, value in overrides.items():
        parts = str(key).split(".")
        if not all(parts):
            raise ParamsError(f"overrides: {key!r}: not a dotted key like 'train.epochs'")
        node = out
        for i, part in enumerate(parts[:-1]):
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ParamsError(f"overrides: {key}: {'.'.join(parts[:i + 1])} is a value, not a section")
            node = nxt
        node[parts[-1]] = json.loads(json.dumps(value, default=str))
    return out


def _find(path_or_profile: str | Path, relative_to: Path | None = None, params_dir: Path = PARAMS_DIR) -> Path:
    """The file of a profile name (in ``params_dir``), a path (relative to ``relative_to``, the cwd or the repository)."""
    p = Path(path_or_profile)
    if str(path_or_profile) in PROFILES:
        return params_dir / f"{path_or_profile}.yaml"
    if not p.is_absolute() and relative_to is not None and (relative_to / p).exists():
        return relative_to / p
    if not p.is_absolute() and not p.exists() and (REPO_ROOT / p).exists():
        return REPO_ROOT / p          # a repository-relative path, from anywhere (sections run in notebooks/)
    return p


def _merge(base: dict, top: dict) -> dict:
    """``top`` over ``base``, section by section (a mapping merges, anything else replaces)."""
    out = dict(base)
    for k, v in top.items():
        out[k] = _merge(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out


class _StrictLoader(yaml.SafeLoader):
    """YAML for params files: a key given twice is an error (PyYAML keeps the last one silently),
    and ``1e-3`` is a float as in YAML 1.2 (PyYAML's YAML 1.1 rule wants ``1.0e-3``)."""


def _no_duplicates(loader, node, deep=False):
    seen = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"key {key!r} given twice (lines {seen[key] + 1} and {key_node.start_mark.line + 1})",
                key_node.start_mark)
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _no_duplicates)
_StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"), list("-+0123456789"))


def _read_raw(p: Path, name: str, seen: tuple = (), params_dir: Path = PARAMS_DIR, read: list | None = None) -> dict:
    """The file's mapping, with its ``base:`` (a profile or a file it states only differences
    from, e.g. ``quick.yaml``: ``base: paper``; a profile name is a file of ``params_dir``) merged
    underneath; one-line errors naming the file. Each file is appended to ``read`` as it is read."""
    if read is not None:
        read.append(p)
    try:
        raw = yaml.load(p.read_bytes().decode("utf-8-sig"), Loader=_StrictLoader)
    except IsADirectoryError:
        raise ParamsError(f"{name}: is a folder, not a params file") from None
    except (FileNotFoundError, NotADirectoryError):
        raise ParamsError(f"{name}: no such params file (profiles: {', '.join(PROFILES)})") from None
    except PermissionError:
        raise ParamsError(f"{name}: not readable (permission denied)") from None
    except UnicodeDecodeError as e:
        raise ParamsError(f"{name}: not a text (UTF-8) params file (byte {e.start}: {e.reason})") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark else ""
        raise ParamsError(f"{name}:{where}: not valid YAML ({getattr(e, 'problem', e)})") from None
    if not isinstance(raw, dict):
        raise ParamsError(f"{name}: (top level): must be a mapping of sections")
    if "base" not in raw:
        return raw
    base = raw.pop("base")
    if not isinstance(base, str) or not base:
        raise ParamsError(f"{name}: base: must be a profile name or a params file (got {base!r})")
    bp = _find(base, relative_to=p.parent, params_dir=params_dir)
    key = str(bp.resolve()) if bp.exists() else str(bp)
    if key in seen or str(p.resolve()) == key:
        raise ParamsError(f"{name}: base: {base} leads back to itself")
    if len(seen) >= 4:
        raise ParamsError(f"{name}: base: more than 4 levels of base files")
    return _merge(_read_raw(bp, f"{name}: base {base}", (*seen, str(p.resolve())), params_dir, read), raw)


def files_read(path: Path, params_dir: Path = PARAMS_DIR) -> list[Path] | None:
    """``path`` and the ``base:`` files under it, top first: the params files a run of ``path`` reads
    (:func:`_read_raw`'s chain, a profile name in a ``base:`` resolved in ``params_dir``). None when
    the chain does not load now (a file missing or unreadable, a base that leads back): then which
    files the run read is not known from the files as they are."""
    read: list[Path] = []
    try:
        _read_raw(path, str(path), params_dir=params_dir, read=read)
    except ParamsError:
        return None
    return read
