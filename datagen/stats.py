"""`datagen stats`: the paper's dataset table and the pipeline's selection/rejection figures.

- images, annotations (valid 3D and all) and categories per split and source, human vs automatic;
- depth histogram of the selected boxes;
- category frequency groups per split (rare < 5, common 5–20, frequent > 20 images);
- per generator: share of the selected boxes, and rejection rate (candidates failing any filter);
- per filter: rejection counts.
All of it is SQL over the workspace views; `--html` adds matplotlib plots to a standalone report and
a gallery of 12 sampled images with their selected boxes drawn (``datagen.render``).
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any

from datagen.store import Workspace

SPLIT_OF_IMAGE = """
SELECT i.image_id,
       coalesce(s.split, CASE WHEN h.image_id IS NOT NULL THEN 'train_human' ELSE 'train_synthetic' END) AS split
FROM images i
LEFT JOIN (SELECT * FROM splits WHERE split IN ('val', 'test')) s USING (image_id)
LEFT JOIN (SELECT DISTINCT o.image_id FROM selections x JOIN objects o USING (annotation_id)
           WHERE x.method = 'human') h USING (image_id)
"""

ANNOTATIONS = f"""
WITH sp AS ({SPLIT_OF_IMAGE})
SELECT o.annotation_id, o.image_id, o.source, o.category_id, sp.split, st.ignore3D,
       sel.method, c.generator, c.center_cam[3] AS depth_m
FROM objects o JOIN sp USING (image_id)
LEFT JOIN annotation_status st USING (annotation_id)
LEFT JOIN selected sel USING (annotation_id)
LEFT JOIN final_candidates c ON c.candidate_id = sel.candidate_id
"""

DEPTH_BINS = (0, 1, 2, 5, 10, 20, 35, 50, 100, 1e9)


def compute_stats(ws: Workspace) -> dict[str, Any]:
    con = ws.connect()
    try:
        con.execute(f"CREATE TEMP TABLE ann AS {ANNOTATIONS}")
        table = con.execute("""
            SELECT split, source, count(DISTINCT image_id) AS images, count(*) AS annotations,
                   count(*) FILTER (WHERE ignore3D = 0) AS valid_3d,
                   count(DISTINCT category_id) FILTER (WHERE ignore3D = 0) AS categories,
                   count(*) FILTER (WHERE ignore3D = 0 AND method = 'human') AS human,
                   count(*) FILTER (WHERE ignore3D = 0 AND method <> 'human') AS automatic
            FROM ann GROUP BY ROLLUP (split, source) ORDER BY split NULLS LAST, source NULLS FIRST""").fetchall()
        dataset = [dict(zip(("split", "source", "images", "annotations", "valid_3d", "categories", "human",
                             "automatic"), r, strict=True)) for r in table]
        depths = [r[0] for r in con.execute(
            "SELECT depth_m FROM ann WHERE ignore3D = 0 AND depth_m IS NOT NULL").fetchall()]
        freq = con.execute("""
            WITH per AS (SELECT split, category_id, count(DISTINCT image_id) AS n FROM ann WHERE ignore3D = 0
                         GROUP BY ALL)
            SELECT split, CASE WHEN n < 5 THEN 'rare' WHEN n <= 20 THEN 'common' ELSE 'frequent' END AS grp,
                   count(*) FROM per GROUP BY ALL ORDER BY 1, 2""").fetchall()
        generators = con.execute("""
            WITH f AS (SELECT candidate_id, bool_or(NOT passed) AS rejected FROM filter_results
                       WHERE candidate_id IS NOT NULL GROUP BY 1),
            c AS (SELECT c.generator, count(*) AS candidates, count(*) FILTER (WHERE f.rejected) AS rejected
                  FROM final_candidates c LEFT JOIN f USING (candidate_id) GROUP BY 1),
            s AS (SELECT generator, count(*) AS selected FROM ann WHERE ignore3D = 0 AND generator IS NOT NULL
                  GROUP BY 1)
            SELECT c.generator, c.candidates, coalesce(s.selected, 0),
                   coalesce(s.selected, 0) / nullif(sum(coalesce(s.selected, 0)) OVER (), 0),
                   c.rejected / nullif(c.candidates, 0)
            FROM c LEFT JOIN s USING (generator) ORDER BY 3 DESC, 1""").fetchall()
        filters = con.execute("""
            SELECT stage, filter, count(*) AS checked, count(*) FILTER (WHERE NOT passed) AS rejected
            FROM filter_results GROUP BY ALL ORDER BY rejected DESC""").fetchall()
    finally:
        con.close()
    hist = [0] * (len(DEPTH_BINS) - 1)
    for d in depths:
        for k in range(len(hist)):
            if DEPTH_BINS[k] <= d < DEPTH_BINS[k + 1]:
                hist[k] += 1
                break
    return {
        "dataset": dataset,
        "depth_histogram": [{"bin_m": f"{DEPTH_BINS[k]:g}–{DEPTH_BINS[k + 1]:g}" if DEPTH_BINS[k + 1] < 1e9
                             else f">{DEPTH_BINS[k]:g}", "boxes": hist[k]} for k in range(len(hist))],
        "frequency_groups": [{"split": s, "group": g, "categories": n} for s, g, n in freq],
        "generators": [{"generator": g, "candidates": n, "selected": s, "selected_share": sh,
                        "rejection_rate": rr} for g, n, s, sh, rr in generators],
        "filters": [{"stage": st, "filter": f, "checked": n, "rejected": r} for st, f, n, r in filters],
        "depths_m": depths,
    }


def _plot(fn) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    fn(ax)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _table_html(rows: list[dict], title: str) -> str:
    if not rows:
        return f"<h2>{html.escape(title)}</h2><p>(no rows)</p>"
    head = "".join(f"<th>{html.escape(str(k))}</th>" for k in rows[0])
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in r.values()) + "</tr>" for r in rows)
    return f"<h2>{html.escape(title)}</h2><table><tr>{head}</tr>{body}</table>"


def _fmt(v: Any) -> str:
    if v is None:
        return "all"
    return f"{v:.3f}" if isinstance(v, float) else str(v)


GALLERY_IMAGES = 12


def gallery_html(ws: Workspace, n: int = GALLERY_IMAGES, max_side: int = 480) -> str:
    """A gallery of ``n`` images (a deterministic sample of those with a selected box) with their selected
    boxes drawn, as PNG data URIs; each captioned with its image id and number of boxes."""
    from datagen.render.show import gallery_images, render_selected
    from datagen.render.style import encode_png

    figures = []
    for image_id in gallery_images(ws, n):
        img, n_boxes = render_selected(ws, image_id, max_side=max_side)
        uri = base64.b64encode(encode_png(img)).decode()
        caption = f"{image_id}: {n_boxes} selected box{'es' if n_boxes != 1 else ''}"
        figures.append(f"<figure><img src='data:image/png;base64,{uri}'/><figcaption>{html.escape(caption)}"
                       "</figcaption></figure>")
    if not figures:
        return "<h2>Gallery</h2><p>(no selected boxes yet)</p>"
    return f"<h2>Gallery: {len(figures)} sampled images with their selected boxes</h2>" \
           f"<div class='gallery'>{''.join(figures)}</div>"


def write_html(stats: dict[str, Any], path: Path, title: str = "datagen dataset statistics",
               ws: Workspace | None = None) -> None:
    """The standalone HTML report of ``stats``; with the workspace ``ws``, also the image gallery."""
    import numpy as np

    def depth_plot(ax):
        d = np.asarray(stats["depths_m"], dtype=float)
        if d.size:
            ax.hist(d, bins=np.logspace(np.log10(max(d.min(), 0.1)), np.log10(max(d.max(), 1.0)), 30))
            ax.set_xscale("log")
        ax.set_xlabel("depth of selected boxes (m)")
        ax.set_ylabel("boxes")

    def gen_plot(ax):
        g = stats["generators"]
        ax.bar([r["generator"] for r in g], [r["selected_share"] or 0 for r in g], label="selected share")
        ax.plot([r["generator"] for r in g], [r["rejection_rate"] or 0 for r in g], "ro-", label="rejection rate")
        ax.legend()

    def filter_plot(ax):
        f = stats["filters"]
        ax.barh([r["filter"] for r in f], [r["rejected"] for r in f])
        ax.set_xlabel("rejected candidates")

    parts = [f"<h1>{html.escape(title)}</h1>", _table_html(stats["dataset"], "Dataset (per split and source)")]
    for name, fn in (("Depth", depth_plot), ("Generators", gen_plot), ("Filters", filter_plot)):
        parts.append(f"<h2>{name}</h2><img src='data:image/png;base64,{_plot(fn)}'/>")
    parts += [_table_html(stats["frequency_groups"], "Category frequency groups"),
              _table_html(stats["generators"], "Generators"), _table_html(stats["filters"], "Filters"),
              _table_html(stats["depth_histogram"], "Depth histogram")]
    if ws is not None:
        parts.append(gallery_html(ws))
    style = "body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}td,th{border:1px solid #ccc;" \
            "padding:3px 8px;text-align:right}.gallery{display:flex;flex-wrap:wrap;gap:8px}" \
            "figure{margin:0}figcaption{font-size:12px;color:#444}"
    path.write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
                    f"<style>{style}</style></head><body>{''.join(parts)}</body></html>")
