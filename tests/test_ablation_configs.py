"""Every shipped ``policies_config/ablation_*.json`` trains: one optimizer step on the paper's shapes.

The policy of each file is decoded as ``lerobot-train --config_path`` decodes it, then built with
random weights (no downloads) at the paper's widths, patch size and image size, with one block in the
SigLIP encoder and in the LM so that a CPU builds each in seconds: shape bugs of an ablation (a patch size
of 14, a 16 x 16 grid, a 1152-wide feature) show up, the depth of the stacks does not matter for them.
"""

from __future__ import annotations

import json
from dataclasses import replace

import draccus
import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import make_policy, make_pre_post_processors
from paths import REPO
from synthetic_data import synthetic_dataset

import lerobot_policy_gstvla  # noqa: F401
from lerobot_gstvla.model.presets import QWEN25_05B_CONFIG

# The files this module trains, named one by one: test_every_ablation_file_is_tested compares them with
# the folder, so a new policies_config/ablation_*.json fails until it is added here.
ABLATIONS = [
    "ablation_alpha_one.json",
    "ablation_dense_ffn.json",
    "ablation_isotropic.json",
    "ablation_mu_zero.json",
    "ablation_ng_256.json",
    "ablation_ng_64.json",
    "ablation_no_action_stream.json",
    "ablation_no_c1.json",
    "ablation_no_c2.json",
    "ablation_no_c3.json",
    "ablation_no_c4.json",
    "ablation_no_dacot.json",
    "ablation_no_stage1.json",
    "ablation_pe_learned2d.json",
    "ablation_pool_average.json",
    "ablation_tokens_dense_depth.json",
    "ablation_tokens_point.json",
    "ablation_tokens_surface_normal.json",
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synthetic_dataset(tmp_path_factory.mktemp("ds") / "synthetic", episodes=1, frames=4)


def paper_shapes_random_weights(cfg):
    enc = cfg.encoder
    siglip = {**enc.semantic_config_overrides, "num_hidden_layers": 1}
    cfg.encoder = replace(enc, semantic_random_init=True, semantic_config_overrides=siglip)
    # the DA-CoT BPE tokenizer of the random-weight paper preset has 1024 tokens: the LM vocabulary matches it
    lm = {**QWEN25_05B_CONFIG, "num_hidden_layers": 1, "vocab_size": 1024}
    cfg.reasoning = replace(cfg.reasoning, lm_config=lm, tokenizer="dacot_bpe")
    return cfg


def test_every_ablation_file_is_tested():
    """Pins that the parametrized test below trains every shipped file: the names it is parametrized
    with (the explicit ABLATIONS list) equal the files in policies_config/ now, so an ablation file added
    without a test here, or a listed file that was removed, fails."""
    on_disk = {p.name for p in (REPO / "policies_config").glob("ablation_*.json")}
    marks = test_ablation_file_trains_one_step_on_the_papers_shapes.pytestmark
    tested = {v for m in marks if m.name == "parametrize" and m.args[0] == "name" for v in m.args[1]}
    assert len(tested) == len(ABLATIONS)  # no name listed twice
    assert tested == on_disk, {"untested": on_disk - tested, "missing": tested - on_disk}
    assert len(on_disk) >= 18 and "ablation_tokens_dense_depth.json" in on_disk


@pytest.mark.parametrize("name", ABLATIONS)
def test_ablation_file_trains_one_step_on_the_papers_shapes(name, dataset):
    policy_dict = json.loads((REPO / "policies_config" / name).read_text())["policy"]
    cfg = draccus.decode(PreTrainedConfig, policy_dict)
    cfg = paper_shapes_random_weights(cfg)
    cfg.device = "cpu"
    assert cfg.encoder.image_size == 224 and cfg.encoder.semantic_config_overrides["patch_size"] == 14
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=dataset.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    batch = pre(next(iter(torch.utils.data.DataLoader(dataset, batch_size=2))))
    params = [p for group in policy.get_optim_params() for p in group["params"]]
    before = [p.detach().clone() for p in params]
    opt = torch.optim.AdamW(params, lr=1e-4)
    policy.train()
    loss, terms = policy.forward(batch)
    assert torch.isfinite(loss) and loss.item() > 0, terms
    loss.backward()
    opt.step()
    changed = sum(not torch.equal(a, p.detach()) for a, p in zip(before, params, strict=True))
    assert changed > 0.5 * len(params), f"{name}: only {changed} of {len(params)} trainable tensors moved"
