"""The configuration of ``race`` and ``evaluate`` on the command line: ``--config FILE.toml`` (a
file as ``--print-config`` prints it, or only some of its settings), the everyday flags (each a thin
alias of one dotted setting: ``--laps`` is ``laps``, ``--solver`` is ``mpcc.solver``), ``--set
KEY=VALUE`` (repeatable, any dotted setting: ``--set mpcc.rti.iterations=3``) and
``--print-config`` (the fully resolved configuration as TOML on stdout, nothing raced).

Precedence: the defaults (the settings' declarations) < ``--config`` < the flags < ``--set``.  A
bad file (unreadable, not TOML, an unknown key, a value out of range) is exit 1 naming the file and
the dotted path; a bad flag or ``--set`` is exit 2 naming it, before any work.  The rules between
settings are checked once, on the result.  Paths (the track, an evaluation's checkpoints) are
resolved against the current directory.  Standard library at import (see :mod:`.common`).
"""

from __future__ import annotations

from pathlib import Path

from .errors import UsageError, UserError

__all__ = ["add_configuration", "resolve", "print_config"]

#: the largest configuration file read (a printed one is about 10 KiB)
MAX_BYTES = 1 << 20


def add_configuration(p, command: str):
    """``--config``, ``--set`` and ``--print-config`` of ``command``."""
    p.add_argument("--config", metavar="TOML",
                   help=f"read the configuration from this TOML file (as `metampc {command} --print-config` "
                        "prints it; the settings it leaves out keep their defaults); the flags and --set apply on top")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="settings",
                   help="set one setting by its dotted name, after --config and the flags (repeatable: "
                        "--set mpcc.rti.iterations=3 --set mpcc.bounds.slip_max=none); every name, its "
                        "default and meaning: --print-config, docs/mpcc.md and docs/race_car.md")
    p.add_argument("--print-config", action="store_true",
                   help=f"print the fully resolved configuration as TOML and exit without running")


def _read_file(path) -> dict:
    from ..config.fields import SettingsError
    from ..config.toml import parse
    from ..files import read_regular
    try:
        data = read_regular(path, limit=MAX_BYTES)
        if len(data) > MAX_BYTES:
            raise UserError(f"--config {path}: larger than {MAX_BYTES >> 10} KiB: not a configuration")
        text = data.decode("utf-8")
    except OSError as e:
        raise UserError(f"--config {path}: cannot read it: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise UserError(f"--config {path}: not a text file (TOML is UTF-8)") from None
    try:
        return parse(text)
    except SettingsError as e:
        raise UserError(f"--config {path}: {' '.join(str(e).split())}") from None


def _pair(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise UsageError(f"--set {text!r}: expected KEY=VALUE (a dotted setting name, e.g. mpcc.rti.iterations=3)")
    return key.strip(), value.strip()


def resolve(cls, args, aliases, paths=("track",)):
    """The settings of class ``cls`` (a :class:`~metampc_drake.config.fields.Settings`) that the
    arguments ``args`` describe: its defaults, then ``--config``, then the flags of ``aliases``
    (``{flag: (args attribute, dotted path)}``; None: not given), then ``--set``.  ``paths``: the
    settings that hold a file name, resolved against the current directory."""
    from ..config.fields import SettingsError
    settings = cls()
    changes, labels = [], []
    for flag, (attr, path) in aliases.items():
        value = getattr(args, attr)
        if value is not None:
            changes.append((path, value))
            labels.append(flag)
    for text in args.settings:
        changes.append(_pair(text))
        labels.append("--set")
    for change, label in zip(changes, labels):  # each name and value on its own: exit 2 before the file is read
        try:
            settings.update([change])
        except SettingsError as e:
            if e.change is not None:
                raise UsageError(f"{label}: {e}") from None
    if args.config is not None:
        try:
            settings = cls.from_dict(_read_file(args.config))
        except SettingsError as e:
            raise UserError(f"--config {args.config}: {e}") from None
    try:
        settings = settings.update(changes)
    except SettingsError as e:
        raise UsageError(f"{labels[e.change]}: {e}" if e.change is not None else str(e)) from None
    for path in paths:
        value = settings.get(path)
        if isinstance(value, str):
            settings = settings.update([(path, str(Path(value).resolve()))])
        elif isinstance(value, dict):
            settings = settings.update([(f"{path}.{k}", str(Path(v).resolve())) for k, v in value.items()])
    return settings


def print_config(settings, header: str) -> None:
    """``--print-config``: the settings as TOML on stdout."""
    from ..config.toml import dumps
    print(dumps(settings, header), end="")
