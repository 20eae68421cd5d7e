"""What computed a row: drifteval's sources and the versions of the packages that set its numbers.

:func:`current` is the provenance of this process: ``drifteval_version``, ``source_hash`` (the
SHA-256 of drifteval's Python sources, :func:`source_hash`), ``git_commit`` (informative only: a
commit says nothing of a dirty tree) and ``<package>_version`` for python and
:data:`PACKAGES`. The manifest records it and every row carries it as columns
(:data:`ROW_COLUMNS`); :func:`changes` names what differs between two of them, and the launch
refuses to resume or extend a folder whose provenance differs, unless told to mix.

The source hash is taken once per process, at its first use: what a process runs is the code it
imported, not the files as edited since (an editable install changes under a running campaign).
"""

from __future__ import annotations

import functools
import hashlib
import platform
import subprocess
from pathlib import Path
from typing import Any

# Packages whose versions can change a row's numbers or how it is stored and read.
PACKAGES = ("jax", "jaxlib", "numpy", "scipy", "osqp", "pyarrow", "duckdb")
# Keys compared on resume (git_commit is not: the same sources under another commit are the same
# code, and "+dirty" says nothing about which edits).
COMPARED = ("drifteval_version", "source_hash", "python_version",
            *(f"{name}_version" for name in PACKAGES))
ROW_COLUMNS = ("drifteval_version", "git_commit", "source_hash", "python_version",
               *(f"{name}_version" for name in PACKAGES))


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """First 16 hex of the SHA-256 of drifteval's Python sources (paths and contents): tells
    apart runs made from different working trees of the same (dirty) commit."""
    root = Path(__file__).resolve().parent.parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def git_commit() -> str | None:
    """``HEAD`` of the checkout drifteval runs from, ``+dirty`` if it has local changes."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "") if head else None


def package_versions() -> dict[str, str | None]:
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {"python_version": platform.python_version()}
    for name in PACKAGES:
        try:
            out[f"{name}_version"] = version(name)
        except PackageNotFoundError:
            out[f"{name}_version"] = None
    return out


def current() -> dict[str, Any]:
    """This process's provenance (keys :data:`ROW_COLUMNS`)."""
    import drifteval

    return {"drifteval_version": drifteval.__version__, "git_commit": git_commit(),
            "source_hash": source_hash(), **package_versions()}


def of_manifest(manifest: dict[str, Any]) -> dict[str, Any]:
    """The provenance a manifest records (folders written before it had one: what they have)."""
    if isinstance(manifest.get("provenance"), dict):
        return manifest["provenance"]
    return {k: manifest.get(k) for k in ("drifteval_version", "source_hash", "git_commit")}


def changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """``key old -> new`` for each compared key that both record and that differs."""
    out = []
    for key in COMPARED:
        a, b = old.get(key), new.get(key)
        if a is not None and a != b:
            out.append(f"{key.removesuffix('_version') if key != 'drifteval_version' else key} "
                       f"{a} -> {b}")
    return out
