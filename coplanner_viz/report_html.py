"""One self-contained HTML page per benchmark run (``report.html`` beside ``table.md``), to browse in any browser.

nuBoard's path, without a server: per-planner metric histograms (plain inline SVG), then every scene
with the planners side by side, worst first, a family filter, and for each scene the one command that
opens its worst episode in the debugger (``python -m coplanner_viz run EPISODE.json``). No external
files, fonts or scripts: the page works offline and can be mailed.
"""

from __future__ import annotations

import argparse
import html
import json
import time
from pathlib import Path

BINS = 10  # histogram bins over [0, 1]
METRICS = (  # (key in an episode's metrics, column name); "score" is the CLS
    ("score", "CLS"),
    ("no_ego_at_fault_collisions", "Collisions"),
    ("time_to_collision_within_bound", "TTC"),
    ("drivable_area_compliance", "Drivable"),
    ("ego_is_comfortable", "Comfort"),
    ("ego_progress_along_expert_route", "Progress"),
)


def episode_name(r: dict) -> str:
    """The file name benchmark gives an episode (benchmark.cmd_benchmark writes episodes/<this>)."""
    return f"{r['planner']}__{r['mode']}__{Path(r['item']).stem.replace(':', '-')}.json"


def family_of(r: dict) -> str:
    """A procedural item's family ("merge:1000003" -> "merge"); a scenario file's folder-free stem otherwise."""
    item = str(r["item"])
    return item.rsplit(":", 1)[0] if not item.endswith(".json") else Path(item).stem


def _value(r: dict, key: str) -> float:
    return float(r["score"] if key == "score" else r["metrics"].get(key, float("nan")))


def histogram_svg(values: list[float], width: int = 150, height: int = 70, color: str = "#4c9be8") -> str:
    """A BINS-bin histogram of values in [0, 1] as inline SVG; the mean as a dark tick on the axis."""
    vals = [v for v in values if v == v]
    counts = [0] * BINS
    for v in vals:
        counts[min(BINS - 1, max(0, int(v * BINS)))] += 1
    top = max(counts) or 1
    bw, base = width / BINS, height - 14
    bars = []
    for i, c in enumerate(counts):
        h = (base - 4) * c / top
        bars.append(
            f'<rect class="bar" x="{i * bw + 1:.1f}" y="{base - h:.1f}" width="{bw - 2:.1f}" height="{h:.1f}" '
            f'fill="{color}"><title>{i / BINS:.1f}-{(i + 1) / BINS:.1f}: {c}</title></rect>'
        )
    mean = sum(vals) / len(vals) if vals else float("nan")
    tick = (
        f'<line x1="{mean * width:.1f}" x2="{mean * width:.1f}" y1="{base}" y2="{base + 5}" stroke="#222" '
        'stroke-width="2"/>'
        if vals
        else ""
    )
    axis = (
        f'<line x1="0" x2="{width}" y1="{base}" y2="{base}" stroke="#888"/>'
        f'<text x="0" y="{height - 2}" font-size="9">0</text>'
        f'<text x="{width - 6}" y="{height - 2}" font-size="9">1</text>'
        f'<text x="{width / 2 - 20:.0f}" y="{height - 2}" font-size="9">'
        + (f"mean {mean:.2f}" if vals else "no data")
        + "</text>"
    )
    return f'<svg class="hist" width="{width}" height="{height}" role="img">{"".join(bars)}{tick}{axis}</svg>'


def _cell_color(v: float) -> str:
    """Red (0) -> yellow (0.5) -> green (1), light enough for black text."""
    if v != v:
        return "#ddd"
    v = min(max(v, 0.0), 1.0)
    r, g = (255, int(170 + 170 * v)) if v < 0.5 else (int(255 - 255 * (v - 0.5)), 255)
    return f"rgb({min(r, 255)},{min(g, 255)},150)"


def open_command(out: Path, r: dict) -> str:
    return f"python -m coplanner_viz run {out / 'episodes' / episode_name(r)}"


def render(results: list[dict], out: Path, labels: list[str], modes: list[str], meta: dict) -> str:
    """The page's HTML for a benchmark's episode results (benchmark.write_reports' input)."""
    ok = [r for r in results if "error" not in r]
    failed = [r for r in results if "error" in r]
    columns = [(label, mode) for label in labels for mode in modes if any(
        r["planner"] == label and r["mode"] == mode for r in ok)]  # fmt: skip
    esc = html.escape
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>benchmark "
        f"{esc(str(meta.get('split', '')))}</title><style>{CSS}</style></head><body>",
        f"<h1>Benchmark <code>{esc(str(meta.get('split', '')))}</code></h1>",
        f"<p>{len({r['item'] for r in results})} scenes, {len(columns)} planner x mode columns, {len(ok)} episodes"
        f" ({len(failed)} failed); {time.strftime('%Y-%m-%d %H:%M')}; wall {meta.get('wall_s', 0) / 60:.1f} min. "
        f"Folder: <code>{esc(str(out))}</code></p>",
    ]
    # ---- summary and histograms: one row per planner x mode, one histogram per metric
    parts.append("<h2>Metric histograms per planner</h2><table class='hists'><tr><th>planner</th><th>mode</th>")
    parts += [f"<th>{esc(name)}</th>" for _, name in METRICS] + ["<th>n</th></tr>"]
    for label, mode in columns:
        rs = [r for r in ok if r["planner"] == label and r["mode"] == mode]
        cells = "".join(f"<td>{histogram_svg([_value(r, key) for r in rs])}</td>" for key, _ in METRICS)
        parts.append(
            f"<tr class='hist-row' data-planner='{esc(label)}'><td>{esc(label)}</td><td>{mode.upper()}</td>"
            f"{cells}<td>{len(rs)}</td></tr>"
        )
    parts.append("</table>")
    # ---- scenes: planners side by side, worst first
    scenes: dict[tuple[str, str], dict] = {}
    for r in ok:
        scenes.setdefault((r["item"], r["mode"]), {})[r["planner"]] = r
    rows = sorted(scenes.items(), key=lambda kv: (min(x["score"] for x in kv[1].values()), kv[0]))
    families = sorted({family_of(r) for r in ok})
    parts.append("<h2>Scenes, worst first</h2><p><label>family <select id='family'><option value=''>all</option>")
    parts += [f"<option value='{esc(f)}'>{esc(f)}</option>" for f in families]
    parts.append(
        "</select></label> <span id='shown'></span> Each cell is one episode's CLS (hover: sub-metrics); the "
        "command opens the scene's worst episode in the debugger at its first failing tick.</p>"
    )
    parts.append("<table id='scenes'><thead><tr><th>scene</th><th>mode</th>")
    parts += [f"<th>{esc(label)}</th>" for label in labels] + ["<th>open the worst in the debugger</th></tr></thead>"]
    parts.append("<tbody>")
    for (item, mode), by in rows:
        worst = min(by.values(), key=lambda x: x["score"])
        fam = family_of(worst)
        cells = []
        for label in labels:
            r = by.get(label)
            if r is None:
                cells.append("<td class='na'>-</td>")
                continue
            tip = "\n".join(f"{name}: {_value(r, key):.3f}" for key, name in METRICS[1:])
            tip += f"\n{open_command(out, r)}"
            cells.append(
                f"<td class='score' style='background:{_cell_color(r['score'])}' title='{esc(tip)}'>"
                f"{r['score']:.3f}</td>"
            )
        parts.append(
            f"<tr class='scene' data-family='{esc(fam)}' data-worst='{worst['score']:.6f}'>"
            f"<td>{esc(worst.get('scenario', item))}<br><small>{esc(str(item))}</small></td><td>{mode.upper()}</td>"
            f"{''.join(cells)}<td><code class='cmd'>{esc(open_command(out, worst))}</code></td></tr>"
        )
    parts.append("</tbody></table>")
    if failed:
        parts.append("<h2>Failed episodes</h2><ul>")
        parts += [f"<li>{esc(r['planner'])} {r['mode']} {esc(str(r['item']))}: {esc(r['error'])}</li>" for r in failed]
        parts.append("</ul>")
    parts.append(f"<script>{SCRIPT}</script></body></html>")
    return "\n".join(parts)


def write_html(results: list[dict], out: Path, labels: list[str], modes: list[str], meta: dict) -> Path:
    path = Path(out) / "report.html"
    path.write_text(render(results, Path(out), labels, modes, meta), encoding="utf-8")
    return path


CSS = """
body { font: 14px system-ui, sans-serif; margin: 1.5em; color: #111; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #ccc; padding: 3px 6px; text-align: left; vertical-align: middle; }
th { background: #f2f2f2; }
td.score { text-align: right; font-variant-numeric: tabular-nums; }
td.na { color: #999; text-align: center; }
code.cmd { font-size: 12px; user-select: all; }
.hist .bar:hover { fill: #f39c12; }
"""

SCRIPT = """
(function () {
  const sel = document.getElementById('family');
  const rows = Array.from(document.querySelectorAll('#scenes tbody tr.scene'));
  function apply() {
    let n = 0;
    for (const tr of rows) {
      const show = !sel.value || tr.dataset.family === sel.value;
      tr.style.display = show ? '' : 'none';
      n += show ? 1 : 0;
    }
    document.getElementById('shown').textContent = n + ' of ' + rows.length + ' scenes';
  }
  sel.addEventListener('change', apply);
  apply();
})();
"""


def main(argv: list[str] | None = None) -> int:
    """Rebuild report.html of an existing benchmark folder from its episodes/*.json."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("folder", type=Path)
    args = ap.parse_args(argv)
    results = [json.loads(p.read_text()) for p in sorted((args.folder / "episodes").glob("*.json"))]
    labels = list(dict.fromkeys(r["planner"] for r in results))
    modes = list(dict.fromkeys(r["mode"] for r in results))
    meta = json.loads((args.folder / "summary.json").read_text()) if (args.folder / "summary.json").exists() else {}
    print(write_html(results, args.folder, labels, modes, meta))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
