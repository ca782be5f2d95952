"""``spinereport batch ROOT --out OUT``: every case under a directory, in parallel.

A case is a directory holding ``case.toml`` (hidden directories and ``OUT`` itself are
not searched; a case directory is not searched for further cases). Each is run into
``OUT/<dir>/`` by :func:`spinereport.pipeline.run_to_dir`, where ``<dir>`` is the case's
name made safe as a directory name (:func:`case_dir_name`: percent-encoded where a file
name cannot hold it, shortened with a hash when too long), on local processes
(:class:`concurrent.futures.ProcessPoolExecutor`) or on an existing Dask cluster
(``--scheduler``, through ``Client.get_executor()``): both are
:class:`concurrent.futures.Executor` objects, so the two share one code path.

Outputs are written beside what exists, never over it (:mod:`spinereport.outputs`).
A batch owns ``OUT/index.html``, ``OUT/summary.json`` and, in each per-case directory,
``results.json``, ``report.html``, ``report.pdf``, ``figures/``, ``case.log`` (the run's
log) and ``batch.json`` (how and from what it was made: the content hash of the case's
files and the software version); other files there are left alone, and a per-case
directory that is (or lies inside, or contains) a case directory, or that holds files of
those names that spinereport did not write, is not written: that case is reported
failed. Each case is made in a staging directory inside ``OUT`` and moved into place
when done, so a crash never leaves half a report. A case whose hash and version match
its ``batch.json`` is not run again (``--force`` runs it anyway); its previous outputs
are kept and listed.

While it runs, a batch holds ``OUT/.spinereport-batch.lock`` (an exclusive ``flock`` and
its PID): a second batch into the same ``OUT`` is refused; the lock of a process that
died is taken over. The workers die with the batch: an interrupted batch (Ctrl-C,
SIGTERM) stops them at once and removes their staging directories; when the main
process is killed (SIGKILL), each worker notices within a second (a parent-death signal,
and a watch on its parent), removes its staging directory and exits. What a killed
process left is removed by the next batch.

``OUT/index.html`` has a row per case (status, levels fitted, worst D_mean, the headline
clinical parameters — Cobb, kyphosis T4–T12, lordosis L1–L5, apical axial rotation,
each with its SD — regional RMSE where a truth exists, links), sortable by any column,
and ``OUT/summary.json`` the same for CI (``rows[i].clinical``).

Exit status (``CASE_FORMAT.md``): 0 when every level of every case was fitted; 1 when a
level or a case failed or could not be read (the others are still run), or when the
mail could not be sent; 2 for a usage error (including a ROOT holding no case, and an
``OUT`` that cannot be used).

The outputs must be on a file system the workers share (for a Dask cluster on several
machines, a network file system).
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import shutil
import signal
import sys
import time
import tomllib
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

from . import __version__
from .cli import add_image_arguments
from .interrupt import reraise_if_stopping
from .outputs import (OutputError, check_output_dir, foreign_names, publish, relation,
                      remove_stale_staging, staging_dir)

__all__ = ["CaseTask", "BatchSummary", "BatchLock", "BatchBusy", "find_cases", "case_name", "case_dir_name",
           "input_hash", "run_one", "run_batch", "write_index", "add_arguments", "run", "SUMMARY_FORMAT",
           "LOCK_NAME"]

SUMMARY_FORMAT = "spinereport-batch/1"
#: Statuses of a case row. ``ok``: every level fitted; ``failed``: some level failed,
#: or the case name is taken; ``unreadable``: the case cannot be read; ``error``: the run
#: crashed (see case.log).
STATUSES = ("ok", "failed", "unreadable", "error")


# ---------------------------------------------------------------- discovery

def find_cases(root, *, exclude=()) -> list[Path]:
    """Case directories (holding ``case.toml``) under ``root``, sorted by path.

    Hidden directories, the directories in ``exclude`` and everything inside a case
    directory are not searched. Symbolic links to directories are followed (a night's
    cases are often linked in from where they are kept), each real directory once, so a
    link loop ends.
    """
    root = Path(root)
    skip = {Path(p).resolve() for p in exclude}
    seen = {root.resolve()}
    found = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        here = Path(dirpath)
        if "case.toml" in filenames:
            found.append(here)
            dirnames[:] = []
            continue
        keep = []
        for d in sorted(dirnames):
            real = (here / d).resolve()
            if d.startswith(".") or real in skip or real in seen:
                continue
            seen.add(real)
            keep.append(d)
        dirnames[:] = keep
    return sorted(found)


def case_name(case_dir) -> str:
    """``name`` of case.toml, else the directory's name (also when case.toml cannot be
    read: the run then reports the problem)."""
    case_dir = Path(case_dir)
    try:
        name = tomllib.loads((case_dir / "case.toml").read_text()).get("name", case_dir.name)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return case_dir.name
    return name.strip() if isinstance(name, str) and name.strip() else case_dir.name


def input_hash(case_dir, *, version: str = __version__) -> str:
    """SHA-256 of every file of a case (relative path, size and content) and ``version``."""
    case_dir = Path(case_dir)
    h = hashlib.sha256(f"spinereport {version}\n".encode())
    files = sorted(p for p in case_dir.rglob("*") if p.is_file())
    for p in files:
        rel = p.relative_to(case_dir).as_posix()
        h.update(f"{rel}\0{p.stat().st_size}\0".encode())
        with open(p, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def case_bytes(case_dir) -> int:
    """Total size of a case's files: what the batch orders its work by (largest first,
    so that a big case does not start last and keep one worker busy alone at the end)."""
    return sum(p.stat().st_size for p in Path(case_dir).rglob("*") if p.is_file())


#: Names a per-case directory may not take: the batch's own files in OUT.
_RESERVED = ("index.html", "summary.json")
#: Longest per-case directory name, in bytes (file systems allow 255; the rest is room).
MAX_DIR_BYTES = 120


def case_dir_name(name: str) -> str:
    """The directory of a case ``name`` in ``OUT``: the name itself where a file name can
    hold it, else percent-encoded (``/``, backslash, ``%``, control characters, a leading
    dot, the batch's own ``index.html`` and ``summary.json``), and shortened to at most
    :data:`MAX_DIR_BYTES` bytes with a hash of the whole name when longer. Different
    names give different directories."""
    out = []
    for i, ch in enumerate(name):
        if ch in "/\\%" or ord(ch) < 32 or ord(ch) == 127 or (i == 0 and ch == "."):
            out.append("".join(f"%{b:02X}" for b in ch.encode("utf-8")))
        else:
            out.append(ch)
    d = "".join(out)
    if d in _RESERVED:
        d = f"%{ord(d[0]):02X}{d[1:]}"
    if len(d.encode("utf-8")) > MAX_DIR_BYTES:
        digest = hashlib.sha256(name.encode("utf-8")).hexdigest()[:16]
        keep = d.encode("utf-8")[:MAX_DIR_BYTES - len(digest) - 1].decode("utf-8", "ignore")
        d = f"{keep}-{digest}"
    return d


# ---------------------------------------------------------------- one case

@dataclass(frozen=True)
class CaseTask:
    """One case to run: everything a worker needs (picklable).

    ``runner`` is ``(case_dir, out_dir, *, log) -> exit status`` (default
    :func:`spinereport.pipeline.run_to_dir`); it must create ``out_dir``. ``dir_name`` is
    the case's directory in ``out_root`` (:func:`case_dir_name`).
    """

    case_dir: str
    out_root: str
    name: str
    digest: str
    version: str = __version__
    runner: object = None
    options: object = None          # passed to the runner as ``options=`` when given
    dir_name: str = ""

    @property
    def out_dir(self) -> Path:
        return Path(self.out_root) / (self.dir_name or case_dir_name(self.name))


#: The staging directory of the case this (worker) process is running, if any.
_CURRENT_WORK = None


def _worker_init(parent_pid: int):
    """Set-up of a local pool's worker process: Ctrl-C is left to the main process (which
    stops the workers); SIGTERM removes the running case's staging directory, then ends
    the process as SIGTERM does; and the worker dies with the batch (:func:`_die_with`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _worker_sigterm)
    _die_with(parent_pid)


def _die_with(parent_pid: int, *, poll_s: float = 0.5):
    """End this process when ``parent_pid`` (the batch's main process) ends, however it
    ends: on Linux the kernel sends SIGTERM when the parent dies (``PR_SET_PDEATHSIG``);
    everywhere, a daemon thread polls the parent, and when it is gone removes the
    running case's staging directory and exits."""
    import threading

    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))   # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass

    def watch():
        while True:
            if os.getppid() != parent_pid:
                _orphaned()
            time.sleep(poll_s)

    threading.Thread(target=watch, name="spinereport-parent-watch", daemon=True).start()


def _orphaned():
    work = _CURRENT_WORK
    if work is not None:
        shutil.rmtree(work, ignore_errors=True)
    os._exit(128 + signal.SIGTERM)


def _worker_sigterm(signum, frame):
    if _CURRENT_WORK is not None:
        shutil.rmtree(_CURRENT_WORK, ignore_errors=True)
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)
    os._exit(128 + signum)


def _new_pool(workers: int) -> ProcessPoolExecutor:
    import multiprocessing as mp

    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                               initializer=_worker_init, initargs=(os.getpid(),))


def _stop_pool(ex: ProcessPoolExecutor):
    """Stop a local pool at once: SIGTERM to its workers (each removes its case's
    staging directory), wait for them, shut the pool down."""
    procs = list((getattr(ex, "_processes", None) or {}).values())
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    for proc in procs:
        proc.join(10)
    ex.shutdown(wait=True, cancel_futures=True)


def _status(code: int) -> str:
    return {0: "ok", 1: "failed", 2: "unreadable"}.get(code, "error")


def _meta(task: CaseTask, code: int, error: str, started: str, seconds) -> dict:
    return {"name": task.name, "case_dir": str(task.case_dir), "input_hash": task.digest,
            "software_version": task.version, "exit_code": code, "status": _status(code),
            "error": error, "started": started, "seconds": seconds}


def run_one(task: CaseTask) -> dict:
    """Run one case into its directory in ``OUT`` and return its summary row.

    Never raises for a problem with the case: an unreadable case or a crash is recorded
    in the row, in ``case.log`` and in ``batch.json``.
    """
    global _CURRENT_WORK
    from .case import CaseError
    from .pipeline import ReportError

    out_root = Path(task.out_root)
    runner = task.runner
    if runner is None:
        from .pipeline import run_to_dir as runner
    work = _CURRENT_WORK = staging_dir(out_root)
    target = work / "case"
    log_path = work / "case.log"
    started = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()
    t0 = time.perf_counter()
    error = ""
    try:
        with open(log_path, "w", encoding="utf-8") as log_fh:
            def log(msg):
                log_fh.write(f"{_dt.datetime.now().strftime('%H:%M:%S')} {msg}\n")
                log_fh.flush()

            log(f"spinereport {task.version}: case {task.name} from {task.case_dir}")
            try:
                kw = {} if task.options is None else {"options": task.options}
                code = int(runner(task.case_dir, target, log=log, **kw))
            except CaseError as exc:
                code, error = 2, str(exc)
                log(f"unreadable case: {exc}")
            except ReportError as exc:
                code, error = exc.status or 1, str(exc)
                log(str(exc))
            except Exception as exc:  # one case's crash spares the others
                reraise_if_stopping(exc)
                code, error = 3, f"{type(exc).__name__}: {exc}"
                log("crashed:\n" + traceback.format_exc())
            log(f"exit status {code} after {time.perf_counter() - t0:.1f} s")
        if code in (0, 1) and not (target / "results.json").is_file():
            code, error = 3, "the run wrote no results.json"
        if code not in (0, 1) and target.exists():
            shutil.rmtree(target)
        target.mkdir(exist_ok=True)
        os.replace(log_path, target / "case.log")
        (target / "batch.json").write_text(json.dumps(
            _meta(task, code, error, started, round(time.perf_counter() - t0, 3)), indent=1) + "\n")
        task.out_dir.mkdir(exist_ok=True)
        publish(target, task.out_dir)
    finally:
        shutil.rmtree(work, ignore_errors=True)
        _CURRENT_WORK = None
    return _row(out_root, task.name, task.case_dir, ran=True, dir_name=task.out_dir.name)


def _record_failure(out_root: Path, task: CaseTask, message: str) -> dict:
    """Record a case whose worker died (no Python exception to catch)."""
    work = staging_dir(out_root)
    try:
        (work / "case.log").write_text(f"worker process died: {message}\n")
        (work / "batch.json").write_text(json.dumps(
            _meta(task, 3, f"worker process died: {message}", "", None), indent=1) + "\n")
        task.out_dir.mkdir(exist_ok=True)
        publish(work, task.out_dir)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return _row(out_root, task.name, task.case_dir, ran=True, dir_name=task.out_dir.name)


def _finite(x):
    return x is not None and isinstance(x, (int, float)) and math.isfinite(x)


def _blank_row(name: str, case_dir, *, status: str, ran: bool, exit_code: int, message: str = "",
               seconds=None, dir_name: str = "") -> dict:
    """A summary row with every field (the same keys for every case)."""
    return {"name": name, "case_dir": str(case_dir), "dir": dir_name, "status": status, "ran": ran,
            "exit_code": exit_code, "message": message, "modality": "", "levels_total": 0,
            "levels_ok": 0, "failed_levels": [], "worst_d_mean_mm": None, "worst_level": "",
            "regions": {}, "truth": "", "seconds": seconds, "links": {},
            "clinical": _headline({})}


#: The headline clinical parameters of a row (``results.json`` ``clinical.<name>``).
HEADLINE = ("cobb", "kyphosis_T4_T12", "lordosis_L1_L5", "apical_axial_rotation")


def _headline(clinical: dict) -> dict:
    """The row's headline parameters from ``results.json`` ``clinical``: ``{"deg", "sd"}``
    each, and the Cobb angle's end vertebrae, apex and the share of the pose draws that
    choose them (``ends_share``, None where not estimated)."""
    out = {}
    for k in HEADLINE:
        v = clinical.get(k) or {}
        out[k] = {"deg": v.get("deg"), "sd": v.get("sd")}
    cobb = clinical.get("cobb") or {}
    out["cobb"].update({key: cobb.get(key, "") for key in ("upper", "lower", "apex", "side")})
    share = cobb.get("ends_share")
    out["cobb"]["ends_share"] = share if isinstance(share, (int, float)) else None
    return out


def _read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None


def _row(out_root: Path, name: str, case_dir, *, ran: bool, dir_name: str) -> dict:
    """The summary row of a case from the files in ``OUT/<dir_name>/``."""
    d = Path(out_root) / dir_name
    meta = _read_json(d / "batch.json") if (d / "batch.json").is_file() else None
    meta = meta if isinstance(meta, dict) else {}
    row = _blank_row(name, case_dir, status=meta.get("status", "error"), ran=ran,
                     exit_code=meta.get("exit_code", 3), message=meta.get("error", ""),
                     seconds=meta.get("seconds"), dir_name=dir_name)
    res = _read_json(d / "results.json") if (d / "results.json").is_file() else None
    if isinstance(res, dict):
        lv = res.get("levels", {})
        row["modality"] = res.get("modality", "")
        row["levels_total"] = len(lv)
        row["levels_ok"] = sum(1 for r in lv.values() if r.get("status") == "ok")
        row["failed_levels"] = [k for k, r in lv.items() if r.get("status") != "ok"]
        dm = {k: r.get("d_mean_mm") for k, r in lv.items() if _finite(r.get("d_mean_mm"))}
        if dm:
            row["worst_level"] = max(dm, key=dm.get)
            row["worst_d_mean_mm"] = dm[row["worst_level"]]
        row["truth"] = res.get("truth", "")
        if isinstance(res.get("clinical"), dict):
            row["clinical"] = _headline(res["clinical"])
        row["regions"] = {k: {"reference": r.get("reference"), "levels": r.get("levels", []),
                              "rmse": r.get("rmse")} for k, r in (res.get("regions") or {}).items()}
        if row["failed_levels"] and not row["message"]:
            row["message"] = "; ".join(f"{k}: {lv[k].get('reason', '')}" for k in row["failed_levels"])
    for key, fname in (("report", "report.html"), ("pdf", "report.pdf"), ("results", "results.json"),
                       ("log", "case.log")):
        if (d / fname).is_file():
            row["links"][key] = f"{quote(dir_name)}/{fname}"
    return row


def _unchanged(out_dir: Path, digest: str, version: str) -> bool:
    try:
        if not (out_dir / "batch.json").is_file() or not (out_dir / "results.json").is_file():
            return False
    except OSError:
        return False
    meta = _read_json(out_dir / "batch.json")
    return (isinstance(meta, dict) and meta.get("input_hash") == digest
            and meta.get("software_version") == version and meta.get("exit_code") in (0, 1))


def _target_problem(target: Path, cases: list[Path], root: Path) -> str:
    """Why a case's output directory ``target`` cannot be written, or ""."""
    rt = target.resolve()
    for c in cases:
        rel = relation(rt, c.resolve())
        if rel:
            what = {"same": "is", "inside": "lies inside", "contains": "contains"}[rel]
            return f"its output directory {target} {what} the case directory {c}; not written"
    if relation(rt, root.resolve()) in ("same", "contains"):
        return f"its output directory {target} would contain the cases' root {root}; not written"
    foreign = foreign_names(target)
    if foreign:
        return (f"its output directory {target} holds {', '.join(foreign)}, which spinereport did not "
                f"write; not overwritten")
    return ""


# ---------------------------------------------------------------- the lock

#: The lock a running batch holds in its output directory.
LOCK_NAME = ".spinereport-batch.lock"


class BatchBusy(Exception):
    """Another live batch holds the output directory's lock."""


class BatchLock:
    """Exclusive hold of an output directory by one batch: an ``flock`` on
    ``OUT/.spinereport-batch.lock``, which holds the holder's PID. The kernel releases it
    when the holder dies, so the lock of a dead process is simply taken over. Removed on
    exit."""

    def __init__(self, out):
        self.path = Path(out) / LOCK_NAME
        self.fd = None

    def __enter__(self):
        import fcntl

        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 64).decode("ascii", "replace").strip() or "?"
                os.close(fd)
                raise BatchBusy(f"{self.path.parent}: another batch (PID {holder}) is writing into it; "
                                f"wait for it to end or choose another --out") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:        # not a file that its last holder removed as we opened it
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd
        return self

    def __exit__(self, *exc):
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self.fd)
            self.fd = None
        return False


# ---------------------------------------------------------------- the batch

@dataclass
class BatchSummary:
    """What a batch did: a row per case (discovery order) and the exit status."""

    root: str
    out: str
    rows: list = field(default_factory=list)
    exit_code: int = 0
    created: str = ""
    seconds: float = math.nan
    software_version: str = __version__

    @property
    def changed(self) -> list:
        """Rows of the cases run this time (new or changed)."""
        return [r for r in self.rows if r["ran"]]

    def counts(self) -> dict:
        c = {s: 0 for s in STATUSES}
        for r in self.rows:
            c[r["status"]] = c.get(r["status"], 0) + 1
        c["unchanged"] = sum(1 for r in self.rows if not r["ran"])
        return c

    def to_json(self) -> dict:
        return {"format": SUMMARY_FORMAT, "root": self.root, "out": self.out,
                "software": {"name": "spinereport", "version": self.software_version},
                "created": self.created,
                "seconds": self.seconds if math.isfinite(self.seconds) else None,
                "exit_code": self.exit_code, "counts": self.counts(), "cases": self.rows}


def _progress(total, enabled):
    from tqdm import tqdm

    return tqdm(total=total, file=sys.stderr, disable=not enabled, unit="case", desc="spinereport",
                dynamic_ncols=True)


def _execute(executor, tasks, out_root, bar) -> list:
    """Run ``tasks`` on ``executor``; rows in completion order, and the tasks whose
    worker process died (a broken local pool)."""
    rows, broken = [], []
    futures = {executor.submit(run_one, t): t for t in tasks}
    for fut in as_completed(futures):
        t = futures[fut]
        try:
            rows.append(fut.result())
        except BrokenProcessPool:
            broken.append(t)
            continue
        except Exception as exc:  # e.g. a Dask worker lost, or the result unpicklable
            reraise_if_stopping(exc)
            rows.append(_record_failure(out_root, t, f"{type(exc).__name__}: {exc}"))
        bar.update(1)
    return rows, broken


def run_batch(root, out, *, jobs: int | None = None, force: bool = False, executor=None,
              runner=None, options=None, progress: bool = True,
              version: str = __version__) -> BatchSummary:
    """Run every case under ``root`` into ``out``; write ``index.html`` and ``summary.json``.

    Parameters
    ----------
    root, out : path-like
    jobs : int, optional
        Local worker processes (default: the number of CPUs). Ignored with ``executor``.
    force : bool
        Run unchanged cases too.
    executor : concurrent.futures.Executor, optional
        Where to run the cases (e.g. ``distributed.Client(address).get_executor()``);
        default a local process pool.
    runner : callable, optional
        ``(case_dir, out_dir, *, log[, options]) -> int``; default ``pipeline.run_to_dir``.
    options : optional
        Passed to the runner (``pipeline.RunOptions``); default the runner's own.
    progress : bool
        Progress bar on stderr.

    Raises
    ------
    ValueError
        ``root`` is not a directory or holds no case.
    spinereport.outputs.OutputError
        ``out`` cannot be used: it is ``root``, a case directory or inside one, cannot
        be written, or holds an index or summary that spinereport did not write.
    BatchBusy
        Another batch is writing into ``out``.
    """
    t0 = time.perf_counter()
    root, out = Path(root), Path(out)
    if not root.is_dir():
        raise ValueError(f"{root}: not a directory")
    cases = find_cases(root, exclude=[out])
    if not cases:
        raise ValueError(f"{root}: no case directory (holding case.toml) found")
    rout = Path(os.path.abspath(out)).resolve()
    if rout == root.resolve():
        raise OutputError(f"--out {out} is the cases' root: the outputs would land among the cases; "
                          f"choose another output directory")
    for c in cases:
        rel = relation(rout, c.resolve())
        if rel in ("same", "inside"):
            raise OutputError(f"--out {out} {'is' if rel == 'same' else 'lies inside'} the case directory "
                              f"{c}; a case directory is input only: choose another output directory")
    out = check_output_dir(out).path
    if (out / "index.html").exists() or (out / "summary.json").exists():
        prev = _read_json(out / "summary.json")
        if not (isinstance(prev, dict) and prev.get("format") == SUMMARY_FORMAT):
            raise OutputError(f"--out {out} holds an index.html or summary.json that spinereport did not "
                              f"write; it is not overwritten: choose another output directory")
    with BatchLock(out):
        return _run_locked(root, out, cases, jobs=jobs, force=force, executor=executor, runner=runner,
                           options=options, progress=progress, version=version, t0=t0)


def _tasks(root: Path, out: Path, cases: list[Path], *, force, runner, options, version):
    """The summary rows decided without running (duplicates, unusable output
    directories, unchanged cases) and the tasks to run."""
    rows, tasks, seen = {}, [], {}
    for cdir in cases:
        name = case_name(cdir)
        key = str(cdir)
        dname = case_dir_name(name)
        problem = ""
        if name in seen:
            problem = f"duplicate case name {name!r}: already used by {seen[name]}"
        else:
            seen[name] = str(cdir)
            problem = _target_problem(out / dname, cases, root)
        if problem:
            rows[key] = _blank_row(name, cdir, status="failed", ran=True, exit_code=1, message=problem,
                                   dir_name=dname)
            continue
        # the options are part of what a result depends on: a run with others is a change
        digest = input_hash(cdir, version=version if options is None else
                            f"{version} options {hashlib.sha256(repr(options).encode()).hexdigest()[:16]}")
        if not force and _unchanged(out / dname, digest, version):
            rows[key] = _row(out, name, cdir, ran=False, dir_name=dname)
            continue
        tasks.append(CaseTask(str(cdir), str(out), name, digest, version, runner, options, dname))
    tasks.sort(key=lambda t: -case_bytes(t.case_dir))   # stable: equal sizes keep path order
    return rows, tasks


def _run_locked(root, out, cases, *, jobs, force, executor, runner, options, progress, version, t0):
    remove_stale_staging(out)                 # left by a batch or worker that was killed
    for stale in [out / ".index.html.tmp", *out.glob(".summary.json.*.tmp")]:
        stale.unlink(missing_ok=True)

    summary = BatchSummary(str(root), str(out), software_version=version,
                           created=_dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat())
    rows, tasks = _tasks(root, out, cases, force=force, runner=runner, options=options, version=version)
    with _progress(len(tasks), progress) as bar:
        if tasks:
            own = executor is None
            ex = executor or _new_pool(jobs or os.cpu_count() or 1)
            try:
                done, broken = _execute(ex, tasks, out, bar)
            except BaseException:       # interrupted (Ctrl-C, SIGTERM): stop, clean up, re-raise
                if own:
                    _stop_pool(ex)
                    remove_stale_staging(out)
                raise
            finally:
                if own:
                    ex.shutdown(wait=True, cancel_futures=True)
            # A worker that died took its pool down: run those cases again one at a
            # time, each in a fresh process, so only the culprit is lost.
            for t in broken:
                remove_stale_staging(out)
                one = _new_pool(1)
                try:
                    more, again = _execute(one, [t], out, bar)
                except BaseException:
                    _stop_pool(one)
                    remove_stale_staging(out)
                    raise
                finally:
                    one.shutdown(wait=True, cancel_futures=True)
                if again:
                    remove_stale_staging(out)
                    more = [_record_failure(out, t, "the process running this case died "
                                                   "(killed, out of memory or a crash in native code)")]
                    bar.update(1)
                done += more
            for r in done:
                rows[r["case_dir"]] = r
    summary.rows = [rows[str(c)] for c in cases]
    summary.exit_code = 0 if all(r["status"] == "ok" for r in summary.rows) else 1
    summary.seconds = time.perf_counter() - t0
    write_index(summary, out)
    return summary


def write_index(summary: BatchSummary, out) -> dict:
    """Write ``OUT/summary.json`` and ``OUT/index.html``, each renamed into place whole."""
    from .report import template_env
    from .results import write_json_atomic

    out = Path(out)
    write_json_atomic(out / "summary.json", _clean(summary.to_json()))
    text = template_env().get_template("index.html.j2").render(
        summary=summary.to_json(), rows=summary.rows, counts=summary.counts())
    tmp = out / ".index.html.tmp"
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, out / "index.html")
    return {"html": out / "index.html", "json": out / "summary.json"}


def _clean(x):
    """JSON-ready copy: non-finite floats become null."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


# ---------------------------------------------------------------- command line

def add_arguments(parser) -> None:
    """Arguments of ``spinereport batch``."""
    parser.add_argument("root", help="directory holding case directories (each with case.toml)")
    parser.add_argument("--out", required=True, help="output directory (OUT/<case name>/ per case)")
    parser.add_argument("--jobs", "-j", type=int, default=None,
                        help="local worker processes (default: the number of CPUs)")
    parser.add_argument("--force", action="store_true", help="run unchanged cases too")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run the cases on this Dask scheduler (e.g. tcp://host:8786) instead "
                             "of local processes; OUT must be reachable by its workers")
    parser.add_argument("--mail-to", metavar="ADDR", action="append", default=[],
                        help="mail the PDFs of the new or changed cases and the summary to ADDR "
                             "(repeatable); SMTP settings from SPINEREPORT_SMTP_* or --mail-config")
    parser.add_argument("--mail-config", metavar="FILE",
                        help="TOML file with [smtp] host, port, user, password, starttls, from")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_image_arguments(parser)


def run(args) -> int:
    """``spinereport batch``: exit status 0, 1 or 2 as the module docstring says."""
    from . import mail

    if args.jobs is not None and args.jobs < 1:
        print("spinereport batch: --jobs must be at least 1", file=sys.stderr)
        return 2
    mail_cfg = None
    if args.mail_to:
        try:
            mail_cfg = mail.load_config(args.mail_config)
        except mail.MailConfigError as exc:
            print(f"spinereport batch: {exc}", file=sys.stderr)
            return 2
    client = None
    executor = None
    try:
        if args.scheduler:
            try:
                from distributed import Client

                client = Client(args.scheduler, timeout="20s")
            except Exception as exc:
                print(f"spinereport batch: cannot reach the Dask scheduler {args.scheduler}: {exc}",
                      file=sys.stderr)
                return 2
            executor = client.get_executor()
        try:
            options = None
            from .pipeline import RunOptions

            if args.no_image_contours or args.image_method != RunOptions.image_method:
                options = RunOptions(image_contours=not args.no_image_contours, image_method=args.image_method)
            summary = run_batch(args.root, args.out, jobs=args.jobs, force=args.force,
                                executor=executor, progress=not args.no_progress, options=options)
        except (ValueError, OutputError, BatchBusy) as exc:
            print(f"spinereport batch: {exc}", file=sys.stderr)
            return 2
    finally:
        if client is not None:
            client.close()
    c = summary.counts()
    print(f"{len(summary.rows)} cases: {c['ok']} ok, {c['failed']} failed, {c['unreadable']} unreadable, "
          f"{c['error']} crashed; {c['unchanged']} unchanged; index: {Path(args.out) / 'index.html'}",
          file=sys.stderr)
    code = summary.exit_code
    if mail_cfg is not None:
        try:
            msg = mail.batch_message(summary, sender=mail_cfg.sender, to=args.mail_to)
            mail.send(msg, mail_cfg)
            print(f"spinereport batch: mailed {len(summary.changed)} changed case(s) to "
                  f"{', '.join(args.mail_to)}", file=sys.stderr)
        except (OSError, mail.MailError) as exc:
            print(f"spinereport batch: mail not sent: {exc}", file=sys.stderr)
            code = code or 1
    return code
