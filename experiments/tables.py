"""Results rows -> the paper-shaped markdown table and a long-format CSV."""

from __future__ import annotations

import csv
import io

ROW_KEYS = (
    "method",
    "ensemble",
    "k",
    "minADE",
    "minFDE",
    "MR",
    "offroad",
    "true_minADE",
    "true_minFDE",
)
WIDE_METRICS = ("minADE", "minFDE", "MR", "offroad", "true_minADE", "true_minFDE")


def _fmt(value) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def to_markdown(rows: list[dict]) -> str:
    """One line per (ensemble, method[, proposals]), one column per metric and k (paper layout).

    A metric column appears only when some row has a value for it; per-seed spreads
    (``*_std``) print as ``mean ± std``.
    """
    ks = sorted({int(r["k"]) for r in rows})
    with_proposals = any("proposals" in r for r in rows)
    groups: dict[tuple, dict[int, dict]] = {}
    for r in rows:
        key = (r["ensemble"], r["method"], r.get("proposals"))
        groups.setdefault(key, {})[int(r["k"])] = r
    metrics = [m for m in WIDE_METRICS if any(r.get(m) is not None for r in rows)]
    header = ["Model(s)", "Method"] + (["proposals"] if with_proposals else [])
    header += [f"{m}_{k}" for m in metrics for k in ks]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for (ensemble, method, proposals), by_k in groups.items():
        cells = [str(ensemble), str(method)] + ([_fmt(proposals)] if with_proposals else [])
        for m in metrics:
            for k in ks:
                r = by_k.get(k)
                if r is None or r.get(m) is None:
                    cells.append("–")
                elif r.get(f"{m}_std") is not None:
                    cells.append(f"{r[m]:.3f} ± {r[f'{m}_std']:.3f}")
                else:
                    cells.append(_fmt(r[m]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def to_csv(rows: list[dict]) -> str:
    """Long format: one CSV line per results row; the documented keys first, extras after."""
    extras = sorted({key for r in rows for key in r} - set(ROW_KEYS))
    fields = list(ROW_KEYS) + extras
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow(
            {key: ("" if r.get(key) is None else _csv_value(r.get(key))) for key in fields}
        )
    return buffer.getvalue()


def _csv_value(value):
    if isinstance(value, list | tuple):
        return " ".join(str(v) for v in value)
    return value
