"""What-if re-plan: plan the current tick's state again with other knobs, beside the run's own plan.

The panel's "re-plan this tick" with changed knobs calls ``what_if``: a fresh planner built from the
new knobs plans the simulation's current observation once. The run itself does not move: its
simulation, planner and recording stay as they were (no tick advances, the original plan of the tick
stays logged). The alternative goes to ``world/whatif/*`` and ``scores/whatif`` at the same tick, and a
decision-log line names the knobs that differ and what the alternative chose. "reset" still starts a
new run with the knobs.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import rerun as rr

from core.datatypes import PlanResult
from core.planners import make_planner as core_make_planner
from core.records import TickRecord

from . import entities as E
from .logging import set_tick
from .report import scores_markdown


def knob_diff(base, new) -> str:
    """e.g. "K=5 strategy=direct": the knobs of ``new`` that differ from ``base`` (panel.Knobs)."""
    a, b = asdict(base), asdict(new)
    return " ".join(f"{k}={b[k]}" for k in b if b[k] != a.get(k)) or "same knobs"


def what_if(session, knobs, make_planner=None) -> PlanResult:
    """Plan the session's current tick with ``knobs`` (a panel.Knobs) and log it beside the run's plan."""
    make = make_planner or session.make_planner or core_make_planner
    with session.lock:
        sim = session.sim
        if sim.done:
            raise RuntimeError("the run has ended: reset to start a new one")
        planner = make(knobs.planner, **knobs.planner_kwargs())
        planner.reset(session.scene)
        obs = sim.observation()
        plan = planner.plan(obs)
        log_what_if(session.rec, sim.tick, plan, knob_diff(session.knobs, knobs))
        session.observer.whatif_tick = sim.tick  # cleared when the run moves on
        session.rec.flush()
    return plan


def log_what_if(rec: rr.RecordingStream, tick: int, plan: PlanResult, label: str) -> None:
    """The alternative plan (dashed-looking white strip over the run's gold one), its candidates, scores, and a log line."""
    set_tick(rec, tick)
    traj = np.asarray(plan.trajectory, float)[:, :2]
    record = plan.info.get("record") if isinstance(plan.info, dict) else None
    color = E.COLOR_EMERGENCY if plan.emergency_brake else E.COLOR_WHATIF
    rec.log(
        E.WHATIF_PLAN,
        rr.LineStrips2D(
            [traj], colors=color, radii=0.12, labels=[f"what-if: {label}"], show_labels=True, draw_order=10.5
        ),  # fmt: skip
        rr.AnyValues(knobs=[label], emergency_brake=[bool(plan.emergency_brake)], reason=[plan.reason or ""]),
    )
    line = f"tick {tick}: WHAT-IF ({label}): "
    if isinstance(record, TickRecord):
        rec.log(E.WHATIF_SCORES, rr.TextDocument(f"**what-if** ({label})\n\n" + scores_markdown(record),
                                                 media_type=rr.MediaType.MARKDOWN))  # fmt: skip
        if record.chosen is not None:
            k, n = record.chosen
            line += f"chose group {k} candidate {n} ({float(np.asarray(record.aggregate, float)[k, n]):.2f})"
        cand = np.asarray(record.candidates, float) if record.candidates is not None else np.zeros(0)
        if cand.ndim == 4 and cand.size:
            strips = [c[:, :2] for c in cand.reshape(-1, *cand.shape[2:]) if np.isfinite(c[:, :2]).all()]
            rec.log(E.WHATIF_CANDIDATES, rr.LineStrips2D(strips, colors=(*E.COLOR_WHATIF[:3], 90), radii=0.06,
                                                          draw_order=6.4))  # fmt: skip
    if plan.emergency_brake:
        line += f" EMERGENCY BRAKE: {plan.reason or 'no reason given'}"
    elif plan.reason:
        line += f" {plan.reason}"
    rec.log(E.DECISIONS, rr.TextLog(line.rstrip(": "), level=rr.TextLogLevel.INFO))
