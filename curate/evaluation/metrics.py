"""The paper's evaluation table from episode results.

One episode result is a plain dict (see :func:`episode_result`); the table is computed from a
list of them, overall and per source dataset. ``curate eval`` and ``curate logs metrics`` both
build their results with :func:`episode_result` from the terminal step's ``info``, so a table
recomputed from logs equals the one the evaluator printed. Every S carries its 95% Wilson
interval ``S_ci`` (``curate.evaluation.stats``); the table also keeps every episode's record, so two tables
of the same objects and seeds can be compared episode by episode (``curate compare``).
Definitions are in ``docs/metrics.md``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from curate.episodes.results import episode_result  # noqa: F401 - re-exported

TABLE_KEYS = ("n", "S", "S_ci", "Q1", "T", "GwL", "GtL")
OBJECT_KEYS = ("n", "successes", "S", "S_ci")


def _mean(values: list[float]) -> float | None:
    return math.fsum(values) / len(values) if values else None


def success_ci(k: int, n: int) -> list[float] | None:
    """The 95% Wilson interval of ``k`` successes in ``n`` episodes, in percent (None if n = 0)."""
    from curate.evaluation.stats import wilson_interval

    if n < 1:
        return None
    lo, hi = wilson_interval(k, n)
    return [100.0 * lo, 100.0 * hi]


def summarize(results: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """One row of the table: ``{"n", "S", "S_ci", "Q1", "T", "GwL", "GtL"}``.

    S, GwL and GtL are percentages of all ``n`` episodes; ``S_ci`` is S's 95% Wilson interval
    ``[lo, hi]`` in percent (None when n = 0); Q1 and T (seconds, T_grasp + T_lift) are means
    over the successful episodes, None when there is none.
    """
    rs = list(results)
    n = len(rs)
    ok = [r for r in rs if r["success"]]

    def pct(k: int) -> float:
        return 100.0 * k / n if n else 0.0

    return {
        "n": n,
        "S": pct(len(ok)),
        "S_ci": success_ci(len(ok), n),
        "Q1": _mean([float(r["Q1"]) for r in ok]),
        "T": _mean([float(r["T_grasp"]) + float(r["T_lift"]) for r in ok]),
        "GwL": pct(sum(1 for r in rs if r.get("mode") == "GwL")),
        "GtL": pct(sum(1 for r in rs if r.get("mode") == "GtL")),
    }


def make_table(
    results: Iterable[Mapping[str, Any]],
    *,
    policy: str,
    manifest: str,
    split: str,
    seed: int | None,
) -> dict[str, Any]:
    """The full table: overall, per dataset and per object (sorted by name), every episode's
    record (by episode index) and what produced it.

    ``per_object`` is there for every table, even with one episode per object (then each S is
    0 or 100), so its shape does not depend on ``--episodes-per-object``.
    """
    rs = [dict(r) for r in sorted(results, key=lambda r: int(r["episode"]))]
    datasets = sorted({str(r["dataset"]) for r in rs})
    return {
        "overall": summarize(rs),
        "per_dataset": {d: summarize(r for r in rs if r["dataset"] == d) for d in datasets},
        "per_object": per_object(rs),
        "episodes": rs,
        "policy": policy,
        "manifest": manifest,
        "split": split,
        "seed": seed,
    }


def per_object(results: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """``{object_id: {"n", "successes", "S", "S_ci"}}`` with ids sorted; S and S_ci in %."""
    counts: dict[str, list[int]] = {}
    for r in results:
        c = counts.setdefault(str(r["object_id"]), [0, 0])
        c[0] += 1
        c[1] += bool(r["success"])
    return {
        oid: {"n": n, "successes": k, "S": 100.0 * k / n, "S_ci": success_ci(k, n)}
        for oid, (n, k) in sorted(counts.items())
    }


def _fmt(v: Any, digits: int) -> str:
    if v is None:
        return "–"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{digits}f}"


def _fmt_ci(ci: Any) -> str:
    return "–" if ci is None else f"{ci[0]:.1f}–{ci[1]:.1f}"


def table_rows(table: Mapping[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """(label, row) pairs: "all" first, then each dataset."""
    return [("all", table["overall"]), *table["per_dataset"].items()]


def _repeated(table: Mapping[str, Any]) -> bool:
    """Whether some object has more than one episode: only then are per-object rates worth a
    section of their own in the Markdown and text (with one episode each they are 0 or 100)."""
    return any(row["n"] > 1 for row in (table.get("per_object") or {}).values())


def to_markdown(table: Mapping[str, Any]) -> str:
    """The table as GitHub Markdown, with a one-line caption naming policy, split and seed; a
    per-object section follows when some object has more than one episode."""
    lines = [
        f"**{table['policy']}** on `{table['manifest']}`, split `{table['split']}`, "
        f"seed {table['seed']}",
        "",
        "| dataset | n | S (%) | S 95% CI | Q1 | T (s) | GwL (%) | GtL (%) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, row in table_rows(table):
        lines.append(
            f"| {label} | {row['n']} | {_fmt(row['S'], 1)} | {_fmt_ci(row.get('S_ci'))} | "
            f"{_fmt(row['Q1'], 3)} | {_fmt(row['T'], 2)} | {_fmt(row['GwL'], 1)} | "
            f"{_fmt(row['GtL'], 1)} |"
        )
    if _repeated(table):
        lines += ["", "| object | n | successes | S (%) | S 95% CI |", "|---|---|---|---|---|"]
        for oid, row in table["per_object"].items():
            lines.append(f"| {oid} | {row['n']} | {row['successes']} | {_fmt(row['S'], 1)} | "
                         f"{_fmt_ci(row['S_ci'])} |")
    return "\n".join(lines) + "\n"


def to_text(table: Mapping[str, Any]) -> str:
    """A fixed-width table for the terminal (per-object rates too when objects repeat)."""
    head = (f"{'dataset':<16}{'n':>6}{'S%':>8}{'S 95% CI':>14}{'Q1':>8}{'T s':>8}"
            f"{'GwL%':>8}{'GtL%':>8}")
    out = [f"policy {table['policy']}  split {table['split']}  seed {table['seed']}", head]
    for label, row in table_rows(table):
        out.append(
            f"{label:<16}{row['n']:>6}{_fmt(row['S'], 1):>8}{_fmt_ci(row.get('S_ci')):>14}"
            f"{_fmt(row['Q1'], 3):>8}{_fmt(row['T'], 2):>8}{_fmt(row['GwL'], 1):>8}"
            f"{_fmt(row['GtL'], 1):>8}"
        )
    if _repeated(table):
        width = max(16, *(len(o) + 2 for o in table["per_object"]))
        out += ["", f"{'object':<{width}}{'n':>6}{'ok':>6}{'S%':>8}{'S 95% CI':>14}"]
        for oid, row in table["per_object"].items():
            out.append(f"{oid:<{width}}{row['n']:>6}{row['successes']:>6}{_fmt(row['S'], 1):>8}"
                       f"{_fmt_ci(row['S_ci']):>14}")
    return "\n".join(out)


SMALL_TABLE_EPISODES = 30
"""Below this many episodes ``curate eval`` warns: S's 95% interval is then about a third of the
scale wide or more (33.7 points at 15 of 30, 65.8 at 2 of 2), too wide to tell most policies
apart."""


def ci_width(row: Mapping[str, Any]) -> float | None:
    """The width of a row's 95% Wilson interval of S, in percentage points (None without one)."""
    ci = row.get("S_ci")
    return None if ci is None else float(ci[1]) - float(ci[0])


def ci_width_line(table: Mapping[str, Any]) -> str:
    """The line ``curate eval`` prints under the table: how wide S's 95% interval is overall."""
    row = table["overall"]
    width = ci_width(row)
    if width is None:
        return "S 95% CI width: – (no episodes)"
    return f"S 95% CI width: {width:.1f} points ({_fmt_ci(row['S_ci'])}%, n = {row['n']})"


def small_table_warning(table: Mapping[str, Any], min_episodes: int = SMALL_TABLE_EPISODES) -> str | None:
    """A warning for a table of fewer than ``min_episodes`` episodes, naming the count and the
    width of S's 95% Wilson interval; None for a table large enough."""
    row = table["overall"]
    n = int(row["n"])
    if n >= min_episodes:
        return None
    width = ci_width(row)
    wide = "no interval" if width is None else f"a 95% Wilson interval of S {width:.1f} points wide"
    return (f"warning: only {n} episode{'' if n == 1 else 's'} ({wide}); S is not comparable "
            f"between policies below {min_episodes} episodes (--episodes, --episodes-per-object)")


def plot_table(table: Mapping[str, Any], path: Path) -> Path:
    """Bar chart PNG: S (with its Wilson interval as error bars), GwL and GtL (%) per dataset,
    and Q1 on a second panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = table_rows(table)
    labels = [lab for lab, _ in rows]
    x = np.arange(len(rows))
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(max(6.0, 1.6 * len(rows) + 3), 3.6))
    width = 0.27
    for i, key in enumerate(("S", "GwL", "GtL")):
        vals = [r[key] or 0.0 for _, r in rows]
        yerr = None
        if key == "S":
            # Error bars span the Wilson interval, which is not symmetric about S.
            cis = [r.get("S_ci") or [v, v] for v, (_, r) in zip(vals, rows)]
            yerr = np.array([[v - ci[0] for v, ci in zip(vals, cis)],
                             [ci[1] - v for v, ci in zip(vals, cis)]])
        ax1.bar(x + (i - 1) * width, vals, width, label="S (95% CI)" if key == "S" else key,
                yerr=yerr, capsize=3 if yerr is not None else 0)
    ax1.set_xticks(x, labels, rotation=30, ha="right")
    ax1.set_ylabel("%")
    ax1.set_ylim(0, 100)
    ax1.legend(fontsize=8)
    ax2.bar(x, [r["Q1"] or 0.0 for _, r in rows], 0.5, color="tab:purple")
    ax2.set_xticks(x, labels, rotation=30, ha="right")
    ax2.set_ylabel("Q1 (mean over successes)")
    fig.suptitle(f"{table['policy']} — split {table['split']}", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # A fixed Software tag and no timestamp keep the PNG bytes reproducible.
    fig.savefig(path, dpi=100, metadata={"Software": "curate"})
    plt.close(fig)
    return path


def write_table(table: Mapping[str, Any], json_path: Path) -> tuple[Path, Path, Path]:
    """Write the table as JSON at ``json_path``, plus ``.md`` and ``.png`` beside it."""
    import orjson

    json_path = Path(json_path)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_bytes(orjson.dumps(table, option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS) + b"\n")
    md = json_path.with_suffix(".md")
    md.write_text(to_markdown(table))
    png = plot_table(table, json_path.with_suffix(".png"))
    return json_path, md, png
