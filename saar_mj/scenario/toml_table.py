"""Reading a TOML file field by field: each reader checks one value's type and range and raises
SceneError naming the file and the dotted field."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SceneError


def read_toml(path: Path, what: str) -> dict:
    """The TOML file at ``path``; SceneError (field '<file>') when it is missing or not valid TOML."""
    if not path.is_file():
        raise SceneError(path, "<file>", f"no such {what} file")
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(path, "<file>", f"not valid TOML: {exc}") from None


class TomlTable:
    """A TOML table that knows its file and dotted location; its readers raise SceneError naming both."""

    def __init__(self, path: Path | None, where: str, data: Any):
        self.path = path
        self.where = where
        if not isinstance(data, dict):
            raise SceneError(path, where or "<root>", f"must be a table, got {type(data).__name__}")
        self.data = data

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def error(self, key: str, message: str) -> SceneError:
        return SceneError(self.path, self._name(key), message)

    def check_keys(self, allowed: set[str]) -> None:
        unknown = sorted(set(self.data) - allowed)
        if unknown:
            raise self.error(unknown[0], f"unknown key; allowed keys here: {', '.join(sorted(allowed))}")

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...) -> Any:
        if key not in self.data:
            if default is ...:
                raise self.error(key, "missing required key")
            return default
        return self.data[key]

    def table(self, key: str, required: bool = True) -> "TomlTable":
        if key not in self.data:
            if required:
                raise self.error(key, "missing required table")
            return TomlTable(self.path, self._name(key), {})
        return TomlTable(self.path, self._name(key), self.data[key])

    def tables(self, key: str) -> list["TomlTable"]:
        value = self.raw(key)
        if not isinstance(value, list) or not value:
            raise self.error(key, "must be a non-empty array of tables ([[...]])")
        return [TomlTable(self.path, f"{self._name(key)}[{k}]", v) for k, v in enumerate(value)]

    def number(self, key: str, default: Any = ..., *, positive: bool = False, nonneg: bool = False) -> float:
        return self._number(key, self.raw(key, default), positive=positive, nonneg=nonneg)

    def _number(self, key: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise self.error(key, f"must be finite, got {value}")
        if positive and value <= 0:
            raise self.error(key, f"must be positive, got {value}")
        if nonneg and value < 0:
            raise self.error(key, f"must be non-negative, got {value}")
        return value

    def integer(self, key: str, default: Any = ..., *, minimum: int | None = None) -> int:
        """A TOML integer (not a float, not a bool), at least ``minimum``."""
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"must be an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.error(key, f"must be at least {minimum}, got {value}")
        return value

    def boolean(self, key: str, default: Any = ...) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f"must be true or false, got {value!r}")
        return value

    def interval(self, key: str, default: Any = ..., *, positive: bool = False,
                 nonneg: bool = False) -> tuple[float, float]:
        """``[low, high]``, or one number for low = high; ``positive``/``nonneg`` bound low."""
        value = self.raw(key, default)
        if isinstance(value, list):
            if len(value) != 2:
                raise self.error(key, f"must be [low, high] or one number, got a list of {len(value)}")
            low, high = (self._number(key, v) for v in value)
        else:
            low = high = self._number(key, value)
        if low > high:
            raise self.error(key, f"low must not exceed high, got [{low}, {high}]")
        if (positive and low <= 0) or (nonneg and low < 0):
            raise self.error(key, f"every value must be {'>' if positive else '>='} 0, got low = {low}")
        return low, high

    def string(self, key: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str):
            raise self.error(key, f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(key, f"must be one of {', '.join(choices)}; got {value!r}")
        return value

    def array(self, key: str, shape: tuple[int | None, ...], default: Any = ...) -> np.ndarray:
        value = self.raw(key, default)
        return _as_array(value, shape, lambda msg: self.error(key, msg))


def _as_array(value: Any, shape: tuple[int | None, ...], err) -> np.ndarray:
    def check_numbers(v: Any, depth: int) -> None:
        if depth == len(shape):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise err(f"entries must be numbers, got {v!r}")
            return
        if not isinstance(v, list):
            raise err(f"must be a {len(shape)}-d array of numbers, got {v!r}")
        for item in v:
            check_numbers(item, depth + 1)

    check_numbers(value, 0)
    try:
        arr = np.array(value, dtype=float)
    except ValueError:
        raise err("rows have unequal lengths") from None
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "x".join("?" if s is None else str(s) for s in shape)
        got = "x".join(str(a) for a in arr.shape) if arr.ndim else "scalar"
        raise err(f"must have shape {want}, got {got}")
    if not np.all(np.isfinite(arr)):
        raise err("entries must be finite (no NaN or inf)")
    return arr
