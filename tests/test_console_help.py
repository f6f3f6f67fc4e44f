"""Every console command of pyproject.toml, and every research diagnostic (``python -m
lerobot_gstvla.experiments.<name>``), answers --help: exit status 0 and a usage text that names the
command's own flags (argparse reads the config fields' comments as help; a bare % in one crashes it)."""

from __future__ import annotations

import contextlib
import importlib
import io
import pkgutil
import sys
import tomllib

import pytest
from paths import REPO

SCRIPTS = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_the_command_answers_help(name, monkeypatch):
    module, function = SCRIPTS[name].split(":")
    main = getattr(importlib.import_module(module), function)
    monkeypatch.setattr(sys, "argv", [name, "--help"])
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exit_:
        main()
    assert exit_.value.code in (0, None), f"{name} --help exited {exit_.value.code}"
    text = out.getvalue()
    assert "usage:" in text and "--help" in text and len(text.splitlines()) > 3, text[:500]


EXPERIMENTS = sorted(
    m.name for m in pkgutil.iter_modules(importlib.import_module("lerobot_gstvla.experiments").__path__)
)


def test_the_experiments_are_modules_not_console_commands():
    assert {"compare", "cot_success", "handover", "probe", "visibility"} <= set(EXPERIMENTS)
    targets = {target.split(":")[0] for target in SCRIPTS.values()}
    assert not {f"lerobot_gstvla.experiments.{name}" for name in EXPERIMENTS} & targets


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_each_experiment_answers_help(name, monkeypatch):
    """``python -m lerobot_gstvla.experiments.<name> --help``, in this process."""
    module = importlib.import_module(f"lerobot_gstvla.experiments.{name}")
    monkeypatch.setattr(sys, "argv", [f"{module.__name__}", "--help"])
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exit_:
        module.main()
    assert exit_.value.code in (0, None), f"{name} --help exited {exit_.value.code}"
    text = out.getvalue()
    assert "usage:" in text and "--help" in text and len(text.splitlines()) > 3, text[:500]
