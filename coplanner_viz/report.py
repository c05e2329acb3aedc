"""Markdown and numbers of a CoPlanner tick for the debugger: score tables, the refine stage, decision lines.

Pure functions of ``core.records.TickRecord`` (and a refine result); ``logging`` puts them into the
recording, the panel and the what-if view show them too.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from core.datatypes import DT
from core.records import TickRecord

from . import entities as E

SCORE_COLUMNS = ("no_collision", "drivable", "direction", "progress", "ttc", "comfort", "total")


def _score_fields(res: Any) -> dict[str, np.ndarray]:
    """Sub-score arrays of a core.scorer.ScoreResult (or any object with as_dict / attributes)."""
    if res is None:
        return {}
    d = res.as_dict() if hasattr(res, "as_dict") else dict(vars(res))
    return {k: np.asarray(d[k], float) for k in SCORE_COLUMNS if k in d}


def _md(v: Any) -> str:
    s = str(v).replace("|", "/").replace("\n", " ")
    return s if len(s) <= 400 else s[:397] + "..."


def legend_markdown() -> str:
    """What each colour of the bird's-eye view means (entities' colours by name)."""
    anchors = ", ".join(f"k{k} {name}" for k, name in enumerate(E.ANCHOR_NAMES[:4]))
    return "\n".join(
        [
            "**plan** thick gold (red: emergency brake) · **ego** blue box and driven path · **route** wide blue band",
            f"**anchors** [0, t_b], one colour per anchor ({anchors}, ...), grey = dropped by the pre-filter; "
            "**branches** the anchor's colour, darker = later branch n, thin = agents' futures",
            "**candidates** tracked ego plans, red -> yellow -> green by aggregate score; **refine** cyan halo = "
            "winner · **agents** light = vehicle, magenta = pedestrian, green = cyclist, dark = static; "
            "long ids shortened to 6 characters (hover: full id) · **lights** lane colour = light state",
        ]
    )


def group_sub_scores(record: TickRecord) -> dict[tuple[int, int], dict[str, float]]:
    """(k, n) -> mean over the group's futures of each sub-score of candidate n of kept group k.

    Kept for the last record asked about (a tick's candidates and its score series both read it; records are
    immutable)."""
    global _last
    if _last[0] is record:
        return _last[1]
    out = {}
    for k, res in enumerate(record.scores or ()):
        f = _score_fields(res)
        if not f:
            continue
        names = list(f)
        means = np.stack([v.reshape(len(v), -1) for v in f.values()]).mean(-1).T.tolist()  # (N, names) over futures
        for n, row in enumerate(means):
            out[(k, n)] = dict(zip(names, row))
    _last = (record, out)
    return out


_last: tuple = (None, {})  # group_sub_scores' last record and its result


def refine_summary(refined: Any) -> dict[str, np.ndarray] | None:
    """Per-candidate numbers of a core.refine.RefineResult: label, aggregate, and where present
    mean_total (mean over the group's generated futures) and observed_total (against the observed world)."""
    if refined is None:
        return None
    agg = np.asarray(refined.aggregate, float).reshape(-1)
    C = len(agg)
    labels = [str(x) for x in (getattr(refined, "labels", None) or ())]
    if len(labels) != C:
        labels = [f"candidate {i}" for i in range(C)]
    out = {"label": np.array(labels, dtype=object), "aggregate": agg}
    futures = _score_fields(getattr(refined, "scores", None)).get("total")
    if futures is not None:
        out["mean_total"] = futures.reshape(C, -1).mean(1)
    observed = _score_fields(getattr(refined, "observed_scores", None)).get("total")
    if observed is not None:
        out["observed_total"] = observed.reshape(C, -1).mean(1)
    return out


def refine_outcome(refined: Any) -> str:
    """e.g. "kept the plan" or "'centerline offset +0 m, 0.8 x limit' (aggregate 0.91 vs plan 0.84)"."""
    s = refine_summary(refined)
    chosen = int(refined.chosen)
    if chosen == 0:
        return f"kept the plan (aggregate {s['aggregate'][0]:.2f})"
    return f"'{s['label'][chosen]}' (aggregate {s['aggregate'][chosen]:.2f} vs plan {s['aggregate'][0]:.2f})"


def refine_markdown(refined: Any) -> list[str]:
    """Markdown lines of the refine stage: outcome, then one row per candidate (winner in bold)."""
    s = refine_summary(refined)
    if s is None:
        return []
    chosen = int(refined.chosen)
    cols = [c for c in ("mean_total", "observed_total") if c in s]
    heads = {"mean_total": "mean total (futures)", "observed_total": "observed total"}
    lines = [f"**refine**: {refine_outcome(refined)}", ""]
    lines += [
        "| # | candidate | " + "".join(f"{heads[c]} | " for c in cols) + "aggregate |",
        "|---" * (len(cols) + 3) + "|",
    ]
    for i in range(len(s["aggregate"])):
        cells = "".join(f"{s[c][i]:.2f} | " for c in cols)
        a = f"**{s['aggregate'][i]:.3f} chosen**" if i == chosen else f"{s['aggregate'][i]:.3f}"
        lines.append(f"| {i} | {_md(s['label'][i])} | {cells}{a} |")
    return lines + [""]


def scores_markdown(record: TickRecord) -> str:
    """Markdown: a compact candidate summary, the pre-filter per anchor, then every candidate x future sub-score."""
    cfg = record.config or {}
    agg_name = cfg.get("aggregator", "agg")
    lines = [
        f"**strategy** {cfg.get('strategy', '?')} · **aggregator** {agg_name} · "
        f"K={cfg.get('K', '?')} N={cfg.get('N', '?')} t_b={cfg.get('tb', '?')} s · steps={cfg.get('steps', '?')}",
        "",
    ]
    if record.emergency_brake:
        lines += [f"**EMERGENCY BRAKE**: {record.reason or 'no reason given'}", ""]
    pre = _score_fields(record.prefilter)
    kept = np.asarray(record.kept, bool) if record.kept is not None else None
    agg = np.asarray(record.aggregate, float) if record.aggregate is not None else None
    groups = [(k, _score_fields(res), res) for k, res in enumerate(record.scores or ())]
    groups = [(k, f, res) for k, f, res in groups if f]
    if groups:
        E_ = max(f["total"].shape[1] for _, f, _ in groups)
        lines += [f"**candidates**: total on each future -> {agg_name}", ""]
        lines += [
            "| k | cand | " + " | ".join(f"future {m}" for m in range(E_)) + f" | {agg_name} |",
            "|---" * (E_ + 3) + "|",
        ]
        for k, f, _ in groups:
            row_fmt = " | ".join(["%.2f"] * f["total"].shape[1])  # one format per row: as f"{v:.2f}" per cell
            for n, row in enumerate(f["total"].tolist()):
                a = agg[k, n] if agg is not None and agg.ndim == 2 else np.nan
                chosen = record.chosen is not None and tuple(record.chosen) == (k, n)
                cells = row_fmt % tuple(row)
                mark = f"**{a:.3f} chosen**" if chosen else f"{a:.3f}"
                lines.append(f"| {k} | {n} | {cells} | {mark} |")
        lines.append("")
    lines += refine_markdown(getattr(record, "refined", None))
    if pre:
        lines += ["**pre-filter** over [0, t_b]", "", "| anchor | kept | " + " | ".join(SCORE_COLUMNS) + " |"]
        lines += ["|---" * (len(SCORE_COLUMNS) + 2) + "|"]
        for k in range(len(pre["total"])):
            vals = " | ".join(f"{pre[c][k]:.2f}" for c in SCORE_COLUMNS if c in pre)
            lines.append(f"| {k} | {'yes' if kept is not None and kept[k] else 'no'} | {vals} |")
        lines.append("")
    lines += ["**sub-scores**: candidates x futures over [0, T]", ""]
    lines += [
        "| k | cand | future | " + " | ".join(SCORE_COLUMNS) + " | first collision |",
        "|---" * (len(SCORE_COLUMNS) + 4) + "|",
    ]
    for k, f, res in groups:
        d = res.as_dict() if hasattr(res, "as_dict") else {}
        step, agent = d.get("collision_step"), d.get("collision_agent")
        steps = np.asarray(step).tolist() if step is not None and np.ndim(step) == 2 else None
        cols = [c for c in SCORE_COLUMNS if c in f]
        cells = np.stack([f[c] for c in cols], -1).tolist()  # (N, M, columns) as Python floats
        row_fmt = "| %d | %d | %d | " + " | ".join(["%.2f"] * len(cols)) + " | %s |"
        for n, futures in enumerate(cells):
            for m, vals in enumerate(futures):
                hit = ""
                if steps is not None and int(steps[n][m]) >= 0:
                    hit = f"{agent[n, m]} @ {int(steps[n][m]) * DT:.1f} s"
                lines.append(row_fmt % (k, n, m, *vals, hit))
    return "\n".join(lines)


def decision_line(tick: int, record: TickRecord) -> str:
    """One line for the decision log, e.g. "tick 12: kept anchors 0,2; chose group 2 candidate 1 (0.93)"."""
    kept = [str(k) for k in np.flatnonzero(np.asarray(record.kept, bool))] if record.kept is not None else []
    parts = [f"tick {tick}: kept anchors {','.join(kept) or 'none'}"]
    if record.chosen is not None:
        k, n = record.chosen
        agg = np.asarray(record.aggregate, float)
        parts.append(f"chose group {k} candidate {n} ({agg[k, n]:.2f})")
    if getattr(record, "refined", None) is not None:
        parts.append(f"refine: {refine_outcome(record.refined)}")
    if record.emergency_brake:
        parts.append(f"EMERGENCY BRAKE: {record.reason or 'no reason given'}")
    elif record.reason:
        parts.append(record.reason)
    # no wall time here: it lives on series/timing/* only, so that one seed gives one recording
    return "; ".join(parts)
