"""`format_table`: the paper's proposal metrics as a text table (used by ``nerfrpn eval``)."""

from __future__ import annotations

import math

from nerfrpn_jax.evaluation.metrics import threshold_tag


def format_table(metrics: dict) -> str:
    """Renders the output of `evaluate_proposals` as a text table, values in percent.

    One row per proposal budget K (Recall at each IoU threshold, and AR), one AP row at
    the largest K, then the counts and what AR averages.
    Undefined values (no GT box at all) print as ``n/a``.

    Raises:
      ValueError: ``metrics`` lacks a key `evaluate_proposals` writes.
    """
    try:
        top_ks = metrics["top_ks"]
        thresholds = metrics["iou_thresholds"]
        tags = [threshold_tag(t) for t in thresholds]
        rows = [
            (f"Recall, top {k}", [metrics[f"recall_{tag}_top{k}"] for tag in tags], metrics[f"ar_top{k}"])
            for k in top_ks
        ]
        rows.append((f"AP, top {top_ks[-1]}", [metrics[f"ap_{tag}"] for tag in tags], None))
        summary = (
            f"{metrics['num_scenes']} scenes, {metrics['num_gt']} GT boxes, "
            f"{metrics['num_proposals']} proposals evaluated, "
            f"{metrics['num_scenes_without_proposals']} scenes without proposals "
            "(their GT boxes count as missed)"
        )
        ar_thresholds = metrics["ar_thresholds"]
        ar_note = (
            f"AR: mean recall over {len(ar_thresholds)} IoU thresholds "
            f"{ar_thresholds[0]:.2f}, {ar_thresholds[1]:.2f}, ..., {ar_thresholds[-1]:.2f}"
        )
    except KeyError as err:
        raise ValueError(
            f"format_table: metrics lacks key {err}; pass the dict of evaluate_proposals"
        ) from None

    header = ["", *(f"IoU {t:.2f}" for t in thresholds), "AR"]
    body = [
        [name, *(_percent(v) for v in values), "" if ar is None else _percent(ar)]
        for name, values, ar in rows
    ]
    widths = [max(len(row[c]) for row in [header, *body]) for c in range(len(header))]

    def line(cells):
        first = cells[0].ljust(widths[0])
        return "  ".join([first, *(cell.rjust(w) for cell, w in zip(cells[1:], widths[1:]))]).rstrip()

    rule = "-" * len(line(header))
    return "\n".join([line(header), rule, *(line(row) for row in body), rule, summary, ar_note])


def _percent(value: float) -> str:
    return "n/a" if value is None or math.isnan(value) else f"{100.0 * value:.1f}%"
