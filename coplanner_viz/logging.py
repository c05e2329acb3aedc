"""Log a closed-loop run (and every CoPlanner intermediate) to an explicit Rerun RecordingStream.

One ``log_*`` function per entity family (paths and colours: ``entities``). Shapes follow the
legend of ``core.datatypes``; all poses are world-frame [x, y, heading] in metres / radians.
``RerunObserver`` subscribes to a ``core.simulator.Simulation`` and logs it tick by tick.
Library code never touches Rerun's global recording: every function takes ``rec``.
The markdown the recording shows is built in ``report``; the scenario inspector is ``inspector``.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import fields, is_dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr

from core.atomic import check_writable
from core.datatypes import DT, AgentType, EgoSpec, Observation, PlanResult, Scene, StateIndex
from core.geometry import box_corners, rear_axle_to_center
from core.metrics import compute_metrics
from core.records import DenoiseStep, TickRecord, denoise_xy
from core.route import route_path
from core.simulator import SimObserver

from . import entities as E
from .arrow import (
    STRIPS,
    Column,
    any_values,
    batches,
    equal_strips,
    finite_strips,
    frozen,
    packed,
    row_points,
    scalar,
    stride_index,
    strips_array,
    strips_batch,
    thinned_strips,
)
from .episode import first_failure
from .errors import UserError
from .report import (
    SCORE_COLUMNS,
    _md,
    _score_fields,
    decision_line,
    group_sub_scores,
    legend_markdown,
    refine_summary,
    scores_markdown,
)

DEFAULT_DENOISE_STRIDE = 12  # [frames] 1.2 s between the logged points of an agent's denoising state (15 s < 50 MB)
DEFAULT_DENOISE_EGO_STRIDE = 4  # [frames] the ego's denoising strips keep more detail than the agents'
DEFAULT_BRANCH_STRIDE = 4  # [frames] agents' branch futures every 0.4 s (smooth; the ego's: every frame)
DENOISE_STAGES = ("shared", "full", "regular")  # core.records.DenoiseStep.stage
_PALETTE = np.array([E.anchor_color(k) for k in range(len(E.ANCHOR_PALETTE))], np.uint8)  # (8, 4) RGBA


# ------------------------------------------------------------------ recording and time
# a recording that only goes to a file needs no low latency: fewer, larger chunks. Each chunk carries its own
# schema (~1 kB), and the default 0.2 s flush makes ~5800 chunks of a 150-tick run (7 of its 43 MB)
FILE_BATCHER = rr.ChunkBatcherConfig(flush_tick=3.0, flush_num_bytes=8 * 2**20)


def make_recording(name: str, recording_id: str | None = None, file_only: bool = False) -> rr.RecordingStream:
    """A new explicit recording of the debugger's application id, named e.g. "merge · pivot K3 N3 seed0".

    file_only: nobody watches it live; batch into larger chunks (smaller file)."""
    rec = rr.RecordingStream(
        E.APP_ID, recording_id=recording_id or str(uuid.uuid4()), batcher_config=FILE_BATCHER if file_only else None
    )
    rec.send_recording_name(name)
    return rec


def prepare_save(path: Path) -> Path:
    """``--save PATH`` checked before a run starts: an .rrd file that can be written."""
    if path.suffix != ".rrd":
        raise UserError(f"--save {path}: the recording file must end in .rrd")
    check_writable(path)  # a folder, an unwritable folder: one OutputError line before the run starts
    return path


def set_tick(rec: rr.RecordingStream, tick: int, global_step: int | None = None) -> None:
    """Point ``tick`` and ``sim_time`` at a closed-loop tick and leave ``denoise_step``.

    global_step: the run's running denoising index at this tick's first step. Per-tick data logged at it
    too keeps every panel (scores, decisions, agents) on that tick while one scrubs ``denoise_global``.
    """
    rec.set_time(E.TL_TICK, sequence=int(tick))
    rec.set_time(E.TL_SIM_TIME, duration=float(tick) * DT)
    rec.disable_timeline(E.TL_DENOISE_STEP)
    if global_step is None:
        rec.disable_timeline(E.TL_DENOISE_GLOBAL)
    else:
        rec.set_time(E.TL_DENOISE_GLOBAL, sequence=int(global_step))


# ------------------------------------------------------------------ geometry helpers
def box_strips(xy: np.ndarray, heading: np.ndarray, length, width) -> np.ndarray:
    """Closed heading-marked outlines (M, 7, 2) of boxes centred at xy (M, 2).

    The strip runs front-centre -> FL -> RL -> RR -> FR -> front-centre -> centre: a closed box
    with a line from the centre to the front bumper so the heading reads at a glance.
    """
    c = box_corners(xy, heading, length, width)  # (M, 4, 2) FL, RL, RR, FR
    front = 0.5 * (c[:, 0] + c[:, 3])
    return np.stack([front, c[:, 0], c[:, 1], c[:, 2], c[:, 3], front, np.asarray(xy, float)], 1)


def real_agents(agent_ids: Sequence[str], num: int) -> np.ndarray:
    """(A,) bool: generated agent slots that hold an agent (the model pads to a fixed A with empty ids)."""
    ids = list(agent_ids) + [""] * max(0, num - len(agent_ids))
    mask = np.array([bool(i) for i in ids[:num]], bool)
    mask[:1] = True  # slot 0 is the ego
    return mask


# ------------------------------------------------------------------ static: map, route, series styles
def log_scene(rec: rr.RecordingStream, scene: Scene, info: dict[str, Any] | None = None, series: bool = True) -> None:
    """Map (lanes, boundaries, crosswalks, drivable areas, stop lines), route, metadata: all static."""
    m = scene.map
    lanes = list(m.lanes.values())
    # the 2D view's y axis points down; flip it once here so the world frame reads as seen from above
    rec.log(E.WORLD, rr.Transform3D(mat3x3=[[1, 0, 0], [0, -1, 0], [0, 0, 1]]), static=True)
    rec.log(
        E.MAP_LANES,
        rr.LineStrips2D([ln.centerline for ln in lanes], colors=E.COLOR_LANE, radii=E.RADIUS_MAP * 0.5, draw_order=1),
        rr.AnyValues(lane_id=[ln.id for ln in lanes], type=[ln.type for ln in lanes]),
        static=True,
    )
    rec.log(
        E.MAP_BOUNDARIES,
        rr.LineStrips2D(
            [b for ln in lanes for b in (ln.left_boundary, ln.right_boundary)],
            colors=E.COLOR_BOUNDARY,
            radii=E.RADIUS_MAP,
            draw_order=0,
        ),
        static=True,
    )
    closed = lambda p: np.concatenate([p, p[:1]])  # noqa: E731
    if m.crosswalks:
        rec.log(
            E.MAP_CROSSWALKS,
            rr.LineStrips2D([closed(c.polygon) for c in m.crosswalks], colors=E.COLOR_CROSSWALK, radii=0.1),
            static=True,
        )
    if m.drivable_areas:
        rec.log(
            E.MAP_DRIVABLE,
            rr.LineStrips2D([closed(d.polygon) for d in m.drivable_areas], colors=E.COLOR_DRIVABLE, radii=0.08),
            static=True,
        )
    if m.stop_lines:
        rec.log(
            E.MAP_STOP_LINES,
            rr.LineStrips2D([s.points for s in m.stop_lines], colors=E.COLOR_STOP_LINE, radii=0.15),
            static=True,
        )
    route = route_polyline(scene)
    if route is not None:
        rec.log(E.MAP_ROUTE, rr.LineStrips2D([route], colors=E.COLOR_ROUTE, radii=1.0, draw_order=0.5), static=True)
    log_info(rec, scene, info or {})
    if series:
        log_series_styles(rec, int((info or {}).get("K", 3)))
        rec.log(E.LEGEND, rr.TextDocument(legend_markdown(), media_type=rr.MediaType.MARKDOWN), static=True)


def route_polyline(scene: Scene) -> np.ndarray | None:
    """(P, 2) the route's reference path (core.route), or the concatenated route centerlines."""
    try:
        path = route_path(scene.map, scene.route)
        return np.asarray(getattr(path, "points", path), float)[:, :2]
    except Exception:  # a map the route builder rejects still shows its lanes
        pts = [scene.map.lanes[i].centerline for i in scene.route if i in scene.map.lanes]
        return np.concatenate(pts) if pts else None


def log_info(rec: rr.RecordingStream, scene: Scene, info: dict[str, Any]) -> None:
    """Scenario metadata (family, recorded agent decisions, ...) and the run's knobs as a static markdown document."""
    lines = [f"# {scene.name}", ""]
    meta = {k: v for k, v in scene.metadata.items() if k != "name"}
    rows = [(k, v) for k, v in [*info.items(), *meta.items()] if not isinstance(v, (list, dict))]
    nested = [(k, v) for k, v in meta.items() if isinstance(v, (list, dict))]
    lines.append(
        f"{len(scene.agents)} agents, {scene.num_frames} frames, {scene.num_ticks} ticks, route: {', '.join(scene.route)}"
    )
    lines.append("")
    if rows:
        lines += ["| key | value |", "|---|---|"]
        lines += [f"| {k} | {_md(v)} |" for k, v in rows]
    short = lambda v: json.dumps(v, default=str, separators=(",", ":")) if isinstance(v, (list, dict)) else str(v)  # noqa: E731
    for k, v in nested:  # e.g. the recorded agent decisions with their outcome probabilities
        lines += ["", f"**{k}**", ""]
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            cols = [c for c in v[0] if all(len(short(x.get(c, ""))) <= 80 for x in v)]  # long fields: hover/JSON
            lines += ["| " + " | ".join(cols) + " |", "|---" * len(cols) + "|"]
            lines += ["| " + " | ".join(_md(short(x.get(c, ""))) for c in cols) + " |" for x in v]
        elif isinstance(v, dict):
            lines += ["| key | value |", "|---|---|"] + [f"| {a} | {_md(short(b))} |" for a, b in v.items()]
        else:
            lines.append(_md(short(v)))
    rec.log(E.INFO, rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)


def log_series_styles(rec: rr.RecordingStream, max_anchors: int = 3) -> None:
    """Names and colours of the time series (static, so every tick's Scalars inherit them)."""
    for name in E.PLAN_SUB_SCORES:
        width = 2.5 if name == "total" else 1.5
        rec.log(
            E.plan_series_path(name),
            rr.SeriesLines(names=name, colors=E.SUB_SCORE_COLORS.get(name, (180, 180, 180)), widths=width),
            static=True,
        )
    for k in range(max_anchors):
        rec.log(E.prefilter_series_path(k), rr.SeriesLines(names=f"anchor {k}", colors=E.anchor_color(k)), static=True)
    rec.log(E.SERIES_EMERGENCY, rr.SeriesLines(names="emergency brake", colors=E.COLOR_EMERGENCY), static=True)
    rec.log(
        E.SERIES_REFINE_IMPROVED, rr.SeriesLines(names="refine improved", colors=E.COLOR_REFINE_CHOSEN), static=True
    )
    rec.log(E.SERIES_SPEED, rr.SeriesLines(names="ego speed [m/s]", colors=E.COLOR_EGO), static=True)


# ------------------------------------------------------------------ per tick: world state
def log_lights(rec: rr.RecordingStream, scene: Scene, lights: dict) -> None:
    """Light-controlled lanes (centerlines) coloured by their state at this tick."""
    lanes = [(lid, s) for lid, s in lights.items() if lid in scene.map.lanes]
    if not lanes:
        return
    states = [getattr(s, "value", str(s)) for _, s in lanes]
    rec.log(
        E.LIGHTS,
        rr.LineStrips2D(
            [scene.map.lanes[lid].centerline for lid, _ in lanes],
            colors=[E.LIGHT_COLORS.get(s, E.LIGHT_COLORS["unknown"]) for s in states],
            radii=0.35,
            draw_order=2,
        ),
        rr.AnyValues(lane_id=[lid for lid, _ in lanes], light=states),
    )


def log_agents(
    rec: rr.RecordingStream,
    ids: Sequence[str],
    types: Sequence[AgentType],
    sizes: np.ndarray,
    xy: np.ndarray,
    heading: np.ndarray,
    velocity: np.ndarray,
    valid: np.ndarray | None = None,
) -> None:
    """Agent boxes: sizes (A, 2) [length, width], xy (A, 2), heading (A,), velocity (A, 2); labels = ids."""
    keep = np.ones(len(ids), bool) if valid is None else np.asarray(valid, bool)
    if len(ids) == 0 or not keep.any():
        rec.log(E.AGENTS, rr.Clear(recursive=False))
        rec.log(E.AGENT_LABELS, rr.Clear(recursive=False))
        return
    idx = np.flatnonzero(keep)
    boxes, labels = _agent_style(
        tuple(ids[i] for i in idx), tuple(getattr(types[i], "value", str(types[i])) for i in idx)
    )
    strips = box_strips(xy[idx], heading[idx], sizes[idx, 0], sizes[idx, 1])
    speed = any_values(speed=np.hypot(velocity[idx, 0], velocity[idx, 1]))  # the hover's last value
    rec.log(
        E.AGENTS,
        [strips_batch(equal_strips(strips)), *boxes, *speed],
    )
    # labels apart from the boxes: light text whatever the agent's colour, and short (a UUID covers the scene)
    rec.log(E.AGENT_LABELS, [*rr.Points2D.from_fields(positions=xy[idx]).as_component_batches(), *labels, *speed])


@lru_cache(maxsize=16)
def _agent_style(ids: tuple, types: tuple) -> tuple[tuple, tuple]:
    """The agent boxes' colours, radii, draw order and hover (id, type), and the labels' whole style: the same
    tick after tick while the agents are, so converted once."""
    hover = rr.AnyValues(id=list(ids), type=list(types))
    colors = [E.AGENT_COLORS.get(t, E.AGENT_COLORS["vehicle"]) for t in types]
    boxes = batches(rr.LineStrips2D.from_fields(colors=colors, radii=0.1, draw_order=11), hover)
    labels = rr.Points2D.from_fields(
        radii=0.05,
        colors=packed(E.COLOR_LABEL),
        labels=[E.short_label(i) for i in ids],
        show_labels=True,
        draw_order=11.5,
    )
    return boxes, batches(labels, hover)


def log_ego(rec: rr.RecordingStream, state: np.ndarray, spec: EgoSpec, driven: np.ndarray | None = None) -> None:
    """Ego box from a rear-axle state (STATE_DIM,), and the driven rear-axle path (n, >=2) so far."""
    h = float(state[StateIndex.HEADING])
    centre = rear_axle_to_center(state[:2], h, spec.rear_axle_to_center)
    box = box_strips(centre[None], np.array([h]), spec.length, spec.width)  # (1, 7, 2)
    rec.log(
        E.EGO_BOX,
        [strips_batch(equal_strips(box)), *_EGO_BOX_STYLE],
        any_values(speed=[float(state[StateIndex.VX])], accel=[float(state[StateIndex.AX])], heading=[h]),
    )
    if driven is not None and len(driven) >= 2:
        path = np.asarray(driven)[:, :2]
        rec.log(E.EGO_DRIVEN, [strips_batch(equal_strips(path[None])), *_DRIVEN_STYLE])
    rec.log(E.SERIES_SPEED, scalar(float(state[StateIndex.VX])))


_EGO_BOX_STYLE = batches(rr.LineStrips2D.from_fields(colors=packed(E.COLOR_EGO), radii=0.15, draw_order=12))
_DRIVEN_STYLE = batches(rr.LineStrips2D.from_fields(colors=packed(E.COLOR_DRIVEN), radii=0.2, draw_order=4))
_PLAN_STYLE = {  # a core inside its anchor
    brake: batches(rr.LineStrips2D.from_fields(colors=packed(c), radii=0.18, draw_order=10))
    for brake, c in ((False, E.COLOR_PLAN), (True, E.COLOR_EMERGENCY))
}


def log_plan(
    rec: rr.RecordingStream, plan: PlanResult, chosen: tuple[int, int] | None = None, score: float = np.nan
) -> None:
    """The planner's output trajectory (T + 1, 3) and its emergency-brake flag."""
    xy = np.asarray(plan.trajectory, float)[:, :2]
    k, n = chosen if chosen is not None else (-1, -1)
    rec.log(
        E.PLAN,
        [strips_batch(equal_strips(xy[None])), *_PLAN_STYLE[bool(plan.emergency_brake)]],
        rr.AnyValues(
            anchor=[k],
            branch=[n],
            score=[score],
            emergency_brake=[bool(plan.emergency_brake)],
            reason=[plan.reason or ""],
        ),
    )
    rec.log(E.SERIES_EMERGENCY, scalar(1.0 if plan.emergency_brake else 0.0))


# ------------------------------------------------------------------ per tick: CoPlanner intermediates
def log_anchors(rec: rr.RecordingStream, record: TickRecord) -> None:
    """K x A shared segments (K, A, tb + 1, 3) in one entity: colour per anchor, grey if dropped; ego thicker."""
    anchors = np.asarray(record.anchors, float)
    if anchors.ndim != 4 or anchors.shape[0] == 0:
        rec.log(E.ANCHORS, rr.Clear(recursive=False))
        return
    K, A = anchors.shape[:2]
    real = real_agents(record.agent_ids, A)
    strips, kept_idx = finite_strips(anchors.reshape(K * A, *anchors.shape[2:]), np.tile(real, K))
    kept = np.asarray(record.kept, bool) if record.kept is not None else np.ones(K, bool)
    style = _anchor_style(A, np.asarray(kept_idx, np.int64).tobytes(), kept.tobytes(), tuple(record.agent_ids))
    rec.log(E.ANCHORS, [strips_batch(strips), *style])


@lru_cache(maxsize=64)
def _anchor_style(A: int, rows: bytes, kept: bytes, ids: tuple) -> tuple:
    """Colours, radii, draw order and hover of the anchor strips (rows of the K x A): the same tick after tick
    while the agents and the pre-filter's outcome are, so converted once."""
    kept_idx, kept_k = np.frombuffer(rows, np.int64), np.frombuffer(kept, bool)
    k_of, a_of = kept_idx // A, kept_idx % A
    colors = [E.anchor_color(int(k)) if kept_k[k] else E.COLOR_DROPPED for k in k_of]
    radii = np.where(a_of == 0, E.RADIUS_EGO * 1.5, E.RADIUS_AGENT * 2)
    return batches(
        rr.LineStrips2D.from_fields(colors=colors, radii=radii, draw_order=8),  # under the plan
        rr.AnyValues(anchor=k_of, agent=[ids[a] if a < len(ids) else str(a) for a in a_of], kept=kept_k[k_of]),
    )


def log_branches(
    rec: rr.RecordingStream, record: TickRecord, clear_up_to: int = 0, branch_stride: int = DEFAULT_BRANCH_STRIDE
) -> None:
    """Branches (K, N, A, T + 1, 3): one entity per anchor k holding its N x A strips (per-strip colours).

    The agents' strips keep every branch_stride-th frame (and the last), the ego's every frame. Anchors
    k >= K up to ``clear_up_to`` (left over from an earlier tick with more anchors) are cleared.
    """
    branches = np.asarray(record.branches, float) if record.branches is not None else np.zeros((0,))
    K = branches.shape[0] if branches.ndim == 5 else 0
    ids = tuple(record.agent_ids)
    for k in range(K):
        N, A = branches.shape[1:3]
        real = real_agents(record.agent_ids, A)
        agent = np.tile(np.arange(A), N)
        strips, kept_idx = thinned_strips(branches[k].reshape(N * A, *branches.shape[3:]), np.tile(real, N), agent,
                                           branch_stride)  # fmt: skip
        if not len(kept_idx):
            rec.log(E.branch_path(k), rr.Clear(recursive=False))
            continue
        style = _branch_style(k, N, A, np.asarray(kept_idx, np.int64).tobytes(), ids)
        rec.log(E.branch_path(k), [strips_batch(strips), *style])
    for k in range(K, clear_up_to):
        rec.log(E.branch_path(k), rr.Clear(recursive=False))


@lru_cache(maxsize=64)
def _branch_style(k: int, N: int, A: int, rows: bytes, ids: tuple) -> tuple:
    """Colours, radii, draw order and hover of anchor k's branch strips (rows of its N x A): the same tick after
    tick while the agents are, so converted once."""
    kept_idx = np.frombuffer(rows, np.int64)
    n_of, a_of = kept_idx // A, kept_idx % A
    base = np.array(E.anchor_color(k), float)
    # shade branch n a little so the N futures of one anchor stay distinguishable
    shade = 1.0 - 0.45 * n_of / max(N - 1, 1)
    colors = np.concatenate([base[None, :3] * shade[:, None], np.where(a_of == 0, 255, 150)[:, None]], 1)
    return batches(
        rr.LineStrips2D.from_fields(
            colors=colors.astype(np.uint8), radii=np.where(a_of == 0, E.RADIUS_EGO, E.RADIUS_AGENT), draw_order=3
        ),
        rr.AnyValues(
            anchor=np.full(len(kept_idx), k), branch=n_of, agent=[ids[a] if a < len(ids) else str(a) for a in a_of]
        ),
    )


def log_candidates(rec: rr.RecordingStream, record: TickRecord) -> None:
    """The K x N tracked ego candidates (K, N, T + 1, STATE_DIM), coloured by aggregate score, hover = sub-scores."""
    cand = np.asarray(record.candidates, float) if record.candidates is not None else np.zeros((0,))
    if cand.ndim != 4 or cand.shape[0] == 0:
        rec.log(E.CANDIDATES, rr.Clear(recursive=False))
        return
    K, N = cand.shape[:2]
    strips, kept_idx = finite_strips(cand.reshape(K * N, *cand.shape[2:]))
    if not strips:
        rec.log(E.CANDIDATES, rr.Clear(recursive=False))
        return
    k_of, n_of = kept_idx // N, kept_idx % N
    agg = np.asarray(record.aggregate, float).reshape(K, N) if record.aggregate is not None else np.full((K, N), np.nan)
    subs = group_sub_scores(record)
    hover = {
        f"mean_{c}": [subs.get((k, n), {}).get(c, np.nan) for k, n in zip(k_of.tolist(), n_of.tolist())]
        for c in SCORE_COLUMNS
    }
    colors = np.concatenate([packed(E.score_color(a)) for a in agg[k_of, n_of].tolist()])
    rec.log(
        E.CANDIDATES,
        [strips_batch(strips), *batches(rr.LineStrips2D.from_fields(colors=colors)), *_CANDIDATE_STYLE],
        _candidate_ids(kept_idx.astype(np.int64).tobytes(), N),
        any_values(aggregate=agg[k_of, n_of], **hover),
    )


_CANDIDATE_STYLE = batches(rr.LineStrips2D.from_fields(radii=0.12, draw_order=6.5))


@lru_cache(maxsize=16)
def _candidate_ids(rows: bytes, N: int) -> tuple:
    """The candidates' hover (anchor, branch) of rows of the K x N, converted once."""
    kept_idx = np.frombuffer(rows, np.int64)
    return batches(rr.AnyValues(anchor=kept_idx // N, branch=kept_idx % N))


def log_refine(rec: rr.RecordingStream, refined: Any) -> None:
    """The refine stage (core.refine.RefineResult or None): C tracked candidates (xy of ``states``) in
    one entity, the winner thick and coloured, the others faint; hover = label, aggregate and scores.

    Also series/refine/improved (1 when the winner is not the original plan). No result: the entity is
    cleared, so an earlier tick's candidates never linger.
    """
    s = refine_summary(refined)
    states = np.asarray(refined.states, float) if s is not None else np.zeros((0,))
    if s is None or states.ndim != 3 or states.shape[0] == 0:
        rec.log(E.REFINE, rr.Clear(recursive=False))
        return
    chosen = int(refined.chosen)
    rec.log(E.SERIES_REFINE_IMPROVED, scalar(1.0 if chosen != 0 else 0.0))
    strips, idx = finite_strips(states)
    if not len(idx):
        rec.log(E.REFINE, rr.Clear(recursive=False))
        return
    win = idx == chosen
    rec.log(
        E.REFINE,
        rr.LineStrips2D(
            strips,
            colors=np.where(win[:, None], E.COLOR_REFINE_CHOSEN, E.COLOR_REFINE).astype(np.uint8),
            radii=np.where(win, E.RADIUS_REFINE_CHOSEN, E.RADIUS_REFINE),
            labels=[str(x) for x in s["label"][idx]],
            show_labels=False,  # a dozen or more overlapping labels: read them on hover
            draw_order=9,  # over the anchors, under the plan
        ),
        rr.AnyValues(
            candidate=idx, chosen=win, **{k: (v[idx].tolist() if k == "label" else v[idx]) for k, v in s.items()}
        ),
    )


def log_scores(rec: rr.RecordingStream, record: TickRecord) -> None:
    """Pre-filter scores (series + hover), the candidate table, and the chosen candidate's sub-scores as series."""
    pre = _score_fields(record.prefilter)
    if pre:
        K = len(pre["total"])
        rec.log(E.SCORES_PREFILTER, rr.AnyValues(anchor=np.arange(K), kept=np.asarray(record.kept, bool), **pre))
        for k in range(K):
            rec.log(E.prefilter_series_path(k), scalar(float(pre["total"][k])))
    rec.log(E.SCORES_TABLE, rr.TextDocument(scores_markdown(record), media_type=rr.MediaType.MARKDOWN))
    if record.chosen is not None:
        chosen = group_sub_scores(record).get(tuple(record.chosen), {})
        for name in E.PLAN_SUB_SCORES:
            if name in chosen:
                rec.log(E.plan_series_path(name), scalar(chosen[name]))
    for stage, ms in (record.timings_ms or {}).items():
        rec.log(E.timing_path(stage), scalar(float(ms)))


def log_denoise_steps(
    rec: rr.RecordingStream,
    tick: int,
    steps: Sequence[DenoiseStep],
    global_start: int,
    stride: int = DEFAULT_DENOISE_STRIDE,
    agent_ids: Sequence[str] = (),
    ego_stride: int = DEFAULT_DENOISE_EGO_STRIDE,
    group: int = 1,
) -> None:
    """Every sample's noisy state and x0 estimate (B, A, T', 3) at each reverse step of one stage.

    One entity per stage and state, a row per step on ``denoise_step`` (within the tick) and
    ``denoise_global`` (global_start + i: the run's running index), at this ``tick``; all steps go in
    one ``send_columns`` call per entity (far cheaper than a ``log`` per step). Per sample the ego
    strip comes first, then its agents; a strip keeps every stride-th frame (ego: ego_stride-th) plus
    the last; one colour per anchor (``group`` consecutive samples share it).
    """
    if not steps:
        return
    stage = steps[0].stage
    B, A, T = steps[0].samples[1].shape[:3]
    real = real_agents(agent_ids, A) if agent_ids else np.ones(A, bool)
    others = np.flatnonzero(real[1:]) + 1
    e_idx, a_idx = stride_index(T, ego_stride), stride_index(T, stride)
    lengths = np.tile(np.r_[len(e_idx), np.full(len(others), len(a_idx))], B)
    frames = np.union1d(e_idx, a_idx)  # one conversion for the ego's and the agents' frames
    e_at, a_at = np.searchsorted(frames, e_idx), np.searchsorted(frames, a_idx)
    xy = denoise_xy(steps, "both", np.r_[0, others], frames)  # (2, S, B, 1 + A', F', 2): x_t, x0
    index_columns: dict[tuple, list] = {}  # per set of logged steps: x_t and x0 share them (built once)
    for which, state in zip(("x_t", "x0"), xy):
        laid, ok = row_points(state, e_at, a_at)  # (S, B, Le + A' La, 2): per sample the ego's strip, then its agents'
        rows = np.flatnonzero(ok)  # a non-finite step is skipped
        if not len(rows):
            continue
        n = len(rows)
        points = (laid if n == len(ok) else laid[rows]).reshape(-1, 2)
        indexes = index_columns.get(tuple(rows))
        if indexes is None:
            sim_ns = np.full(n, round(1e9 * float(tick * DT)), "timedelta64[ns]")  # rerun's own rounding, at once
            indexes = index_columns[tuple(rows)] = [
                rr.TimeColumn(E.TL_TICK, sequence=np.full(n, tick, np.int64)),
                rr.TimeColumn(E.TL_SIM_TIME, duration=sim_ns),
                rr.TimeColumn(E.TL_DENOISE_STEP, sequence=[int(steps[i].step) for i in rows]),
                rr.TimeColumn(E.TL_DENOISE_GLOBAL, sequence=global_start + rows.astype(np.int64)),
            ]
        strips = strips_array(points, np.tile(lengths, n))  # n rows of len(lengths) strips each
        cols = [
            Column(STRIPS, pa.ListArray.from_arrays(np.arange(n + 1, dtype=np.int32) * len(lengths), strips)),
            *_denoise_style(which, n, B, len(others), max(group, 1)),
        ]
        if which == "x0":  # hover values once per step
            cols += _denoise_hover(tuple((int(steps[i].step), steps[i].h, steps[i].sigma) for i in rows))
        rec.send_columns(E.denoise_path(stage, which), indexes=indexes, columns=cols)


@lru_cache(maxsize=64)
def _denoise_style(which: str, n: int, samples: int, agents: int, group: int) -> tuple:
    """The denoising strips' colours (one per anchor, the ego's opaque), radii, draw order and (x0) sample index
    for n steps of ``samples`` samples of 1 + ``agents`` strips: the same every tick, so built once (a tick's
    four denoising entities spent ~2 ms on these columns)."""
    per_sample = 1 + agents
    sample = np.repeat(np.arange(samples, dtype=np.uint16), per_sample)  # (B * per_sample,)
    colors = _PALETTE[(sample // group) % len(_PALETTE)]
    colors[:, 3] = np.tile(np.r_[230, np.full(agents, 110)], samples)  # the ego stands out
    per_row = [len(sample)] * n
    cols = [
        *rr.LineStrips2D.columns(colors=np.tile(colors, (n, 1))).partition(per_row),
        *rr.LineStrips2D.columns(radii=[0.08] * n, draw_order=[9.0 if which == "x0" else 2.0] * n),
    ]
    if which == "x0":
        cols += [*rr.AnyValues.columns(sample=np.tile(sample, n)).partition(per_row)]
    return frozen(cols)


@lru_cache(maxsize=64)
def _denoise_hover(values: tuple) -> tuple:
    """Hover columns step, h and sigma of the logged steps (the same grid every tick)."""
    step, h, sigma = (list(v) for v in zip(*values))
    return frozen([*rr.AnyValues.columns(step=step, h=h), *rr.AnyValues.columns(sigma=sigma)])


def log_tick_record(
    rec: rr.RecordingStream,
    tick: int,
    record: TickRecord,
    denoise: bool = True,
    global_start: int = 0,
    stride: int = DEFAULT_DENOISE_STRIDE,
    clear_up_to: int = 0,
    ego_stride: int = DEFAULT_DENOISE_EGO_STRIDE,
) -> int:
    """Everything of one CoPlanner tick; returns how many denoising steps were logged."""
    log_anchors(rec, record)
    log_branches(rec, record, clear_up_to=clear_up_to)
    log_candidates(rec, record)
    log_refine(rec, getattr(record, "refined", None))
    log_scores(rec, record)
    level = rr.TextLogLevel.WARN if record.emergency_brake else rr.TextLogLevel.INFO
    rec.log(E.DECISIONS, rr.TextLog(decision_line(tick, record), level=level))
    n = 0
    if denoise:
        i = 0
        while i < len(record.denoise):  # the steps of one stage are contiguous
            stage = record.denoise[i].stage
            j = i
            while j < len(record.denoise) and record.denoise[j].stage == stage:
                j += 1
            group = int((record.config or {}).get("N", 1)) if stage == "full" else 1
            log_denoise_steps(
                rec, tick, record.denoise[i:j], global_start + i, stride, record.agent_ids, ego_stride, group
            )
            i = j
        n = len(record.denoise)
        set_tick(rec, tick, global_start)  # leave the denoising timelines
        ran = {s.stage for s in record.denoise}
        for stage in DENOISE_STAGES:
            if stage not in ran:  # e.g. no full stage after an emergency brake: do not show the last tick's
                rec.log(f"{E.DENOISE}/{stage}", rr.Clear(recursive=True))
    return n


def log_tick(
    rec: rr.RecordingStream,
    tick: int,
    scene: Scene,
    obs: Observation,
    plan: PlanResult,
    driven: np.ndarray | None = None,
    **kw,
) -> int:
    """World state at a tick (lights, agents, ego, driven path), the plan, and the TickRecord if there is one."""
    set_tick(rec, tick, kw.get("global_start"))
    log_lights(rec, scene, obs.traffic_lights)
    ag = obs.agents
    log_agents(rec, ag.ids, ag.types, ag.sizes, ag.xy[-1], ag.heading[-1], ag.velocity[-1], ag.valid[-1])
    log_ego(rec, obs.ego_state, obs.ego_spec, driven)
    record = plan.info.get("record") if isinstance(plan.info, dict) else None
    if isinstance(record, TickRecord):
        chosen = record.chosen
        score = float(np.asarray(record.aggregate, float)[chosen]) if chosen is not None else np.nan
        log_plan(rec, plan, chosen, score)
        return log_tick_record(rec, tick, record, **kw)
    log_plan(rec, plan)
    rec.log(
        E.DECISIONS,
        rr.TextLog(f"tick {tick}: {plan.reason or 'planned'}" + (" (EMERGENCY BRAKE)" if plan.emergency_brake else "")),
    )
    return 0


def log_metrics(rec: rr.RecordingStream, tick: int, metrics: Any, table: bool = True) -> None:
    """Closed-loop metrics at a tick: Scalars metrics/{name} (+ metrics/score) and, with table, a markdown summary.

    metrics: a core.metrics.MetricsResult (metrics dict, score, details) or any dict of numbers.
    """
    if hasattr(metrics, "metrics") and hasattr(metrics, "score"):
        values = {"score": metrics.score, **metrics.metrics}
        details = dict(_flatten(getattr(metrics, "details", {}) or {}))
    else:
        values, details = dict(_flatten(metrics)), {}
    set_tick(rec, tick)
    lines = [f"closed-loop metrics after tick {tick}", "", "| metric | value |", "|---|---|"]
    for name, v in values.items():
        if isinstance(v, (bool, int, float, np.floating, np.integer)) and np.isfinite(float(v)):
            rec.log(E.metric_path(name), scalar(float(v)))
            lines.append(f"| {name} | {float(v):.4g} |")
    if table:
        if details:
            lines += ["", "| detail | value |", "|---|---|"] + [f"| {k} | {_md(v)} |" for k, v in details.items()]
        rec.log(E.METRICS_SUMMARY, rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN))


def truncate_log(log, ticks: int):
    """The first ``ticks`` ticks of a SimLog (frames 0..ticks), for metrics over time."""
    a, f = log.agents, ticks + 1
    agents = replace(a, xy=a.xy[:f], heading=a.heading[:f], velocity=a.velocity[:f], valid=a.valid[:f])
    return replace(
        log,
        ego_states=log.ego_states[:f],
        agents=agents,
        plans=log.plans[:ticks],
        lights=log.lights[:f],
        tick_wall_s=log.tick_wall_s[:ticks],
    )


def log_metrics_over_time(rec: rr.RecordingStream, log, compute: Callable, every: int = 10) -> Any:
    """Metrics of the run's prefixes every ``every`` ticks (a time series) and of the whole run (with the table)."""
    n = log.num_ticks
    for t in range(every, n, every):
        try:
            log_metrics(rec, t, compute(truncate_log(log, t)), table=False)
        except ValueError:  # a prefix too short for some metric
            continue
    final = compute(log)
    log_metrics(rec, n, final)
    return final


def _flatten(obj: Any, prefix: str = "") -> Iterable[tuple[str, Any]]:
    if is_dataclass(obj) and not isinstance(obj, type):
        obj = {f.name: getattr(obj, f.name) for f in fields(obj)}
    elif hasattr(obj, "as_dict"):
        obj = obj.as_dict()
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _flatten(v, f"{prefix}{k}/" if isinstance(v, dict) else f"{prefix}{k}")
    elif isinstance(obj, np.ndarray) and obj.size == 1:
        yield prefix.rstrip("/"), obj.item()
    else:
        yield prefix.rstrip("/"), obj


# ------------------------------------------------------------------ the observer
class RerunObserver(SimObserver):
    """Logs a Simulation as it runs: the map once, then every tick (and every denoising step).

    denoise: log the denoising steps (off: ``--no-denoise``); denoise_stride / denoise_ego_stride: keep
    every n-th frame of an agent's / the ego's denoising state; metrics: compute core.metrics on the
    finished run (prefixes every metrics_every ticks, then the whole run).
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        info: dict[str, Any] | None = None,
        denoise: bool = True,
        denoise_stride: int = DEFAULT_DENOISE_STRIDE,
        metrics: bool = True,
        metrics_every: int = 25,
        denoise_ego_stride: int = DEFAULT_DENOISE_EGO_STRIDE,
    ):
        self.rec = rec
        self.denoise_ego_stride = denoise_ego_stride
        self.metrics_every = metrics_every
        self.result = None  # the final core.metrics result once the run ended
        self.info = info or {}
        self.denoise = denoise
        self.denoise_stride = denoise_stride
        self.metrics = metrics
        self.global_step = 0
        self.ticks_logged = 0
        self.max_k = 0
        self.failure = None  # episode.Failure of the finished run, if any
        self.whatif_tick = None  # the tick a what-if re-plan was logged at (whatif.what_if)
        self._scene_logged = False

    def on_start(self, sim) -> None:
        if not self._scene_logged:  # reset() of the same run: the map is already there
            log_scene(self.rec, sim.scene, self.info)
            self._scene_logged = True

    def on_tick_start(self, sim, tick: int, obs: Observation) -> None:
        if self.ticks_logged == 0:  # the first frame: the world before the first plan, so a viewer shows it now
            set_tick(self.rec, tick, self.global_step)
            ag = obs.agents
            log_agents(self.rec, ag.ids, ag.types, ag.sizes, ag.xy[-1], ag.heading[-1], ag.velocity[-1], ag.valid[-1])
            log_ego(self.rec, obs.ego_state, obs.ego_spec)
            self.rec.flush()

    def on_plan(self, sim, tick: int, obs: Observation, plan: PlanResult, wall_s: float) -> None:
        if self.whatif_tick is not None and self.whatif_tick != tick:  # a what-if belongs to its own tick only
            set_tick(self.rec, tick)
            self.rec.log(E.WHATIF, rr.Clear(recursive=True))
            self.rec.log(E.WHATIF_SCORES, rr.Clear(recursive=False))
            self.whatif_tick = None
        driven = sim.ego_states()[:, :2]
        self.global_step += log_tick(
            self.rec,
            tick,
            sim.scene,
            obs,
            plan,
            driven,
            denoise=self.denoise,
            global_start=self.global_step,
            stride=self.denoise_stride,
            clear_up_to=self.max_k,
            ego_stride=self.denoise_ego_stride,
        )
        rec = plan.info.get("record") if isinstance(plan.info, dict) else None
        if isinstance(rec, TickRecord) and rec.branches is not None and np.ndim(rec.branches) == 5:
            self.max_k = max(self.max_k, int(np.shape(rec.branches)[0]))
        self.rec.log(E.timing_path("total"), scalar(wall_s * 1e3))
        self.ticks_logged += 1

    def on_end(self, sim, log) -> None:
        if not self.metrics:
            return
        try:
            self.result = log_metrics_over_time(self.rec, log, compute_metrics, self.metrics_every)
        except Exception as err:  # a metric failure must not lose the recording
            set_tick(self.rec, sim.tick)
            self.rec.log(E.DECISIONS, rr.TextLog(f"metrics failed: {err}", level=rr.TextLogLevel.ERROR))
            return
        self.failure = log_failure(self.rec, self.result, sim.tick)


def log_failure(rec: rr.RecordingStream, result: Any, ticks: int):
    """Name the run's first failure (episode.first_failure) in the decision log at its tick; returns it or None."""
    failure = first_failure(result)
    if failure is not None:
        tick = min(failure.tick, ticks)
        set_tick(rec, tick)
        line = f"tick {tick}: FIRST FAILURE: {failure.text} (CLS {float(result.score):.3f})"
        rec.log(E.DECISIONS, rr.TextLog(line, level=rr.TextLogLevel.ERROR))
    return failure
