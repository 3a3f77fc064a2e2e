"""Type-checked reading of a parsed TOML table, with errors that name the file, the key and its line.

The TOML reader of :mod:`capctl.config.load` reads every key through :class:`Reader`: a wrong
type, an out-of-range value, an unknown key or a non-finite number raises
:class:`~capctl.errors.ConfigError` as ``<file>:<line>: <key path>: <what was expected>``.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

from capctl.errors import ConfigError

__all__ = ["Reader", "POS", "NONNEG", "UNIT"]

POS = lambda v: v > 0  # noqa: E731
NONNEG = lambda v: v >= 0  # noqa: E731
UNIT = lambda v: 0 < v <= 1  # noqa: E731


class Reader:
    """Type-checked access to a TOML table, with error messages that name file, key and line."""

    def __init__(self, path: Path, text: str) -> None:
        self.path = path
        self.lines = text.splitlines()

    def line_of(self, keypath: str) -> int | None:
        """Best-effort line number of a dotted key (``experiment[3].timesteps``)."""
        parts = keypath.split(".")
        start = 0
        header = None
        # find the table header: the longest prefix that appears as [a.b] or [[a]]
        m = re.match(r"(\w+)\[(\d+)\]", parts[0])
        if m:
            name, idx = m.group(1), int(m.group(2))
            count = -1
            for i, line in enumerate(self.lines):
                if line.strip() == f"[[{name}]]":
                    count += 1
                    if count == idx:
                        start, header = i, name
                        break
            rest = parts[1:]
        else:
            for k in range(len(parts), 0, -1):
                h = "[" + ".".join(parts[:k]) + "]"
                for i, line in enumerate(self.lines):
                    if line.strip().startswith(h):
                        start, header = i, h
                        break
                if header:
                    rest = parts[k:]
                    break
            else:
                rest = parts
        if not rest:
            return start + 1 if header else None
        key = rest[-1]
        for i in range(start + (1 if header else 0), len(self.lines)):
            s = self.lines[i].strip()
            if header and i > start and s.startswith("["):
                break
            if re.match(rf"{re.escape(key)}\s*=", s):
                return i + 1
        return start + 1 if header else None

    def fail(self, keypath: str, msg: str) -> ConfigError:
        line = self.line_of(keypath) if keypath else None
        where = f"{self.path}" + (f":{line}" if line else "")
        return ConfigError(f"{where}: {keypath + ': ' if keypath else ''}{msg}")

    def table(self, obj: Any, keypath: str) -> dict:
        if not isinstance(obj, dict):
            raise self.fail(keypath, f"expected a table, got {type(obj).__name__}")
        return obj

    def unknown(self, obj: dict, allowed: set[str], keypath: str) -> None:
        bad = sorted(set(obj) - allowed)
        if bad:
            sub = f"{keypath}.{bad[0]}" if keypath else bad[0]
            raise self.fail(sub, f"unknown key {bad[0]!r}; allowed: {', '.join(sorted(allowed))}")

    def get(self, obj: dict, key: str, typ: Any, keypath: str, default: Any = ..., check=None,
            expect: str = "") -> Any:
        kp = f"{keypath}.{key}" if keypath else key
        if key not in obj:
            if default is ...:
                raise self.fail(keypath or key, f"missing required key {key!r}")
            return default
        v = obj[key]
        ok = isinstance(v, typ) and not (isinstance(v, bool) and typ in (int, float, (int, float)))
        if typ is float and isinstance(v, int) and not isinstance(v, bool):
            v, ok = float(v), True
        if not ok:
            raise self.fail(kp, f"expected {expect or _tname(typ)}, got {v!r}")
        if _has_nonfinite(v):  # TOML reads inf and nan: no setting of capctl's means either
            raise self.fail(kp, f"expected {expect or 'a finite number'}, got {v!r} (inf and nan are not allowed)")
        if check is not None and not check(v):
            raise self.fail(kp, f"expected {expect}, got {v!r}")
        return v

    def vec3(self, obj: dict, key: str, keypath: str, default: Any = ...) -> tuple[float, float, float]:
        v = self.get(obj, key, list, keypath, default=default,
                     check=lambda x: len(x) == 3 and all(
                         isinstance(a, (int, float)) and not isinstance(a, bool) for a in x),
                     expect="three numbers")
        t = tuple(float(a) for a in v)
        if math.sqrt(sum(a * a for a in t)) < 1e-9:
            raise self.fail(f"{keypath}.{key}", "must not be the zero vector")
        return t  # type: ignore[return-value]


def _has_nonfinite(v: Any) -> bool:
    if isinstance(v, float):
        return not math.isfinite(v)
    if isinstance(v, list):
        return any(_has_nonfinite(a) for a in v)
    return False


def _tname(t: Any) -> str:
    if isinstance(t, tuple):
        return " or ".join(x.__name__ for x in t)
    return {"int": "an integer", "float": "a number", "str": "a string", "list": "a list",
            "bool": "true or false", "dict": "a table"}.get(t.__name__, t.__name__)
