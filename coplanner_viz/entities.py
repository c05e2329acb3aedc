"""Every Rerun entity path, timeline and colour of the visual debugger, defined once.

World-frame 2D data (metres) lives under ``world/``; the bird's-eye view is rooted there.
Per-tick data is logged on the ``tick`` and ``sim_time`` timelines; denoising steps additionally
on ``denoise_step`` (within a tick) and ``denoise_global`` (a running index over the whole run,
so one tick's denoising can be scrubbed on its own). The scenario inspector logs on ``frame``.

| path                                   | archetype            | timelines                     | what                                                |
|----------------------------------------|----------------------|-------------------------------|-----------------------------------------------------|
| world/map/lanes                        | LineStrips2D         | static                        | lane and connector centerlines (L strips)           |
| world/map/boundaries                   | LineStrips2D         | static                        | left + right lane boundaries (2L strips)            |
| world/map/crosswalks                   | LineStrips2D         | static                        | closed crosswalk polygons                           |
| world/map/drivable                     | LineStrips2D         | static                        | closed extra drivable-area polygons                 |
| world/map/stop_lines                   | LineStrips2D         | static                        | stop lines                                          |
| world/map/route                        | LineStrips2D         | static                        | the route's reference path                          |
| world/lights                           | LineStrips2D         | tick, sim_time (frame)        | light-controlled lanes coloured by light state      |
| world/agents                           | LineStrips2D         | tick, sim_time (frame)        | heading-rotated agent boxes; AnyValues (full id)    |
| world/agent_labels                     | Points2D             | tick, sim_time (frame)        | short agent labels (short_label) at box centres     |
| world/ego/box                          | LineStrips2D         | tick, sim_time (frame)        | the simulated ego box                               |
| world/ego/driven                       | LineStrips2D         | tick, sim_time                | the ego's driven path so far (rear axle)            |
| world/ego/plan                         | LineStrips2D         | tick, sim_time                | the chosen plan (any planner)                       |
| world/anchors                          | LineStrips2D         | tick, sim_time                | K x A shared segments [0, t_b], colour per anchor   |
| world/branches/k{k}                    | LineStrips2D         | tick, sim_time                | N x A branches of anchor k (one entity per anchor)  |
| world/candidates                       | LineStrips2D         | tick, sim_time                | K x N tracked ego candidates; AnyValues sub-scores  |
| world/refine                           | LineStrips2D         | tick, sim_time                | C refine candidates (tracked), winner thick; scores |
| world/denoise/{stage}/x_t, .../x0      | LineStrips2D         | tick, denoise_step, _global   | every sample's noisy state / x0 estimate per step   |
| world/whatif/plan, .../candidates      | LineStrips2D         | tick, sim_time                | a what-if re-plan of this tick with other knobs     |
| world/tracks                           | LineStrips2D         | static (inspector)            | every logged track over the whole scenario          |
| scores/table                           | TextDocument         | tick, sim_time                | markdown table: pre-filter + every candidate        |
| scores/prefilter                       | AnyValues            | tick, sim_time                | pre-filter sub-scores per anchor                    |
| scores/whatif                          | TextDocument         | tick, sim_time                | the what-if re-plan's candidate table               |
| series/plan/{sub_score}                | Scalars              | tick, sim_time                | the chosen candidate's sub-scores (mean over futures)|
| series/prefilter/k{k}                  | Scalars              | tick, sim_time                | pre-filter total of anchor k                        |
| series/emergency_brake                 | Scalars              | tick, sim_time                | 1 when the planner braked                           |
| series/refine/improved                 | Scalars              | tick, sim_time                | 1 when refine replaced the plan (ticks it ran)      |
| series/timing/{stage}                  | Scalars              | tick, sim_time                | wall time [ms] of the planning stages               |
| series/speed                           | Scalars              | tick, sim_time                | ego speed [m/s]                                     |
| metrics/{name}                         | Scalars              | tick (last)                   | closed-loop metrics after the run                   |
| metrics/summary                        | TextDocument         | tick (last)                   | the metrics as a table                              |
| log/decisions                          | TextLog              | tick, sim_time                | one line per tick: kept anchors, choice, brake      |
| info/scenario                          | TextDocument         | static                        | scenario metadata and the run's knobs               |
| info/legend                            | TextDocument         | static                        | what each colour of the bird's-eye view means       |
| log/validation                         | TextLog              | static (inspector)            | scenario validation warnings                        |
"""

from __future__ import annotations

# ------------------------------------------------------------------ application and timelines
APP_ID = "coplanner_viz"

TL_TICK = "tick"  # sequence: closed-loop tick
TL_SIM_TIME = "sim_time"  # duration [s] since t=0
TL_DENOISE_STEP = "denoise_step"  # sequence: step within one sampling stage
TL_DENOISE_GLOBAL = "denoise_global"  # sequence: running over every step of every tick of the run
TL_FRAME = "frame"  # sequence: scenario frame (inspector only)

# ------------------------------------------------------------------ entity paths
WORLD = "world"
MAP = "world/map"
MAP_LANES = "world/map/lanes"
MAP_BOUNDARIES = "world/map/boundaries"
MAP_CROSSWALKS = "world/map/crosswalks"
MAP_DRIVABLE = "world/map/drivable"
MAP_STOP_LINES = "world/map/stop_lines"
MAP_ROUTE = "world/map/route"
LIGHTS = "world/lights"
AGENTS = "world/agents"
AGENT_LABELS = "world/agent_labels"  # a Points2D of its own: light text, not the box colour
EGO_BOX = "world/ego/box"
EGO_DRIVEN = "world/ego/driven"
PLAN = "world/ego/plan"
ANCHORS = "world/anchors"
BRANCHES = "world/branches"
CANDIDATES = "world/candidates"
REFINE = "world/refine"  # the refine stage's tracked candidates (core.refine.RefineResult)
DENOISE = "world/denoise"
WHATIF = "world/whatif"  # a what-if re-plan of the current tick with other knobs (coplanner_viz.whatif)
WHATIF_PLAN = "world/whatif/plan"
WHATIF_CANDIDATES = "world/whatif/candidates"
TRACKS = "world/tracks"

SCORES_TABLE = "scores/table"
SCORES_PREFILTER = "scores/prefilter"
WHATIF_SCORES = "scores/whatif"
SERIES = "series"
SERIES_PLAN = "series/plan"
SERIES_PREFILTER = "series/prefilter"
SERIES_EMERGENCY = "series/emergency_brake"
SERIES_REFINE_IMPROVED = "series/refine/improved"
SERIES_TIMING = "series/timing"
SERIES_SPEED = "series/speed"
METRICS = "metrics"
METRICS_SUMMARY = "metrics/summary"
DECISIONS = "log/decisions"
VALIDATION = "log/validation"
INFO = "info/scenario"
LEGEND = "info/legend"

# the chosen candidate's sub-scores drawn as time series (names of core.scorer.ScoreResult fields)
PLAN_SUB_SCORES = ("total", "no_collision", "drivable", "direction", "progress", "ttc", "comfort")


def branch_path(k: int) -> str:
    """Entity of anchor k's N x A branches."""
    return f"{BRANCHES}/k{k}"


def denoise_path(stage: str, which: str) -> str:
    """Entity of one sampling stage's states: which is "x_t" (noisy state) or "x0" (x0 estimate)."""
    return f"{DENOISE}/{stage}/{which}"


def plan_series_path(name: str) -> str:
    return f"{SERIES_PLAN}/{name}"


def prefilter_series_path(k: int) -> str:
    return f"{SERIES_PREFILTER}/k{k}"


def timing_path(stage: str) -> str:
    return f"{SERIES_TIMING}/{stage}"


def metric_path(name: str) -> str:
    return f"{METRICS}/{name}"


# ------------------------------------------------------------------ colours (RGBA, 0-255)
COLOR_LANE = (120, 120, 120, 255)
COLOR_BOUNDARY = (70, 70, 70, 255)
COLOR_CROSSWALK = (200, 200, 200, 255)
COLOR_DRIVABLE = (90, 90, 110, 255)
COLOR_STOP_LINE = (230, 230, 230, 255)
COLOR_ROUTE = (60, 110, 200, 110)
COLOR_EGO = (30, 144, 255, 255)
COLOR_DRIVEN = (30, 144, 255, 200)
COLOR_PLAN = (255, 215, 0, 255)
COLOR_TRACK = (150, 150, 150, 90)
COLOR_EMERGENCY = (255, 40, 40, 255)
COLOR_DROPPED = (110, 110, 110, 120)  # anchors that failed the pre-filter
COLOR_REFINE = (170, 170, 230, 70)  # refine candidates that lost
COLOR_REFINE_CHOSEN = (0, 230, 255, 255)  # the refine winner
COLOR_WHATIF = (250, 250, 250, 255)  # a what-if re-plan, over the run's gold plan

AGENT_COLORS = {  # by core.datatypes.AgentType value; vehicles light, apart from every anchor colour
    "vehicle": (205, 210, 225, 255),
    "pedestrian": (240, 110, 220, 255),
    "cyclist": (110, 225, 140, 255),
    "static": (125, 125, 135, 255),
}
COLOR_LABEL = (240, 240, 240, 255)

LIGHT_COLORS = {  # by core.datatypes.LightState value
    "green": (40, 200, 70, 255),
    "yellow": (240, 200, 40, 255),
    "red": (230, 40, 40, 255),
    "unknown": (140, 140, 140, 255),
}

# anchor k (and its branches) -> colour; cycles past 8 anchors (names: the legend)
ANCHOR_NAMES = ("green", "tomato", "violet", "sky blue", "orange", "crimson", "lime", "pink")
ANCHOR_PALETTE = (
    (0, 200, 120),
    (255, 99, 71),
    (138, 43, 226),
    (0, 191, 255),
    (255, 165, 0),
    (199, 21, 133),
    (154, 205, 50),
    (255, 20, 147),
)

# strip widths [m]
RADIUS_EGO = 0.25
RADIUS_AGENT = 0.08
RADIUS_MAP = 0.06
RADIUS_REFINE = 0.06
RADIUS_REFINE_CHOSEN = 0.3  # a halo around the plan (0.18)


# the chosen plan's sub-scores (series/plan/*): one distinct colour each
SUB_SCORE_COLORS = {
    "total": (255, 215, 0),
    "no_collision": (240, 70, 70),
    "drivable": (120, 140, 255),
    "direction": (190, 120, 255),
    "progress": (80, 220, 160),
    "ttc": (255, 150, 60),
    "comfort": (200, 200, 200),
}


def short_label(agent_id: str) -> str:
    """A label that does not cover the scene: UUIDs and hex tokens (AV2, nuScenes) -> their first 6
    characters, other ids over 14 characters -> 12 and an ellipsis; the full id is in the hover values."""
    s = str(agent_id)
    if len(s) >= 12 and all(c in "0123456789abcdefABCDEF-" for c in s):
        return s[:6]
    return s if len(s) <= 14 else s[:12] + "\u2026"


def anchor_color(k: int, alpha: int = 255) -> tuple[int, int, int, int]:
    return (*ANCHOR_PALETTE[k % len(ANCHOR_PALETTE)], alpha)


def score_color(score: float) -> tuple[int, int, int, int]:
    """Red (0) -> yellow (0.5) -> green (1) for a score in [0, 1]; grey for NaN (dropped)."""
    if score != score:  # NaN
        return COLOR_DROPPED
    s = min(max(float(score), 0.0), 1.0)
    r = int(255 * min(1.0, 2 * (1 - s)))
    g = int(255 * min(1.0, 2 * s))
    return (r, g, 40, 255)
