"""Outcome-labelled decisions: how they are recorded in Scene.metadata and how a future is classified.

A decision stores, for both outcomes, reference positions of the deciding agent every
``REF_STEP`` frames from its decision frame. ``classify_outcome`` projects a candidate future
(e.g. a model sample) onto the segment between the two references at the frame where they are
furthest apart (within the future's span): near the first outcome's reference or near the second's.

Why the peak frame and not a vote over all frames where the references are apart (the rule until
2026-12-18, ``vote="median"``): when the decision's timing is hidden at the observed frame (lead_brake:
the lead brakes 0.5-3 s after the start, nothing in the history says when), a faithful sample brakes at
another time than the log. Early on it is still near "keep", so a median over all frames calls a later
brake "keep"; at the peak frame it has braked too and sits near "brake". ``experiments/classifier_floor.py``
measures it: a model that knows the probability exactly and draws the hidden fields (the lead_brake's
brake time and strength) from the family's own distribution scores MAE 0.120 on lead_brake under the median
rule and 0.017 under the peak rule (the other families: 0.000 under both; their decision time is either
observable or does not move the vote).
"""

from __future__ import annotations

import numpy as np

from ..datatypes import Scene, Track

REF_STEP = 5  # [frames] spacing of the stored reference positions
REF_HORIZON = 80  # [frames] references cover 8 s after the decision frame
SEPARATION_MIN = 1.5  # [m] frames where the two references are closer than this do not vote
VOTES = ("peak", "median")  # classify_outcome's rules: the peak-separation frame, or the median over frames
DIFFER_TOL = 1e-3  # [m] positions closer than this count as identical


def sigmoid(x: float) -> float:
    return float(1.0 / (1.0 + np.exp(-x)))


def first_difference(a: Track, b: Track) -> int:
    """First frame at which two tracks' positions differ (len if never)."""
    diff = np.abs(a.xy - b.xy).max(1) > DIFFER_TOL
    return int(np.argmax(diff)) if diff.any() else len(diff)


def make_decision(
    agent_id: str,
    kind: str,
    outcomes: tuple[str, str],
    p_first: float,
    outcome: str,
    tracks: dict[str, Track],
    features: dict[str, float],
) -> dict:
    """The metadata record of one decision; tracks holds the agent's track under each outcome."""
    a, b = tracks[outcomes[0]], tracks[outcomes[1]]
    frame = first_difference(a, b)
    frames = list(range(frame, min(a.num_frames, frame + REF_HORIZON + 1), REF_STEP))
    return {
        "agent_id": agent_id,
        "kind": kind,
        "outcomes": list(outcomes),
        "probability": {outcomes[0]: round(p_first, 4), outcomes[1]: round(1.0 - round(p_first, 4), 4)},
        "outcome": outcome,
        "decision_frame": frame,
        "features": {k: round(float(v), 3) for k, v in features.items()},
        "reference_frames": frames,
        "reference_xy": {o: np.round(tracks[o].xy[frames], 2).tolist() for o in outcomes},
    }


def classify_outcome(scene: Scene, decision: dict, agent_xy: np.ndarray, frame: int, vote: str = "peak") -> str | None:
    """Which of decision["outcomes"] the future agent_xy (T, 2) at frames frame+1..frame+T shows.

    vote="peak": its position at the reference frame where the two outcomes are furthest apart, projected
    onto the segment between them (below halfway: the first outcome); vote="median": the median of that
    projection over every frame where they are at least SEPARATION_MIN apart (the earlier rule).
    None when the future does not reach a frame where the two outcomes are SEPARATION_MIN apart,
    or when it has no finite positions there.
    """
    v = outcome_position(decision, agent_xy, frame, vote)
    if v is None:
        return None
    outcomes = decision["outcomes"]
    return outcomes[0] if v < 0.5 else outcomes[1]


def outcome_position(decision: dict, agent_xy: np.ndarray, frame: int, vote: str = "peak") -> float | None:
    """Where the future agent_xy lies between the decision's two outcomes, by ``classify_outcome``'s rule:
    0 on the first outcome's reference track, 1 on the second's (unclipped; a blend of the two reads ~0.5).
    None where ``classify_outcome`` gives None."""
    if vote not in VOTES:
        raise ValueError(f"unknown vote {vote!r} (allowed: {', '.join(VOTES)})")
    agent_xy = np.asarray(agent_xy, float).reshape(-1, 2)
    outcomes = decision["outcomes"]
    ref_a = np.asarray(decision["reference_xy"][outcomes[0]], float)
    ref_b = np.asarray(decision["reference_xy"][outcomes[1]], float)
    votes, seps = [], []
    for i, f in enumerate(decision["reference_frames"]):
        k = f - frame - 1
        if k < 0 or k >= len(agent_xy) or not np.isfinite(agent_xy[k]).all():
            continue
        ab = ref_b[i] - ref_a[i]
        sep2 = float(ab @ ab)
        if sep2 < SEPARATION_MIN**2:
            continue
        votes.append(float((agent_xy[k] - ref_a[i]) @ ab) / sep2)  # 0 at outcome a, 1 at outcome b
        seps.append(sep2)
    if not votes:
        return None
    return votes[int(np.argmax(seps))] if vote == "peak" else float(np.median(votes))
