"""Behaviour fingerprint of the planners for refactors: closed-loop outputs that must stay bitwise equal.

    python experiments/bitwise_check.py save /tmp/ref.npz      # on the untouched code
    python experiments/bitwise_check.py check /tmp/ref.npz     # after the change: "N / N arrays identical"

The fixed set: 3 families x strategies pivot / direct / regular x NR / R x refine off / on (a few ticks
each), the single-stage diffusion baseline with and without refine, PDM-Closed, the emergency-brake
poses, and the debugger's headless recording of scenarios/merge.json (every tick's record, and the
recording's logged data without its wall-clock columns). Arrays: ego states, agents, plans, every
TickRecord array (anchors, kept, branches, candidates, aggregate, chosen, sub-scores, refine result).
"""

from __future__ import annotations

import json
import re
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
FAMILIES = ("merge", "cut_in", "unprotected_left")
TICKS = 3


def _record_arrays(prefix: str, rec, out: dict) -> None:
    """Every array a TickRecord holds, under prefix."""
    for name in ("anchors", "kept", "branches", "candidates", "aggregate", "plan"):
        out[f"{prefix}/{name}"] = np.asarray(getattr(rec, name))
    out[f"{prefix}/chosen"] = np.asarray(rec.chosen if rec.chosen is not None else (-1, -1))
    out[f"{prefix}/brake"] = np.asarray([rec.emergency_brake])
    out[f"{prefix}/reason"] = np.asarray(rec.reason)
    out[f"{prefix}/config"] = np.asarray(json.dumps(rec.config, sort_keys=True, default=str))
    if rec.prefilter is not None:
        out[f"{prefix}/prefilter"] = np.asarray(rec.prefilter.total)
    for k, s in enumerate(rec.scores):
        if s is not None:
            for field, value in s.__dict__.items():
                if isinstance(value, np.ndarray):
                    out[f"{prefix}/scores{k}/{field}"] = value
    if rec.refined is not None:
        out[f"{prefix}/refined/candidates"] = np.asarray(rec.refined.candidates)
        out[f"{prefix}/refined/chosen"] = np.asarray(rec.refined.chosen)
        out[f"{prefix}/refined/labels"] = np.asarray(list(rec.refined.labels))
    for i, d in enumerate(rec.denoise):
        out[f"{prefix}/denoise{i}/x0"] = d.x0
        out[f"{prefix}/denoise{i}/x_t"] = d.x_t
        out[f"{prefix}/denoise{i}/meta"] = np.asarray(
            [d.stage, d.step, d.num_steps, d.h, d.sigma], dtype=object
        ).astype(str)


def _log_arrays(prefix: str, log, out: dict) -> None:
    out[f"{prefix}/ego_states"] = log.ego_states
    out[f"{prefix}/agents_xy"] = log.agents.xy
    out[f"{prefix}/plans"] = np.stack(log.plans)


def episodes(out: dict) -> None:
    from core.families import generate_scene, split_items
    from core.planners import make_planner
    from core.simulator import SimConfig, SimObserver, Simulation

    seeds = dict(split_items("val"))
    runs = []
    for family in FAMILIES:
        for strategy in ("pivot", "direct", "regular"):
            for mode in ("nr", "r"):
                for refine in (False, True):
                    name = "coplanner-refine" if refine else "coplanner"
                    runs.append((family, name, mode, {"strategy": strategy}))
    for refine in (False, True):
        runs.append(("merge", "diffusion", "nr", {"refine": refine}))
    runs.append(("cut_in", "pdm-closed", "r", {}))
    runs.append(("merge", "coplanner", "nr", {"guidance": 1.0, "aggregator": "cvar", "continuity": True}))
    for refine in (False, True):  # a car parked across the ego's path: every anchor collides, so it brakes
        runs.append(("blocked", "coplanner-refine" if refine else "coplanner", "nr", {}))

    class Records(SimObserver):
        def __init__(self):
            self.records = []

        def on_plan(self, sim, tick, obs, plan, wall_s):
            self.records.append(plan.info.get("record"))

    for family, name, mode, knobs in runs:
        scene = _blocked(generate_scene("merge", seeds["merge"])) if family == "blocked" else None
        scene = scene or generate_scene(family, seeds[family])
        planner = make_planner(name, **knobs)
        obs = Records()
        sim = Simulation(scene, planner, SimConfig(mode=mode, ticks=TICKS), observers=[obs])
        log = sim.run()
        key = f"{family}/{name}/{mode}/" + ",".join(f"{k}={v}" for k, v in sorted(knobs.items()))
        _log_arrays(key, log, out)
        for t, rec in enumerate(obs.records):
            if rec is not None:
                _record_arrays(f"{key}/t{t}", rec, out)
        print(key, flush=True)


def _blocked(scene):
    """The scene with its first agent parked 7 m ahead of the ego (box centre), for the emergency brake."""
    from dataclasses import replace

    from core.datatypes import Track

    f0, ego = scene.start_frame, scene.ego.track
    h = float(ego.heading[f0])
    xy = ego.xy[f0] + 7.0 * np.array([np.cos(h), np.sin(h)])
    n = ego.num_frames
    track = Track(np.tile(xy, (n, 1)), np.full(n, h), np.zeros((n, 2)), np.ones(n, bool))
    agents = (replace(scene.agents[0], track=track), *scene.agents[1:])
    return replace(scene, agents=agents)


def brakes(out: dict) -> None:
    from core.brake import brake_poses, constant_speed_distances, stop_distances
    from core.pdm_closed import Path as PPath
    from core.pdm_closed import emergency_brake_speed

    line = np.stack([np.linspace(0, 80, 81), 0.05 * np.linspace(0, 80, 81) ** 1.5], -1)
    path = PPath.from_polyline(line, 0.5)
    for i, (vx, ax, y) in enumerate(((8.0, 0.0, 0.3), (0.1, -1.0, 0.0), (12.0, 1.0, 3.0))):
        st = np.zeros(11)
        st[1], st[3], st[5] = y, vx, ax
        out[f"brake/{i}/coplanner"] = brake_poses(st, stop_distances(vx, 4.0))
        out[f"brake/{i}/coplanner_path"] = brake_poses(st, stop_distances(vx, 4.0), path=path)
        out[f"brake/{i}/pdm"] = brake_poses(st, constant_speed_distances(emergency_brake_speed(st)))


def recording(out: dict) -> None:
    """The debugger's headless recording of merge (denoising on), through the CLI."""
    import rerun as rr

    from coplanner_viz.__main__ import main
    from core.coplanner import CoPlanner

    records, plan = [], CoPlanner.plan

    def recorded(self, obs):
        result = plan(self, obs)
        records.append(result.info["record"])
        return result

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "merge.rrd"
        CoPlanner.plan = recorded
        try:
            argv = ["run", str(ROOT / "scenarios/merge.json"), "--headless", "--ticks", str(TICKS), "--save", str(path)]
            assert main(argv) == 0
        finally:
            CoPlanner.plan = plan
        for t, rec in enumerate(records):
            _record_arrays(f"rrd/t{t}", rec, out)
        # the recording's logged data, without wall-clock columns (log_time, row ids)
        rows = {}  # per entity and column, its rows (the chunking varies from run to run: compare rows)
        for chunk in rr.chunk.RrdReader(str(path)).stream().to_chunks():
            if "/series/timing/" in str(chunk.entity_path):
                continue  # wall-clock figures
            batch = chunk.to_record_batch()
            cols = [c for c in batch.schema.names if not ("log_time" in c or "RowId" in c or "start_time" in c)]
            for col in cols:
                key = f"rrd/data/{chunk.entity_path}/{col}"
                values = [json.dumps(v, default=str) for v in batch.column(col).to_pylist()]
                rows.setdefault(key, []).extend(re.sub(r"\d+ ms", "_ ms", v) for v in values)  # timings
        for key, parts in rows.items():
            out[key] = np.asarray(sorted(parts))


def collect() -> dict:
    torch.set_num_threads(1)
    out: dict = {}
    episodes(out)
    brakes(out)
    recording(out)
    return {k: _plain(np.asarray(v)) for k, v in out.items()}


def _plain(a: np.ndarray) -> np.ndarray:
    """Object arrays (e.g. ragged labels) as their JSON text, so the file loads without pickle."""
    return np.asarray(json.dumps(a.tolist(), default=str)) if a.dtype == object else a


def main() -> int:
    action, path = sys.argv[1], sys.argv[2]
    out = collect()
    if action == "save":
        np.savez_compressed(path, **out)
        print(f"saved {len(out)} arrays to {path}")
        return 0
    ref = np.load(path, allow_pickle=False)
    names = sorted(set(ref.files) | set(out))
    same = [n for n in names if n in ref.files and n in out and _equal(ref[n], np.asarray(out[n]))]
    for n in names:
        if n not in same:
            print("DIFFERS:", n, "(missing)" if n not in ref.files or n not in out else "")
    print(f"{len(same)} / {len(names)} arrays identical")
    return 0 if len(same) == len(names) else 1


def _equal(a: np.ndarray, b: np.ndarray) -> bool:
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype.kind == "f":
        return a.tobytes() == b.tobytes()  # bitwise, NaN patterns included
    return bool(np.array_equal(a, b))


if __name__ == "__main__":
    sys.exit(main())
