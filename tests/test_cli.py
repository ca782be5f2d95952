"""The command line: every subcommand is listed, and a ``run`` does not load the modules
of the subcommands it does not use (the simulator, the CT models)."""
from __future__ import annotations

import subprocess
import sys

import pytest

from spinereport.cli import build_parser, main


def test_run_does_not_import_the_simulator_or_the_ct_models():
    code = ("import sys; from spinereport.cli import build_parser; "
            "a = build_parser('run').parse_args(['run', 'C', '--out', 'O', '--image-method', 'intensity']); "
            "print(a.image_method, 'spinereport.sim.simulate' in sys.modules, 'spinereport.ctmodels' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["intensity", "False", "False"]


def test_every_subcommand_is_listed_and_its_own_arguments_parse(capsys):
    full = build_parser()
    for cmd in ("run", "demo", "batch", "simulate", "models"):
        assert cmd in full.format_help()
    args = build_parser("simulate").parse_args(["simulate", "OUT", "--modality", "eos"])
    assert args.modality == "eos" and callable(args.func)
    # the subcommand named on the line is built whole: its own options show in --help
    with pytest.raises(SystemExit) as exc:
        main(["models", "--help"])
    assert exc.value.code == 0
    assert "--levels" in capsys.readouterr().out
