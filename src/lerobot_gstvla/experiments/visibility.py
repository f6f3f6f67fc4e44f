"""Does the first frame show where to go? The goal marker and the task's cube in the front camera at reset.

``python -m lerobot_gstvla.experiments.visibility --env.type=gstvla_fetch --env.task=reach,push,pick_place,pick_color --episodes=200``
resets every task on seeds ``--seed`` .. ``--seed + episodes - 1`` and counts, from the simulator's
segmentation (``GstvlaFetchEnv.visible_pixels``), the episodes whose purple goal marker shows at least
``--min_pixels`` pixels, those whose goal lies outside the image (a goal in the air above the top edge),
those where it is in the image but hidden (behind the arm), and those whose named cube shows. At rest the
image is all a policy has to find the goal (docs/experiments.md, "What limits control: the first step"), so
the share of hidden goals bounds what any policy of this camera can reach from the first frame.

With several cameras (``--env.cameras='[front,wrist]'``) each task has a row per camera and one for
"any camera": the goal marker (or the cube) counts as shown when at least one camera shows it, as out of
frame when it is outside every camera's image, and as hidden in frame when some camera has it in its image
and none shows it. One camera gives the one table it always has.

``--eval_info=outputs/demo/eval/gst_vla/eval_info.json`` takes the episodes of a ``lerobot-eval`` run
instead (its per-episode seeds) and splits its successes by whether the goal marker showed. The table is
printed and written to ``--out`` as JSON.
"""

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import parser
from lerobot.envs.configs import EnvConfig
from tqdm import tqdm

import lerobot_policy_gstvla  # noqa: F401  (registers --env.type=gstvla_fetch)
from lerobot_gstvla.envs.configs import GstvlaFetchEnvConfig
from lerobot_gstvla.envs.fetch import GstvlaFetchEnv


@dataclass
class VisibilityConfig:
    env: EnvConfig = field(default_factory=GstvlaFetchEnvConfig)
    episodes: int = 200  # per task, on seeds seed .. seed + episodes - 1 (without --eval_info)
    seed: int = 100000  # the demo's evaluation seeds
    eval_info: str | None = None  # a lerobot-eval eval_info.json: its tasks' episodes and successes instead
    min_pixels: int = 5  # a marker or cube showing fewer pixels counts as not shown
    out: str | None = None  # JSON of the table

    def __post_init__(self):
        if not isinstance(self.env, GstvlaFetchEnvConfig):
            raise ValueError(
                f"--env.type={self.env.type}: experiments.visibility reads --env.type=gstvla_fetch scenes"
            )
        if self.eval_info is not None and not Path(self.eval_info).is_file():
            raise FileNotFoundError(
                f"--eval_info={self.eval_info}: no such file (lerobot-eval writes eval_info.json)"
            )


def eval_episodes(path: str) -> dict[str, list[tuple[int, bool]]]:
    """(seed, success) of every episode of a lerobot-eval ``eval_info.json``, per task."""
    info = json.loads(Path(path).read_text())
    out: dict[str, list[tuple[int, bool]]] = {}
    for row in info["per_task"]:
        episodes = row["metrics"]["per_episode"]
        out.setdefault(row["task_group"], []).extend((int(e["seed"]), bool(e["success"])) for e in episodes)
    return out


def count(
    seen: list[dict[str, int]], successes: list[bool] | None, min_pixels: int, has_object: bool
) -> dict:
    """The table row of one task from its episodes' ``visible_pixels`` (and successes, when evaluated)."""
    shown = [v["target"] >= min_pixels for v in seen]
    row = {
        "episodes": len(seen),
        "target_shown": sum(shown),
        "target_out_of_frame": sum(not v["target_in_frame"] for v in seen),
        "target_hidden_in_frame": sum(v["target_in_frame"] and v["target"] < min_pixels for v in seen),
        "object_shown": sum(v["object"] >= min_pixels for v in seen) if has_object else None,
    }
    if successes is not None:
        row["success_target_shown"] = [sum(s for s, v in zip(successes, shown, strict=True) if v), sum(shown)]
        row["success_target_hidden"] = [
            sum(s for s, v in zip(successes, shown, strict=True) if not v),
            len(shown) - sum(shown),
        ]
    return row


ANY_CAMERA = "any camera"


def any_camera(views: dict[str, dict[str, int]]) -> dict[str, int]:
    """One episode's ``visible_pixels`` over several cameras, as one camera that sees what any of them sees:
    the most target and object pixels of any camera, and in frame if the goal is in any camera's image."""
    return {k: max(v[k] for v in views.values()) for k in ("target", "object", "target_in_frame")}


def markdown(table: dict[str, dict]) -> str:
    """The table of one camera (``{task: row}``), or of several (``{task: {camera: row}}``, with a camera
    column)."""

    def share(n, total):
        return "-" if n is None else f"{n}/{total} ({100 * n / total:.0f} %)"

    per_camera = any("episodes" not in r for r in table.values())
    rows = []  # (the row's leading cells, the row)
    for task, r in table.items():
        if per_camera:
            rows += [([task, camera], row) for camera, row in r.items()]
        else:
            rows.append(([task], r))
    evaluated = any("success_target_shown" in r for _, r in rows)
    head = [
        "task",
        *(["camera"] if per_camera else []),
        "episodes",
        "goal marker shown",
        "goal out of frame",
        "goal hidden in frame",
        "task cube shown",
    ]
    if evaluated:
        head += ["success, goal shown", "success, goal hidden"]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for names, r in rows:
        n = r["episodes"]
        cells = [*names, str(n)] + [
            share(r[k], n)
            for k in ("target_shown", "target_out_of_frame", "target_hidden_in_frame", "object_shown")
        ]
        if evaluated:
            cells += [f"{a}/{b}" for a, b in (r["success_target_shown"], r["success_target_hidden"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


@parser.wrap()
def visibility(cfg: VisibilityConfig) -> dict:
    if cfg.eval_info is not None:
        runs = eval_episodes(cfg.eval_info)
    else:
        runs = {t: [(cfg.seed + i, None) for i in range(cfg.episodes)] for t in cfg.env.tasks}
    bar = tqdm(total=sum(len(r) for r in runs.values()), desc="resets", unit="ep")
    table = {}
    for task, episodes in runs.items():
        env = GstvlaFetchEnv(task, **cfg.env.gym_kwargs)
        try:
            seen = []  # per episode: {camera: visible_pixels}
            for seed, _ in episodes:
                env.reset(seed=seed)
                seen.append({cam: env.visible_pixels(cam) for cam in env.cameras})
                bar.update(1)
            successes = None if cfg.eval_info is None else [s for _, s in episodes]
            has_object = env.scene.n_objects > 0
            rows = {
                cam: count([v[cam] for v in seen], successes, cfg.min_pixels, has_object)
                for cam in env.cameras
            }
            if len(env.cameras) == 1:
                table[task] = rows[env.cameras[0]]
            else:
                rows[ANY_CAMERA] = count([any_camera(v) for v in seen], successes, cfg.min_pixels, has_object)
                table[task] = rows
        finally:
            env.close()
    bar.close()
    print(markdown(table))
    if cfg.out:
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        out = {"eval_info": cfg.eval_info, "visibility": table}
        if len(cfg.env.cameras) > 1:  # one camera: the file it always was
            out["cameras"] = list(cfg.env.cameras)
        Path(cfg.out).write_text(json.dumps(out, indent=2))
        logging.info("wrote %s", cfg.out)
    return table


def main():
    from lerobot.utils.utils import init_logging

    init_logging()
    visibility()


if __name__ == "__main__":
    main()
