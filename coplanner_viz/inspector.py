"""The scenario inspector: a scenario's map, tracks and validation warnings, without planning."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import rerun as rr
import shapely

from core.datatypes import AgentType, Scene

from . import entities as E
from .logging import box_strips, log_agents, log_lights, log_scene


def scene_warnings(scene: Scene) -> list[str]:
    """Cheap plausibility checks of a loaded scenario (the loader already rejected invalid files)."""
    out = []
    start = scene.start_frame
    if scene.num_ticks < 150:
        out.append(f"log supports {scene.num_ticks} ticks (< 150 = 15 s)")
    drivable = scene.map.drivable_union
    ego0 = scene.ego.track.xy[start]
    if not drivable.contains(shapely.Point(*ego0)):
        out.append(f"ego starts off the drivable area at ({ego0[0]:.1f}, {ego0[1]:.1f})")
    route_union = shapely.union_all([scene.map.lanes[i].polygon for i in scene.route])
    if route_union.distance(shapely.Point(*ego0)) > 2.0:
        out.append("ego starts more than 2 m away from its route lanes")
    for a in scene.agents:
        tr = a.track
        if not tr.valid[start]:
            continue
        if a.type.is_dynamic and a.type is AgentType.VEHICLE and not drivable.contains(shapely.Point(*tr.xy[start])):
            out.append(f"agent {a.id}: vehicle starts off the drivable area")
        ok = tr.valid[1:] & tr.valid[:-1]
        if ok.any():
            implied = np.hypot(*np.diff(tr.xy, axis=0).T) / scene.dt
            jump = np.abs(implied - tr.speed[1:])[ok]
            if jump.max() > 5.0:
                out.append(f"agent {a.id}: positions and velocities disagree by {jump.max():.1f} m/s")
        if tr.valid.sum() < 0.5 * tr.num_frames:
            out.append(f"agent {a.id}: valid in only {tr.valid.sum()} of {tr.num_frames} frames")
    return out


def log_inspection(rec: rr.RecordingStream, scene: Scene, warnings: Sequence[str] = ()) -> None:
    """A scenario without planning: static map and tracks, every object per ``frame``, metadata, warnings."""
    log_scene(rec, scene, {"start_frame": scene.start_frame}, series=False)
    everyone = [scene.ego, *scene.agents]
    strips = [a.track.xy[a.track.valid] for a in everyone]
    keep = [i for i, s in enumerate(strips) if len(s) >= 2]
    rec.log(
        E.TRACKS,
        rr.LineStrips2D(
            [strips[i] for i in keep],
            colors=[E.COLOR_EGO if i == 0 else E.COLOR_TRACK for i in keep],
            radii=0.1,
            draw_order=1.5,
        ),
        rr.AnyValues(id=[everyone[i].id for i in keep], type=[everyone[i].type.value for i in keep]),
        static=True,
    )
    rec.set_time(E.TL_FRAME, sequence=0)  # on the inspector's timeline, so the log view lists them
    for w in warnings:
        rec.log(E.VALIDATION, rr.TextLog(w, level=rr.TextLogLevel.WARN))
    for k, v in scene.metadata.get("assumed", {}).items():  # imported logs: what the source lacked
        rec.log(E.VALIDATION, rr.TextLog(f"assumed {k}: {v}", level=rr.TextLogLevel.INFO))
    imported = scene.metadata.get("import_warnings", [])
    for w in imported:  # at the frame where each starts (core.importers.validate)
        rec.set_time(E.TL_FRAME, sequence=int(w["frame"]))
        rec.log(E.VALIDATION, rr.TextLog(f"frame {w['frame']}: {w['text']}", level=rr.TextLogLevel.WARN))
    rec.set_time(E.TL_FRAME, sequence=0)
    if not warnings and not imported:
        rec.log(E.VALIDATION, rr.TextLog("no validation warnings", level=rr.TextLogLevel.INFO))
    ids = tuple(a.id for a in scene.agents)
    types = tuple(a.type for a in scene.agents)
    sizes = np.array([[a.length, a.width] for a in scene.agents]).reshape(-1, 2)
    spec = scene.ego_spec
    for f in range(scene.num_frames):
        rec.set_time(E.TL_FRAME, sequence=f)
        log_lights(rec, scene, scene.light_states(f))
        if ids:
            log_agents(
                rec,
                ids,
                types,
                sizes,
                np.stack([a.track.xy[f] for a in scene.agents]),
                np.array([a.track.heading[f] for a in scene.agents]),
                np.stack([a.track.velocity[f] for a in scene.agents]),
                np.array([a.track.valid[f] for a in scene.agents]),
            )
        e = scene.ego.track
        rec.log(
            E.EGO_BOX,
            rr.LineStrips2D(
                box_strips(e.xy[f][None], e.heading[f : f + 1], spec.length, spec.width), colors=E.COLOR_EGO, radii=0.15
            ),
        )
    rec.disable_timeline(E.TL_FRAME)
