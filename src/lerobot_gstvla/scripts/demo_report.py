"""The report of ``gstvla-demo``, one for every suite: success per task and per difficulty group from
lerobot-eval's ``eval_info.json`` (Wilson intervals), the loss terms and step times from lerobot-train's
logs, the loss-curve figure, and results.md's tables beside the suite's published rows."""

from __future__ import annotations

from pathlib import Path


def success_by_task(info: dict, groups: dict[str, tuple[str, ...]] | None = None) -> dict:
    """lerobot-eval's eval_info -> {task: {pc_success, n_episodes, ci95}} and "overall"; with ``groups``
    (Meta-World's difficulty groups) also a row per group the tasks fall in, pooled over its episodes, and
    "average", the mean of the groups' rates (as SmolVLA's Table 2 averages its groups)."""

    def keep(g):
        return {
            "pc_success": g["pc_success"],
            "n_episodes": g["n_episodes"],
            "ci95": g.get("pc_success_ci95"),
        }

    out = {task: keep(g) for task, g in info.get("per_group", {}).items()}
    out["overall"] = keep(info["overall"])
    from lerobot.utils.eval_stats import success_summary

    pooled = {}
    for group, members in (groups or {}).items():
        successes = [
            ok
            for t in info.get("per_task", [])
            if t["task_group"] in members
            for ok in t["metrics"]["successes"]
        ]
        if successes:
            summary = success_summary(successes)
            pooled[group] = {
                "pc_success": summary["pc_success"],
                "n_episodes": summary["n_episodes"],
                "ci95": summary["pc_success_ci95"],
            }
    if pooled:
        out.update({f"group {g}": v for g, v in pooled.items()})
        out["average"] = {
            "pc_success": sum(v["pc_success"] for v in pooled.values()) / len(pooled),
            "n_episodes": sum(v["n_episodes"] for v in pooled.values()),
            "ci95": None,
        }
    return out


LOSS_TERMS = ("loss", "flow_loss", "cot_loss", "depth_loss")
TIME_TERMS = ("data_s", "updt_s", "step_s")


def _number(text: str) -> float:
    """lerobot-train's log numbers: 12, 3.4e-04, 1K (thousands), 2M."""
    scale = {"K": 1e3, "M": 1e6, "B": 1e9}.get(text[-1:], 1.0)
    return float(text[:-1] if scale != 1.0 else text) * scale


def parse_train_log(log: Path) -> dict:
    """Logged steps of one lerobot-train run: {"step": [...], "<term>": [...]} for the loss terms and the
    time split (data_s: waiting for samples, updt_s: forward + backward + optimizer step), plus the mean of
    the last three logged values of each loss term ("final") and the median step times ("median_s")."""
    rows = []
    for line in log.read_text().splitlines() if log.exists() else []:
        if " step:" not in line or "loss:" not in line:
            continue
        fields = dict(part.split(":", 1) for part in line.split() if ":" in part and not part.endswith(":"))
        try:
            rows.append({k: _number(fields[k]) for k in ("step", *LOSS_TERMS, *TIME_TERMS) if k in fields})
        except ValueError:
            continue
    out: dict = {k: [r.get(k, float("nan")) for r in rows] for k in ("step", *LOSS_TERMS, *TIME_TERMS)}
    # lerobot-train logs at every multiple of log_freq and prints 1000-1499 as "1K": the first (exact) logged
    # step is the interval, which gives every step
    if out["step"] and out["step"][0] < 1000:
        out["step"] = [(i + 1) * out["step"][0] for i in range(len(out["step"]))]
    last = rows[-3:]
    out["final"] = {
        k: sum(r[k] for r in last) / len(last) for k in LOSS_TERMS if last and all(k in r for r in last)
    }
    times = sorted(rows, key=lambda r: r.get("step_s", 0.0))
    mid = times[len(times) // 2] if times else {}
    out["median_s"] = {k: mid[k] for k in TIME_TERMS if k in mid}
    return out


def plot_curves(curves: dict, png: Path) -> Path:
    """flow, CoT and depth loss over the optimizer steps of the three stages, one panel per term."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    offset = 0.0
    for stage, c in curves.items():
        steps = [offset + s for s in c["step"]]
        for ax, term in zip(axes, ("flow_loss", "cot_loss", "depth_loss"), strict=True):
            ax.plot(steps, c[term], marker=".", label=f"stage {stage}")
        offset = steps[-1] if steps else offset
        for ax in axes:
            ax.axvline(offset, color="0.8", lw=0.8)
    for ax, title in zip(axes, ("L_flow", "L_CoT (nats / token)", "L_depth (SILog)"), strict=True):
        ax.set_title(title)
        ax.set_xlabel("optimizer step (stages in sequence)")
    axes[1].axhline(4.4, color="r", ls="--", lw=0.8, label="frozen random head floor")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def format_results(r: dict) -> str:
    evals = r["eval"]
    first = next(iter(evals.values()))
    tasks = [t for t in first if t != "overall" and t != "average" and not t.startswith("group ")]
    tasks.append("overall")
    lines = [
        f"Results of gstvla-demo (all artefacts under {r['output_dir']}); total {r['total_seconds'] / 60:.1f} min",
        "",
        "| policy | " + " | ".join(tasks) + " |",
        "|---" * (len(tasks) + 1) + "|",
    ]
    for name, e in evals.items():
        lines.append(f"| {name} | " + " | ".join(_cell(e.get(t)) for t in tasks) + " |")
    lines += ["", "Success in % (episodes), with its 95% Wilson interval; every policy runs the same seeds."]
    groups = [t for t in first if t.startswith("group ")]
    if groups:  # Meta-World: the difficulty groups the tasks fall in, beside the published rows
        cols = [*groups, "average"]
        names = [g.removeprefix("group ") for g in groups]
        lines += [
            "",
            "| policy | " + " | ".join(names) + " | average of the groups |",
            "|---" * (len(cols) + 1) + "|",
        ]
        for name, e in evals.items():
            lines.append(f"| {name} | " + " | ".join(_cell(e.get(t)) for t in cols) + " |")
        for row in r.get("published", []):
            values = [row["values"].get(g) for g in [*names, "average"]]
            cells = " | ".join("-" if v is None else f"{v:.1f}%" for v in values)
            lines.append(f"| {row['name']} (published, all the group's tasks) | {cells} |")
        sources = sorted({row["source"] for row in r.get("published", [])})
        lines += [
            "",
            "Measured: the tasks run here, pooled per LeRobot difficulty group; average = mean of those groups. "
            "Published: " + "; ".join(sources) + ", over every task of each group.",
        ]
    lines += [
        "",
        "| stage | steps | final loss | L_flow | L_CoT | L_depth | step s (median) | of which sample loading | update |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for stage, c in r.get("training", {}).items():
        f, t = c.get("final", {}), c.get("median_s", {})

        def fmt(v):
            return f"{v:.3f}" if isinstance(v, float) else "-"

        lines.append(
            f"| {stage} | {int(c['step'][-1]) if c['step'] else 0} | {fmt(f.get('loss'))} | {fmt(f.get('flow_loss'))} | "
            f"{fmt(f.get('cot_loss'))} | {fmt(f.get('depth_loss'))} | {fmt(t.get('step_s'))} | {fmt(t.get('data_s'))} | "
            f"{fmt(t.get('updt_s'))} |"
        )
    if r.get("loss_terms"):
        lines += [
            "",
            "| final checkpoint, training objective on | frames | L_flow | L_CoT | L_depth |",
            "|---|---|---|---|---|",
        ]
        for name, t in r["loss_terms"].items():
            lines.append(
                f"| {name} demonstrations | {t['frames']} | {t['flow_loss']:.3f} | {t['cot_loss']:.3f} | "
                f"{t['depth_loss']:.3f} |"
            )
    d = r["dacot_and_latency"]
    lines += [
        "",
        f"DA-CoT on {d['frames']} held-out frames: median c1 {d['c1_cm']:.1f} cm, c2 {d['c2_cm']:.1f} cm, "
        f"c4 {d['c4_cm']:.1f} cm (nan: no generated text gave the thought back); parse rate "
        f"{100 * d['parse_rate']:.0f}% of {d['parse_frames']} annotated frames (every annotated field read back)",
        "",
        "| latency per inference (ms, batch 1) | encode | GST | DA-CoT | flow ODE | total | per control step |",
        "|---|---|---|---|---|---|---|",
    ]
    lat = d["latency_ms"]
    lines.append(
        f"| median over {d['frames']} frames ({d['cot_tokens']:.0f} CoT tokens) | {lat['encode']:.1f} | "
        f"{lat['gst']:.1f} | {lat['cot']:.1f} | {lat['ode']:.1f} | {lat['total']:.1f} | "
        f"{lat['per_step']:.1f} (a chunk serves {d['n_action_steps']} steps) |"
    )
    if r.get("confidence"):
        lines += [
            "",
            "| DA-CoT at reset vs success (experiments.cot_success) | this run | paper |",
            "|---|---|---|",
        ]
        lines += [f"| {row['quantity']} | {row['value']} | {row['paper']} |" for row in r["confidence"]]
    lines += [
        "",
        f"Gaussian field picture: {r['picture']}",
        f"Loss curves: {r.get('loss_curves', '-')}",
        "Step times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in r["seconds"].items()),
    ]
    return "\n".join(lines)


def _cell(e: dict | None) -> str:
    if e is None:
        return "-"
    ci = e.get("ci95")
    interval = f" [{ci[0]:.0f}-{ci[1]:.0f}]" if ci else ""
    return f"{e['pc_success']:.0f}%{interval} ({e['n_episodes']})"
