"""Settings as TOML: :func:`dumps` writes the fully resolved settings (every field, nested groups as
tables, ``"none"`` for None: TOML has no null, each value with its doc as a comment) and
:func:`loads` reads them back into the same settings; ``tomllib`` reads (``tomli`` before Python
3.11).  A file may hold only some settings: the rest take their defaults."""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Mapping

from .fields import NONE, Settings, SettingsError

__all__ = ["dumps", "loads", "parse"]

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(name: str) -> str:
    return name if _BARE_KEY.match(name) else '"' + name.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _value(v) -> str:
    if v is None:
        return f'"{NONE}"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise SettingsError(f"a setting is not finite: {v!r}")
        text = repr(v)
        return text if ("." in text or "e" in text or "n" in text) else text + ".0"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise SettingsError(f"cannot write {v!r} as TOML")


def dumps(settings: Settings, header: str = "") -> str:
    """The TOML text of ``settings`` (every field; ``header``: comment lines at the top)."""
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]

    def table(obj: Settings, path: str):
        scalars, groups = [], []
        for f in dataclasses.fields(obj):
            if "kind" not in f.metadata:
                continue
            v = getattr(obj, f.name)
            (groups if isinstance(v, Settings) else scalars).append((f, v))
        if path:
            lines.append("")
            lines.append(f"[{path}]")
        for f, v in scalars:
            unit = f" ({f.metadata['unit']})" if f.metadata["unit"] else ""
            lines.append(f"{_key(f.name)} = {_value(v)}  # {f.metadata['doc']}{unit}")
        for f, v in groups:
            table(v, f"{path}.{f.name}" if path else f.name)

    table(settings, "")
    return "\n".join(lines).lstrip("\n") + "\n"


def parse(text: str) -> dict:
    """The TOML text as a dict (a :class:`SettingsError` naming the line for bad TOML)."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SettingsError(f"not valid TOML: {e}") from None


def loads(text: str, cls):
    """The settings of class ``cls`` that the TOML ``text`` describes (the missing fields: defaults)."""
    return cls.from_dict(parse(text))
