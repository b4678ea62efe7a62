"""Settings as frozen dataclasses whose fields say what they accept: one place validates each value.

A field made by :func:`setting` carries its kind (``float``, ``int``, ``bool``, ``str``, a tuple of
floats, a mapping of solver options, or a nested :class:`Settings`), its range or choices, whether
``None`` is allowed, its unit and a one-line doc.  :class:`Settings` checks and coerces every field
on construction (a ``ValueError`` naming the field, its dotted path included: ``rti.iterations
must be in 1..10, got 0``), copies with changes (:meth:`Settings.replace`, nested groups as dicts),
sets one dotted path from text (:meth:`Settings.set`; several at once, the rules between fields checked
on the result, by :meth:`Settings.update`: the command line's ``--set key=value``), and
turns into plain values (:meth:`Settings.to_dict`) and back (:meth:`Settings.from_dict`), which
:mod:`.toml` writes and reads.  No imports beyond the standard library.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping

__all__ = ["setting", "Settings", "SettingsError", "describe", "markdown_table", "option_value"]

#: the text that stands for None in a TOML file or on the command line (TOML has no null)
NONE = "none"


class SettingsError(ValueError):
    """A setting's value is not one it accepts; the message names the setting."""

    #: the index of the change that :meth:`Settings.update` refused (None: a rule between fields)
    change = None


def setting(default=dataclasses.MISSING, *, doc: str, kind=float, lo=None, hi=None, lo_open: bool = False,
            hi_open: bool = False, optional: bool = False, choices=None, length=None, unit: str = "",
            default_factory=dataclasses.MISSING, default_text: str | None = None, item=float):
    """A dataclass field with what it accepts: ``kind`` (float, int, bool, str, tuple (of ``item``:
    floats, or names from ``choices`` with ``item=str``; ``length`` of them), dict (options by
    name) or a :class:`Settings` class), an interval
    [``lo``, ``hi``] (open ends by ``lo_open``/``hi_open``), ``choices``, ``optional`` (None
    allowed), ``unit`` and ``doc`` (one line, for the documentation and ``--help``); ``default_text``
    says what a ``default_factory`` gives (the documentation shows it instead of this machine's value)."""
    meta = {"kind": kind, "lo": lo, "hi": hi, "lo_open": lo_open, "hi_open": hi_open, "optional": optional,
            "choices": None if choices is None else tuple(choices), "length": length, "unit": unit, "doc": doc,
            "default_text": default_text, "item": item}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    if isinstance(kind, type) and issubclass(kind, Settings) and default is dataclasses.MISSING:
        return dataclasses.field(default_factory=kind, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _range_text(m) -> str:
    lo, hi = m["lo"], m["hi"]
    if m["kind"] is int and lo is not None and hi is not None:
        return f"in {lo}..{hi}"
    parts = []
    if lo is not None:
        parts.append(f"{'>' if m['lo_open'] else '≥'} {lo:g}")
    if hi is not None:
        parts.append(f"{'<' if m['hi_open'] else '≤'} {hi:g}")
    return " and ".join(parts)


def _in_range(value, m) -> bool:
    lo, hi = m["lo"], m["hi"]
    if lo is not None and (value < lo or (m["lo_open"] and value == lo)):
        return False
    if hi is not None and (value > hi or (m["hi_open"] and value == hi)):
        return False
    return True


def _coerce(value, m, name: str):
    """``value`` checked against the field's metadata ``m`` and converted to its kind."""
    kind = m["kind"]
    if value is None or (isinstance(value, str) and value.strip().lower() == NONE and (kind is not str or m["optional"])):
        if m["optional"]:
            return None
        raise SettingsError(f"{name} must be given (it cannot be none)")
    if isinstance(kind, type) and issubclass(kind, Settings):
        if isinstance(value, kind):
            return value
        if isinstance(value, Mapping):
            return kind.from_dict(value, prefix=name)
        raise SettingsError(f"{name} must be a table of {kind.__name__} settings, got {value!r}")
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in ("true", "false"):
            return value.strip().lower() == "true"
        raise SettingsError(f"{name} must be true or false, got {value!r}")
    if kind is str:
        if not isinstance(value, str):
            raise SettingsError(f"{name} must be a name, got {value!r}")
        if m["choices"] is not None and value not in m["choices"]:
            raise SettingsError(f"{name} must be one of {', '.join(m['choices'])}, got {value!r}")
        return value
    if kind is dict:
        if not isinstance(value, Mapping):
            raise SettingsError(f"{name} must be a table of options, got {value!r}")
        out = {}
        for k, v in value.items():
            if not isinstance(k, str) or isinstance(v, (Mapping, list, tuple)) or v is None:
                raise SettingsError(f"{name}: option {k!r} must have a number, a name or true/false, got {v!r}")
            out[k] = v
        return out
    if kind is tuple and m.get("item") is str:
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise SettingsError(f"{name} must be a list of names, got {value!r}")
        bad = [v for v in value if m["choices"] is not None and v not in m["choices"]]
        if bad or not value:
            raise SettingsError(f"{name}: unknown name(s) {', '.join(map(repr, bad)) or '(none given)'}; choose from "
                                f"{', '.join(m['choices'] or ())}")
        if m["length"] is not None and len(value) != m["length"]:
            raise SettingsError(f"{name} must have {m['length']} names, got {len(value)}")
        return tuple(dict.fromkeys(value))
    if kind is tuple:
        if isinstance(value, str):
            value = [v for v in value.replace("(", "").replace(")", "").replace("[", "").replace("]", "").split(",")
                     if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise SettingsError(f"{name} must be a list of numbers, got {value!r}")
        items = tuple(_number(v, float, name) for v in value)
        if m["length"] is not None and len(items) != m["length"]:
            raise SettingsError(f"{name} must have {m['length']} numbers, got {len(items)}")
        for v in items:
            if not _in_range(v, m):
                raise SettingsError(f"{name} must hold numbers {_range_text(m)}, got {v:g}")
        return items
    number = _number(value, kind, name)
    if not _in_range(number, m):
        raise SettingsError(f"{name} must be {_range_text(m)}{' ' + m['unit'] if m['unit'] else ''}, got {number:g}")
    return number


def _number(value, kind, name):
    if isinstance(value, bool):
        raise SettingsError(f"{name} must be a number, got {value!r}")
    if kind is int:
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, str):
            try:
                value = int(value.strip())
            except ValueError:
                raise SettingsError(f"{name} must be an integer, got {value!r}") from None
        if not isinstance(value, int):
            try:
                import numbers
                if isinstance(value, numbers.Integral):
                    return int(value)
            except ImportError:  # pragma: no cover
                pass
            raise SettingsError(f"{name} must be an integer, got {value!r}")
        return int(value)
    try:
        number = float(value.strip() if isinstance(value, str) else value)
    except (TypeError, ValueError, OverflowError):
        raise SettingsError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise SettingsError(f"{name} must be a finite number, got {value!r}")
    return number


class Settings:
    """Base of frozen dataclasses of :func:`setting` fields (module docstring).  A subclass may
    define ``check(self)`` for rules between its fields (called after every field is coerced);
    its errors should name the fields."""

    #: the dotted path of this group inside its parent (for error messages), set on construction
    _prefix = ""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if "kind" not in f.metadata:
                continue
            name = f"{self._prefix}{f.name}"
            object.__setattr__(self, f.name, _coerce(getattr(self, f.name), f.metadata, name))
        check = getattr(self, "check", None)
        if check is not None:
            try:
                check()
            except SettingsError:
                raise
            except ValueError as e:
                raise SettingsError(f"{self._prefix}{e}" if self._prefix else str(e)) from None

    # ------------------------------------------------------------------ copies
    def replace(self, **changes):
        """A copy with ``changes``: fields by name, nested groups as a group or a dict of its
        fields (``rti={"iterations": 2}``: the rest of ``rti`` kept)."""
        kinds = {f.name: f.metadata.get("kind") for f in dataclasses.fields(self)}
        out = {}
        for name, value in changes.items():
            if name not in kinds:
                raise TypeError(f"{type(self).__name__} has no setting {name!r}")
            kind = kinds[name]
            if isinstance(kind, type) and issubclass(kind, Settings) and isinstance(value, Mapping):
                value = getattr(self, name).replace(**value)
            out[name] = value
        return dataclasses.replace(self, **out)

    def set(self, path: str, value):
        """A copy with the setting at the dotted ``path`` (``rti.iterations``, or one option of a
        table of options: ``solver_options.max_iter``) set to ``value`` (text as the command line
        gives it: ``none`` for None, ``a,b`` for a list); errors name the whole path."""
        return self.update([(path, value)])

    def update(self, changes):
        """A copy with every ``(dotted path, value)`` of ``changes`` set (values as :meth:`set` takes
        them), each value checked at once (errors name its path) and the rules between fields
        checked once, on the result: the order of the changes does not matter (setting
        ``model_backend`` before the ``rti.qp_solver`` it needs is fine).  A bad value's error has
        ``change``, the index of its change (a rule between fields: none)."""
        data = self.to_dict()
        for index, (path, value) in enumerate(changes):
            try:
                _assign(type(self), data, path, value, "")
            except SettingsError as e:
                e.change = index  # which change it was (the command line names its option)
                raise
        return type(self).from_dict(data, prefix=self._prefix.rstrip("."))

    def get(self, path: str):
        """The value at the dotted ``path``."""
        obj = self
        for part in path.split("."):
            obj = getattr(obj, part)
        return obj

    # ------------------------------------------------------------------ plain values
    def to_dict(self) -> dict:
        """The settings as plain values (nested dicts, lists for tuples, None kept)."""
        out = {}
        for f in dataclasses.fields(self):
            if "kind" not in f.metadata:
                continue
            v = getattr(self, f.name)
            if isinstance(v, Settings):
                v = v.to_dict()
            elif isinstance(v, tuple):
                v = list(v)
            elif isinstance(v, Mapping):
                v = dict(v)
            out[f.name] = v
        return out

    @classmethod
    def from_dict(cls, data: Mapping, prefix: str = ""):
        """The settings of ``data`` (plain values as :meth:`to_dict` gives them; missing fields take
        their defaults; an unknown key is refused)."""
        if not isinstance(data, Mapping):
            raise SettingsError(f"{prefix or cls.__name__} must be a table, got {data!r}")
        names = {f.name for f in dataclasses.fields(cls) if "kind" in f.metadata}
        unknown = sorted(set(data) - names)
        if unknown:
            where = f"{prefix}." if prefix else ""
            raise SettingsError(f"unknown setting {where + unknown[0]!r} (the settings here: {', '.join(sorted(names))})")
        obj = cls.__new__(cls)
        object.__setattr__(obj, "_prefix", f"{prefix}." if prefix else "")
        kwargs = {}
        for f in dataclasses.fields(cls):
            if f.name in data:
                kind = f.metadata.get("kind")
                value = data[f.name]
                if isinstance(kind, type) and issubclass(kind, Settings) and isinstance(value, Mapping):
                    value = kind.from_dict(value, prefix=f"{obj._prefix}{f.name}")
                kwargs[f.name] = value
        obj.__init__(**kwargs)
        return obj


def option_value(text):
    """An option's value from text (``--set mpcc.solver_options.max_iter=30``): true/false, an
    integer, a number, else the text itself; a value that is not text is kept."""
    if not isinstance(text, str):
        return text
    t = text.strip()
    if t.lower() in ("true", "false"):
        return t.lower() == "true"
    for convert in (int, float):
        try:
            return convert(t)
        except ValueError:
            pass
    return text


def _assign(cls, data: dict, path: str, value, where: str):
    """Put ``value`` (checked against the field's metadata) at the dotted ``path`` of the plain
    values ``data`` of the :class:`Settings` class ``cls`` (:meth:`Settings.update`)."""
    head, _, rest = path.partition(".")
    fields = {f.name: f for f in dataclasses.fields(cls) if "kind" in f.metadata}
    name = f"{where}{head}"
    if head not in fields:
        raise SettingsError(f"unknown setting {name!r} (the settings here: {', '.join(sorted(fields))})")
    meta = fields[head].metadata
    kind = meta["kind"]
    group = isinstance(kind, type) and issubclass(kind, Settings)
    if rest and kind is dict:
        data[head] = _coerce({**(data.get(head) or {}), rest: option_value(value)}, meta, name)
    elif rest:
        if not group:
            raise SettingsError(f"{name} is a setting, not a group: cannot set {where}{path!r}")
        if not isinstance(data.get(head), dict):
            data[head] = {}
        _assign(kind, data[head], rest, value, f"{name}.")
    elif group:
        raise SettingsError(f"{name} is a group of settings: set one of its fields ({name}.NAME)")
    else:
        value = _coerce(value, meta, name)
        data[head] = list(value) if isinstance(value, tuple) else value


class _Text(str):
    """A default shown as text (what a default factory gives)."""


def describe(cls, prefix: str = "") -> list:
    """(dotted name, default, unit, doc) of every setting of ``cls``, nested groups expanded: the
    table the documentation and ``--help`` show."""
    rows = []
    default = cls()
    for f in dataclasses.fields(cls):
        if "kind" not in f.metadata:
            continue
        kind, name = f.metadata["kind"], f"{prefix}{f.name}"
        if isinstance(kind, type) and issubclass(kind, Settings):
            rows += describe(kind, f"{name}.")
        else:
            shown = f.metadata.get("default_text")
            rows.append((name, getattr(default, f.name) if shown is None else _Text(shown), f.metadata["unit"],
                         f.metadata["doc"]))
    return rows


def markdown_table(cls, prefix: str = "", skip=()) -> str:
    """The settings of ``cls`` as a Markdown table (dotted name, default, unit, meaning): what the
    documentation shows, generated so that it cannot drift from the code (``skip``: settings and groups left
    out)."""
    def fmt(v):
        if isinstance(v, _Text):
            return str(v)
        if v is None:
            return "none"
        if isinstance(v, float):
            return f"{v:.6g}"
        if isinstance(v, tuple):
            return "(" + ", ".join(fmt(x) for x in v) + ")"
        return str(v)
    lines = ["| setting | default | unit | meaning |", "|---|---|---|---|"]
    for name, default, unit, doc in describe(cls, prefix):
        if name in skip or any(name.startswith(s + ".") for s in skip):
            continue
        meaning = doc.replace("|", "\\|")
        shown = fmt(default) if isinstance(default, _Text) else f"`{fmt(default)}`"
        lines.append(f"| `{name}` | {shown} | {unit} | {meaning} |")
    return "\n".join(lines) + "\n"
