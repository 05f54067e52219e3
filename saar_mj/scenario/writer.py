"""Writing a scene file: the TOML text of a TOML-shaped scene dict (inline arrays, read back and
compared with tomllib) and an atomic write that never replaces a file unless asked."""

from __future__ import annotations

import json
import math
import os
import re
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError


def dumps_scene(scene: dict) -> str:
    """The scene as TOML text, behind a two-line header comment.

    Arrays are written inline (a matrix one row per line when long), so that a 100-follower
    scene stays readable; the text is read back with tomllib and must give ``scene`` again.
    """
    header = f"# {scene['scene'].get('description', 'generated scene')}\n# See saar_mj/generate.py for the design.\n"
    body = []
    for key, value in scene.items():
        if isinstance(value, dict):
            body.append(f"\n[{_toml_key(key)}]\n" + "".join(_toml_pairs(value)))
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            body.extend(f"\n[[{_toml_key(key)}]]\n" + "".join(_toml_pairs(v)) for v in value)
        else:
            body.insert(0, "".join(_toml_pairs({key: value})))
    text = header + "".join(body)
    if tomllib.loads(text) != scene:  # cannot happen for the types generate_scene writes
        raise RuntimeError("the TOML writer did not reproduce the scene")
    return text


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key, ensure_ascii=False)


def _toml_pairs(table: dict) -> list[str]:
    return [f"{_toml_key(k)} = {_toml_value(v)}\n" for k, v in table.items()]


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        if not math.isfinite(v):
            raise ValueError(f"non-finite number {v!r} in a scene")
        return repr(float(v))
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a valid TOML basic string
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }" if v else "{}"
    if isinstance(v, (list, tuple)):
        items = [_toml_value(x) for x in v]
        inline = "[" + ", ".join(items) + "]"
        if len(inline) <= 100 or not all(isinstance(x, (list, tuple)) for x in v):
            return inline
        return "[\n" + "".join(f"    {item},\n" for item in items) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to a scene file")


def write_scene(scene: dict, path: str | Path, force: bool = False) -> Path:
    """Write ``scene`` to ``path`` atomically (a temporary file in the same folder, then a rename).

    An existing file is only replaced with ``force``; otherwise :class:`InputError` names it."""
    path = Path(path)
    text = dumps_scene(scene)
    if path.is_dir():
        raise InputError(f"--out {path}: is a folder, not a file")
    if not path.parent.is_dir():
        raise InputError(f"--out {path}: folder {path.parent} does not exist")
    if path.exists() and not force:
        raise InputError(f"--out {path}: file exists; pass --force to replace it")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        if force:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)  # atomic, and never clobbers a file that appeared meanwhile
            except FileExistsError:
                raise InputError(f"--out {path}: file exists; pass --force to replace it") from None
            except OSError:  # no hard links on this file system
                if path.exists():
                    raise InputError(f"--out {path}: file exists; pass --force to replace it") from None
                os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
