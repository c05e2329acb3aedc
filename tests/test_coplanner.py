"""CoPlanner pipeline on the shipped generator: shared anchors, emergency brake, choice = candidate, seeds."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from core.coplanner import CoPlanner, CoPlannerConfig
from core.datatypes import DT, Agent, AgentType
from core.scorer import score_against_futures
from core.simulator import SimConfig, Simulation
from tests.scene_builders import const_track, straight_road_scene

CHECKPOINT = Path(__file__).resolve().parents[1] / "core" / "checkpoints" / "G_full.safetensors"


@pytest.fixture(scope="module")
def gen():
    if not CHECKPOINT.exists():
        pytest.skip("no shipped generator checkpoint in core/checkpoints/")
    from core.generator import Generator

    return Generator.load()


def _scene():
    return straight_road_scene(ego_speed=10.0, agents=(("lead", 40.0, 0.0, 8.0), ("side", 5.0, 3.6, 10.0)))


def _plan(gen, scene, **cfg):
    planner = CoPlanner(CoPlannerConfig(**cfg), gen)
    sim = Simulation(scene, planner, SimConfig(ticks=3))
    return sim, sim.plan()


@pytest.mark.parametrize("strategy", ["pivot", "direct"])
def test_candidates_of_a_group_share_the_anchor_up_to_tb(gen, strategy):
    _, res = _plan(gen, _scene(), strategy=strategy)
    rec = res.info["record"]
    assert not rec.emergency_brake, rec.reason
    tb = rec.config["tb"]
    n_tb = int(round(tb / DT))
    for k in np.flatnonzero(rec.kept):
        for n in range(rec.branches.shape[1]):
            # all generated agents, ego included, are the anchor's on [0, t_b]
            np.testing.assert_allclose(rec.branches[k, n, :, : n_tb + 1], rec.anchors[k], atol=1e-4)


def test_record_shapes(gen):
    _, res = _plan(gen, _scene(), K=2, N=4, tb=3.0)
    rec = res.info["record"]
    a = gen.num_agents
    assert rec.anchors.shape == (2, a, 31, 3)
    assert rec.branches.shape == (2, 4, a, 81, 3)
    assert rec.candidates.shape == (2, 4, 81, 11)
    assert rec.aggregate.shape == (2, 4)


def test_recorded_denoising_steps_convert_on_demand_and_only_the_latest_tick_keeps_them(gen):
    """x_t / x0 are the world poses of the final sample (the last x0 is the anchors' own); ``denoise_xy`` gives
    the same xy at the frames and agents asked for; the planner's history drops older ticks' steps."""
    from core.records import denoise_xy

    sim, res = _plan(gen, _scene(), record_denoising=True)
    rec = res.info["record"]
    shared = [st for st in rec.denoise if st.stage == "shared"]
    assert [st.step for st in shared] == list(range(len(shared))) and shared[-1].sigma == 0.0
    tb = rec.anchors.shape[2] - 1
    np.testing.assert_allclose(shared[-1].x0[:, :, :tb], rec.anchors[:, :, 1:], atol=1e-3)
    frames, agents = np.array([0, 5, tb - 1]), np.array([0, 1])
    xy = denoise_xy(shared, "x_t", agents, frames)  # (S, K, 2, 3, 2)
    full = np.stack([st.x_t for st in shared])
    np.testing.assert_array_equal(xy, full[:, :, agents][:, :, :, frames, :2])
    agents, frames = np.array([1, 0]), np.array([tb - 1, 3, 3])  # out of order, repeated: still a plain gather
    both = denoise_xy(shared, "both", agents, frames)
    np.testing.assert_array_equal(both[1], np.stack([st.x0 for st in shared])[:, :, agents][:, :, :, frames, :2])
    with pytest.raises(ValueError, match="which"):
        denoise_xy(shared, "x1", agents, frames)
    A, T = shared[0].samples[0].shape[1:3]
    for bad in ({"agents": [0, A]}, {"frames": [T]}, {"frames": [-1]}):  # the kernel does not check bounds itself
        with pytest.raises(IndexError, match="out of range"):
            denoise_xy(shared, "x0", bad.get("agents", [0]), bad.get("frames", [0]))
    while len(sim.planner._history) < 2:
        sim.step()
    first, second = sim.planner._history[-2:]
    assert first.denoise == () and len(second.denoise) == len(rec.denoise)
    assert len(rec.denoise) > 0  # the record handed out keeps its steps


def test_chosen_plan_is_a_candidate_and_its_score_matches_a_rescore(gen):
    sim, res = _plan(gen, _scene())
    rec = res.info["record"]
    k, n = rec.chosen
    np.testing.assert_allclose(res.trajectory, rec.candidates[k, n, :, :3])
    obs = sim.observation()
    planner = sim.planner
    futures = [
        planner._explicit_forecast(obs, rec.branches[k, j], planner.generator.build_features(obs)) for j in range(3)
    ]
    from core.scorer import ScoringContext

    again = score_against_futures(
        rec.candidates[k], futures, ScoringContext.from_observation(obs, planner._centerline), 80
    )
    np.testing.assert_allclose(again.total, rec.scores[k].total)
    assert rec.aggregate[k, n] == pytest.approx(again.total[n].mean())
    assert rec.aggregate[k, n] == pytest.approx(np.nanmax(rec.aggregate))
    for name in ("no_collision", "drivable", "direction", "progress", "ttc", "comfort", "total"):
        v = np.asarray(getattr(rec.scores[k], name), float)
        assert ((v >= 0) & (v <= 1)).all()


def test_the_cv_forecast_is_built_once_per_observation(gen):
    """Every explicit forecast of a tick shares one CV forecast; a new observation gets its own."""
    sim, _ = _plan(gen, _scene())
    obs, planner = sim.observation(), sim.planner
    a = planner._cv(obs, 81)
    assert planner._cv(obs, 81) is a and planner._cv(obs, 41).num_frames == 41
    b = planner._cv(sim.observation(), 81)
    assert b is not a and b.ids == a.ids
    np.testing.assert_array_equal(b.poses, a.poses)


def test_refine_output_is_its_chosen_candidate_and_includes_centreline_proposals(gen):
    _, res = _plan(gen, _scene(), refine=True)
    rec = res.info["record"]
    ref = rec.refined
    k, n = rec.chosen
    np.testing.assert_allclose(ref.candidates[0], rec.candidates[k, n, :, :3])  # the CoPlanner plan competes first
    # the output is the chosen candidate itself (the reference its score was tracked from), not its tracked poses
    np.testing.assert_allclose(res.trajectory, ref.candidates[ref.chosen])
    assert sum(label.startswith("centerline") for label in ref.labels) == 15
    assert ref.scores.total.shape == (len(ref.labels), 3) and ref.observed_scores.total.shape == (len(ref.labels),)
    both = np.concatenate([ref.scores.total, ref.observed_scores.total[:, None]], 1)
    np.testing.assert_allclose(ref.aggregate, both.mean(1))  # mean over 3 generated futures + the observed one
    assert ref.aggregate[ref.chosen] == pytest.approx(ref.aggregate.max())
    # both knobs off: only the plan's own speed variants, scored on the generated futures alone
    _, res2 = _plan(gen, _scene(), refine=True, refine_centerline=False, refine_observed=False)
    r2 = res2.info["record"].refined
    assert len(r2.labels) == 6 and r2.observed_scores is None


def test_identical_seeds_give_identical_plans(gen):
    a = _plan(gen, _scene(), seed=7)[1].trajectory
    b = _plan(gen, _scene(), seed=7)[1].trajectory
    c = _plan(gen, _scene(), seed=8)[1].trajectory
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def _wall_scene():
    """Stopped cars 0.5 m ahead of the bumper (10 m/s) across the road: nothing can avoid an at-fault hit."""
    scene = _scene()
    x_wall = -20.0 + 2.0 * 10.0 + 2.588 + 0.5 + 2.4
    walls = tuple(
        Agent(f"car{i}", AgentType.VEHICLE, 4.8, 2.0, const_track(x_wall, y, 0.0, scene.num_frames))
        for i, y in enumerate((-1.2, 1.2, 3.6, 6.0))
    )
    return replace(scene, agents=walls)


def test_emergency_brake_when_every_segment_collides(gen):
    _, res = _plan(gen, _wall_scene())
    rec = res.info["record"]
    assert res.emergency_brake and rec.emergency_brake
    assert "scores 0" in rec.reason
    assert (rec.prefilter.total == 0).all()
    v = np.diff(res.trajectory[:, 0]) / DT
    assert (np.diff(v) <= 1e-9).all()  # monotone deceleration to a stop


def test_non_finite_model_output_brakes_instead_of_crashing(gen, monkeypatch):
    model = gen.shared
    original = model.forward

    def broken(*args, **kwargs):
        return original(*args, **kwargs) * torch.tensor(float("nan"))

    monkeypatch.setattr(model, "forward", broken)
    _, res = _plan(gen, _scene())
    assert res.emergency_brake
    assert "non-finite" in res.reason
    assert np.isfinite(res.trajectory).all()


def test_refine_replaces_the_brake_when_a_proposal_is_executable(gen, monkeypatch):
    # force Step A to reject every anchor on a clear road: without refine the ego brakes; with refine,
    # PDM-Closed's proposals scored against the observed world compete with the brake and win
    def reject_all(self, t, anchors):
        res = score_against_futures(
            np.repeat(t.obs.ego_state[None, None], anchors.shape[2], 1),
            [self._explicit_forecast(t.obs, anchors[0], t.feats)],
            t.sctx,
        )
        return res, np.zeros(len(anchors), bool)

    monkeypatch.setattr(CoPlanner, "_prefilter", reject_all)
    scene = straight_road_scene(ego_speed=10.0)
    _, braked = _plan(gen, scene)
    assert braked.emergency_brake and braked.info["record"].refined is None
    _, res = _plan(gen, scene, refine=True)
    rec = res.info["record"]
    assert not res.emergency_brake and not rec.emergency_brake
    assert rec.refined.labels[0] == "emergency brake" and rec.refined.chosen != 0
    assert "the refine replaced the brake" in rec.reason
    np.testing.assert_allclose(res.trajectory, rec.refined.candidates[rec.refined.chosen])
    assert res.trajectory[-1, 0] - res.trajectory[0, 0] > braked.trajectory[-1, 0] - braked.trajectory[0, 0] + 20.0


def test_refine_keeps_the_brake_when_every_proposal_collides(gen):
    _, res = _plan(gen, _wall_scene(), refine=True)
    rec = res.info["record"]
    assert res.emergency_brake and rec.refined is not None and rec.refined.chosen == 0
    assert "scores 0" in rec.reason and "replaced" not in rec.reason


def test_generated_headings_follow_the_generated_paths_in_turns(gen):
    """The decoded heading of every generated box points along its own path where that path turns (the
    2026-12-15 decoding bug, heading_scale applied on decode only, gave a median error of 41 degrees)."""
    from core.families import generate_scene
    from core.features import build_training_clip
    from core.geometry import wrap_angle

    errors = []
    for family, seed in (("unprotected_left", 5), ("unprotected_left", 1000001), ("signalised_intersection", 3)):
        scene = generate_scene(family, seed)
        feats = build_training_clip(scene, scene.start_frame, gen.feature_config).features
        x = gen.sample_full(gen.encode(feats), None, 16, 40, 10, "regular", generator=torch.Generator().manual_seed(0))
        poses = gen.to_world(x[0], feats)[:, feats.gen_mask[0].numpy()]  # (S, A, T, 3)
        step = np.diff(poses[..., :2], axis=-2)  # (S, A, T-1, 2)
        travel = np.arctan2(step[..., 1], step[..., 0])
        turning = (np.linalg.norm(step, axis=-1) > 0.3) & (np.abs(wrap_angle(travel - travel[..., :1])) > 0.3)
        errors.append(np.abs(wrap_angle(poses[..., 1:, 2] - travel))[turning])
    e = np.degrees(np.concatenate(errors))
    assert e.size > 200  # the scenes do turn
    assert np.median(e) < 12.0, np.median(e)


def test_continuity_removes_the_step_at_tb_and_keeps_the_anchor(gen):
    """G_full's continuation follows its own estimate of the anchor; with continuity the branches start
    where their anchor ends (measured on 24 val scenes: 0.20 m -> 0.02 m median second difference at t_b)."""
    from core.families import generate_scene
    from core.features import build_training_clip

    scene = generate_scene("merge", 1000001)
    feats = build_training_clip(scene, scene.start_frame, gen.feature_config).features
    ctx, m = gen.encode(feats), feats.gen_mask[0].numpy()
    anchors = gen.sample_shared(ctx, 3, 40, 10, generator=torch.Generator().manual_seed(1))
    kink = {}
    for on in (False, True):
        x = gen.sample_full(ctx, anchors, 3, 40, 10, "pivot", generator=torch.Generator().manual_seed(2), continuity=on)
        assert torch.equal(x[:, :, :, :40], anchors[:, None].expand(-1, 3, -1, -1, -1))
        w = gen.to_world(x.flatten(0, 1), feats)[:, m, :, :2]  # (S, A, T, 2)
        kink[on] = np.linalg.norm(w[:, :, 40] - 2 * w[:, :, 39] + w[:, :, 38], axis=-1).mean()
    assert kink[True] < 0.5 * kink[False], kink


def test_withholding_the_anchor_from_the_conditioning_leaves_only_the_overwrite(gen):
    """condition=False: G_full sees no known frames (as in training with the conditioning dropped), so its
    branches differ from the conditioned ones, while the strategy's overwrite still keeps the anchor exact."""
    from core.families import generate_scene
    from core.features import build_training_clip

    scene = generate_scene("cut_in", 1000002)
    feats = build_training_clip(scene, scene.start_frame, gen.feature_config).features
    ctx = gen.encode(feats)
    anchors = gen.sample_shared(ctx, 2, 40, 10, generator=torch.Generator().manual_seed(1))
    out = {
        c: gen.sample_full(ctx, anchors, 2, 40, 10, "pivot", generator=torch.Generator().manual_seed(2), condition=c)
        for c in (True, False)
    }
    for x in out.values():
        assert torch.equal(x[:, :, :, :40], anchors[:, None].expand(-1, 2, -1, -1, -1))
    assert (out[True][..., 40:, :] - out[False][..., 40:, :]).abs().max() > 0.05
