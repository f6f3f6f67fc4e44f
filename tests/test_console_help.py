"""Every console command of pyproject.toml answers --help: exit status 0 and a usage text that names
the command's own flags (argparse reads the config fields' comments as help; a bare % in one crashes it)."""

from __future__ import annotations

import contextlib
import importlib
import io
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
