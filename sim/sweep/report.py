"""``spr sweep report DIR``: grouped means with spread and metric-vs-parameter plots into ``DIR/report.md``.

Tables: every parameter combination (over seeds and repeats) with mean ± standard deviation and the
number of successful runs per metric, then the marginal table of each parameter when there are several.
Count metrics (``<name>.tp``, ``.fp``, ``.fn``, and ``.tn`` when recorded) are also pooled: summed over the
runs of each combination, with the precision, recall, F1 (and accuracy) of the sums — per parking type when
the metrics name them (``spots.per_type.<type>.tp``, …), since a mean of per-run ratios weighs a lot with
one spot of a type like one with twenty.
Plots (matplotlib PNG, ``DIR/plots/``): each metric against each parameter, mean with ±1σ bars, one line
per value of another parameter when it has few values. Failed runs are listed with their errors; each
run's latest row counts (a retried run replaces its failure).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from robot.config import ConfigError
from sim.runs.outputs import atomic_write_text
from sim.sweep.results import FILENAME, latest_by_key, read_rows
from sim.sweep.runner import failures

MAX_LINES = 8  # a second parameter with at most this many values becomes one line per value


def _num(v: Any) -> float | None:
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)):
        return float(v)
    return None


def _key(v: Any) -> str:
    return json.dumps(v, sort_keys=True) if isinstance(v, (list, dict)) else str(v)


def _sort_values(vals: list[Any]) -> list[Any]:
    uniq = {_key(v): v for v in vals}
    items = list(uniq.values())
    if all(_num(v) is not None for v in items):
        return sorted(items, key=_num)
    return sorted(items, key=_key)


def group_stats(rows: list[dict], by: list[str], metrics: list[str]) -> list[dict]:
    """One entry per distinct value combination of ``by``: {"values", "n", metric: (mean, std, n)}."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(_key(r.get(b)) for b in by), []).append(r)
    order = {b: [_key(v) for v in _sort_values([r.get(b) for r in rows])] for b in by}
    out = []
    for k in sorted(groups, key=lambda k: tuple(order[b].index(x) for b, x in zip(by, k))):
        rs = groups[k]
        entry: dict[str, Any] = {"values": [rs[0].get(b) for b in by], "n": len(rs)}
        for m in metrics:
            xs = np.array([x for x in (_num(r.get(m)) for r in rs) if x is not None and math.isfinite(x)])
            entry[m] = (
                float(xs.mean()) if len(xs) else math.nan,
                float(xs.std(ddof=1)) if len(xs) > 1 else 0.0 if len(xs) else math.nan,
                len(xs),
            )
        out.append(entry)
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _table(stats: list[dict], by: list[str], metrics: list[str]) -> list[str]:
    head = by + ["runs"] + metrics
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for e in stats:
        cells = [_fmt(v) for v in e["values"]] + [str(e["n"])]
        for m in metrics:
            mean, std, n = e[m]
            spread = f" ± {std:.2g}" if n > 1 else ""
            cells.append("–" if n == 0 else f"{mean:.4g}{spread}" + ("" if n == e["n"] else f" (n={n})"))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _ratio(num: float, den: float) -> float:
    return num / den if den > 0 else math.nan


def pooled_counts(rows: list[dict], metrics: list[str]) -> list[dict]:
    """Per ``<name>`` with ``.tp``, ``.fp`` and ``.fn`` among ``metrics`` (``.tn`` optional): the sums over
    ``rows`` and their precision, recall, F1 and (with tn) accuracy; NaN where a denominator is 0."""
    out = []
    for m in metrics:
        if not m.endswith(".tp"):
            continue
        name = m[: -len(".tp")]
        if not all(f"{name}.{k}" in metrics for k in ("fp", "fn")):
            continue
        keys = ("tp", "fp", "fn", "tn") if f"{name}.tn" in metrics else ("tp", "fp", "fn")
        sums = {k: sum(_num(r.get(f"{name}.{k}")) or 0.0 for r in rows) for k in keys}
        tp, fp, fn, tn = sums["tp"], sums["fp"], sums["fn"], sums.get("tn")
        entry = {"name": name, "runs": len(rows), **{k: int(v) for k, v in sums.items()}}
        entry["precision"], entry["recall"] = _ratio(tp, tp + fp), _ratio(tp, tp + fn)
        entry["f1"] = _ratio(2 * tp, 2 * tp + fp + fn)
        if tn is not None:
            entry["accuracy"] = _ratio(tp + tn, tp + tn + fp + fn)
        out.append(entry)
    return out


def _pooled_table(entries: list[dict]) -> list[str]:
    head = ["counts", "runs", "TP", "FP", "FN", "TN", "precision", "recall", "F1", "accuracy"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for e in entries:
        cells = [e["name"], str(e["runs"]), str(e["tp"]), str(e["fp"]), str(e["fn"]), str(e.get("tn", "–"))]
        cells += [
            "–" if k not in e or math.isnan(e[k]) else f"{e[k]:.3f}"
            for k in ("precision", "recall", "f1", "accuracy")
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", s).strip("_")[:60]


def plot_metric(path: Path, rows: list[dict], x: str, metric: str, line_by: str | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs_all = _sort_values([r.get(x) for r in rows])
    numeric = all(_num(v) is not None and not isinstance(v, bool) for v in xs_all)
    pos = {_key(v): (_num(v) if numeric else i) for i, v in enumerate(xs_all)}
    fig, ax = plt.subplots(figsize=(6.0, 4.0), dpi=100)
    lines = [None] if line_by is None else _sort_values([r.get(line_by) for r in rows])
    for lv in lines:
        sub = rows if line_by is None else [r for r in rows if _key(r.get(line_by)) == _key(lv)]
        st = group_stats(sub, [x], [metric])
        px = [pos[_key(e["values"][0])] for e in st if e[metric][2] > 0]
        mean = [e[metric][0] for e in st if e[metric][2] > 0]
        std = [e[metric][1] for e in st if e[metric][2] > 0]
        if not px:
            continue
        ax.errorbar(
            px, mean, yerr=std, marker="o", capsize=3, label=None if line_by is None else f"{line_by}={lv}"
        )
    if not numeric:
        ax.set_xticks(range(len(xs_all)), [_fmt(v) for v in xs_all])
    ax.set_xlabel(x)
    ax.set_ylabel(metric)
    ax.grid(alpha=0.3)
    if line_by is not None:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_report(out: str | Path) -> Path:
    """Write ``out/report.md`` (and ``out/plots/*.png``) from ``results.csv`` and ``sweep.json``."""
    out = Path(out)
    desc_path, res_path = out / "sweep.json", out / FILENAME
    if not desc_path.is_file() or not res_path.is_file():
        raise ConfigError(f"{out}: not a sweep results folder (no sweep.json / {FILENAME})")
    desc = json.loads(desc_path.read_text())
    params, metrics = desc["params"], desc["metrics"]
    latest = list(latest_by_key(read_rows(res_path)).values())
    ok = [r for r in latest if r["status"] == "ok"]
    bad = [r for r in latest if r["status"] != "ok"]
    md = [
        f"# Sweep report: {desc['name']}",
        "",
        f"Sweep file `{desc['source']}`, job `{desc['job']}`; {desc['runs']} runs planned "
        f"({len(desc['seeds'])} seed(s) × {desc['repeats']} repeat(s) per point), {len(latest)} recorded: "
        f"{len(ok)} ok, {len(bad)} failed. Cells: mean ± standard deviation over seeds and repeats"
        " (n = successful runs with that metric when fewer than the group's runs).",
        "",
    ]
    if desc.get("axes"):
        md += [
            "Axes: "
            + "; ".join(
                f"`{a['path']}`"
                + (" (offset from the base value)" if a["offset"] else "")
                + f" = {a['values']}"
                for a in desc["axes"]
            ),
            "",
        ]
    by = params or []
    if ok:
        md += ["## All parameter combinations", ""] + _table(group_stats(ok, by, metrics), by, metrics) + [""]
        groups: dict[str, list[dict]] = {}
        for r in ok:
            groups.setdefault(", ".join(f"{b}={_fmt(r.get(b))}" for b in by), []).append(r)
        for label, rs in sorted(groups.items()):
            entries = pooled_counts(rs, metrics)
            if entries:
                title = "## Pooled counts" + (f" ({label})" if label else "")
                md += [title, ""] + _pooled_table(entries) + [""]
        if len(by) > 1:
            for p in by:
                md += [f"## By {p}", ""] + _table(group_stats(ok, [p], metrics), [p], metrics) + [""]
        plots = out / "plots"
        plots.mkdir(exist_ok=True)
        if by:
            md += ["## Plots", ""]
        for p in by:
            others = [q for q in by if q != p and len({_key(r.get(q)) for r in ok}) <= MAX_LINES]
            for m in metrics:
                if not any(_num(r.get(m)) is not None for r in ok):
                    continue
                name = f"{_slug(m)}__vs__{_slug(p)}.png"
                plot_metric(plots / name, ok, p, m, others[0] if others else None)
                md += [f"![{m} vs {p}](plots/{name})", ""]
    else:
        md += ["No successful runs yet.", ""]
    if bad:
        md += [
            "## Failed runs",
            "",
            "| index | key | " + " | ".join(by) + " | seed | error | traceback |",
            "|" + "---|" * (len(by) + 5),
        ]
        tracebacks = {f["key"]: f["traceback"] for f in failures(out, latest)}
        for r in sorted(bad, key=lambda r: r["index"]):
            tb = tracebacks.get(r["key"])
            md.append(
                f"| {r['index']} | {r['key']} | "
                + " | ".join(_fmt(r.get(p)) for p in by)
                + f" | {r['seed']} | {str(r['error']).replace('|', '/')} | "
                + (f"[{tb}]({tb})" if tb else "–")
                + " |"
            )
        md.append("")
    return atomic_write_text(out / "report.md", "\n".join(md))
