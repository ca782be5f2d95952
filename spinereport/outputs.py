"""Output directories: written beside what exists, never over it.

A run owns a fixed set of names in its output directory (:data:`OWNED`): ``results.json``,
``report.html``, ``report.pdf`` and ``figures/``, and in a batch's per-case directory also
``case.log`` and ``batch.json``. Everything else there is left untouched, and a directory
that holds one of those names without being an earlier output of spinereport is refused
rather than overwritten.

Files are made in a hidden staging directory inside the output directory
(``.spinereport-staging-<pid>-*``) and moved into place one name at a time by
:func:`publish` (a rename within one file system: a reader sees the old file or the new
one, never half of one). What a killed process left is removed by the next run into that
directory (:func:`remove_stale_staging`).

:func:`check_output_dir` refuses, before any fitting, an output directory that cannot
work: the case itself, inside it or containing it; a name too long for the file system;
a place that cannot be created or written.
"""
from __future__ import annotations

import errno
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from .results import FORMAT as RESULTS_FORMAT
from .results import public_mode

__all__ = ["OWNED", "STAGING_PREFIX", "OutputError", "OutputDir", "check_output_dir", "is_ours", "foreign_names",
           "staging_dir", "publish", "remove_stale_staging", "pid_alive", "relation"]

#: Names a run or a batch owns in an output directory (files, and the figures folder).
OWNED = ("results.json", "report.html", "report.pdf", "figures", "case.log", "batch.json")
#: Prefix of the staging directories inside an output directory.
STAGING_PREFIX = ".spinereport-staging-"


class OutputError(Exception):
    """An output path that cannot work; the message is one line naming it (exit status 2)."""


def relation(a: Path, b: Path) -> str:
    """How resolved path ``a`` lies to resolved path ``b``: ``"same"``, ``"inside"`` (a in
    b), ``"contains"`` (b in a) or ``""``."""
    if a == b:
        return "same"
    if b in a.parents:
        return "inside"
    if a in b.parents:
        return "contains"
    return ""


def _name_max(existing: Path) -> int:
    try:
        return int(os.pathconf(existing, "PC_NAME_MAX"))
    except (OSError, ValueError):
        return 255


def _existing_ancestor(p: Path) -> Path:
    """The nearest of ``p`` and its parents that exists (``os.path.lexists`` answers
    False, where ``Path.exists`` raises, for a name too long)."""
    while not os.path.lexists(p) and p != p.parent:
        p = p.parent
    return p


@dataclass(frozen=True)
class OutputDir:
    """An output directory checked by :func:`check_output_dir`: its resolved ``path``
    and the directories that the check created (outermost first)."""

    path: Path
    created: tuple = ()

    def discard_if_unused(self) -> None:
        """Remove the directories the check created, where they are still empty: a run
        that ends before writing anything leaves nothing behind."""
        for d in reversed(self.created):
            try:
                d.rmdir()
            except OSError:
                break


def check_output_dir(out_dir, *, inputs=(), what: str = "the case") -> OutputDir:
    """Check an output directory before any work and create it.

    Parameters
    ----------
    out_dir : path-like
    inputs : sequence of path-like
        Input directories (a case) that the output may not be, lie inside, or contain.
    what : str
        How to name an input in the message.

    Raises
    ------
    OutputError
        The output is an input directory, inside one or contains one; a component of its
        name is too long for the file system; it is a file; it cannot be created or
        written; or it holds one of :data:`OWNED` that spinereport did not write.
    """
    out = Path(os.path.abspath(os.fspath(out_dir)))
    anc = _existing_ancestor(out)
    limit = _name_max(anc)
    for part in out.parts:
        if len(os.fsencode(part)) > limit:
            raise OutputError(f"output directory name too long ({len(os.fsencode(part))} bytes, "
                              f"the file system allows {limit}): {part[:40]}...")
    try:
        resolved = out.resolve()
    except OSError as exc:
        raise OutputError(f"{out_dir}: cannot resolve the output path ({exc.strerror or exc})") from None
    for src in inputs:
        src = Path(src).resolve()
        rel = relation(resolved, src)
        if rel:
            where = {"same": f"is {what}", "inside": f"lies inside {what}",
                     "contains": f"contains {what}"}[rel]
            raise OutputError(f"--out {out_dir} {where} ({src}); a case directory is input only: "
                              f"choose an output directory outside it")
    if os.path.lexists(resolved) and not resolved.is_dir():
        raise OutputError(f"--out {out_dir}: exists and is not a directory")
    created = []
    p = resolved
    while not os.path.lexists(p) and p != p.parent:
        created.append(p)
        p = p.parent
    try:
        resolved.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".spinereport-probe-", dir=resolved)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        reason = exc.strerror or str(exc)
        if exc.errno == errno.ENAMETOOLONG:
            reason = "name too long"
        OutputDir(resolved, tuple(reversed(created))).discard_if_unused()
        raise OutputError(f"--out {out_dir}: cannot write there ({reason})") from None
    foreign = foreign_names(resolved)
    if foreign:
        raise OutputError(f"--out {out_dir} holds {', '.join(foreign)}, which spinereport did not write; "
                          f"it is not overwritten: choose another output directory")
    return OutputDir(resolved, tuple(reversed(created)))


def _json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None


def is_ours(directory) -> bool:
    """Whether ``directory`` holds an earlier output of spinereport: a ``results.json``
    of the results format, or a batch's ``batch.json``."""
    d = Path(directory)
    res = _json(d / "results.json") if (d / "results.json").is_file() else None
    if isinstance(res, dict) and res.get("format") == RESULTS_FORMAT:
        return True
    meta = _json(d / "batch.json") if (d / "batch.json").is_file() else None
    return isinstance(meta, dict) and "input_hash" in meta and "software_version" in meta


def foreign_names(directory) -> list[str]:
    """The names of :data:`OWNED` present in ``directory`` when it is not an earlier
    output of ours (:func:`is_ours`): files a run would overwrite that are not its own."""
    d = Path(directory)
    if not d.is_dir():
        return []
    present = [n for n in OWNED if os.path.lexists(d / n)]
    if not present or is_ours(d):
        return []
    return present


def staging_dir(out_dir) -> Path:
    """A new staging directory inside ``out_dir`` (which must exist), readable as an
    ordinary directory would be."""
    tmp = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{os.getpid()}-", dir=out_dir))
    public_mode(tmp, directory=True)
    return tmp


def _remove(path: Path):
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif os.path.lexists(path):
        path.unlink()


def publish(staging, out_dir, *, names=None, remove_missing: bool = True) -> list[str]:
    """Move the owned names found in ``staging`` into ``out_dir``, one rename each.

    Parameters
    ----------
    staging : path
        A directory inside ``out_dir`` (:func:`staging_dir`).
    out_dir : path
    names : sequence of str, optional
        Which of :data:`OWNED` to publish (default all).
    remove_missing : bool
        Remove from ``out_dir`` those of ``names`` that ``staging`` lacks: an earlier
        run's report does not stay beside a new run's results.

    Returns
    -------
    list of str
        The names moved into place.
    """
    staging, out_dir = Path(staging), Path(out_dir)
    moved = []
    for name in (OWNED if names is None else names):
        if name not in OWNED:
            raise ValueError(f"{name!r} is not an output spinereport owns")
        src, dst = staging / name, out_dir / name
        if os.path.lexists(src):
            if src.is_dir() and os.path.lexists(dst):
                # a folder cannot replace a folder in one rename: swap, then remove the old one
                old = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{os.getpid()}-old-", dir=out_dir))
                os.replace(dst, old / name)
                os.replace(src, dst)
                shutil.rmtree(old, ignore_errors=True)
            else:
                if os.path.isdir(dst) and not os.path.islink(dst):
                    shutil.rmtree(dst)
                os.replace(src, dst)
            moved.append(name)
        elif remove_missing and os.path.lexists(dst):
            _remove(dst)
    return moved


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (on this machine)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_staging(out_dir) -> list[Path]:
    """Remove the staging directories in ``out_dir`` that dead processes left; those of
    processes still alive are kept. Returns what was removed."""
    gone = []
    d = Path(out_dir)
    if not d.is_dir():
        return gone
    for p in d.glob(f"{STAGING_PREFIX}*"):
        pid = p.name[len(STAGING_PREFIX):].split("-")[0]
        if pid.isdigit() and not pid_alive(int(pid)):
            shutil.rmtree(p, ignore_errors=True)
            gone.append(p)
    return gone
