"""Several ``gstvla-demo`` runs side by side, as success grows (or not) with training
(``python -m lerobot_gstvla.experiments.compare``).

    python -m lerobot_gstvla.experiments.compare --runs='[outputs/demo_s16, outputs/demo_f, outputs/demo_e]' --x=episodes \\
        --out=outputs/compare

Reads each run's ``results.json`` and writes ``compare.md`` (one row per run: its training sizes, GST-VLA's
success per task with the overall 95 % interval, the DA-CoT on held-out frames, the final checkpoint's
flow loss on training and on held-out demonstrations, and the wall time) and ``compare.png`` (overall
success with its interval and each task's success, and the two flow losses, against ``--x``: the number
of training episodes or the optimizer steps of the three stages). The runs should share their
evaluation seeds and held-out demonstrations, as every ``gstvla-demo`` does. For a run older than
``gstvla-demo``'s loss terms, ``--measure_missing=true`` (the default) measures them now, with the same
function on the run's final checkpoint and its ``data/train`` and ``data/heldout``; with false such a run
has none in the table or the plot.
"""

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import draccus

POLICY = "GST-VLA"
X_AXES = {"episodes": "training episodes", "steps": "optimizer steps (three stages)"}


@dataclass
class CompareConfig:
    runs: list[str] = field(default_factory=list)  # gstvla-demo output dirs (each has results.json)
    x: str = "episodes"  # the horizontal axis: episodes | steps
    out: str = "outputs/compare"  # compare.md and compare.png go here
    measure_missing: bool = True  # measure the loss terms of runs whose results.json predates them

    def validate(self) -> None:
        if len(self.runs) < 1:
            raise ValueError("give the runs: --runs='[outputs/demo_a, outputs/demo_b]'")
        if self.x not in X_AXES:
            raise ValueError(f"--x={self.x}: choose one of {sorted(X_AXES)}")


def load_run(run: Path, measure_missing: bool = True) -> dict:
    """One row of the comparison from a gstvla-demo output dir."""
    path = run / "results.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a finished gstvla-demo run (it writes results.json last)")
    r = json.loads(path.read_text())
    policy = r.get("policy", POLICY)  # "GST-VLA + DAgger" for a run with a DAgger round
    if policy not in r["eval"]:
        raise KeyError(f"{path}: no {policy} evaluation (eval has {sorted(r['eval'])})")
    c, d, losses = r["config"], r["dacot_and_latency"], r.get("loss_terms") or {}
    if not losses and measure_missing:
        from lerobot_gstvla.analysis.metrics import loss_terms

        logging.info("%s: results.json predates the loss terms; measuring them on its checkpoint", run)
        data = {name: run / "data" / name for name in ("train", "heldout")}
        losses = loss_terms(Path(r["checkpoints"][policy]), data, c.get("loss_frames", 160))
    return {
        "run": run.name,
        "episodes": c["episodes"],
        "steps": sum(c["steps"]) + (c.get("dagger_steps", 0) if c.get("dagger_episodes") else 0),
        "n_action_steps": c.get("n_action_steps") or _checkpoint_n_action_steps(r),
        "success": r["eval"][policy],
        "parse_rate": d["parse_rate"],
        "c1_cm": d["c1_cm"],
        "flow_train": losses.get("train", {}).get("flow_loss"),
        "flow_heldout": losses.get("heldout", {}).get("flow_loss"),
        "minutes": r["total_seconds"] / 60,
    }


def _checkpoint_n_action_steps(results: dict) -> int | None:
    """The executed actions per inference stored in the checkpoint (runs older than the demo's flag)."""
    ckpt = results.get("checkpoints", {}).get(POLICY)
    config = Path(ckpt) / "config.json" if ckpt else None
    return json.loads(config.read_text()).get("n_action_steps") if config and config.is_file() else None


def format_table(rows: list[dict]) -> str:
    tasks = [t for t in rows[0]["success"] if t != "overall"]
    head = ["run", "episodes", "steps", "actions per inference", *tasks, "overall [95 %]"]
    head += ["parse", "c1 (cm)", "L_flow training", "L_flow held-out", "minutes"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]

    def num(v, fmt):
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)

    for r in rows:
        s = r["success"]
        lo, hi = s["overall"]["ci95"] or (math.nan, math.nan)
        cells = [r["run"], str(r["episodes"]), str(r["steps"]), num(r["n_action_steps"], "d")]
        cells += [f"{s[t]['pc_success']:.0f} %" if t in s else "-" for t in tasks]
        cells += [f"{s['overall']['pc_success']:.1f} % [{lo:.0f}-{hi:.0f}]"]
        cells += [num(100 * r["parse_rate"], ".0f") + " %", num(r["c1_cm"], ".1f")]
        cells += [num(r["flow_train"], ".3f"), num(r["flow_heldout"], ".3f"), num(r["minutes"], ".1f")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _mean_line(ax, xs: list, ys: list, **kw) -> None:
    """The points, and a line through the mean of the runs at each x (repeated trainings share an x)."""
    pts = [(a, b) for a, b in zip(xs, ys, strict=True) if b is not None and not math.isnan(b)]
    if not pts:
        return
    at = sorted({a for a, _ in pts})
    mean = [sum(b for a, b in pts if a == u) / sum(a == u for a, _ in pts) for u in at]
    (line,) = ax.plot(at, mean, "-", lw=kw.pop("lw", 1.0), **kw)
    ax.plot(*zip(*pts, strict=True), "o", ms=4, color=line.get_color())


def plot(rows: list[dict], x: str, png: Path) -> Path:
    """Success (overall with its interval, each task thin) and the two flow losses against ``x``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs = [r[x] for r in rows]
    fig, (ok, loss) = plt.subplots(1, 2, figsize=(10, 3.6))
    for task in [t for t in rows[0]["success"] if t != "overall"]:
        ys = [r["success"].get(task, {}).get("pc_success", math.nan) for r in rows]
        _mean_line(ok, xs, ys, lw=0.8, label=task)
    overall = [r["success"]["overall"] for r in rows]
    mid = [o["pc_success"] for o in overall]
    ci = [o["ci95"] or (m, m) for o, m in zip(overall, mid, strict=True)]
    err = [
        [m - lo for m, (lo, _) in zip(mid, ci, strict=True)],
        [hi - m for m, (_, hi) in zip(mid, ci, strict=True)],
    ]
    _mean_line(ok, xs, mid, color="k", lw=2, label="overall, 95 % interval")
    ok.errorbar(xs, mid, yerr=err, fmt="none", ecolor="k", capsize=4)
    ok.set_ylabel("success (%)")
    ok.set_ylim(0, 100)
    ok.set_title(f"{POLICY} success ({rows[0]['success']['overall']['n_episodes']} episodes per run)")
    _mean_line(loss, xs, [r["flow_train"] for r in rows], label="training frames")
    _mean_line(loss, xs, [r["flow_heldout"] for r in rows], label="held-out demonstrations")
    loss.set_title("L_flow of the final checkpoint")
    for ax in (ok, loss):
        if x == "episodes":  # data doubles between runs: an even spacing per doubling
            ax.set_xscale("log", base=2)
            ax.set_xticks(sorted(set(xs)), [str(v) for v in sorted(set(xs))])
        ax.set_xlabel(X_AXES[x])
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def compare(cfg: CompareConfig) -> str:
    cfg.validate()
    rows = sorted((load_run(Path(r), cfg.measure_missing) for r in cfg.runs), key=lambda r: r[cfg.x])
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    table = format_table(rows)
    (out / "compare.md").write_text(table + "\n")
    plot(rows, cfg.x, out / "compare.png")
    return table


def main() -> None:
    logging.basicConfig(level=logging.INFO)
    print(compare(draccus.parse(CompareConfig)))


if __name__ == "__main__":
    main()
