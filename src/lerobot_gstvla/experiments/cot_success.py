"""Does the DA-CoT predict success? The paper's two statistics and a run-time score
(``python -m lerobot_gstvla.experiments.cot_success``).

    lerobot-eval --policy.path=CKPT --policy.cot_log=OUT/cot.jsonl --env.type=gstvla_fetch \\
        --env.task=reach,push,pick_place,pick_color --eval.n_episodes=20 --eval.batch_size=5 \\
        --seed=100000 --output_dir=OUT
    python -m lerobot_gstvla.experiments.cot_success --eval_dir=OUT --env.type=gstvla_fetch \\
        --env.task=reach,push,pick_place,pick_color --seed=100000 --batch_size=5

lerobot-eval writes each episode's success (``eval_info.json``) and, with ``--policy.cot_log``, every
generated DA-CoT with its run-time confidence (``dacot/confidence.py``). Episode e of a task is seeded
``seed + e`` and its rollout is batch ``e // batch_size``; this command matches the first DA-CoT of each
episode (generated on the reset observation) with the simulator's truth at that reset, by resetting
the task's env with the same seed: c1 is the target object's centre (reach: the target point) in the
camera frame. Reported, beside the paper's: the success rate of episodes whose c1 error is above and at
most 5 cm (paper: above 5 cm -> below 30 %), the Pearson correlation of the composite DA-CoT accuracy with
success (paper: 0.71; with the simulator's truth at reset only c1 is defined, so the composite is
exp(-c1 error / 5 cm), ``composite_accuracy``), and how well the run-time confidence, which needs no
truth, predicts success (Pearson, and the AUROC of low confidence for failure). Writes
``confidence.json``, ``confidence.md`` and ``confidence.png`` to ``--out`` (default: the eval dir).
"""

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lerobot.configs import parser
from lerobot.envs.configs import EnvConfig

import lerobot_policy_gstvla  # noqa: F401  (registers the env config)
from lerobot_gstvla.analysis.tables import format_table
from lerobot_gstvla.dacot.schema import composite_accuracy, parse, pearson

C1_FAIL_CM = 5.0  # the paper's threshold


@dataclass
class ConfidenceConfig:
    eval_dir: str = ""  # lerobot-eval's --output_dir (eval_info.json)
    cot_log: str | None = None  # the --policy.cot_log of that run; None = <eval_dir>/cot.jsonl
    env: EnvConfig | None = None  # the --env.* of that run (its tasks, in order)
    seed: int = 100_000  # lerobot-eval's --seed
    batch_size: int = 5  # lerobot-eval's --eval.batch_size
    out: str | None = None  # None = eval_dir

    def validate(self) -> None:
        if not self.eval_dir:
            raise ValueError("give lerobot-eval's output: --eval_dir=DIR")
        if self.env is None or self.env.type != "gstvla_fetch":
            raise ValueError("give the evaluated suite: --env.type=gstvla_fetch --env.task=...")
        if self.batch_size < 1:
            raise ValueError(f"--batch_size={self.batch_size} must be >= 1")


def first_thoughts(log: Path) -> list[dict[int, dict]]:
    """The cot_log's first call of each rollout, as {row: entry}, in rollout order."""
    if not log.is_file():
        raise FileNotFoundError(f"{log}: run lerobot-eval with --policy.cot_log={log}")
    rollouts: dict[int, dict[int, dict]] = {}
    for n, line in enumerate(log.read_text().splitlines(), 1):
        try:
            entry = json.loads(line)
        except json.JSONDecodeError as e:
            raise ValueError(f"{log}:{n}: not a JSON line ({e})") from e
        if entry["call"] == 0:
            rollouts.setdefault(entry["rollout"], {})[entry["row"]] = entry
    return [rollouts[k] for k in sorted(rollouts)]


def true_centroid(env, seed: int) -> np.ndarray:
    """c1 at the reset of ``seed``: the target object's centre (reach: the target), camera frame."""
    from lerobot_gstvla.data.poses import camera_from_world

    env.reset(seed=seed)
    s = env.sim_state()
    point = s["goal"] if s["target_object"] < 0 else s["object_poses"][s["target_object"], :3]
    return camera_from_world(np.asarray(point, np.float64), s["world_from_camera"])


def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``score`` for ``positive`` (ties count half); NaN without both classes."""
    pos, neg = score[positive], score[~positive]
    if not len(pos) or not len(neg):
        return math.nan
    greater = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(greater / (len(pos) * len(neg)))


def summarize(episodes: list[dict]) -> list[dict]:
    """The table: success by c1 error, the correlations, and the confidence's power to predict failure."""
    success = np.array([e["success"] for e in episodes], bool)
    err = np.array([e["c1_cm"] for e in episodes], np.float64)  # NaN: no c1 in the text
    comp = np.array([e["composite_accuracy"] for e in episodes])
    conf = np.array([e["confidence"] for e in episodes])
    high = ~(err <= C1_FAIL_CM)  # above 5 cm, or no c1 at all

    def rate(mask):
        return f"{100 * success[mask].mean():.0f} % of {int(mask.sum())}" if mask.any() else "-"

    def corr(x):
        return pearson(x, success.astype(float)) if len(x) >= 2 else math.nan

    return [
        {"quantity": "episodes (success)", "value": rate(np.ones_like(success)), "paper": ""},
        {
            "quantity": f"success when c1 error > {C1_FAIL_CM:.0f} cm or no c1",
            "value": rate(high),
            "paper": "< 30 %",
        },
        {"quantity": f"success when c1 error <= {C1_FAIL_CM:.0f} cm", "value": rate(~high), "paper": ""},
        {
            "quantity": "median c1 error at reset (cm)",
            "value": f"{np.nanmedian(err):.1f}" if (~np.isnan(err)).any() else "-",
            "paper": "2.3 (held-out frames)",
        },
        {
            "quantity": "Pearson: composite DA-CoT accuracy vs success",
            "value": f"{corr(comp):.2f}",
            "paper": "0.71",
        },
        {"quantity": "Pearson: run-time confidence vs success", "value": f"{corr(conf):.2f}", "paper": ""},
        {
            "quantity": "AUROC: low confidence predicts failure",
            "value": f"{auroc(-conf, ~success):.2f}",
            "paper": "",
        },
        {
            "quantity": "Pearson: run-time confidence vs composite accuracy",
            "value": f"{pearson(conf, comp) if len(conf) >= 2 else math.nan:.2f}",
            "paper": "",
        },
    ]


def figure(episodes: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    success = np.array([e["success"] for e in episodes], bool)
    jitter = np.random.default_rng(0).uniform(-0.08, 0.08, len(episodes))
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, key, label in (
        (axes[0], "c1_cm", "c1 error at reset (cm)"),
        (axes[1], "confidence", "run-time confidence"),
    ):
        x = np.array([e[key] if e[key] is not None else np.nan for e in episodes], float)
        ax.scatter(x, success + jitter, s=14, c=np.where(success, "tab:green", "tab:red"), alpha=0.7)
        ax.set_yticks([0, 1], ["failure", "success"])
        ax.set_xlabel(label)
    axes[0].axvline(C1_FAIL_CM, color="k", ls="--", lw=0.8)
    fig.suptitle("Per episode: DA-CoT at reset against the outcome (lerobot-eval)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def confidence(cfg: ConfidenceConfig) -> tuple[list[dict], list[dict]]:
    from lerobot_gstvla.envs.fetch import GstvlaFetchEnv

    cfg.validate()
    eval_dir = Path(cfg.eval_dir)
    info_path = eval_dir / "eval_info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{info_path}: not a lerobot-eval output directory")
    info = json.loads(info_path.read_text())
    rollouts = first_thoughts(Path(cfg.cot_log) if cfg.cot_log else eval_dir / "cot.jsonl")
    tasks = list(cfg.env.tasks)
    per_task = info["per_task"]
    if [t["task_group"] for t in per_task] != tasks:
        raise ValueError(
            f"eval_info.json evaluated {[t['task_group'] for t in per_task]}, --env.task gives {tasks}: "
            "give the same --env.task"
        )
    n_batches = [math.ceil(len(t["metrics"]["successes"]) / cfg.batch_size) for t in per_task]
    if len(rollouts) != sum(n_batches):
        raise ValueError(
            f"the cot_log has {len(rollouts)} rollouts, lerobot-eval ran {sum(n_batches)} "
            f"({n_batches} per task at --batch_size={cfg.batch_size}): give the run's --batch_size and cot_log"
        )
    episodes, r = [], 0
    for task, t, nb in zip(tasks, per_task, n_batches, strict=True):
        env = GstvlaFetchEnv(task, **cfg.env.gym_kwargs)
        try:
            for e, success in enumerate(t["metrics"]["successes"]):
                entry = rollouts[r + e // cfg.batch_size].get(e % cfg.batch_size)
                if entry is None:
                    raise ValueError(f"no DA-CoT logged for {task} episode {e}")
                truth = true_centroid(env, cfg.seed + e)
                c1 = parse(entry["text"]).record.centroid
                err = math.nan if c1 is None else float(np.linalg.norm(np.asarray(c1) - truth) * 100)
                episodes.append(
                    {
                        "task": task,
                        "episode": e,
                        "seed": cfg.seed + e,
                        "success": bool(success),
                        "c1_cm": err,
                        "composite_accuracy": composite_accuracy({"c1_cm": err}),
                        "confidence": entry["confidence"],
                        "text": entry["text"],
                    }
                )
        finally:
            env.close()
        r += nb
    rows = summarize(episodes)
    out = Path(cfg.out) if cfg.out else eval_dir
    out.mkdir(parents=True, exist_ok=True)
    (out / "confidence.json").write_text(json.dumps({"rows": rows, "episodes": episodes}, indent=2))
    table = format_table(rows, columns={"quantity": "quantity", "value": "this run", "paper": "paper"})
    (out / "confidence.md").write_text(table + "\n")
    figure(episodes, out / "confidence.png")
    print(table)
    print(f"{len(episodes)} episodes; wrote {out / 'confidence.json'}")
    return rows, episodes


@parser.wrap()
def main_config(cfg: ConfidenceConfig):
    return confidence(cfg)


def main():
    from lerobot.utils.utils import init_logging

    init_logging()
    main_config()


if __name__ == "__main__":
    main()
