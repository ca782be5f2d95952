"""Command line: ``spinereport run|batch|simulate|models``.

``main(argv=None)`` parses, builds the options, hands them to the pipeline and maps
failures to the contract's exit codes: ``run`` 0 (every level fitted), 1 (a level
failed), 2 (usage error or unreadable case). Messages go to stderr, one line each, with
no traceback for a problem in the input.
"""
from __future__ import annotations

import argparse
import os
import signal
import sys

from . import __version__

__all__ = ["main"]


#: ``--image-method``'s values (those of ``pipeline.IMAGE_METHODS``, kept here so that
#: parsing imports no numerical module).
IMAGE_METHOD_CHOICES = ("auto", "edges", "intensity", "edges+intensity")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # usage errors exit 2, as the contract says
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


def _run(args) -> int:
    from . import collector

    with collector.paused():  # the numerical modules' import makes next to no garbage
        from .case import CaseError
        from .outputs import OutputError
        from .pipeline import ReportError, RunOptions, run_to_dir

    def log(msg):
        if args.verbose:
            print(msg, file=sys.stderr)

    try:
        status = run_to_dir(args.case, args.out, log=log, options=RunOptions(
            report=not args.no_report, image_contours=not args.no_image_contours, image_method=args.image_method))
    except CaseError as exc:
        print(f"spinereport: {args.case}: {exc}", file=sys.stderr)
        return 2
    except OutputError as exc:
        print(f"spinereport: {exc}", file=sys.stderr)
        return 2
    except ReportError as exc:
        print(os.path.join(args.out, "results.json"))
        print(f"spinereport: {args.case}: {exc}", file=sys.stderr)
        return 1
    print(os.path.join(args.out, "results.json"))
    if status:
        print(f"spinereport: {args.case}: some levels failed; see results.json", file=sys.stderr)
    return status


def default_demo_cases() -> str:
    """Where ``spinereport demo`` keeps the demo cases it simulates: the user's cache
    (``$XDG_CACHE_HOME/spinereport/demo-cases``, by default ``~/.cache/...``)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "spinereport", "demo-cases")


def _demo(args) -> int:
    """Make the demo cases of the packaged recipes (first use only), run them as the
    nightly batch would, and list the reports written."""
    import json
    from pathlib import Path

    from . import batch
    from .sim.simulate import ensure_demo_cases

    cases = Path(args.cases or default_demo_cases())
    print(f"spinereport demo: demo cases in {cases}/ (simulated on first use)", file=sys.stderr)
    ensure_demo_cases(cases, verbose=True, jobs=args.jobs)
    bargs = build_parser("batch").parse_args(["batch", str(cases), "--out", args.out] +
                                      (["--jobs", str(args.jobs)] if args.jobs else []))
    status = batch.run(bargs)
    out = Path(args.out)
    summary = out / "summary.json"
    if summary.is_file():
        for row in json.loads(summary.read_text()).get("cases", []):
            for link, fname in (("report", "report.html"), ("pdf", "report.pdf")):
                if link in row.get("links", {}):
                    print(out / row["dir"] / fname)
    print(out / "index.html")
    return status


def add_image_arguments(parser) -> None:
    """The options of the image stages, shared by ``run`` and ``batch``."""
    parser.add_argument("--no-image-contours", action="store_true",
                        help="fit to the picked points only, as the paper does (no refinement with the radiographs; "
                             "centre-only levels then fail)")
    parser.add_argument("--image-method", choices=IMAGE_METHOD_CHOICES, default="auto",
                        help="how the radiographs refine the fits: auto (default: edge points along the outline, "
                             "then the DRR matched to them for the levels the edges leave and for the centre-only "
                             "levels), edges, intensity (the match alone), or edges+intensity (both in turn)")


def _command_of(argv) -> str | None:
    """The subcommand named in ``argv`` (its first word that is not an option), or None."""
    for word in sys.argv[1:] if argv is None else argv:
        if not word.startswith("-"):
            return word
    return None


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The command line's parser. With ``command``, the modules of the other subcommands
    that own their arguments (the simulator, the CT models) are not imported: they are
    listed by name and help alone, which keeps a ``run``'s start-up short."""
    p = _Parser(prog="spinereport", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"spinereport {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser("run", help="fit one case and write results.json and the report")
    r.add_argument("case", help="case directory (holding case.toml)")
    r.add_argument("--out", required=True, help="output directory")
    r.add_argument("--no-report", action="store_true", help="write results.json only")
    add_image_arguments(r)
    r.add_argument("-v", "--verbose", action="store_true", help="log each level to stderr")
    r.set_defaults(func=_run)

    d = sub.add_parser("demo", help="run the embedded demo cases (simulated on first use) into a report")
    d.add_argument("--cases", default=None,
                   help="directory to simulate the demo cases into (default: ~/.cache/spinereport/demo-cases)")
    d.add_argument("--out", default="out/demo", help="output directory (default: out/demo)")
    d.add_argument("--jobs", type=int, default=None, help="worker processes (default: all CPUs)")
    d.set_defaults(func=_demo)

    for name, module, text in (
        ("batch", "batch", "run every case under a directory, with an index and summary"),
        ("simulate", "sim.simulate", "write a simulated case with ground truth"),
        ("models", "ctmodels", "make per-level models and frames from a CT and its labels"),
    ):
        if command is not None and command != name:
            sub.add_parser(name, help=text)
            continue
        try:
            mod = __import__(f"spinereport.{module}", fromlist=["add_arguments", "run"])
        except ModuleNotFoundError as exc:
            if exc.name != f"spinereport.{module}":
                raise
            continue
        s = sub.add_parser(name, help=text)
        mod.add_arguments(s)
        s.set_defaults(func=mod.run)
    return p


def main(argv=None) -> int:
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    # One core per case: the fit is serial, and a batch spreads cases over the cores, so
    # BLAS thread pools would only oversubscribe them. Set before numpy is imported. (The
    # fit's compiled kernels are serial; numba's threads serve the simulator alone, and
    # its thread count is left alone: numba refuses a change once they are running.)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from .interrupt import Terminated, handling_signals, reraise_if_stopping

    args = build_parser(_command_of(argv)).parse_args(argv)
    try:
        with handling_signals():
            try:
                try:
                    return int(args.func(args))
                except Exception as exc:  # a stop that surfaced wrapped (see spinereport.interrupt)
                    reraise_if_stopping(exc)
                    raise
            except Terminated:
                print("spinereport: terminated", file=sys.stderr)
                return 128 + signal.SIGTERM
            except KeyboardInterrupt:
                print("spinereport: interrupted", file=sys.stderr)
                return 130
    finally:
        if argv is None:  # run as the program, which exits next; a caller from Python goes on
            from .collector import freeze_before_exit

            freeze_before_exit()


if __name__ == "__main__":
    sys.exit(main())
