"""The default Rerun layouts, built in one place: the debugger's and the scenario inspector's.

Debugger first screen: the bird's-eye view (with a denoising tab and the run's info beside it) on the
left, showing ``world/**`` less the denoising states (so anchors, branches, candidates and the refine
candidates), the colour legend under it; on the right the chosen plan's sub-scores over time, the candidate score table and the
decision log. The time panel starts on the ``tick`` timeline.
"""

from __future__ import annotations

import numpy as np
import rerun.blueprint as rrb

from . import entities as E


def bounds_ranges(xy: np.ndarray, margin: float = 15.0, aspect: float = 1.3) -> tuple[list[float], list[float]]:
    """(x_range, y_range) around points (M, 2) [m] plus a margin, widened to the view's aspect ratio (w / h).

    The map is logged with y flipped (the 2D view's y axis points down, see ``logging.log_scene``),
    hence the negated y range.
    """
    lo, hi = xy.min(0) - margin, xy.max(0) + margin
    w, h = hi - lo
    if w / h < aspect:
        lo[0], hi[0] = lo[0] - (h * aspect - w) / 2, hi[0] + (h * aspect - w) / 2
    else:
        lo[1], hi[1] = lo[1] - (w / aspect - h) / 2, hi[1] + (w / aspect - h) / 2
    return [float(lo[0]), float(hi[0])], [float(-hi[1]), float(-lo[1])]


def focus_points(scene, ticks: int | None = None, start_tick: int = 0, window: int = 60) -> np.ndarray:
    """World points (M, 2) the bird's-eye view frames: the ego's logged path over ``window`` ticks from start_tick.

    A 2D view cannot follow the ego, so the default frames the first 6 s (zoom out or pan for the rest).
    """
    n = min(ticks or scene.num_ticks, scene.num_ticks, start_tick + window)
    f0 = scene.start_frame + min(start_tick, n)
    return scene.ego.track.xy[f0 : scene.start_frame + n + 1]


def view_bounds(xy: np.ndarray, margin: float = 15.0, aspect: float = 1.3) -> rrb.VisualBounds2D:
    x, y = bounds_ranges(xy, margin, aspect)
    return rrb.VisualBounds2D(x_range=x, y_range=y)


def _birds_eye(name: str, bounds, exclude_denoise: bool = True) -> rrb.Spatial2DView:
    contents = ["+ world/**"]
    if exclude_denoise:
        contents.append(f"- {E.DENOISE}/**")
    return rrb.Spatial2DView(origin="/", contents=contents, name=name, visual_bounds=bounds, background=(25, 25, 30))


def denoising_view(bounds) -> rrb.Spatial2DView:
    """One tick's denoising under ``tick`` as opened: every step's x0 estimate of the tick at once (a
    zero-width visible range on ``tick`` shows all rows logged at the cursor's tick, not only the last): the
    fan of estimates converging on the sampled futures, over the map, ego and agents. Scrubbing
    ``denoise_global`` instead steps through them one by one. The noisy states x_t are in the recording
    too; left out of this view, whose early steps they cover with noise (add ``world/denoise/**`` to see them)."""
    at_cursor = rrb.TimeRangeBoundary.cursor_relative(seq=0)
    return rrb.Spatial2DView(
        origin="/",
        contents=[  # entity filters have no single-level wildcard: each stage's x0 by name
            "+ world/map/**",
            *(f"+ {E.denoise_path(stage, 'x0')}" for stage in ("shared", "full", "regular")),
            f"+ {E.EGO_BOX}",
            f"+ {E.AGENTS}",
            f"+ {E.AGENT_LABELS}",
        ],
        name="denoising",
        visual_bounds=bounds,
        background=(25, 25, 30),
        time_ranges=[
            rrb.VisibleTimeRange(E.TL_TICK, start=at_cursor, end=at_cursor),
            rrb.VisibleTimeRange(
                E.TL_SIM_TIME,
                start=rrb.TimeRangeBoundary.cursor_relative(seconds=0.0),
                end=rrb.TimeRangeBoundary.cursor_relative(seconds=0.0),
            ),
        ],  # fmt: skip
    )


def debugger_blueprint(focus_xy: np.ndarray | None = None, active_tab: int = 0) -> rrb.Blueprint:
    """Layout of a closed-loop run; focus_xy (M, 2) are world points the bird's-eye view should frame.

    active_tab: 0 bird's-eye, 1 denoising, 2 scenario info.
    """
    bounds = view_bounds(np.asarray(focus_xy, float)) if focus_xy is not None and len(focus_xy) else None
    world = rrb.Tabs(
        _birds_eye("bird's-eye", bounds),
        denoising_view(bounds),
        rrb.TextDocumentView(origin=E.INFO, name="scenario"),
        active_tab=active_tab,
    )
    # the legend under the bird's-eye view: what anchors, branches, candidates and the plan look like
    left = rrb.Vertical(world, rrb.TextDocumentView(origin=E.LEGEND, name="legend"), row_shares=[6.0, 1.0])
    legend = rrb.PlotLegend(corner="LeftBottom")
    right = rrb.Vertical(
        rrb.Tabs(
            # auto range: sub-scores that sit at 1.0 stay visible below the frame and a dip fills the plot
            rrb.TimeSeriesView(origin=E.SERIES_PLAN, name="chosen plan sub-scores", plot_legend=legend),
            rrb.TimeSeriesView(origin=E.SERIES_PREFILTER, name="pre-filter per anchor", plot_legend=legend),
            rrb.TimeSeriesView(origin=E.SERIES_TIMING, name="timing [ms]"),
            rrb.TimeSeriesView(
                origin="/",
                contents=[f"+ {E.SERIES_SPEED}", f"+ {E.SERIES_EMERGENCY}", f"+ {E.SERIES_REFINE_IMPROVED}"],
                name="speed / brake / refine",
            ),
            rrb.TextDocumentView(origin=E.METRICS_SUMMARY, name="metrics"),
            active_tab=0,
        ),
        rrb.Tabs(
            rrb.TextDocumentView(origin=E.SCORES_TABLE, name="candidate scores"),
            rrb.TextDocumentView(origin=E.WHATIF_SCORES, name="what-if scores"),
        ),
        rrb.TextLogView(origin=E.DECISIONS, name="decisions"),
        row_shares=[1.0, 1.3, 0.8],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[1.6, 1.0]),
        rrb.TimePanel(timeline=E.TL_TICK, state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        collapse_panels=False,
    )


def inspector_blueprint(focus_xy: np.ndarray | None = None) -> rrb.Blueprint:
    """Layout of the scenario inspector (``inspect``): map + tracks over ``frame``, metadata, warnings."""
    bounds = view_bounds(np.asarray(focus_xy, float)) if focus_xy is not None and len(focus_xy) else None
    return rrb.Blueprint(
        rrb.Horizontal(
            _birds_eye("scenario", bounds),
            rrb.Vertical(
                rrb.TextDocumentView(origin=E.INFO, name="metadata"),
                rrb.TextLogView(origin=E.VALIDATION, name="validation"),
                row_shares=[2.0, 1.0],
            ),
            column_shares=[1.8, 1.0],
        ),
        rrb.TimePanel(timeline=E.TL_FRAME, state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        collapse_panels=False,
    )
