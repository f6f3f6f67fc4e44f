"""``gstvla-demo``: the offline end-to-end run, from expert demonstrations to one results table.

    record (gstvla-record, all Fetch RGB-D tasks in one dataset, plus held-out episodes)
    -> annotate DA-CoT targets (gstvla-annotate)
    -> lerobot-train stage 1 -> stage 2 -> stage 3 (tiny preset, each from the previous checkpoint)
    -> with --dagger_episodes: record episodes driven by stage 3's policy and labelled by the expert
       (gstvla-record --policy.path), annotate them, train stage 3 further on the union (DAgger)
    -> lerobot-eval on held-out seeds of every task
    -> DA-CoT accuracy and control-loop latency on held-out frames
    -> a picture of the Gaussian field (gstvla-visualize)
    -> results.md / results.json in --output_dir, printed as a table

``--baseline=true`` also trains LeRobot's ACT (RGB + state; ACT cannot read depth) and two paper
ablations (no DA-CoT; dense depth tokens instead of Gaussians) with the same number of optimizer steps,
and evaluates them on the same seeds; ``--act=true`` adds ACT alone. Both read the same cameras
(``--policy_cameras``, default every camera of ``--cameras``); ``--train_seed`` trains again. Every
command is the real CLI a user runs; each one's output goes to ``<output_dir>/logs/<step>.log`` (the
demo's own log: ``logs/demo.log``), and the terminal shows one progress bar per step (stderr) and the
results table (stdout).

    gstvla-demo [--output_dir=outputs/demo] [--episodes=96] [--steps='[600,1200,600]'] [--baseline=true]
"""

from __future__ import annotations

import json
import logging
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from dataclasses import asdict, dataclass, field
from pathlib import Path

import draccus
from tqdm import tqdm

from lerobot_gstvla.keys import OBS_DACOT, OBS_DACOT_VALID, SIM_SEGMENTATION, CameraKeys
from lerobot_gstvla.scripts.demo_report import format_results, parse_train_log, plot_curves, success_by_task
from lerobot_gstvla.scripts.demo_suites import Suite, suite

REPO_CONFIGS = Path(__file__).resolve().parents[3] / "policies_config"
# disjoint seed ranges: train / DAgger / held-out / eval
DEMO_SEED, DAGGER_SEED, HELDOUT_SEED, EVAL_SEED = 0, 20_000, 50_000, 100_000
# the child commands' own progress bars ("recording ...:  33%|...| 1/3 [...]"): a step's bar follows them
CHILD_BAR = re.compile(r"^\s*(?P<desc>[^|\n]*?):?\s+\d+%\|[^|]*\|\s*(?P<n>\d+)/(?P<total>\d+)")


# GST-VLA's training path (DemoConfig.fast_step; docs/speed.md §4): the fast one is the tiny preset's default
# (model.presets.fast_training), the plain one is asked for by name; passed at every stage (a checkpoint's
# config keeps its own otherwise)
def step_flags(fast: bool) -> list[str]:
    on = str(fast).lower()
    return [
        f"--policy.render.fused={on}",
        f"--policy.expert.moe_dispatch={'dense' if fast else 'sparse'}",
        f"--policy.loss.fused_adamw={on}",
    ]


# progress bars of datasets (a "Map:" bar per episode saved) and huggingface_hub, in the children and here
QUIET_ENV = {"HF_DATASETS_DISABLE_PROGRESS_BARS": "1", "HF_HUB_DISABLE_PROGRESS_BARS": "1"}


@dataclass
class DemoConfig:
    output_dir: str = "outputs/demo"
    # the benchmark (scripts/demo_suites.py): "fetch" (this package's Fetch RGB-D tasks) or "metaworld"
    # (LeRobot's Meta-World with corner2's depth, MT10 by default); it sets the defaults marked "suite's"
    suite: str = "fetch"
    tasks: str | None = None  # None: the suite's (Fetch: reach,push,pick_place,pick_color; Meta-World: mt10)
    # training demonstrations, cycling through the tasks; None: the suite's (Fetch 96, Meta-World 150). On
    # Fetch, at the same 2400 steps, 48 / 96 / 192 episodes gave a held-out L_flow of 0.71-0.74 / 0.57 / 0.35
    # and parse 87-92 / 95 / 97 percent (docs/experiments.md, experiments.compare); recording and annotation
    # scale with it (3.5 min for 48 on the idle 2-core CPU)
    episodes: int | None = None
    # episodes of a task per cycle (gstvla-record --task_weights; the others: 1). '{reach: 4}' with 84
    # episodes gives reach 22 percent of the frames instead of 7 percent: measured, reach stayed at 35 percent
    # (docs/experiments.md)
    task_weights: dict[str, int] = field(default_factory=dict)
    heldout_episodes: int | None = None  # demonstrations for the DA-CoT accuracy (never trained on); suite's
    # training demonstrations only (gstvla-record's docs): frames after the success step with the expert
    # holding, and noise on the executed displacement with the expert's clean action recorded. Off: at
    # this budget 5 hold steps with 0.2 noise lowered success from 20 percent to 12.5 percent (docs/experiments.md, measured)
    hold_steps: int = 0
    action_noise: float = 0.0
    # the env's state with the gripper's velocities (8-D); false: positions only (4-D). Measured
    # (docs/experiments.md, "What limits control: the first step"): 17.5 percent without, within the 8-D runs
    state_velocity: bool = True
    # the env's cameras (--env.cameras): recorded and evaluated (docs/method.md §9; '[front,wrist]' adds
    # the gripper camera)
    cameras: list[str] = field(default_factory=lambda: ["front"])
    # the cameras GST-VLA and ACT read (empty: every one of --cameras): a subset trains on the same
    # recording and evaluates on the same env, e.g. --cameras='[front,wrist]' --policy_cameras='[front]'
    policy_cameras: list[str] = field(default_factory=list)
    # the env's goal marker radius (--env.goal_marker_radius): the reach goal drawn larger, up to the 5 cm
    # region that counts as success; drawn only, success unchanged. None: the env's default (2 cm)
    goal_marker_radius: float | None = None
    # Meta-World's render quality (--env.render_profile): "fast" (2.3x faster frames, recorded and
    # evaluated alike) or "lerobot" (frames equal to LeRobot's env and lerobot/metaworld_mt50)
    render_profile: str = "fast"
    image_size: int = 128  # recorded resolution (the tiny preset's model resolution); RGB stored as PNG
    # frames, not video: random access to video frames costs more than a training step here
    # optimizer steps of stages 1, 2, 3: 0.43-0.49 s each at batch 16 on a 2-core CPU (about 19 min in all);
    # the DA-CoT needs stage 2's 1200 (c1 3.1 cm on held-out frames), L_flow still falls at the end
    steps: list[int] = field(default_factory=lambda: [600, 1200, 600])
    batch_size: int = 16
    # GST-VLA's preset, policies_config/<preset>_stage{1,2,3}.json: "tiny" (offline, CPU) or "paper"
    # (SigLIP and Qwen2.5 by name from the Hub: a GPU machine that reaches it, or a filled Hub cache)
    preset: str = "tiny"
    # lerobot-train's data workers. 0 loads each batch in the training process (about 0.05 s of a 0.28 s
    # step): on two cores a worker competes with the update's two threads and its update took 0.25-0.28 s
    # instead of 0.22 s, about what it saved, and its spawned process costs about 20 s per stage
    # (docs/speed.md §4)
    num_workers: int = 0
    # GST-VLA's fast training step (docs/speed.md §4), the tiny preset's default: the fused renderer, the
    # dense MoE dispatch and the fused AdamW; the same losses, 1.3x faster per step here. false trains on the
    # plain path.
    fast_step: bool = True
    # actions executed per inference, for GST-VLA and ACT alike (stored in their checkpoints; lerobot-eval
    # --policy.n_action_steps overrides it). 1 re-plans every control step: on four GST-VLA checkpoints
    # and the same 80 seeds it changed overall success by +5, +11, -3, -1 points (docs/experiments.md),
    # within the spread, at 5x the inferences, so the demo keeps the tiny preset's 5
    n_action_steps: int = 5
    # per task, on the same seeds for every policy (95 percent Wilson interval); None: the suite's (Fetch
    # 20, Meta-World 10, LeRobot's protocol for it)
    eval_episodes: int | None = None
    # first evaluation seed (each task's episodes take the seeds from here on); 100000+ chose every lever
    # of docs/experiments.md, so a claim is checked on a range no earlier run was evaluated on
    eval_seed: int = EVAL_SEED
    eval_batch_size: int = 5
    episode_length: int | None = None  # None: each task's own time limit (evaluation and DAgger rollouts)
    cot_frames: int = 40  # held-out frames for DA-CoT accuracy and latency
    loss_frames: int = 160  # frames of the training and of the held-out set for the final loss terms
    # also the baselines: Fetch, ACT and the no-DA-CoT / dense-depth ablations; Meta-World, ACT, Diffusion
    # Policy and GST-VLA without depth (--no_depth)
    baseline: bool = False
    act: bool = False  # also LeRobot's ACT (RGB + state) on the same cameras (--baseline includes it)
    diffusion: bool = False  # also LeRobot's Diffusion Policy (RGB + state; Meta-World's --baseline has it)
    # also GST-VLA reading no depth (--policy.gst.token_type=rgb: image features and a learned 2D position,
    # no L_depth), the same recipe otherwise: does depth help? (Meta-World's --baseline has it)
    no_depth: bool = False
    # lerobot-train's --seed of every training (LeRobot's default 1000): a second training of the same
    # recipe on the same recording (weights' initialisation, batch order, flow-matching noise)
    train_seed: int = 1000
    # extra lerobot-train flags of GST-VLA's stage 1 (later stages inherit them through --policy.path),
    # e.g. '["--policy.encoder.feature_stride=8"]'
    policy_overrides: list[str] = field(default_factory=list)
    # stage 1 on depth-only RGB-D scenes too (the paper's S1): > 0 renders --scenes MuJoCo table-top scenes
    # of 8 views (gstvla-render-scenes), converts them (gstvla-convert-rgbd) and trains stage 1 on the robot
    # frames mixed with this fraction of scene frames (gstvla-mix-rgbd). --steps='[0,...]' skips stage 1
    # (the paper's no-S1 ablation: stage 2 from random GST and expert).
    scene_fraction: float = 0.0
    scenes: int = 64
    # one DAgger round after stage 3 (off at 0): this many episodes driven by stage 3's policy, the expert
    # labelling every frame and executed on a share --expert_fraction of the steps (DAgger's beta),
    # failures kept; annotated and added to the training demonstrations, on which stage 3 trains
    # --dagger_steps more steps. The stage-3 checkpoint is evaluated too. --recovery_steps=N records
    # recovery demonstrations instead: the policy acts for the first 1..N steps, then the expert's own
    # episode from there is recorded (gstvla-record's docs); its folders are named "recovery"
    dagger_episodes: int = 0
    dagger_steps: int = 600
    expert_fraction: float = 0.5
    recovery_steps: int = 0
    resume: bool = True  # reuse finished steps found in output_dir

    def __post_init__(self) -> None:
        s = suite(self.suite)
        self.tasks = self.tasks or s.tasks
        self.episodes = self.episodes if self.episodes is not None else s.episodes
        self.heldout_episodes = (
            self.heldout_episodes if self.heldout_episodes is not None else s.heldout_episodes
        )
        self.eval_episodes = self.eval_episodes if self.eval_episodes is not None else s.eval_episodes
        if not s.fetch_scene:
            fetch_only = {
                "--cameras": self.cameras != ["front"],
                "--policy_cameras": bool(self.policy_cameras),
                "--goal_marker_radius": self.goal_marker_radius is not None,
                "--state_velocity": not self.state_velocity,
                "--hold_steps": self.hold_steps > 0,
                "--action_noise": self.action_noise > 0,
                "--dagger_episodes": self.dagger_episodes > 0,
                "--scene_fraction": self.scene_fraction > 0,
            }
            given = [k for k, v in fetch_only.items() if v]
            if given:
                raise ValueError(
                    f"--suite={self.suite}: {given} are flags of the Fetch suite only; drop them"
                )
            self.cameras = [s.camera]
        unknown = [cam for cam in self.policy_cameras if cam not in self.cameras]
        if unknown:
            raise ValueError(
                f"--policy_cameras={self.policy_cameras} names {unknown}, which --cameras={self.cameras} does "
                f"not record: add them to --cameras or drop them from --policy_cameras"
            )


class Demo:
    def __init__(self, cfg: DemoConfig):
        self.cfg = cfg
        self.out = Path(cfg.output_dir).resolve()
        (self.out / "logs").mkdir(parents=True, exist_ok=True)
        self.bin = Path(sys.executable).parent
        self.env = {
            **os.environ,
            "HF_HUB_OFFLINE": "1",
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
            "TOKENIZERS_PARALLELISM": "false",
            **QUIET_ENV,
        }
        self.timings: dict[str, float] = {}
        self.t0 = time.perf_counter()
        quiet(self.out / "logs" / "demo.log")

    # ---- plumbing ------------------------------------------------------------------------------

    def run(self, name: str, cmd: list[str], done: Path | None = None) -> None:
        """Run one CLI step, its output to logs/<name>.log; the terminal shows one progress bar, which
        follows the command's own (the first it draws, then the next once that one is full)."""
        if done is not None and done.exists() and self.cfg.resume:
            with self.phase(name) as bar:
                bar.set_postfix_str(f"found {done.name}, skipped")
            self.timings.pop(name)
            return
        log_path = self.out / "logs" / f"{name}.log"
        with self.phase(name) as bar, open(log_path, "w") as log:
            log.write(" ".join(cmd) + "\n")
            proc = subprocess.Popen(
                cmd, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
            )
            followed = None
            for line in proc.stdout:  # text mode: tqdm's carriage returns end lines too
                log.write(line)
                m = CHILD_BAR.match(line)
                if m is None:
                    continue
                n, total = int(m["n"]), int(m["total"])
                if followed is None or (m["desc"] != followed and bar.n >= bar.total):
                    followed = m["desc"]
                if m["desc"] == followed and total > 0:
                    bar.total, bar.n = total, min(n, total)
                    bar.set_postfix_str(followed[:40], refresh=False)
                    bar.refresh()
            if proc.wait() != 0:
                log.flush()
                tail = "".join(log_path.read_text().splitlines(keepends=True)[-20:])
                raise RuntimeError(
                    f"demo step {name!r} failed (exit {proc.returncode}); see {log_path}. Its last lines:\n{tail}"
                )

    @contextmanager
    def phase(self, name: str, capture: bool = False) -> Iterator[tqdm]:
        """One progress bar (stderr) for one step of the demo, full when it ends; its time goes to
        results.json's ``seconds``. ``capture``: a step run in this process, whose output (LeRobot's
        dataset tools draw their own bars) goes to logs/<name>.log."""
        start = time.perf_counter()
        with tqdm(total=1, desc=name, bar_format=BAR, dynamic_ncols=True, leave=True, file=sys.stderr) as bar:
            if capture:
                with (
                    open(self.out / "logs" / f"{name}.log", "a") as log,
                    redirect_stdout(log),
                    redirect_stderr(log),
                ):
                    yield bar
            else:
                yield bar
            bar.n = bar.total
            bar.refresh()
        self.timings[name] = time.perf_counter() - start

    @property
    def suite(self) -> Suite:
        return suite(self.cfg.suite)

    def env_flags(self, each_task: bool = False) -> list[str]:
        """The simulator every command of the demo records, evaluates or replays: the tasks, at the image
        size. ``each_task``: Meta-World's groups (mt10, easy, ...) as their tasks, so that lerobot-eval
        reports each task."""
        c = self.cfg
        if not self.suite.fetch_scene:
            from lerobot_gstvla.envs.metaworld_tasks import tasks_of

            return [
                f"--env.type={self.suite.env_type}",
                f"--env.task={','.join(tasks_of(c.tasks)) if each_task else c.tasks}",
                f"--env.observation_height={c.image_size}",
                f"--env.observation_width={c.image_size}",
                f"--env.render_profile={c.render_profile}",
            ]
        scene = [] if c.cameras == ["front"] else [f"--env.cameras=[{','.join(c.cameras)}]"]
        if c.goal_marker_radius is not None:
            scene.append(f"--env.goal_marker_radius={c.goal_marker_radius}")
        return [
            "--env.type=gstvla_fetch",
            f"--env.task={c.tasks}",
            f"--env.observation_height={c.image_size}",
            f"--env.observation_width={c.image_size}",
            f"--env.state_velocity={str(c.state_velocity).lower()}",
            *scene,
        ]

    @property
    def policy_cameras(self) -> list[str]:
        """The cameras the policies read: --policy_cameras, or every camera of the env."""
        return self.cfg.policy_cameras or self.cfg.cameras

    def camera_flags(self) -> list[str]:
        """GST-VLA's --policy.cameras (JSON: so lerobot-train parses a list beside --config_path) when it
        reads fewer cameras than the env has; none otherwise (the policy's default: every camera)."""
        if self.policy_cameras == self.cfg.cameras:
            return []
        return [f"--policy.cameras={json.dumps(self.policy_cameras)}"]

    def train_flags(self, steps: int, run_dir: Path) -> list[str]:
        """The lerobot-train flags every training of the demo shares: one checkpoint at the end, ten
        log lines."""
        return [
            f"--steps={steps}",
            f"--batch_size={self.cfg.batch_size}",
            f"--save_freq={steps}",
            f"--log_freq={max(steps // 10, 1)}",
            f"--num_workers={self.cfg.num_workers}",
            f"--seed={self.cfg.train_seed}",
            f"--output_dir={run_dir}",
        ]

    def data(self, name: str) -> list[str]:
        return [f"--dataset.repo_id=local/{name}", f"--dataset.root={self.out / 'data' / name}"]

    # ---- steps ---------------------------------------------------------------------------------

    def record(self) -> None:
        c = self.cfg
        coverage = [f"--task_weights={json.dumps(c.task_weights)}"]
        if self.suite.fetch_scene:
            coverage += [f"--hold_steps={c.hold_steps}", f"--action_noise={c.action_noise}"]
        for name, episodes, seed, extra in (
            ("train_raw", c.episodes, DEMO_SEED, coverage),
            ("heldout_raw", c.heldout_episodes, HELDOUT_SEED, []),
        ):
            self.run(
                f"record_{name}",
                [
                    str(self.bin / "gstvla-record"),
                    *self.env_flags(),
                    f"--episodes={episodes}",
                    f"--seed={seed}",
                    "--dataset.video=false",
                    *extra,
                    *self.data(name),
                ],
            )
        for name in ("train", "heldout"):
            self.annotate(name)

    def annotate(self, name: str) -> None:
        """``<name>_raw`` -> DA-CoT targets (gstvla-annotate) -> ``<name>``, without the masks."""
        annotated = self.out / "data" / f"{name}_annotated"
        self.run(
            f"annotate_{name}",
            [
                str(self.bin / "gstvla-annotate"),
                *self.data(f"{name}_raw"),
                f"--output_root={annotated}",
                f"--output_repo_id=local/{name}",
                *self.suite.annotate_flags,
            ],
            done=annotated / "meta" / "info.json",
        )
        self.drop_segmentation(annotated, self.out / "data" / name, f"local/{name}")

    def stage1_scenes(self) -> str:
        """The stage-1 dataset: ``train``, or ``stage1`` (train + rendered scenes) with --scene_fraction."""
        c = self.cfg
        if c.scene_fraction <= 0:
            return "train"
        data = self.out / "data"
        self.run(
            "render_scenes",
            [
                str(self.bin / "gstvla-render-scenes"),
                f"--out={data / 'scenes_raw'}",
                f"--scenes={c.scenes}",
                f"--size={c.image_size}",
            ],
            done=data / "scenes_raw" / f"scene{c.scenes - 1:04d}_00",
        )
        self.run(
            "convert_scenes",
            [
                str(self.bin / "gstvla-convert-rgbd"),
                f"--input={data / 'scenes_raw'}",
                "--layout=scannet",
                f"--image_size={c.image_size}",
                *self.data("scenes"),
            ],
            done=data / "scenes" / "meta" / "info.json",
        )
        self.run(
            "mix_scenes",
            [
                str(self.bin / "gstvla-mix-rgbd"),
                "--robot.repo_id=local/train",
                f"--robot.root={data / 'train'}",
                "--scenes.repo_id=local/scenes",
                f"--scenes.root={data / 'scenes'}",
                f"--scene_fraction={c.scene_fraction}",
                *self.data("stage1"),
            ],
            done=data / "stage1" / "meta" / "info.json",
        )
        return "stage1"

    def drop_segmentation(self, src: Path, dst: Path, repo_id: str) -> None:
        """Training copy without the (H, W) segmentation masks: LeRobot decodes every column of the 10
        frames of an action chunk, and the masks make each sample about 3x slower to load."""
        if (dst / "meta" / "info.json").exists():
            return
        if not self.suite.segmentation:  # no masks recorded: the annotated dataset trains as it is
            dst.symlink_to(src.name)
            return
        from lerobot.datasets.dataset_tools import remove_feature
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        with self.phase(f"drop_segmentation_{dst.name}", capture=True):
            ds = LeRobotDataset(repo_id, root=src)
            masks = [k for k in ds.meta.features if k.startswith(f"{SIM_SEGMENTATION}.")]
            remove_feature(ds, masks, output_dir=dst, repo_id=repo_id)

    def train_gstvla(self, tag: str, extra: list[str] = ()) -> Path:
        """The three stages, each from the previous one's checkpoint; returns stage 3's checkpoint."""
        prev = None
        stage1_data = self.stage1_scenes()
        fast = step_flags(self.cfg.fast_step)
        for stage, steps in zip((1, 2, 3), self.cfg.steps, strict=True):
            if steps == 0:
                continue  # a skipped stage (no S1: stage 2 starts from random GST and expert)
            run_dir = self.out / "train" / f"{tag}_s{stage}"
            if prev is None:  # the first stage trained: the whole tiny preset, from its stage-1 file
                policy = [
                    f"--config_path={REPO_CONFIGS / f'{self.cfg.preset}_stage1.json'}",
                    f"--policy.n_action_steps={self.cfg.n_action_steps}",
                    *self.camera_flags(),
                    *extra,
                    f"--policy.stage={stage}",
                    *fast,
                ]
            else:
                policy = [
                    f"--config_path={REPO_CONFIGS / f'{self.cfg.preset}_stage{stage}.json'}",
                    f"--policy.path={prev}",
                    f"--policy.stage={stage}",
                    *fast,
                ]
            self.run(
                f"train_{tag}_s{stage}",
                [
                    str(self.bin / "lerobot-train"),
                    *policy,
                    *self.data(stage1_data if stage == 1 else "train"),
                    *self.train_flags(steps, run_dir),
                ],
                done=last_checkpoint(run_dir) / "model.safetensors",
            )
            prev = last_checkpoint(run_dir)
        return prev

    @property
    def round_kind(self) -> str:
        """The name of the round's folders: "dagger" (relabelled rollouts) or "recovery"."""
        return "recovery" if self.cfg.recovery_steps else "dagger"

    def dagger(self, ckpt: Path, tag: str = "gstvla") -> Path:
        """One DAgger round from ``ckpt`` (stage 3's); returns the checkpoint trained on the union."""
        c, kind = self.cfg, self.round_kind
        data = self.out / "data"
        if c.recovery_steps:  # the expert's own episodes after the hand-over: kept when they succeed
            mode = [f"--recovery_steps={c.recovery_steps}"]
        else:
            mode = [f"--expert_fraction={c.expert_fraction}", "--keep_failed=true"]
        self.run(
            f"record_{kind}_raw",
            [
                str(self.bin / "gstvla-record"),
                *self.env_flags(),
                f"--policy.path={ckpt}",
                *mode,
                *([f"--env.episode_length={c.episode_length}"] if c.episode_length else []),
                f"--episodes={c.dagger_episodes}",
                f"--seed={DAGGER_SEED}",
                "--dataset.video=false",
                f"--task_weights={json.dumps(c.task_weights)}",
                *self.data(f"{kind}_raw"),
            ],
        )
        self.annotate(kind)
        union = data / f"train_{kind}"
        if not (union / "meta" / "info.json").exists():
            from lerobot.datasets.dataset_tools import merge_datasets
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

            with self.phase(f"merge_train_{kind}", capture=True):
                parts = [LeRobotDataset(f"local/{n}", root=data / n) for n in ("train", kind)]
                # one data file per source: packing them into one (pd.concat) fails on the multi-dimensional
                # array columns (datasets' PandasArrayExtensionDtype under this pandas)
                merge_datasets(parts, f"local/train_{kind}", output_dir=union, concatenate_data=False)
        run_dir = self.out / "train" / f"{tag}_{kind}"
        self.run(
            f"train_{tag}_{kind}",
            [
                str(self.bin / "lerobot-train"),
                f"--config_path={REPO_CONFIGS / f'{self.cfg.preset}_stage3.json'}",
                f"--policy.path={ckpt}",
                "--policy.stage=3",
                *self.data(f"train_{kind}"),
                *self.train_flags(c.dagger_steps, run_dir),
            ],
            done=last_checkpoint(run_dir) / "model.safetensors",
        )
        return last_checkpoint(run_dir)

    def rgb_dataset(self) -> str:
        """The training frames as LeRobot's RGB policies read them, RGB + state only: ACT and Diffusion
        Policy read every image feature as RGB (so no depth) and would normalise any other observation.*
        array as if it were state. Returns the dataset's name."""
        cameras = self.policy_cameras
        name = "train_rgb" if cameras == self.cfg.cameras else f"train_rgb_{'_'.join(cameras)}"
        rgb = self.out / "data" / name
        if not (rgb / "meta" / "info.json").exists():
            from lerobot.datasets.dataset_tools import remove_feature
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

            with self.phase(f"drop_depth_{name}", capture=True):
                ds = LeRobotDataset("local/train", root=self.out / "data" / "train")
                drop = [OBS_DACOT, OBS_DACOT_VALID]
                for cam in self.cfg.cameras:  # the RGB of the policy's cameras stays
                    keys = CameraKeys(cam)
                    drop += [
                        keys.depth,
                        keys.intrinsics,
                        keys.pose,
                        *([] if cam in cameras else [keys.image]),
                    ]
                drop += [k for k in ds.meta.features if k.startswith("sim.")]  # ground truth, not inputs
                remove_feature(
                    ds, [k for k in drop if k in ds.meta.features], output_dir=rgb, repo_id=f"local/{name}"
                )
        return name

    def train_act(self) -> Path:
        """LeRobot's ACT on the same frames, RGB + state (:meth:`rgb_dataset`), as many optimizer steps as
        GST-VLA's three stages."""
        name = self.rgb_dataset()
        run_dir = self.out / "train" / "act"
        steps = sum(self.cfg.steps)
        # Fitted to these short episodes and this budget, as GST-VLA is: the same chunk (10) and executed
        # steps (--n_action_steps); a randomly initialised ResNet backbone (no ImageNet download offline),
        # so the backbone trains at the same learning rate as the rest; 1e-4 instead of ACT's 1e-5 for runs of a few
        # thousand steps (ACT's default is tuned for 100k-step runs with a pretrained backbone).
        self.run(
            "train_act",
            [
                str(self.bin / "lerobot-train"),
                "--policy.type=act",
                "--policy.device=cpu",
                "--policy.push_to_hub=false",
                "--policy.pretrained_backbone_weights=null",
                "--policy.chunk_size=10",
                f"--policy.n_action_steps={self.cfg.n_action_steps}",
                "--policy.optimizer_lr=1e-4",
                "--policy.optimizer_lr_backbone=1e-4",
                *self.data(name),
                "--trackio.enable=false",
                *self.train_flags(steps, run_dir),
            ],
            done=last_checkpoint(run_dir) / "model.safetensors",
        )
        return last_checkpoint(run_dir)

    def train_diffusion(self) -> Path:
        """LeRobot's Diffusion Policy on the same frames, RGB + state, as many optimizer steps as GST-VLA."""
        name = self.rgb_dataset()
        run_dir = self.out / "train" / "diffusion"
        crop = max(self.cfg.image_size * 7 // 8, 8)
        # Diffusion Policy's own recipe (Chi et al. 2023) scaled to this budget: 2 observed frames, a
        # 16-step horizon of which 8 are executed, a random crop of 7/8 of the image, the U-Net's
        # (256, 512, 1024) widths; a randomly initialised ResNet-18 (no ImageNet download offline); DDIM
        # with 10 denoising steps at inference (DDPM's 100 would cost 10x the evaluation on a CPU)
        self.run(
            "train_diffusion",
            [
                str(self.bin / "lerobot-train"),
                "--policy.type=diffusion",
                "--policy.device=cpu",
                "--policy.push_to_hub=false",
                "--policy.pretrained_backbone_weights=null",
                "--policy.n_obs_steps=2",
                "--policy.horizon=16",
                "--policy.n_action_steps=8",
                "--policy.drop_n_last_frames=7",
                f"--policy.crop_shape=[{crop},{crop}]",
                "--policy.down_dims=[256,512,1024]",
                "--policy.noise_scheduler_type=DDIM",
                "--policy.num_inference_steps=10",
                *self.data(name),
                "--trackio.enable=false",
                *self.train_flags(sum(self.cfg.steps), run_dir),
            ],
            done=last_checkpoint(run_dir) / "model.safetensors",
        )
        return last_checkpoint(run_dir)

    def evaluate(self, tag: str, ckpt: Path, cot_log: bool = False) -> dict:
        """lerobot-eval on the evaluation seeds; ``cot_log`` also logs every generated DA-CoT (cot.jsonl)."""
        c = self.cfg
        out = self.out / "eval" / tag
        length = [f"--env.episode_length={c.episode_length}"] if c.episode_length else []
        if cot_log:
            if not (out / "eval_info.json").exists():
                (out / "cot.jsonl").unlink(missing_ok=True)  # the policy appends: start a fresh log
            length.append(f"--policy.cot_log={out / 'cot.jsonl'}")
        self.run(
            f"eval_{tag}",
            [
                str(self.bin / "lerobot-eval"),
                f"--policy.path={ckpt}",
                *self.env_flags(each_task=True),
                *length,
                f"--eval.n_episodes={c.eval_episodes}",
                f"--eval.batch_size={min(c.eval_batch_size, c.eval_episodes)}",
                "--eval.use_async_envs=false",
                f"--seed={c.eval_seed}",
                f"--output_dir={out}",
            ],
            done=out / "eval_info.json",
        )
        return json.loads((out / "eval_info.json").read_text())

    def training_curves(self, tag: str) -> dict:
        """Loss terms and step-time split of the three stages of ``tag`` (and its DAgger round), read from
        lerobot-train's logs."""
        curves = {
            str(stage): parse_train_log(self.out / "logs" / f"train_{tag}_s{stage}.log")
            for stage, steps in zip((1, 2, 3), self.cfg.steps, strict=True)
            if steps > 0
        }
        if self.cfg.dagger_episodes and tag == "gstvla":
            curves[f"3 + {self.round_kind}"] = parse_train_log(
                self.out / "logs" / f"train_{tag}_{self.round_kind}.log"
            )
        return curves

    def confidence(self, eval_dir: Path) -> list[dict]:
        """The confidence experiment (``python -m lerobot_gstvla.experiments.cot_success``) on GST-VLA's
        evaluation: its DA-CoT at reset against success."""
        c = self.cfg
        self.run(
            "confidence",
            [
                sys.executable,
                "-m",
                "lerobot_gstvla.experiments.cot_success",
                f"--eval_dir={eval_dir}",
                *self.env_flags(),
                f"--seed={c.eval_seed}",
                f"--batch_size={min(c.eval_batch_size, c.eval_episodes)}",
            ],
            done=eval_dir / "confidence.json",
        )
        return json.loads((eval_dir / "confidence.json").read_text())["rows"]

    def picture(self, ckpt: Path, name: str) -> Path:
        """gstvla-visualize of the policy ``name`` on the first held-out frame (one file per policy, so a
        rerun that adds a DAgger round draws its checkpoint)."""
        png = self.out / ("gaussian_field.png" if name == "GST-VLA" else f"gaussian_field_{_slug(name)}.png")
        self.run(
            f"visualize_{_slug(name)}",
            [
                str(self.bin / "gstvla-visualize"),
                f"--policy.path={ckpt}",
                *self.data("heldout"),
                "--frame=0",
                f"--out={png}",
            ],
            done=png,
        )
        return png

    def main(self) -> dict:
        c = self.cfg
        self.record()
        ckpts = {"GST-VLA": self.train_gstvla("gstvla", self.cfg.policy_overrides)}
        main = "GST-VLA"  # the policy the DA-CoT, loss and confidence measurements are of
        if c.dagger_episodes:
            main = "GST-VLA + DAgger" if self.round_kind == "dagger" else "GST-VLA + recovery"
            ckpts[main] = self.dagger(ckpts["GST-VLA"])
        extra = c.policy_overrides
        fetch_baseline = c.baseline and self.suite.fetch_scene
        if fetch_baseline:
            ckpts["no DA-CoT (L_CoT = 0)"] = self.train_gstvla(
                "no_cot", [*extra, "--policy.reasoning.use_cot=false"]
            )
            ckpts["dense depth tokens"] = self.train_gstvla(
                "dense_depth", [*extra, "--policy.gst.token_type=dense_depth"]
            )
        if c.no_depth or (c.baseline and not fetch_baseline):
            ckpts["GST-VLA without depth (RGB tokens)"] = self.train_gstvla(
                "no_depth", [*extra, "--policy.gst.token_type=rgb"]
            )
        if c.baseline or c.act:
            ckpts["ACT (RGB + state)"] = self.train_act()
        if c.diffusion or (c.baseline and not fetch_baseline):
            ckpts["Diffusion Policy (RGB + state)"] = self.train_diffusion()
        evals = {name: self.evaluate(_slug(name), path, name == main) for name, path in ckpts.items()}
        confidence = self.confidence(self.out / "eval" / _slug(main)) if self.suite.confidence else []
        from lerobot_gstvla.analysis.metrics import cot_accuracy_and_latency, loss_terms

        with self.phase("cot_accuracy_and_latency", capture=True):
            cot = cot_accuracy_and_latency(
                ckpts[main], self.out / "data" / "heldout", "local/heldout", c.cot_frames
            )
        with self.phase("loss_terms", capture=True):
            # the training frames are the recorded demonstrations (without the DAgger episodes)
            losses = loss_terms(
                ckpts[main], {s: self.out / "data" / s for s in ("train", "heldout")}, c.loss_frames
            )
        png = self.picture(ckpts[main], main)
        groups = self.suite.difficulty_groups() if self.suite.difficulty_groups else None
        curves = self.training_curves("gstvla")
        curves_png = plot_curves(curves, self.out / "loss_curves.png")
        results = {
            "config": asdict(c),
            "output_dir": str(self.out),
            "policy": main,
            "checkpoints": {k: str(v) for k, v in ckpts.items()},
            "eval": {k: success_by_task(v, groups) for k, v in evals.items()},
            "published": [asdict(row) for row in self.suite.published],
            "dacot_and_latency": cot,
            "loss_terms": losses,
            "confidence": confidence,
            "training": curves,
            "loss_curves": str(curves_png),
            "picture": str(png),
            "seconds": self.timings,
            "total_seconds": time.perf_counter() - self.t0,
        }
        (self.out / "results.json").write_text(json.dumps(results, indent=2))
        table = format_results(results)
        (self.out / "results.md").write_text(table + "\n")
        tqdm.write(f"logs: {self.out / 'logs'}", file=sys.stderr)
        print("\n" + table, flush=True)
        return results


def last_checkpoint(run_dir: Path) -> Path:
    """The final checkpoint of a lerobot-train ``--output_dir``."""
    return run_dir / "checkpoints" / "last" / "pretrained_model"


def _slug(name: str) -> str:
    """The eval folder of a policy name: "GST-VLA + DAgger" -> "gst_vla_dagger"."""
    return re.sub(r"[^0-9a-z]+", "_", name.lower()).strip("_")


BAR = "{desc}: {percentage:3.0f}%|{bar:20}| {n_fmt}/{total_fmt} [{elapsed}]{postfix}"


def quiet(log: Path) -> None:
    """The demo's own output off the terminal: its logging and warnings go to ``log``, and no
    ``datasets`` / huggingface_hub progress bars are drawn (saving an episode draws a "Map:" bar)."""
    os.environ.update(QUIET_ENV)
    import datasets
    import datasets.utils.tqdm
    import huggingface_hub.utils

    # as if HF_DATASETS_DISABLE_PROGRESS_BARS=1 had been set before datasets was imported: LeRobot's
    # SuppressProgressBars re-enables the bars when it exits, unless that variable has priority
    datasets.utils.tqdm.HF_DATASETS_DISABLE_PROGRESS_BARS = True
    datasets.disable_progress_bars()
    huggingface_hub.utils.disable_progress_bars()
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    handler = logging.FileHandler(log)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    logging.captureWarnings(True)


def main() -> None:
    cfg = draccus.parse(DemoConfig)
    if len(cfg.steps) != 3 or min(cfg.steps) < 0:
        raise ValueError(
            f"--steps needs three values >= 0 (stages 1, 2, 3; stage 1 may be 0), got {cfg.steps}"
        )
    if cfg.steps[1] == 0 or cfg.steps[2] == 0:
        raise ValueError(f"--steps={cfg.steps}: only stage 1 can be skipped (0 steps)")
    if cfg.preset not in ("tiny", "paper"):
        raise ValueError(f"--preset={cfg.preset!r}; use tiny or paper (policies_config/<preset>_stage1.json)")
    if not 0.0 <= cfg.scene_fraction < 1.0:
        raise ValueError(f"--scene_fraction={cfg.scene_fraction} must be in [0, 1)")
    if cfg.recovery_steps < 0:
        raise ValueError(f"--recovery_steps={cfg.recovery_steps} must be >= 0")
    if cfg.dagger_episodes < 0 or (cfg.dagger_episodes and cfg.dagger_steps < 1):
        raise ValueError(
            f"--dagger_episodes={cfg.dagger_episodes} must be >= 0 and --dagger_steps={cfg.dagger_steps} >= 1"
        )
    Demo(cfg).main()


if __name__ == "__main__":
    main()
