"""Strict reading of TOML tables: unknown keys, wrong types and missing keys become one error
line naming the file, the key and what was expected."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

from .errors import HippolocError

_MISSING = object()


class ConfigValueError(ValueError):
    """Raised by dataclass validation; ``key`` is the dotted key the problem belongs to."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(f"{key}: {message}")


# Bounds checked before the TOML reader runs (issue 32: a key of 100,000 dotted parts took
# over 90 s; the reader is quadratic in them). hippoloc's largest files are sweep plans and
# missions of some hundred kilobytes; its deepest keys have four parts.
TOML_MAX_BYTES = 16 * 2 ** 20
TOML_MAX_KEY_PARTS = 32


def _key_parts_problem(text: str) -> str | None:
    """The first line whose key (before its '=', or a [table] header) has more than
    TOML_MAX_KEY_PARTS dotted parts; lines inside a multi-line string are skipped. A scan of
    the lines, not a parse: a quoted key with dots in it counts each dot (no hippoloc file
    has one)."""
    inside = None                         # the quotes of a multi-line string being read
    for n, line in enumerate(text.splitlines(), 1):
        if inside is not None:
            if inside in line:
                inside = None
            continue
        s = line.lstrip()
        if not s or s.startswith("#"):
            continue
        head, _, rest = s.partition("=") if not s.startswith("[") else (s.split("]", 1)[0], "", "")
        if head.count(".") >= TOML_MAX_KEY_PARTS:
            return f"line {n}: a key of {head.count('.') + 1} dotted parts (at most {TOML_MAX_KEY_PARTS})"
        for quotes in ('"""', "'''"):
            if rest.count(quotes) % 2 == 1:
                inside = quotes
    return None


def load_toml(path: str | Path, what: str = "file") -> dict:
    path = Path(path)
    if not path.is_file():
        raise HippolocError(f"{what} not found", path)
    try:
        with open(path, "rb") as f:
            data = f.read(TOML_MAX_BYTES + 1)
        if len(data) > TOML_MAX_BYTES:
            raise HippolocError(f"not a {what} hippoloc reads: larger than {TOML_MAX_BYTES:,} bytes", path)
        text = data.decode("utf-8")
        problem = _key_parts_problem(text)
        if problem is not None:
            raise HippolocError(f"not a {what} hippoloc reads: {problem}", path)
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise HippolocError(f"not valid TOML: {exc}", path) from None
    except UnicodeDecodeError:
        raise HippolocError("not valid TOML: not UTF-8 text", path) from None
    except RecursionError:
        raise HippolocError("not valid TOML: nested too deeply", path) from None
    except (IsADirectoryError, PermissionError) as exc:
        raise HippolocError(f"cannot read {what}: {exc.strerror}", path) from None


class TableReader:
    """Reads one TOML table, remembering which keys were used so that leftovers are errors."""

    def __init__(self, data: dict, file: Path, where: str = ""):
        if not isinstance(data, dict):
            raise HippolocError(f"{where or 'top level'}: expected a table", file)
        self.data = data
        self.file = Path(file)
        self.where = where
        self._used: set[str] = set()

    def key(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def error(self, key: str, message: str) -> HippolocError:
        return HippolocError(f"{self.key(key)}: {message}", self.file)

    def has(self, key: str) -> bool:
        return key in self.data

    def get(self, key: str, kind: str, default: Any = _MISSING) -> Any:
        """Return ``data[key]`` checked against ``kind``.

        kinds: 'float' (int accepted, finite), 'int', 'str', 'bool', 'vec3' (3 finite numbers),
        'vec2', 'strlist', 'floatlist'.
        """
        self._used.add(key)
        if key not in self.data:
            if default is _MISSING:
                raise self.error(key, "missing (required)")
            return default
        value = self.data[key]
        return _check(value, kind, lambda msg: self.error(key, msg))

    def number(self, key: str, lo: float, hi: float, default: Any = _MISSING, unit: str = "",
               lo_open: bool = False) -> float:
        """A finite number within [lo, hi] (``lo_open``: (lo, hi]), else one error naming the
        key and the range."""
        value = self.get(key, "float", default)
        if value is None:
            return value
        if (value <= lo if lo_open else value < lo) or value > hi:
            u = f" {unit}" if unit else ""
            bound = f"> {lo:g} and <= {hi:g}" if lo_open else f"from {lo:g} to {hi:g}"
            raise self.error(key, f"must be {bound}{u}, got {value:g}")
        return value

    def existing_path(self, key: str) -> Path:
        """``data[key]``, a path relative to this file's folder, which must exist."""
        rel = self.get(key, "str")
        if not rel.strip() or "\x00" in rel:
            raise self.error(key, "expected a file name, got an empty or NUL-containing string")
        path = self.file.parent / rel
        try:
            exists = path.exists()
        except OSError as exc:        # e.g. a name longer than the file system allows
            raise self.error(key, f"names an impossible path ({exc.strerror})") from None
        if not exists:
            raise self.error(key, f"names {rel!r}, which does not exist in {self.file.parent}")
        return path

    def check_version(self, expected: int) -> None:
        """The file's ``format_version`` must be ``expected``."""
        version = self.get("format_version", "int")
        if version != expected:
            raise self.error("format_version", f"version {version} is not supported (expected {expected})")

    def table(self, key: str, required: bool = True) -> TableReader | None:
        self._used.add(key)
        if key not in self.data:
            if required:
                raise self.error(key, "missing table (required)")
            return None
        if not isinstance(self.data[key], dict):
            raise self.error(key, f"expected a table, got {_typename(self.data[key])}")
        return TableReader(self.data[key], self.file, self.key(key))

    def tables(self, key: str, required: bool = True) -> list[TableReader]:
        self._used.add(key)
        if key not in self.data:
            if required:
                raise self.error(key, "missing array of tables (required)")
            return []
        value = self.data[key]
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.error(key, f"expected an array of tables ([[{self.key(key)}]])")
        return [TableReader(v, self.file, f"{self.key(key)}[{i}]") for i, v in enumerate(value)]

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self._used)
        if unknown:
            raise self.error(unknown[0], "unknown key" + (
                f" (also unknown: {', '.join(unknown[1:])})" if len(unknown) > 1 else ""))


def _typename(v: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "an array", dict: "a table"}.get(type(v), type(v).__name__)


def _check(value: Any, kind: str, err) -> Any:
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise err(f"expected a number, got {_typename(value)}")
        if not math.isfinite(value):
            raise err("expected a finite number")
        return float(value)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise err(f"expected an integer, got {_typename(value)}")
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise err(f"expected a string, got {_typename(value)}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise err(f"expected true or false, got {_typename(value)}")
        return value
    if kind in ("vec3", "vec2"):
        n = int(kind[-1])
        if not isinstance(value, list) or len(value) != n:
            raise err(f"expected an array of {n} numbers")
        return tuple(_check(v, "float", err) for v in value)
    if kind == "strlist":
        if not isinstance(value, list):
            raise err(f"expected an array of strings, got {_typename(value)}")
        return tuple(_check(v, "str", err) for v in value)
    if kind == "floatlist":
        if not isinstance(value, list):
            raise err(f"expected an array of numbers, got {_typename(value)}")
        return tuple(_check(v, "float", err) for v in value)
    raise AssertionError(kind)
