"""The training step, as ``lerobot-train`` runs it, split into its parts, on three paths side by side.

Rows per stage (1, 2, 3) of the tiny preset at the demo's batch (scripts/demo.py: 16) and image size
(128 px), with the feature cache the tiny preset sets (``feature_cache_mb``), warm (one epoch through the
frozen encoder first, as after a stage's first epoch):

- ``data``: one batch from a DataLoader over a LeRobotDataset of the demo's layout (RGB PNG, depth as
  uint16 millimetre PNG as ``gstvla-record`` writes it, per-frame K, state 8, action 4, DA-CoT targets with
  all four thoughts), read in this process (``--num_workers=0``; the demo's one worker overlaps it with
  the update);
- ``preprocess``: the policy's preprocessor on that batch (checks, depth to metres, tokens, normaliser);
- ``forward``, ``backward``, ``optimizer`` (gradient clipping, AdamW with the policy's parameter groups,
  zero_grad), as ``update_policy`` of lerobot/scripts/lerobot_train.py runs them; ``update`` is the three
  timed together (what ``lerobot-train`` logs as ``updt_s``), ``step`` all five;
- ``forward <module>``: the forward by module (the ``gstvla.*`` ``record_function`` labels of
  ``GSTVLAModel``: encoder / cache, GST, render loss, reasoning, expert) from ``torch.profiler`` over
  the timed steps (its own overhead included; labels inside the compiled losses are not recorded);
- ``forward encoder, cache miss``: the frozen encoder on a batch (what a frame costs in the first epoch).

Paths (``speed_overrides``, docs/speed.md §4): ``plain`` is the tiny preset as configured, the reference
the tests compare against; ``fast`` switches on the fused renderer, the dense MoE dispatch and the fused
AdamW (what ``gstvla-demo`` trains with); ``compiled`` adds ``loss.compile``. ``x_plain`` is
the plain row over the row, ``first_update_s`` the first step (with the compiles). Each timing is the
median (``ms``) and minimum (``min_ms``) over the repeats after warm-up; nothing asserts a time. The paper
preset (``paper_model_config(random_init=True)``, random weights, nothing downloaded) is timed the same
way, plain and fast, with one block per stack (SigLIP, LM and expert layers), so its shape mix is seen,
at batch 2, from tensors in the preprocessor's output shapes.

``loss_check`` trains 200 steps of each stage (chained as the demo chains them) on every path with the
same seeds and data, and on the plain path with other random draws, and compares the loss curves.

    python -m lerobot_gstvla.bench.train [--quick] [--out rows.json]
    python -m lerobot_gstvla.bench --sections train
    python -m lerobot_gstvla.bench.train losses [steps] [paths]   # the loss check (paths: plain,fast,...)
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

from lerobot_gstvla.bench.cli import section_main
from lerobot_gstvla.bench.timing import Timing, time_ms

SIZE, BATCH, CAMERA = 128, 16, "front"  # scripts/demo.py: image_size, batch_size; gstvla-record's camera
FPS, STATE_DIM, ACTION_DIM = 10, 8, 4  # gstvla_fetch
PAPER_BATCH = 2
MODULES = ("encode", "gst", "render_loss", "reasoning", "expert")  # GSTVLAModel.forward's labels
INSTRUCTIONS = (
    "move the gripper to the purple target",
    "push the red cube to the purple target",
    "pick up the red cube and move it to the purple target",
    "pick up the green cube and place it on the purple target",
)


# ---- the demo's data layout ------------------------------------------------------------------------


def _intrinsics() -> np.ndarray:
    f = SIZE / (2 * np.tan(np.deg2rad(45.0) / 2))
    return np.array([[f, 0, SIZE / 2], [0, f, SIZE / 2], [0, 0, 1]], dtype=np.float32)


def _record(rng: np.random.Generator):
    """A DA-CoT record with every thought, at the scale of the Fetch scenes (about 58 tokens of text)."""
    from lerobot_gstvla.dacot.schema import DaCoT

    def vec(std: float) -> tuple[float, ...]:
        return tuple(rng.normal(0.0, std, 3).tolist())

    normal = rng.normal(size=3)
    normal /= np.linalg.norm(normal)
    return DaCoT(
        centroid=(*rng.uniform(-0.2, 0.2, 2).tolist(), float(rng.uniform(0.6, 1.0))),
        contact_offset=vec(0.03),
        approach_normal=tuple(normal.tolist()),
        object_to_target=vec(0.2),
        object_to_table=vec(0.05),
        pre_grasp=vec(0.08) + vec(0.3),
        grasp=vec(0.08) + vec(0.3),
        retract=vec(0.08) + vec(0.3),
    )


def _frame(rng: np.random.Generator, episode: int, t: int) -> dict:
    """A table plane at 0.9 m with a cube in front of it that moves with the episode and time."""
    from lerobot_gstvla.data.depth import depth_as_recorded
    from lerobot_gstvla.keys import ACTION, OBS_DACOT, OBS_DACOT_VALID, OBS_STATE, CameraKeys

    keys = CameraKeys(CAMERA)
    u, v = 30 + (7 * episode + 2 * t) % 60, 40 + (5 * episode) % 40
    depth = np.full((SIZE, SIZE, 1), 0.9, dtype=np.float32)
    depth[v : v + 16, u : u + 16] = 0.8
    depth[:4] = 0.0  # an invalid band, as at a sensor's border
    rgb = rng.integers(60, 120, (SIZE, SIZE, 3), dtype=np.uint8)
    rgb[v : v + 16, u : u + 16] = (200, 40, 40)
    vec, valid = _record(rng).to_vector()
    return {
        keys.image: rgb,
        keys.depth: depth_as_recorded(depth),
        keys.intrinsics: _intrinsics(),
        OBS_STATE: rng.normal(0, 0.1, STATE_DIM).astype(np.float32),
        ACTION: rng.normal(0, 0.5, ACTION_DIM).astype(np.float32),
        OBS_DACOT: vec,
        OBS_DACOT_VALID: valid,
        "task": INSTRUCTIONS[episode % len(INSTRUCTIONS)],
    }


def make_dataset(root: Path, episodes: int, frames: int, chunk: int):
    """A LeRobotDataset of the demo's layout (module docstring), read back as lerobot-train reads it."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_gstvla.dacot.schema import DACOT_DIM
    from lerobot_gstvla.data.writer import camera_features
    from lerobot_gstvla.keys import ACTION, OBS_DACOT, OBS_DACOT_VALID, OBS_STATE

    features = {
        **camera_features(CAMERA, SIZE, SIZE, video=False),
        OBS_STATE: {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        ACTION: {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
        OBS_DACOT: {"dtype": "float32", "shape": (DACOT_DIM,), "names": None},
        OBS_DACOT_VALID: {"dtype": "bool", "shape": (DACOT_DIM,), "names": None},
    }
    repo_id = "local/bench_train"
    ds = LeRobotDataset.create(repo_id, FPS, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for e in range(episodes):
        for t in range(frames):
            ds.add_frame(_frame(rng, e, t))
        ds.save_episode()
    ds.finalize()
    return LeRobotDataset(repo_id, root=root, delta_timestamps={ACTION: [i / FPS for i in range(chunk)]})


# ---- one training step ------------------------------------------------------------------------------


PATHS = ("plain", "fast", "compiled")


def speed_overrides(cfg, path: str) -> dict:
    """GSTVLAConfig overrides of the training step's speed switches (docs/speed.md §4): none on the plain
    path (the preset as configured); the fused renderer, the dense MoE dispatch and the fused AdamW on the fast one;
    and the compiled losses on top of those on the compiled one."""
    if path not in PATHS:
        raise ValueError(f"path {path!r}: expected one of {PATHS}")
    if path == "plain":
        return {}
    return {
        "render": replace(cfg.render, fused=True),
        "expert": replace(cfg.expert, moe_dispatch="dense"),
        "loss": replace(cfg.loss, fused_adamw=True, compile=path == "compiled"),
    }


def tiny_policy(ds, stage: int, path: str = "plain"):
    """The tiny preset's policy for ``ds`` as lerobot-train makes it (make_policy), with its processors,
    with the speed switches of ``path`` (speed_overrides)."""
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig

    cfg = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, stage=stage)
    cfg = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, stage=stage, **speed_overrides(cfg, path))
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    return policy, pre


def optimizer_for(policy) -> tuple[torch.optim.Optimizer, float]:
    """AdamW on the policy's parameter groups with its preset (lerobot-train's make_optimizer_and_scheduler),
    fused with ``loss.fused_adamw``."""
    preset = policy.config.get_optimizer_preset()
    return preset.build(policy.get_optim_params()), preset.grad_clip_norm


class Step:
    """lerobot-train's update_policy without the accelerator (a no-op on one CPU): forward, backward,
    gradient clipping, optimizer step, zero_grad; each part callable on its own so it can be timed."""

    def __init__(self, policy):
        self.policy = policy
        self.optimizer, self.clip = optimizer_for(policy)
        self.loss, self.terms = None, {}

    def forward(self, batch: dict) -> None:
        self.policy.train()
        self.loss, self.terms = self.policy(batch)

    def backward(self) -> None:
        self.loss.backward()

    def optimize(self) -> None:
        torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.clip)
        self.optimizer.step()
        self.optimizer.zero_grad()

    def update(self, batch: dict) -> dict[str, float]:
        """One optimizer step; the loss terms of its forward."""
        self.forward(batch)
        self.backward()
        self.optimize()
        return self.terms


class Batches:
    """Batches of a DataLoader over ``ds`` as lerobot-train draws them (shuffled, seeded, cycling), raw
    and preprocessed (uint8 RGB to [0, 1] first, as lerobot-train's _preprocess_dataset_batch)."""

    def __init__(self, ds, pre, seed: int = 0):
        self.pre = pre
        self.loader = torch.utils.data.DataLoader(
            ds, batch_size=BATCH, shuffle=True, num_workers=0, generator=torch.Generator().manual_seed(seed)
        )
        self.it = iter(self.loader)

    def raw(self) -> dict:
        try:
            return next(self.it)
        except StopIteration:
            self.it = iter(self.loader)
            return next(self.it)

    def preprocess(self, raw: dict) -> dict:
        from lerobot_gstvla.keys import CameraKeys

        raw = dict(raw)
        image = CameraKeys(CAMERA).image
        if raw[image].dtype == torch.uint8:
            raw[image] = raw[image].float() / 255.0
        return self.pre(raw)

    def next(self) -> dict:
        return self.preprocess(self.raw())


def _split_times(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, Timing]:
    """The parts of one step, each timed, run in order ``repeats`` times."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(1e3 * (time.perf_counter() - t0))
    return {name: Timing(tuple(t)) for name, t in times.items()}


def module_times(step: Callable[[], object], steps: int) -> dict[str, float]:
    """Median milliseconds per step of each ``gstvla.<module>`` label of the forward, from torch.profiler
    (labels inside a compiled region are not recorded: 0)."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            step()
    per_step: dict[str, list[float]] = {m: [] for m in MODULES}
    for event in prof.events():
        name = event.name.removeprefix("gstvla.")
        if event.name.startswith("gstvla.") and name in per_step:
            per_step[name].append(event.cpu_time_total / 1e3)
    return {m: statistics.median(t) if t else 0.0 for m, t in per_step.items()}


def _row(name: str, t: Timing, **extra) -> dict:
    return {"name": name, "ms": t.median_ms, "min_ms": t.min_ms, **extra}


def stage_rows(ds, stage: int, path: str, repeats: int, warmup: int) -> list[dict]:
    """The rows of one stage on one path (module docstring)."""
    from lerobot_gstvla.keys import CameraKeys

    policy, pre = tiny_policy(ds, stage, path)
    step, data = Step(policy), Batches(ds, pre)
    keys = CameraKeys(CAMERA)
    for _ in range(len(data.loader)):  # one epoch through the frozen encoders: the feature cache is warm
        b = data.next()
        policy.model.encode(b[keys.image], b[keys.depth], b["index"])
    raws = [data.raw() for _ in range(repeats)]
    data_t = time_ms(data.raw, repeats)
    pre_t = time_ms(lambda: data.preprocess(raws[0]), repeats)
    batches = [data.preprocess(r) for r in raws]
    cursor = iter(range(10**9))

    def next_batch() -> dict:
        return batches[next(cursor) % len(batches)]

    start = time.perf_counter()
    step.update(next_batch())  # the compiled path compiles here
    first_ms = 1e3 * (time.perf_counter() - start)
    for _ in range(warmup):
        step.update(next_batch())
    current: dict = {}
    parts = _split_times(
        {
            "forward": lambda: (current.update(b=next_batch()), step.forward(current["b"])),
            "backward": step.backward,
            "optimizer": step.optimize,
        },
        repeats,
    )
    update = time_ms(lambda: step.update(next_batch()), repeats, warmup=0)
    whole = time_ms(lambda: step.update(data.next()), repeats, warmup=0)
    modules = module_times(lambda: step.update(next_batch()), max(2, repeats // 2))
    miss = time_ms(lambda: policy.model.semantic_encoder(batches[0][keys.image]), 3)
    tag = f"tiny s{stage} {path}"
    rows = [
        _row(f"{tag} data (DataLoader batch)", data_t, part="data"),
        _row(f"{tag} preprocess", pre_t, part="preprocess"),
        *(_row(f"{tag} {p}", parts[p], part=p) for p in ("forward", "backward", "optimizer")),
        _row(f"{tag} update (forward+backward+optimizer)", update, part="update"),
        _row(f"{tag} step (data+preprocess+update)", whole, part="step"),
    ]
    rows += [{"name": f"{tag} forward {m}", "ms": ms, "part": f"forward.{m}"} for m, ms in modules.items()]
    rows.append(_row(f"{tag} forward encoder, cache miss (batch {BATCH})", miss, part="encoder_miss"))
    rows[0]["first_update_s"] = first_ms / 1e3  # with the compiles of the fused renderer and the losses
    for r in rows:
        r |= {"preset": "tiny", "stage": stage, "path": path, "batch": BATCH}
    return rows


# ---- the paper preset -------------------------------------------------------------------------------


def paper_model_inputs(model, batch: int):
    """ModelInputs in the preprocessor's output shapes for the paper preset (224 px, state and action 7)."""
    from lerobot_gstvla.dacot.schema import render
    from lerobot_gstvla.model.geometry import intrinsics_from_fovy
    from lerobot_gstvla.model.gstvla import ModelInputs
    from lerobot_gstvla.model.text import encode_cot, encode_instructions

    cfg, g = model.cfg, torch.Generator().manual_seed(0)
    size = cfg.encoder.image_size
    depth = torch.full((batch, 1, size, size), 0.9)
    depth[:, :, size // 3 : size // 2, size // 3 : size // 2] = 0.8
    rng = np.random.default_rng(0)
    texts = [render(_record(rng), decimals=cfg.reasoning.cot_decimals) for _ in range(batch)]
    words = encode_instructions(model.tokenizer, list(INSTRUCTIONS[:batch]) * batch, 48)
    cot = encode_cot(model.tokenizer, texts, cfg.reasoning.max_cot_tokens)
    return ModelInputs(
        images=torch.rand(batch, 3, size, size, generator=g),
        intrinsics=intrinsics_from_fovy(45.0, size, size).expand(batch, 3, 3),
        state=torch.randn(batch, cfg.state_dim, generator=g),
        instruction_ids=words[0][:batch],
        instruction_mask=words[1][:batch],
        depth=depth,
        cot_ids=cot[0],
        cot_mask=cot[1],
        actions=torch.randn(batch, cfg.expert.chunk_size, cfg.action_dim, generator=g),
        action_is_pad=torch.zeros(batch, cfg.expert.chunk_size, dtype=torch.bool),
        frame_ids=torch.arange(batch),
    )


def paper_rows(stage: int, path: str, repeats: int, warmup: int) -> list[dict]:
    """The paper preset's step at PAPER_BATCH with one block per stack; the stage's roles train (stage 2
    with the LM base, as for a random LM)."""
    from lerobot_gstvla.model.encoders import FrozenFeatureCache
    from lerobot_gstvla.model.gstvla import STAGE_ROLES, GSTVLAModel
    from lerobot_gstvla.model.presets import paper_model_config

    cfg = paper_model_config(random_init=True)
    cfg.encoder.semantic_config_overrides = {**cfg.encoder.semantic_config_overrides, "num_hidden_layers": 1}
    cfg.reasoning.lm_config = {**cfg.reasoning.lm_config, "num_hidden_layers": 1}
    cfg.expert = replace(cfg.expert, num_layers=1)
    for name, section in speed_overrides(cfg, path).items():
        setattr(cfg, name, section)
    torch.manual_seed(0)
    model = GSTVLAModel(cfg).train()
    model.feature_cache = FrozenFeatureCache(1 << 30)
    roles = model.parameter_roles()
    trainable = STAGE_ROLES[stage] | ({"lm_base"} if stage == 2 else set())
    for n, p in model.named_parameters():
        p.requires_grad_(roles[n] in trainable)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-4, weight_decay=1e-2, fused=cfg.loss.fused_adamw or None)
    x = paper_model_inputs(model, PAPER_BATCH)
    if stage == 1:
        x.cot_ids = x.cot_mask = None
    state = {}

    def forward():
        state["loss"] = model(x)[0]

    def optimize():
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        optimizer.zero_grad()

    def update():
        forward()
        state["loss"].backward()
        optimize()

    start = time.perf_counter()
    update()
    first_s = time.perf_counter() - start
    for _ in range(warmup):
        update()
    parts = _split_times(
        {"forward": forward, "backward": lambda: state["loss"].backward(), "optimizer": optimize}, repeats
    )
    whole = time_ms(update, repeats, warmup=0)
    modules = module_times(update, max(1, repeats // 2))
    tag = f"paper s{stage} {path} (1 block per stack)"
    rows = [_row(f"{tag} {p}", parts[p], part=p) for p in ("forward", "backward", "optimizer")]
    rows.append(_row(f"{tag} update (forward+backward+optimizer)", whole, part="update"))
    rows += [{"name": f"{tag} forward {m}", "ms": ms, "part": f"forward.{m}"} for m, ms in modules.items()]
    rows[0]["first_update_s"] = first_s
    for r in rows:
        r |= {"preset": "paper", "stage": stage, "path": path, "batch": PAPER_BATCH}
    return rows


def _speedups(rows: list[dict]) -> None:
    """``x_plain`` on the rows of the other paths: the plain row of the same preset, stage and part over it."""
    plain = {(r["preset"], r["stage"], r["part"]): r["ms"] for r in rows if r["path"] == "plain"}
    for r in rows:
        ref = plain.get((r["preset"], r["stage"], r["part"]))
        if r["path"] != "plain" and ref and r["ms"]:
            r["x_plain"] = ref / r["ms"]


# (stage, path) of the rows. The full run times every stage on every path, side by side; the paper preset
# is not compiled (minutes per stage). The quick run (the tests): stage 2, plain and fast (the fused
# renderer compiles), and the paper preset's plain stage 2.
TINY_RUNS = tuple((stage, path) for stage in (1, 2, 3) for path in PATHS)
PAPER_RUNS = tuple((stage, path) for stage in (1, 2, 3) for path in ("plain", "fast"))
QUICK_TINY = ((2, "plain"), (2, "fast"))
QUICK_PAPER = ((2, "plain"),)


def run(quick: bool = False) -> list[dict]:
    repeats, warmup = (3, 1) if quick else (10, 4)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        ds = make_dataset(
            Path(tmp) / "data", episodes=2 if quick else 4, frames=24 if quick else 40, chunk=10
        )
        for stage, path in QUICK_TINY if quick else TINY_RUNS:
            rows += stage_rows(ds, stage, path, repeats, warmup)
    for stage, path in QUICK_PAPER if quick else PAPER_RUNS:
        rows += paper_rows(stage, path, 2 if quick else 4, 1)
    _speedups(rows)
    for r in rows:
        r["section"] = "train"
    return rows


# ---- the loss check: the fast paths train as the plain one --------------------------------------------


def train_curves(ds, path: str, steps: int, draw_seed: int = 0) -> dict[int, list[dict[str, float]]]:
    """The loss terms of ``steps`` optimizer steps of each stage on ``path``, the stages chained as the demo
    chains them (stage s + 1 starts from stage s's weights), with the policy's cosine schedule over
    ``steps``. The initial weights and the batch order are seeded; the random draws of step i (noise,
    flow times, rays) come from a seed of ``(draw_seed, stage, i)``, so two paths with the same
    ``draw_seed`` see the same numbers, and another ``draw_seed`` shows how far the draws alone move the
    curves."""
    curves, weights = {}, None
    for stage in (1, 2, 3):
        policy, pre = tiny_policy(ds, stage, path)
        if weights is not None:
            policy.load_state_dict(weights)
        step, data = Step(policy), Batches(ds, pre, seed=stage)
        schedule = policy.config.get_scheduler_preset().build(step.optimizer, steps)
        curve = []
        for i in range(steps):
            batch = data.next()
            torch.manual_seed(1_000_003 * draw_seed + 10_007 * stage + i)
            curve.append(dict(step.update(batch)))
            schedule.step()
        curves[stage], weights = curve, policy.state_dict()
    return curves


COLUMNS = {
    "name": "row",
    "ms": "ms (median)",
    "min_ms": "ms (min)",
    "x_plain": "x plain",
    "first_update_s": "first update (s)",
}
LOSS_TERMS = ("loss", "flow_loss", "cot_loss", "depth_loss")


def loss_check(
    steps: int = 200, episodes: int = 4, frames: int = 40, paths: tuple[str, ...] = PATHS
) -> list[dict]:
    """Rows per stage and loss term: the mean over the ``steps`` steps on every path and on the plain path
    with other draws, the mean absolute step-by-step difference of each from the plain curve (that of the
    other draws is the noise the others are read against), and the means over the last quarter."""
    runs, seconds = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        ds = make_dataset(Path(tmp) / "data", episodes=episodes, frames=frames, chunk=10)
        for name, path, draw_seed in (*((p, p, 0) for p in paths), ("other_draws", "plain", 1)):
            start = time.perf_counter()
            runs[name] = train_curves(ds, path, steps, draw_seed)
            seconds[name] = time.perf_counter() - start
    tail = slice(3 * steps // 4, steps)
    rows = []
    for stage in (1, 2, 3):
        for term in LOSS_TERMS:
            curve = {name: np.array([c[term] for c in run[stage]]) for name, run in runs.items()}
            row = {"stage": stage, "term": term}
            for name, c in curve.items():
                row[name] = c.mean()
                row[f"{name} last quarter"] = c[tail].mean()
                if name != "plain":
                    row[f"|{name} - plain|"] = np.abs(c - curve["plain"]).mean()
            rows.append(row)
    rows.append({"stage": "all", "term": "wall s (with compiles)", **seconds})
    return rows


if __name__ == "__main__":
    if sys.argv[1:2] == ["losses"]:  # python -m lerobot_gstvla.bench.train losses [steps]
        from lerobot_gstvla.analysis.tables import format_table

        steps = int(sys.argv[2]) if len(sys.argv) > 2 else 200
        checked = loss_check(steps, paths=tuple(sys.argv[3].split(",")) if len(sys.argv) > 3 else PATHS)
        print(format_table(checked, columns={k: k for k in dict.fromkeys(k for r in checked for k in r)}))
    else:
        section_main("train", COLUMNS)
