"""What produced a result, for its JSON: the package's version, the git commit of the checkout it
runs from (when it runs from one) and the versions of the libraries whose numbers it depends on.
Standard library only, no process started; never an error (what cannot be told is None)."""

from __future__ import annotations

import platform
from importlib import metadata
from pathlib import Path

__all__ = ["package_version", "git_commit", "provenance"]

#: the directory holding the package: a checkout's top level when it runs from one
_PARENT = Path(__file__).resolve().parents[2]
#: the distributions whose versions a result records (as pip names them)
LIBRARIES = ("numpy", "scipy", "drake", "numba", "torch")


def package_version() -> str:
    """The installed distribution's version, else the package's own ``__version__``."""
    try:
        return metadata.version("metampc_drake")
    except metadata.PackageNotFoundError:
        from .. import __version__
        return __version__


def _read(path: Path) -> str | None:
    try:
        with open(path, encoding="utf-8") as f:
            return f.read(4096).strip()
    except (OSError, UnicodeError):
        return None


def _is_sha(text) -> bool:
    return isinstance(text, str) and len(text) in (40, 64) and all(c in "0123456789abcdef" for c in text)


def _git_dirs(parent: Path):
    """The git directory of the work tree whose top level is ``parent`` (``.git`` itself, or where a
    ``.git`` file points: a linked work tree or a submodule) and its common directory (a linked
    work tree's refs live in the main one's), or None."""
    dot = parent / ".git"
    if dot.is_dir():
        git_dir = dot
    elif dot.is_file():
        text = _read(dot) or ""
        if not text.startswith("gitdir:"):
            return None
        git_dir = Path(text[len("gitdir:"):].strip())
        git_dir = git_dir if git_dir.is_absolute() else parent / git_dir
    else:
        return None
    common = _read(git_dir / "commondir")
    common_dir = git_dir if common is None else (Path(common) if Path(common).is_absolute() else git_dir / common)
    return git_dir, common_dir


def _resolve_ref(ref: str, git_dir: Path, common_dir: Path, depth: int = 0) -> str | None:
    """The commit a ref names: its loose file (the work tree's own, then the common one), else the
    common directory's ``packed-refs``; a symbolic ref followed (5 levels at most)."""
    if depth > 5 or ".." in ref:
        return None
    for base in (git_dir, common_dir):
        value = _read(base / ref)
        if value is not None:
            if value.startswith("ref:"):
                return _resolve_ref(value[4:].strip(), git_dir, common_dir, depth + 1)
            return value if _is_sha(value) else None
    packed = _read_all(common_dir / "packed-refs") or ""
    for line in packed.splitlines():
        sha, _, name = line.partition(" ")
        if name.strip() == ref and _is_sha(sha):
            return sha
    return None


def _read_all(path: Path) -> str | None:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeError):
        return None


def git_commit(parent: Path = _PARENT) -> str | None:
    """The commit checked out in the git work tree whose top level is ``parent`` (by default the
    package's parent directory: the checkout it runs from), read from the repository's files
    (``HEAD``, its ref's file or ``packed-refs``; no git process); None when ``parent`` is no work
    tree's top level (an installed package, even inside another repository's tree) or the
    repository's layout is not one of those (the reftable format)."""
    try:
        dirs = _git_dirs(Path(parent))
        if dirs is None:
            return None
        head = _read(dirs[0] / "HEAD")
        if head is None:
            return None
        if head.startswith("ref:"):
            return _resolve_ref(head[4:].strip(), *dirs)
        return head if _is_sha(head) else None  # a detached HEAD
    except OSError:
        return None


def provenance() -> dict:
    """The package (name, version), the commit of the checkout it runs from (None: not run from
    one; :func:`git_commit`), Python's and the libraries' versions (None: not installed)."""
    versions = {"python": platform.python_version()}
    for name in LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {"package": "metampc_drake", "version": package_version(), "git_commit": git_commit(),
            "versions": versions}
