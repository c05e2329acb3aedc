"""The training data: clips drawn from the procedural families, cached as safetensors, batched; the
mixture target's other outcome."""

from __future__ import annotations

import multiprocessing as mp
import zlib
from dataclasses import dataclass, replace

import numpy as np
import torch
from safetensors.numpy import load_file, save_file
from tqdm import tqdm

from .. import families
from ..atomic import atomic_path
from ..errors import ConfigError
from ..families import FAMILIES
from ..features import Features, build_training_clip
from ..observation import ego_states_from_log
from .config import CACHE_DIR, FEATURE_KEYS, HALF_KEYS, DataSpec, TrainConfig

# ----------------------------------------------------------------------------- data


def clip_frames(scene, n: int, spec: DataSpec, rng: np.random.Generator) -> list[int]:
    """n clip frames for one scene: the start frame, then mostly before the first decision
    (``spec.frames == "start"``), or all uniform over the closed-loop range (``"uniform"``)."""
    F = scene.num_frames
    lo = max(scene.start_frame - spec.history_back, 0)
    hi = F - 1 - 80
    if spec.frames == "uniform":
        return [int(f) for f in rng.integers(lo, max(F - 41, lo) + 1, size=n)]
    decs = [d.get("decision_frame") for d in scene.metadata.get("decisions", []) if d.get("decision_frame") is not None]
    dec = int(min(decs)) if decs else hi
    frames = [min(scene.start_frame, hi)]
    for _ in range(n - 1):
        u = rng.random()
        if u < spec.before_decision:
            frames.append(int(rng.integers(lo, max(min(dec, hi), lo) + 1)))
        elif u < spec.before_decision + spec.late:
            frames.append(int(rng.integers(hi, max(F - 41, hi) + 1)))
        else:
            frames.append(int(rng.integers(lo, hi + 1)))
    return frames


def _scene_versions(fam, family: str, seed: int, spec: DataSpec) -> list[tuple[object, float]]:
    """(scene, probability of the outcome it shows) pairs: the logged scene with probability 1 ("logged"),
    or the scene under each outcome of its decision with that outcome's probability ("both")."""
    if spec.outcomes == "logged":
        return [(fam.generate_scene(family, seed), 1.0)]
    scenes = fam.generate_scene_outcomes(family, seed)
    probability = next(iter(scenes.values())).metadata["decisions"][0]["probability"]
    return [(s, float(probability[o])) for o, s in scenes.items()]


def _scene_clips(args) -> dict[str, np.ndarray]:
    family, seed, spec = args
    torch.set_num_threads(1)
    try:
        versions = _scene_versions(families, family, seed, spec)
    except Exception as err:  # noqa: BLE001 - a family that cannot build this seed is skipped (counted)
        return {"error": f"{family} {seed}: {err!r}"[:300]}
    rng = np.random.default_rng([spec.seed, seed, zlib.crc32(family.encode())])
    frames = clip_frames(versions[0][0], spec.clips_per_scene, spec, rng)
    extra = ("outcome_p",) if spec.outcomes == "both" else ()
    out: dict[str, list] = {k: [] for k in FEATURE_KEYS + ("target", "valid") + extra}
    ego_states = [ego_states_from_log(scene) for scene, _ in versions]
    for f in frames:  # "both": the clips of one frame are consecutive, one per outcome (see draw_clips)
        for (scene, prob), es in zip(versions, ego_states):
            clip = build_training_clip(scene, f, ego_states=es)
            for k in FEATURE_KEYS:
                out[k].append(getattr(clip.features, k)[0].numpy())
            out["target"].append(clip.target.numpy())
            out["valid"].append(clip.valid.numpy())
            if extra:
                out["outcome_p"].append(np.float32(prob))
    return {k: np.stack(v) for k, v in out.items()}


def draw_clips(
    data: dict[str, np.ndarray], rng: np.random.Generator, n: int, weights: np.ndarray | None = None
) -> np.ndarray:
    """n clip indices drawn uniformly; for "both"-outcome data (``outcome_p``, clips in consecutive pairs of
    one scene and frame) a pair is drawn uniformly and then one of its outcomes with its probability.

    ``weights``: one sampling weight per stored clip (``family_clip_weights``; a pair is drawn with its first
    clip's weight) instead of the uniform draw."""
    both = "outcome_p" in data
    units = len(data["target"]) // 2 if both else len(data["target"])
    if weights is None:
        unit = rng.integers(0, units, n)
    else:
        cdf = np.cumsum(weights[::2] if both else weights, dtype=np.float64)
        unit = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), units - 1)
    if not both:
        return unit
    return 2 * unit + (rng.random(n) >= data["outcome_p"][2 * unit])


def clip_families(data: dict[str, np.ndarray], spec: DataSpec, extra: tuple[tuple[str, int], ...] = ()) -> np.ndarray:
    """The family (its index in ``core.families.FAMILIES``) of every stored clip of a training cache.

    Read from the cache's layout: ``DataSpec.items`` (the split's families interleaved scene by scene), and each scene
    stores ``clips_per_scene`` frames (times its two outcomes for "both" data) as consecutive rows. ``extra``:
    (family, clips) blocks appended after the cache's rows (``append_extra_clips``), in order. A cache with
    skipped scenes has no such layout and is refused."""
    rows = spec.clips_per_scene * (2 if spec.outcomes == "both" else 1)
    failed = int(data["num_failed"][0]) if "num_failed" in data else 0
    main = len(data["target"]) - sum(n for _, n in extra)
    if failed or main != spec.num_scenes * rows:
        raise ConfigError(
            f"{spec.key()}: {main} clips where {spec.num_scenes} scenes x {rows} were expected "
            f"({failed} scenes failed to generate), so the clips' families are unknown; drop --family-weights and "
            "--visible-weights"
        )
    scene_family = np.array([FAMILIES.index(f) for f, _ in spec.items()])
    blocks = [np.repeat(scene_family, rows)] + [np.full(n, FAMILIES.index(f), dtype=np.int64) for f, n in extra]
    return np.concatenate(blocks)


def family_clip_weights(
    families: np.ndarray, weights: tuple[tuple[str, float], ...], where: np.ndarray | None = None
) -> np.ndarray:
    """Per clip, its family's weight in ``weights`` (1 for a family not named); with ``where`` (bool per
    clip), only on the clips where it is True (1 elsewhere)."""
    table = np.ones(len(FAMILIES))
    for name, w in weights:
        table[FAMILIES.index(name)] = w
    out = table[families]
    return out if where is None else np.where(where, out, 1.0)


def visible_decision_pairs(data: dict[str, np.ndarray], threshold: float = 0.1, chunk: int = 4096) -> np.ndarray:
    """Per stored clip of "both"-outcome data, whether its pair shows the deciding agent's two futures: some
    generated agent other than the ego differs between the two stored outcomes by more than ``threshold``
    model units rms over the frames valid in both. False where the deciding agent is not among the
    generated ones (e.g. an oncoming car beyond the feature radius), so the pair teaches no agent's
    decision. Both clips of a pair get the pair's flag."""
    target, valid = data["target"], data["valid"]  # (2P, A, T, D), (2P, A, T)
    out = np.zeros(len(target) // 2, dtype=bool)
    for s in range(0, len(out), chunk):
        a, b = target[2 * s : 2 * (s + chunk) : 2], target[2 * s + 1 : 2 * (s + chunk) : 2]
        v = valid[2 * s : 2 * (s + chunk) : 2] & valid[2 * s + 1 : 2 * (s + chunk) : 2]  # (p, A, T)
        sq = ((a.astype(np.float64) - b) ** 2).sum(-1) * v  # (p, A, T)
        rms = np.sqrt(sq.sum(-1) / np.maximum(v.sum(-1), 1))  # (p, A)
        out[s : s + chunk] = (rms[:, 1:] > threshold).any(1)
    return np.repeat(out, 2)


def parse_family_weights(text: str, option: str = "--family-weights") -> tuple[tuple[str, float], ...]:
    """``--family-weights`` "cut_in=2,narrow_passing=1.5" -> (("cut_in", 2.0), ("narrow_passing", 1.5)); ``option``
    names the option in the errors."""
    out = []
    for part in filter(None, (p.strip() for p in str(text).split(","))):
        name, eq, value = part.partition("=")
        name = name.strip()
        try:
            w = float(value) if eq else float("nan")
        except ValueError:
            w = float("nan")
        if name not in FAMILIES:
            raise ConfigError(f"{option}: {name!r} is not a family (one of {', '.join(FAMILIES)})")
        if not (np.isfinite(w) and w > 0):
            raise ConfigError(f"{option}: {part!r} needs a positive number after '=' (e.g. {name}=2)")
        if any(n == name for n, _ in out):
            raise ConfigError(f"{option}: {name!r} is named twice")
        out.append((name, w))
    return tuple(out)


def parse_extra_scenes(text: str) -> tuple[tuple[str, int], ...]:
    """``--extra-scenes`` "narrow_passing=16000" -> (("narrow_passing", 16000),)."""
    out = []
    for part in filter(None, (p.strip() for p in str(text).split(","))):
        name, eq, value = (x.strip() for x in part.partition("="))
        if name not in FAMILIES:
            raise ConfigError(f"--extra-scenes: {name!r} is not a family (one of {', '.join(FAMILIES)})")
        if not (eq and value.isdigit() and int(value) > 0):
            raise ConfigError(
                f"--extra-scenes: {part!r} needs a positive whole number of scenes after '=' (e.g. {name}=8000)"
            )
        if any(n == name for n, _ in out):
            raise ConfigError(f"--extra-scenes: {name!r} is named twice")
        out.append((name, int(value)))
    return tuple(out)


def extra_spec(spec: DataSpec, family: str, num_scenes: int) -> DataSpec:
    """The DataSpec of ``num_scenes`` more scenes of ``family`` for a main cache ``spec``: the same clip
    scheme, the family's seeds after the ones the main cache's interleaved split used."""
    return replace(spec, num_scenes=num_scenes, family=family, first_seed=-(-spec.num_scenes // len(FAMILIES)))


def append_extra_clips(
    data: dict[str, np.ndarray], extra: dict[str, np.ndarray], pairs: str, threshold: float = 0.1
) -> tuple[dict[str, np.ndarray], int]:
    """``data`` with ``extra``'s clips (one family's scenes, ``extra_spec``) appended: all of them (``pairs``
    "all") or only its pairs whose deciding agent is generated ("visible", ``visible_decision_pairs``; needs
    "both"-outcome data, and keeps each pair whole). Returns the new arrays and the number of clips appended
    (``clip_families``' ``extra``)."""
    if pairs == "visible":
        if "outcome_p" not in extra:
            raise ConfigError(
                "--extra-pairs visible: needs --outcomes both (a pair's two futures show its deciding agent)"
            )
        keep = np.flatnonzero(visible_decision_pairs(extra, threshold))
    elif pairs == "all":
        keep = np.arange(len(extra["target"]))
    else:
        raise ValueError(f"extra pairs {pairs!r}: expected 'visible' or 'all'")
    out = {k: (v if k == "num_failed" else np.concatenate([v, extra[k][keep]])) for k, v in data.items()}
    return out, int(len(keep))


def generate_clips(spec: DataSpec, workers: int = 2, progress: bool = True) -> dict[str, np.ndarray]:
    """All clips of a DataSpec as arrays (N, ...); scene generation + features, ``workers`` processes."""
    items = [(f, s, spec) for f, s in spec.items()]
    parts = []
    bar = tqdm(total=len(items), desc=f"clips {spec.split}", unit="scene", disable=not progress)
    if workers > 1:
        with mp.get_context("fork").Pool(workers) as pool:
            for part in pool.imap(_scene_clips, items, chunksize=16):
                parts.append(part)
                bar.update()
    else:
        for it in items:
            parts.append(_scene_clips(it))
            bar.update()
    bar.close()
    errors = [p["error"] for p in parts if "error" in p]
    parts = [p for p in parts if "error" not in p]
    if errors:
        print(f"skipped {len(errors)} of {len(items)} scenes that failed to generate, e.g. {errors[:3]}", flush=True)
    if not parts:
        raise RuntimeError(f"no scene could be generated for {spec}")
    data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    data["num_failed"] = np.array([len(errors)])
    for k in HALF_KEYS:
        data[k] = data[k].astype(np.float16)
    return data


def load_or_generate(spec: DataSpec, workers: int = 2, regenerate: bool = False) -> dict[str, np.ndarray]:
    path = CACHE_DIR / f"{spec.key()}.safetensors"
    if path.exists() and not regenerate:
        return load_file(str(path))
    data = generate_clips(spec, workers)

    with atomic_path(path) as tmp:
        save_file({k: np.ascontiguousarray(v) for k, v in data.items()}, str(tmp))
    return data


def batch_from_arrays(
    data: dict[str, np.ndarray], idx: np.ndarray, device="cpu"
) -> tuple[Features, torch.Tensor, torch.Tensor]:
    """Features (B, ...), target (B, A, T, D), valid (B, A, T) for clip indices idx."""
    t = {}
    for k in FEATURE_KEYS:
        v = torch.from_numpy(np.ascontiguousarray(data[k][idx]))
        t[k] = v.float() if v.dtype == torch.float16 else v
    B = len(idx)
    feats = Features(**t, origin=torch.zeros(B, 3, dtype=torch.float64), gen_ids=()).to(device)
    target = torch.from_numpy(data["target"][idx]).to(device)
    valid = torch.from_numpy(data["valid"][idx]).to(device)
    return feats, target, valid


def start_clips(data: dict[str, np.ndarray], spec: DataSpec, scenes: np.ndarray | None = None) -> np.ndarray:
    """Clip index of each scene's start frame (its first clip; under "both" outcomes the first outcome's,
    whose other outcome follows) for scene numbers ``scenes`` (default: all) of ``spec``'s split order.
    Raises ValueError when failed scenes were skipped, since the clips' scenes are then unknown."""
    per_scene = spec.clips_per_scene * (2 if spec.outcomes == "both" else 1)
    if int(data["num_failed"][0]) or len(data["target"]) != per_scene * spec.num_scenes:
        raise ValueError(f"{spec.key()}: some scenes failed to generate, so which clip is whose is unknown")
    scenes = np.arange(spec.num_scenes) if scenes is None else np.asarray(scenes)
    return scenes * per_scene


def same_observation_pairs(data: dict[str, np.ndarray], chunk: int = 4096) -> np.ndarray:
    """(N / 2,) bool per clip pair of "both"-outcome data: are the two outcomes' features identical (the
    observation does not yet reveal the outcome, so the pair is a two-point mixture for that observation)?"""
    n = len(data["target"]) // 2
    out = np.ones(n, bool)
    for s in range(0, n, chunk):
        sl = slice(2 * s, 2 * min(s + chunk, n))
        for k in FEATURE_KEYS:
            v = data[k][sl]
            out[s : s + chunk] &= (v[0::2] == v[1::2]).reshape(len(v) // 2, -1).all(1)
    return out


@dataclass(frozen=True)
class OtherOutcome:
    """For each clip of a batch, its pair's other outcome: future (B, A, T, D), valid (B, A, T), the log
    probabilities of the drawn and the other outcome (B,), and whether the pair shares its observation (B,)."""

    target: torch.Tensor
    valid: torch.Tensor
    log_p: torch.Tensor
    log_q: torch.Tensor
    mixable: torch.Tensor

    def cut(self, T: int) -> OtherOutcome:
        return replace(self, target=self.target[:, :, :T], valid=self.valid[:, :, :T])


def other_outcome(data: dict[str, np.ndarray], idx: np.ndarray, same_obs: np.ndarray, device="cpu") -> OtherOutcome:
    other = idx ^ 1  # "both" data: the two outcomes of a clip are consecutive (see draw_clips)
    p, q = data["outcome_p"][idx].astype(np.float64), data["outcome_p"][other].astype(np.float64)

    def log(v):
        return torch.from_numpy(np.log(np.maximum(v, 1e-12))).float().to(device)

    return OtherOutcome(
        target=torch.from_numpy(data["target"][other]).to(device),
        valid=torch.from_numpy(data["valid"][other]).to(device),
        log_p=log(p),
        log_q=log(q),
        mixable=torch.from_numpy(same_obs[idx // 2] & (q > 0)).to(device),
    )


@torch.no_grad()
def mixture_target(x0, valid, other: OtherOutcome, x_t, alpha, sigma, known=None, known_sd: float = 0.05):
    """E[x0 | x_t, obs] when the observation's future is one of two outcomes: the drawn x0 (B, A, T, D) with
    log-probability log_p, or other.target with log_q (both deterministic given the outcome).

    x_t (B, A, T, D) = alpha x0 + sigma eps on the unknown frames (alpha, sigma (B,)); known (B, T) bool marks
    frames the model sees clean (G_full's condition channel): they weigh the outcomes with a Gaussian of
    ``known_sd``. Elements that either outcome leaves invalid do not weigh and keep the drawn x0. Pairs that
    are not ``mixable`` (their observations differ: the outcome is already visible) keep the drawn x0."""
    both = (valid & other.valid).float()[..., None]  # (B, A, T, 1)
    a, s = alpha.view(-1, 1, 1, 1), sigma.view(-1, 1, 1, 1)
    if known is None:
        known = torch.zeros(x0.shape[0], x0.shape[2], dtype=torch.bool, device=x0.device)
    k = known[:, None, :, None].float()  # (B, 1, T, 1)

    def log_lik(mu):  # (B,) log N(obs | mu), up to a constant shared by both outcomes
        noisy = (x_t - a * mu).square() / (2.0 * s.square())  # (B, A, T, D)
        clean = (x0 - mu).square() / (2.0 * known_sd**2)  # the drawn known frames, seen clean
        return -((noisy * (1.0 - k) + clean * k) * both).sum((1, 2, 3))

    logit = other.log_q + log_lik(other.target) - other.log_p - log_lik(x0)  # (B,) log odds other : drawn
    w = torch.sigmoid(logit) * other.mixable.float()  # (B,) posterior weight of the other outcome
    return x0 + w.view(-1, 1, 1, 1) * both * (other.target - x0)  # (B, A, T, D)


def decision_weights(weight, x0, valid, other: OtherOutcome | None, cfg: TrainConfig | None):
    """The x0 loss weights (B, A, T), times 1 + cfg.decision_weight where the pair's two outcomes differ:
    both valid, rms over the coordinates above cfg.decision_threshold, and the pair shares its observation
    (``other.mixable``). Unchanged without ``other`` or with decision_weight 0."""
    if other is None or cfg is None or cfg.decision_weight <= 0:
        return weight
    diff = (other.target - x0).square().mean(-1)  # (B, A, T)
    differs = (diff > cfg.decision_threshold**2) & valid & other.valid & other.mixable[:, None, None]
    return weight * (1.0 + cfg.decision_weight * differs.float())
