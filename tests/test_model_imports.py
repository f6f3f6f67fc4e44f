"""model/ imports no LeRobot (docs/design.md, Layout): each of its modules, imported in a fresh interpreter,
loads neither ``lerobot`` nor ``gymnasium``; ``lerobot_gstvla`` itself registers nothing."""

from __future__ import annotations

import json
import pkgutil
from pathlib import Path

from paths import fresh_interpreter

import lerobot_gstvla.model

FORBIDDEN = ("lerobot", "gymnasium")


def _model_modules() -> list[str]:
    """Every module of lerobot_gstvla/model/, found on disk (a new module is checked without listing it)."""
    path = Path(lerobot_gstvla.model.__file__).parent
    return ["lerobot_gstvla.model"] + [
        f"lerobot_gstvla.model.{m.name}" for m in pkgutil.iter_modules([str(path)])
    ]


def _loaded_after(imports: list[str]) -> dict:
    """Imports ``imports`` in a fresh interpreter (this one's PYTHONPATH): the packages of FORBIDDEN
    that got loaded."""
    probe = (
        "import importlib, json, sys\n"
        f"for name in {imports!r}:\n"
        "    importlib.import_module(name)\n"
        f"print(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}} & set({FORBIDDEN!r}))))\n"
    )
    return json.loads(fresh_interpreter(probe))


def test_model_modules_are_found():
    modules = _model_modules()
    for name in ("gstvla", "gst", "render", "reasoning", "action_expert", "text", "ensembling", "presets"):
        assert f"lerobot_gstvla.model.{name}" in modules


def test_importing_model_loads_neither_lerobot_nor_gymnasium():
    # all of model/ at once, plus the DA-CoT record it renders and the package itself
    assert _loaded_after(["lerobot_gstvla", *_model_modules(), "lerobot_gstvla.dacot.schema"]) == []


def test_a_model_runs_without_lerobot():
    """The tiny model builds and samples an action chunk in an interpreter that never loads LeRobot."""
    probe = (
        "import sys, torch\n"
        "from lerobot_gstvla.model.gstvla import GSTVLAModel, ModelInputs\n"
        "from lerobot_gstvla.model.presets import tiny_model_config\n"
        "from lerobot_gstvla.model.text import encode_instructions\n"
        "torch.manual_seed(0)\n"
        "m = GSTVLAModel(tiny_model_config(state_dim=8, action_dim=4)).eval()\n"
        "ids, mask = encode_instructions(m.tokenizer, ['pick the cube'], m.cfg.reasoning.max_instruction_tokens)\n"
        "K = torch.tensor([[[100.0, 0, 64], [0, 100.0, 64], [0, 0, 1]]])\n"
        "x = ModelInputs(torch.rand(1, 3, 128, 128), K, torch.zeros(1, 8), ids, mask, depth=torch.full((1, 1, 128, 128), 0.8))\n"
        "out = m.sample_actions(x, generate_cot=False)\n"
        "print(tuple(out.actions.shape), bool(torch.isfinite(out.actions).all()),\n"
        "      sorted({k.split('.')[0] for k in sys.modules} & {'lerobot', 'gymnasium'}))\n"
    )
    assert fresh_interpreter(probe) == "(1, 10, 4) True []"
