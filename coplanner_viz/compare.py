"""Compare mode: ``run SCENARIO --compare KNOB=V1,V2[,V3]`` runs two or three variants of one knob in lockstep.

Every variant starts from the same scene, seed and other knobs; each tick all variants plan and step
before the next tick, so the recording holds them on one shared ``tick`` timeline. Each variant logs
the debugger's usual entities under its own root ``v{i}/`` (``v0/world/...``); the layout puts their
bird's-eye views side by side (synchronised: one time cursor) next to ``compare/diff``, a per-tick
table of what differs: the chosen anchor and branch, the chosen plan's sub-scores, and its shift from
variant 0's plan [m]. Denoising steps are not logged here (three runs' worth would be large): open a
variant alone with ``run`` for them. ``--summary OUT.md`` also writes that data as markdown (``summary_markdown``):
per tick the chosen anchor, shift and differing sub-scores; aggregated, the ticks where the choices differ and
the mean shift (docs/results/compare-strategies/).
"""

from __future__ import annotations

import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from core.atomic import atomic_write, check_writable
from core.checkpoint_integrity import checkpoint_digest
from core.coplanner_config import KNOBS
from core.planners import MODEL_PLANNERS
from core.records import TickRecord
from core.simulator import SimConfig, SimObserver, Simulation

from . import entities as E
from .blueprint import focus_points, view_bounds
from .episode import first_failure
from .errors import UserError
from .logging import RerunObserver, make_recording, prepare_save, set_tick
from .provenance import command_line
from .report import group_sub_scores
from .viewer import has_display, start_viewer

DIFF = "compare/diff"
SERIES_TOTAL = "compare/total"  # compare/total/v{i}: the chosen plan's total (mean over its futures)
SERIES_SHIFT = "compare/shift"  # compare/shift/v{i}: mean distance of the chosen plan from variant 0's [m]
VARIANT_COLORS = ((255, 215, 0), (0, 200, 255), (255, 99, 200))


def parse_compare(text: str, knobs) -> tuple[str, list]:
    """ "strategy=pivot,direct" -> ("strategy", ["pivot", "direct"]), values typed like the knob in panel.Knobs."""
    name, _, values = text.partition("=")
    known = {f.name: f for f in fields(knobs) if f.name not in ("ticks", "record_denoising")}
    if name not in known:
        raise UserError(f"--compare: unknown knob {name!r} (allowed: {', '.join(known)})")
    raw = [v.strip() for v in values.split(",") if v.strip()]
    if not 2 <= len(raw) <= 3:
        raise UserError(f"--compare {text}: give two or three values, e.g. {name}=a,b")
    current = getattr(knobs, name)
    kind = KNOBS[name].kind if name in KNOBS else type(current)  # the knob table's type (None: the planner's)
    out = []
    for v in raw:
        try:
            if kind is bool:
                if v.lower() not in ("true", "false", "on", "off", "1", "0"):
                    raise ValueError
                out.append(v.lower() in ("true", "on", "1"))
            elif kind is int:
                out.append(int(v))
            elif kind is float:
                out.append(float(v))
            else:
                out.append(v)
        except ValueError:
            raise UserError(f"--compare: {name}={v!r} is not a valid value") from None
    if len(set(out)) != len(out):
        raise UserError(f"--compare {text}: the values must differ")
    return name, out


class _Prefixed:
    """A RecordingStream whose entity paths sit under ``prefix/`` (one variant's root); the rest passes through."""

    def __init__(self, rec: rr.RecordingStream, prefix: str):
        self._rec, self._prefix = rec, prefix

    def log(self, path, *args, **kw):
        return self._rec.log(f"{self._prefix}/{str(path).lstrip('/')}", *args, **kw)

    def send_columns(self, path, *args, **kw):
        return self._rec.send_columns(f"{self._prefix}/{str(path).lstrip('/')}", *args, **kw)

    def __getattr__(self, name):
        return getattr(self._rec, name)


class _Last(SimObserver):
    def __init__(self):
        self.plan = None

    def on_plan(self, sim, tick, obs, plan, wall_s):
        self.plan = plan


def compare_blueprint(labels: list[str], focus_xy: np.ndarray | None) -> rrb.Blueprint:
    bounds = view_bounds(np.asarray(focus_xy, float), aspect=0.9) if focus_xy is not None and len(focus_xy) else None
    views = [
        rrb.Spatial2DView(
            origin=f"/v{i}",
            contents=["+ $origin/world/**", f"- $origin/{E.DENOISE}/**"],
            name=label,
            visual_bounds=bounds,
            background=(25, 25, 30),
        )
        for i, label in enumerate(labels)
    ]
    right = rrb.Vertical(
        rrb.TextDocumentView(origin=DIFF, name="what differs this tick"),
        rrb.Tabs(
            rrb.TimeSeriesView(origin=SERIES_TOTAL, name="chosen plan total"),
            rrb.TimeSeriesView(origin=SERIES_SHIFT, name="plan shift from v0 [m]"),
        ),
        rrb.TextLogView(origin="/", contents=[f"+ /v{i}/{E.DECISIONS}" for i in range(len(labels))], name="decisions"),
        row_shares=[1.4, 1.0, 1.0],
    )
    return rrb.Blueprint(
        rrb.Horizontal(*views, right, column_shares=[1.0] * len(views) + [1.1]),
        rrb.TimePanel(timeline=E.TL_TICK, state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        collapse_panels=False,
    )


def _chosen(plan) -> dict:
    """What the diff table shows of one variant's plan at a tick."""
    rec = plan.info.get("record") if isinstance(plan.info, dict) else None
    out = {"traj": np.asarray(plan.trajectory, float)[:, :2], "brake": bool(plan.emergency_brake)}
    if isinstance(rec, TickRecord) and rec.chosen is not None:
        k, n = (int(x) for x in rec.chosen)
        out.update(anchor=k, branch=n, **group_sub_scores(rec).get((k, n), {}))
    return out


def diff_markdown(tick: int, labels: list[str], chosen: list[dict]) -> tuple[str, list[float]]:
    """The per-tick table (markdown) and each variant's mean shift from variant 0's plan [m]."""
    base = chosen[0]["traj"]
    subs_all = ("no_collision", "drivable", "direction", "progress", "ttc", "comfort")
    # the total, and the sub-scores where the variants differ (the others are listed below the table)
    differ = [s for s in subs_all if len({round(c[s], 3) if s in c else None for c in chosen}) > 1]
    cols = ("total", *differ)
    lines = [f"**tick {tick}**: chosen plans of each variant (sub-scores: mean over the group's futures)", ""]
    lines += ["| variant | anchor | branch | shift mean / max [m] | " + " | ".join(cols) + " | brake |"]
    lines += ["|---" * (len(cols) + 5) + "|"]
    shifts = []
    for label, c in zip(labels, chosen):
        n = min(len(base), len(c["traj"]))
        d = np.linalg.norm(c["traj"][:n] - base[:n], axis=-1)
        shifts.append(float(d.mean()))
        subs = " | ".join(f"{c[s]:.2f}" if s in c else "-" for s in cols)
        same = c.get("anchor") == chosen[0].get("anchor")
        anchor = str(c.get("anchor", "-")) + ("" if same or c is chosen[0] else " *")
        lines.append(
            f"| {label} | {anchor} | {c.get('branch', '-')} | {d.mean():.2f} / {d.max():.2f} | {subs} | "
            f"{'**yes**' if c['brake'] else 'no'} |"
        )
    same = [s for s in subs_all if s not in differ]
    lines += ["", "`*`: another anchor than the first variant's" + (f"; equal: {', '.join(same)}" if same else "")]
    return "\n".join(lines), shifts


SUB_SCORES = ("no_collision", "drivable", "direction", "progress", "ttc", "comfort")


def _choice(c: dict) -> str:
    """A variant's choice at a tick: "anchor (branch)", or "brake" when no group was executable."""
    if "anchor" not in c:
        return "brake" if c["brake"] else "-"
    return f"{c['anchor']} ({c['branch']})" + (" brake" if c["brake"] else "")


def summary_markdown(header: list[str], labels: list[str], ticks: list, results: list) -> str:
    """The compare run as markdown: aggregated over ticks (how often each variant chose another anchor or
    plan than variant 0, its mean shift from variant 0's plan), then one row per tick (each variant's
    chosen anchor (branch), the shifts, the sub-scores where the variants differ). ``ticks`` as collected
    by ``run_compare``; ``results`` the variants' MetricsResults."""
    n = len(ticks)
    chosen = [row[1] for row in ticks]
    shifts = np.array([row[2] for row in ticks], float).reshape(n, len(labels))
    short = [label.partition("=")[2] or label for label in labels]  # the values: the per-tick columns
    lines = [*header, "", f"## Aggregated over {n} ticks", ""]
    lines += ["| variant | CLS | first failure | other anchor than v0 | other plan (anchor, branch) | "
              "shift from v0 mean / max [m] | brake ticks |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for i, (label, res) in enumerate(zip(labels, results)):
        anchor = sum(c[i].get("anchor") != c[0].get("anchor") for c in chosen)
        plan = sum(_choice(c[i]) != _choice(c[0]) for c in chosen)
        fail = first_failure(res) if res is not None else None
        cls = f"{res.score:.4f}" if res is not None else "-"
        why = f"tick {fail.tick}: {fail.text}" if fail is not None else "none"
        sh = shifts[:, i]
        lines.append(
            f"| {label} | {cls} | {why} | {anchor} / {n} | {plan} / {n} | "
            f"{sh.mean():.2f} / {sh.max() if n else 0:.2f} | {sum(c[i]['brake'] for c in chosen)} |"
        )
    any_anchor = sum(len({c.get("anchor") for c in cs}) > 1 for cs in chosen)
    any_plan = sum(len({_choice(c) for c in cs}) > 1 for cs in chosen)
    lines += [
        "",
        f"Ticks where the variants' chosen anchors differ: **{any_anchor} / {n}**; chosen (anchor, branch): "
        f"**{any_plan} / {n}**.",
        "Anchor = index k of the chosen anchor group, branch = candidate n in it; indices name samples of each "
        "variant's own draw, so the shift (mean distance of the chosen plan from variant 0's at the same tick, "
        "which includes how far the variants' egos have drifted apart) says how different the plans are.",
        "",
        "## Per tick",
        "",
        "Chosen anchor (branch) of each variant, its shift from the first variant's plan [m], and the chosen plans' "
        "sub-scores (mean over the group's futures, in variant order) where they differ.",
        "",
        "| tick | " + " | ".join(short) + " | " + " | ".join(f"shift {v}" for v in short[1:]) + " | differing |",
        "|---" * (2 * len(labels) + 1) + "|",
    ]
    for tick, cs, sh in ticks:
        # among the variants that scored a plan (a brake has none; the choice column says so)
        differ = [s for s in ("total", *SUB_SCORES) if len({round(c[s], 3) for c in cs if s in c}) > 1]
        subs = "; ".join(f"{s} " + " / ".join(f"{c[s]:.2f}" if s in c else "-" for c in cs) for s in differ)
        cells = [str(tick), *(_choice(c) for c in cs), *(f"{x:.2f}" for x in sh[1:]), subs or "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run_compare(scene, knobs, spec: str, make_planner, sinks: list, focus_xy=None, ticks: list | None = None) -> list:
    """Run the variants of ``spec`` ("KNOB=V1,V2[,V3]") in lockstep into one recording; returns their metrics.
    ``ticks``, when given, receives each tick's (tick, [chosen of each variant, without its trajectory], shifts)."""
    name, values = parse_compare(spec, knobs)
    variants = [replace(knobs, **{name: v}) for v in values]
    labels = [f"{name}={v}" for v in values]
    rec = make_recording(f"{scene.name} · compare {name}={','.join(map(str, values))}")
    rec.set_sinks(*sinks, default_blueprint=compare_blueprint(labels, focus_xy))
    sims, lasts, observers = [], [], []
    for i, (kn, label) in enumerate(zip(variants, labels)):
        planner = make_planner(kn.planner, **kn.planner_kwargs())
        obs = RerunObserver(_Prefixed(rec, f"v{i}"), info={"variant": label, "compared": name}, denoise=False)
        last = _Last()
        sims.append(Simulation(scene, planner, SimConfig(mode=kn.mode, ticks=kn.ticks), observers=[obs, last]))
        lasts.append(last)
        observers.append(obs)
    for i, label in enumerate(labels):
        color = VARIANT_COLORS[i % len(VARIANT_COLORS)]
        rec.log(f"{SERIES_TOTAL}/v{i}", rr.SeriesLines(names=label, colors=color), static=True)
        rec.log(f"{SERIES_SHIFT}/v{i}", rr.SeriesLines(names=label, colors=color), static=True)
    try:
        while not all(s.done for s in sims):
            tick = sims[0].tick
            for s in sims:
                if not s.done:
                    s.step()
            chosen = [_chosen(last.plan) for last in lasts]
            text, shifts = diff_markdown(tick, labels, chosen)
            if ticks is not None:
                ticks.append((tick, [{k: v for k, v in c.items() if k != "traj"} for c in chosen], shifts))
            set_tick(rec, tick)
            rec.log(DIFF, rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))
            for i, (c, sh) in enumerate(zip(chosen, shifts)):
                if "total" in c:
                    rec.log(f"{SERIES_TOTAL}/v{i}", rr.Scalars(c["total"]))
                rec.log(f"{SERIES_SHIFT}/v{i}", rr.Scalars(sh))
    finally:
        rec.flush()
        rec.disconnect()
    return [o.result for o in observers]


def cmd_compare(args, scene, knobs, make_planner) -> int:
    """``run --compare``: headless into --save (default runs/<scene>.compare.rrd), or streamed to the viewer."""
    if args.compare and knobs.planner not in MODEL_PLANNERS:
        name = args.compare.partition("=")[0]
        if name not in ("mode", "planner"):
            raise UserError(f"--compare {name}: planner {knobs.planner} has no such knob (use coplanner)")
    save = args.save
    if args.headless:
        stem = Path(args.scenario).stem if args.scenario else scene.name.replace(":", "-")
        save = save or Path("runs") / f"{stem}.compare.rrd"
    sinks = [rr.FileSink(str(prepare_save(save)))] if save else []
    viewer = None
    if not args.headless:
        viewer = start_viewer(args.host, args.viewer_port, args.web_port, web=args.web or not has_display())
        sinks.append(rr.GrpcSink(viewer.grpc_url))
        print(f"Rerun {'web ' if viewer.web else ''}viewer: {viewer.url}", flush=True)
    try:
        summary = getattr(args, "summary", None)
        if summary is not None:
            check_writable(summary)  # before the run, not after minutes of it
        ticks: list = []
        results = run_compare(scene, knobs, args.compare, make_planner, sinks, focus_points(scene, knobs.ticks), ticks)
        name, values = parse_compare(args.compare, knobs)
        for v, r in zip(values, results):
            print(f"{name}={v}: CLS {r.score:.4f}" if r is not None else f"{name}={v}: no metrics")
        if summary is not None:
            labels = [f"{name}={v}" for v in values]
            atomic_write(summary, summary_markdown(summary_header(scene, knobs, args), labels, ticks, results))
            print(f"summary: {summary}", flush=True)
        if save:
            print(f"recording: {save}", flush=True)
        if viewer is not None:
            print("serving; press Ctrl-C to quit", flush=True)
            while viewer.proc.poll() is None:
                time.sleep(0.3)
        return 0
    except KeyboardInterrupt:
        return 130 if viewer is None else 0
    finally:
        if viewer is not None:
            viewer.stop()


def summary_header(scene, knobs, args) -> list[str]:
    """The summary's title and provenance: scene, the command, the shared knobs and the generator's digest."""
    source = f"`{args.split}` split scene `{args.scene}`" if args.split else f"`{args.scenario}`"
    shared = f"planner {knobs.planner}, mode {knobs.mode.upper()}, K {knobs.K}, N {knobs.N}, tb {knobs.tb:g} s, "
    shared += f"seed {knobs.seed}" + (f", {knobs.ticks} ticks" if knobs.ticks else "")
    weights = checkpoint_digest(knobs.checkpoint) if knobs.planner in MODEL_PLANNERS else "none"
    return [
        f"# Compare {args.compare} on {scene.name}",
        "",
        f"Scene: {source}. Shared: {shared}; generator {weights}.",
        f"Command: `{command_line()}` (written by `--summary`; the variants run in lockstep from one seed).",
    ]
