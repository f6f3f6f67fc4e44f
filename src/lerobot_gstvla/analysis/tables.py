"""The one table printer of the benchmarks and the diagnostics: rows (dicts) in aligned ``a | b`` columns."""

from __future__ import annotations

FIXED = ("section", "name", "ms", "GFLOP/s", "% peak", "peak_rss_mb")


def format_table(rows: list[dict], peak: float = 0.0, columns: dict[str, str] | None = None) -> str:
    """The rows as a table. By default the columns are ``FIXED`` then every other key of the rows,
    sorted; a row with ``flops`` gets its achieved GFLOP/s and, with ``peak`` (this machine's
    matmul GFLOP/s) given, its percentage of it. ``columns`` (key -> header) picks and names the
    columns instead."""
    if columns is None:
        extra = sorted({k for r in rows for k in r} - set(FIXED) - {"flops"})
        columns = {k: k for k in (*FIXED, *extra)}
    lines = []
    for r in rows:
        cells = dict(r)
        if r.get("flops"):
            cells["GFLOP/s"] = r["flops"] / (r["ms"] / 1e3) / 1e9
            if peak:
                cells["% peak"] = 100 * cells["GFLOP/s"] / peak
        lines.append([_fmt(cells.get(k, "")) for k in columns])
    header = list(columns.values())
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(header)]
    out = [" | ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))]
    out.append("-|-".join("-" * w for w in widths))
    out += [" | ".join(c.ljust(w) for c, w in zip(line, widths, strict=True)) for line in lines]
    return "\n".join(out)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.1f}" if abs(v) >= 10 else f"{v:.3g}"
    return str(v)
