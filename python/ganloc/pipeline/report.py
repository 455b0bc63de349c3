"""The run report, written from a pipeline summary.

``report.md`` links the figures; ``report.html`` embeds them and is self-contained.
"""

from __future__ import annotations

import base64
import html
import os
from pathlib import Path
from typing import Any, Mapping, Sequence, Union

from ganloc.pipeline.stages import match, pose, select_layer, train_gan
from ganloc.pipeline.stages.match import METHOD_LABELS

__all__ = ["f1_table", "gan_objective", "write_report"]

Block = tuple[Any, ...]


def f1_table(summary: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Table 2's layout: one row per (query, database) pair, one F1 column per method."""
    pr = summary.get(match.SUMMARY) or {"pairs": []}
    methods: list[str] = []
    for p in pr["pairs"]:
        methods += [m for m in p["results"] if m not in methods]
    labels = {**METHOD_LABELS, **(pr.get("labels") or {})}  # the run's own (NetVLAD variant)
    header = ["query vs database", *[labels.get(m, m) for m in methods]]
    rows = []
    for p in pr["pairs"]:
        cells = [f"{p['query']} vs {p['database']}"]
        best = max(r["max_f1"] for r in p["results"].values())
        for m in methods:
            r = p["results"].get(m)
            v = "" if r is None else f"{r['max_f1']:.3f}"
            cells.append(f"**{v}**" if r is not None and r["max_f1"] == best else v)
        rows.append(cells)
    return header, rows


def _metric_rows(summary: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    pr = summary.get(match.SUMMARY) or {"pairs": []}
    ks = sorted({k for p in pr["pairs"] for r in p["results"].values() for k in r["recall_at_k"]},
                key=int)
    header = ["pair", "method", "max F1", "AUC-PR", "R@100P", *[f"R@{k}" for k in ks]]
    labels = {**METHOD_LABELS, **(pr.get("labels") or {})}
    rows = []
    for p in pr["pairs"]:
        for m, r in p["results"].items():
            rows.append([f"{p['query']} vs {p['database']}", labels.get(m, m),
                         f"{r['max_f1']:.3f}", f"{r['auc_pr']:.3f}",
                         f"{r['recall_at_100_precision']:.3f}",
                         *[f"{r['recall_at_k'][k]:.3f}" if k in r["recall_at_k"] else "–"
                           for k in ks]])
    return header, rows


def _network_rows(summary: Mapping[str, Any]) -> list[list[str]]:
    """One row per trained network: parameters, preset, input size, iterations, device."""
    nets = dict(summary.get("networks") or {})
    poses = summary.get(pose.SUMMARY) or {}
    nets.update({f"PoseNet regressor ({m})": v for m, v in (poses.get("networks") or {}).items()})
    dev = str(summary.get("device", ""))
    return [[name, f"{v['parameters']:,}", str(v.get("preset")), str(v.get("input")),
             f"{v['iterations']:,}" if isinstance(v.get("iterations"), int) else "",
             dev] for name, v in nets.items()]


def gan_objective(config: Mapping[str, Any]) -> str:
    """One line naming the terms of a CycleGAN configuration's objective and their weights.

    Terms beyond the paper (feature consistency, the place-contrastive term) say so.
    """
    c = config
    gan_w = c.get("lambda_gan", 1.0)
    parts = [f"{c.get('gan_mode', 'lsgan')} adversarial" + (f" x {gan_w:g}" if gan_w != 1 else ""),
             f"cycle consistency omega = {c.get('lambda_cycle', 0):g}"]
    if c.get("lambda_identity", 0) > 0:
        parts.append(f"identity {c['lambda_identity']:g}")
    if c.get("lambda_feature", 0) > 0:
        parts.append(f"encoder feature consistency lambda_f = {c['lambda_feature']:g} "
                     f"(beyond the paper)")
    if c.get("lambda_place", 0) > 0:
        size = c.get("place_size")
        at = f" at {size[0]} x {size[1]}" if size else ""
        parts.append(f"place-contrastive lambda_p = {c['lambda_place']:g}, "
                     f"{c.get('place_batch')} paired places per iteration{at} (beyond the paper)")
        if c.get("place_jitter", 0) > 0:
            parts.append(f"photometric jitter of the place term's views, p = "
                         f"{c['place_jitter']:g} (beyond the paper)")
    return "Objective: " + "; ".join(parts) + "."


def _blocks(summary: Mapping[str, Any]) -> list[Block]:
    b: list[Block] = [("h1", "ganloc run report")]
    b.append(("p", f"Run directory `{summary['run_dir']}` · preset `{summary['preset']}` · "
                   f"device `{summary['device']}` · total "
                   f"{summary.get('total_seconds', 0.0):.0f} s"))
    b.append(("pre", summary.get("dataset", "")))
    nets = _network_rows(summary)
    if nets:
        b.append(("table", ["network", "parameters", "preset", "input", "iterations",
                            "device"], nets))
    gan = summary.get(train_gan.SUMMARY)
    if gan:
        b.append(("h2", "1. Multi-condition CycleGAN"))
        w = gan.get("weights")
        if isinstance(w, Mapping) and w.get("source") == "bundled":
            b.append(("p", "Not trained in this run: G_AB is the generator that ships with "
                           "ganloc, trained by ganloc's own `train-gan` with this run's "
                           f"configuration (`{w.get('command', '')}`; sha256 "
                           f"`{str(w.get('sha256', ''))[:16]}`). The figures are from that "
                           "training. `ganloc demo --train` trains it from scratch."))
        elif isinstance(w, Mapping) and w.get("named"):
            b.append(("p", f"Nothing was trained in this run: G_AB and its read-out are the "
                           f"pretrained weights **`{w['named']}`** that ship with ganloc"
                           f"{': ' + w['description'] if w.get('description') else ''} "
                           f"(made by `{w.get('command', '')}`; generator sha256 "
                           f"`{str(w.get('sha256', ''))[:16]}`). The figures are from that "
                           "training."))
        elif isinstance(w, Mapping):
            b.append(("p", f"Not trained in this run: G_AB loaded from `{w.get('source')}` "
                           f"(`gan.weights`, sha256 `{str(w.get('sha256', ''))[:16]}`)."))
        if isinstance(gan.get("config"), Mapping) and gan["config"]:
            b.append(("p", gan_objective(gan["config"])))
        gd = Path(gan["run_dir"])
        b.append(("img", gd / "loss_curve.png", "Training losses (cf. Fig. 4)"))
        b.append(("img", gd / "translations.png", "G_AB / G_BA translations (cf. Fig. 3)"))
    layer = summary.get(select_layer.SUMMARY)
    if layer:
        b.append(("h2", "2. Layer selection"))
        if layer.get("selected"):
            b.append(("p", f"Best layer by max F1 on the paired set: **{layer['best_layer']}** "
                           f"(tap `{layer['tap']}`, {layer['n_places']} places)."))
            b.append(("table", ["layer", "max F1", "R@1"],
                      [[k, f"{v:.3f}", f"{layer['recall_at_1'][k]:.3f}"]
                       for k, v in layer["f1"].items()]))
            files = layer.get("files", {})
            if "bar_chart" in files:
                b.append(("img", Path(files["bar_chart"]), "Max F1 per layer (cf. Fig. 5)"))
            if "overview" in files:
                b.append(("img", Path(files["overview"]), "Fused maps per layer (cf. Fig. 3)"))
        elif layer.get("readout"):
            ly = list(layer.get("layers") or {}) or [layer["best_layer"]]
            b.append(("p", f"Nothing selected or fitted: the read-out shipped with "
                           f"`{layer['readout']}` (layers {', '.join(ly)})."))
        else:
            b.append(("p", f"Layer fixed by the configuration: **{layer['best_layer']}**."))
    pr = summary.get(match.SUMMARY)
    if pr:
        tol, unit = pr["tolerance"]
        b.append(("h2", "3. Place recognition"))
        b.append(("p", "F1 = maximum F1 over the threshold sweep of each query's best match "
                       "(protocol \"single\": recall over queries with a ground-truth match); "
                       f"a match is correct within ±{tol:g} {unit} of the query's place."))
        b.append(("table", *f1_table(summary)))
        b.append(("table", *_metric_rows(summary)))
        for p in pr["pairs"]:
            b.append(("img", Path(p["figure"]),
                      f"PR curves, query {p['query']} vs database {p['database']} (cf. Fig. 6)"))
    res = summary.get(pose.SUMMARY)
    if res:
        b.append(("h2", "4. 6-DoF pose regression"))
        trained = ", ".join(f"{m}: {'+'.join(c)}" for m, c in res["train_conditions"].items())
        extra = ""
        if res.get("augment"):
            extra += f" Each training image also enters as {res['augment']} photometric copies."
        if res.get("init"):
            extra += f" Initialisation: {res['init']}."
        b.append(("p", "Mean translation (m) and rotation (°) error on held-out conditions "
                       f"(Table 3's layout). Trained on {trained}.{extra}"))
        b.append(("md", res["table"]))
        if res.get("table_median"):
            b.append(("p", "Median translation (m) and rotation (°) error, the statistic "
                           "localization benchmarks report:"))
            b.append(("md", res["table_median"]))
        how = res.get("localizer_methods") or {}
        if how:
            b.append(("p", "Ours + PnP and Retrieval (ours) + interpolation are ganloc's "
                           "localizer (ganloc.localization) on a map of the database frames: "
                           "top-K retrieval by the fused maps, SIFT keypoints lifted with the "
                           "database's depth, PnP with RANSAC; Ours + PnP then refines the "
                           "pose densely against the nearest map images (every textured pixel "
                           "with depth). How each pose was obtained:"))
            cols = ("pnp", "interpolated", "retrieval", "refined")
            rows = [[t, m, *(str(c.get(k, 0)) for k in cols)]
                    for t, per in how.items() for m, c in per.items()]
            b.append(("table", ["test", "method", *cols], rows))
        for t, fig in res["figures"].items():
            b.append(("img", Path(fig), f"Top-down trajectories, test on {t} (cf. Fig. 8)"))
    if summary.get("stage_seconds"):
        b.append(("h2", "Stage timings"))
        b.append(("table", ["stage", "seconds"],
                  [[k, "reused" if k in summary.get("reused_stages", []) else f"{v:.1f}"]
                   for k, v in summary["stage_seconds"].items()]))
    return b


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _inline(text: str) -> str:
    import re

    t = html.escape(text)
    t = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", t)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", t)


def _md_to_html_table(md: str) -> str:
    lines = [ln.strip() for ln in md.strip().splitlines() if ln.strip().startswith("|")]
    if len(lines) < 2:
        return f"<pre>{html.escape(md)}</pre>"
    cells = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines]
    return _html_table(cells[0], cells[2:])


def _html_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    h = "".join(f"<th>{_inline(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


_CSS = ("body{font-family:sans-serif;max-width:60em;margin:2em auto;line-height:1.4}"
        "table{border-collapse:collapse;margin:1em 0;display:block;max-width:100%;"
        "overflow-x:auto}td,th{border:1px solid #bbb;"
        "padding:.25em .6em;text-align:left}img{max-width:100%}figure{margin:1em 0}"
        "figcaption{font-size:.9em;color:#444}pre{background:#f4f4f4;padding:.5em;"
        "white-space:pre-wrap;overflow-wrap:anywhere}")  # nothing scrolls the page sideways


def write_report(summary: Mapping[str, Any], run_dir: Union[str, os.PathLike[str]]
                 ) -> tuple[Path, Path]:
    """Write ``report.md`` and a self-contained ``report.html`` into ``run_dir``.

    Args:
        summary: The dict returned by :func:`ganloc.pipeline.experiment.run_pipeline`.
        run_dir: The run directory.

    Returns:
        The paths of the Markdown and the HTML report.
    """
    d = Path(run_dir)
    md: list[str] = []
    out: list[str] = []
    for blk in _blocks(summary):
        kind = blk[0]
        if kind in ("h1", "h2"):
            level = 1 if kind == "h1" else 2
            md.append("#" * level + " " + blk[1])
            out.append(f"<{kind}>{_inline(blk[1])}</{kind}>")
        elif kind == "p":
            md.append(blk[1])
            out.append(f"<p>{_inline(blk[1])}</p>")
        elif kind == "pre":
            md.append("```\n" + blk[1] + "\n```")
            out.append(f"<pre>{html.escape(blk[1])}</pre>")
        elif kind == "table":
            md.append(_md_table(blk[1], blk[2]))
            out.append(_html_table(blk[1], blk[2]))
        elif kind == "md":
            md.append(blk[1])
            out.append(_md_to_html_table(blk[1]))
        elif kind == "img":
            path, caption = d / blk[1], blk[2]  # stage results hold run-relative paths
            if not path.is_file():
                continue
            rel = os.path.relpath(path, d)
            md.append(f"![{caption}]({rel})\n\n*{caption}*")
            data = base64.b64encode(path.read_bytes()).decode()
            out.append(f'<figure><img alt="{html.escape(caption)}" '
                       f'src="data:image/png;base64,{data}"><figcaption>'
                       f"{html.escape(caption)}</figcaption></figure>")
    md_path = d / "report.md"
    html_path = d / "report.html"
    md_path.write_text("\n\n".join(md) + "\n")
    html_path.write_text("<!doctype html><html><head><meta charset='utf-8'><title>ganloc "
                         f"report</title><style>{_CSS}</style></head><body>"
                         + "\n".join(out) + "</body></html>\n")
    return md_path, html_path
