"""Closed-loop benchmark: planners x modes x scenarios, in parallel worker processes (or on Ray).

Writes to the output folder: ``episodes/<planner>__<mode>__<scenario>.json`` per run (with its whole spec
under ``"episode"``: ``python -m coplanner_viz run`` replays the file, see ``episode``), ``results.csv``,
``table.md`` (CLS and sub-metrics per planner and mode, like the paper's Table I), ``plot.png`` and
``report.html`` (a page to browse: histograms, scenes worst first, the command that opens each; ``report_html``).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import os
import time
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from core.atomic import atomic_path, atomic_write, check_writable
from core.checkpoint_integrity import checkpoint_digest
from core.metrics import compute_metrics
from core.planners import PLANNER_NAMES, make_planner
from core.scenario import load_scene
from core.simulator import SimConfig, simulate

from .cli_knobs import HelpFormatter, add_knob_options, apply_threads, knobs_from_args
from .episode import spec_of
from .errors import UserError
from .provenance import MODEL_PLANNERS, check_reuse, column_digests, command_line
from .real_logs import real_items, scene_items
from .report_html import write_html
from .stats import PAIR_HEAD, cell_text, pair_row, table_stats
from .watchdog import EpisodeLimits, EpisodeTimeout, episode_limit, install

SPLITS = ("train", "val", "test-hard", "hard", "curated", "real")
PRESETS = {
    "table1": {"planners": "expert,idm,pdm-closed,diffusion,coplanner,coplanner-refine", "variants": []},
    "table2": {
        "planners": "diffusion,coplanner",
        "variants": [
            "pdm-8s=diffusion:refine=true,score_window=8",
            "pdm-4s=diffusion:refine=true,score_window=4",
            "regular=coplanner:refine=true,strategy=regular",
            "direct=coplanner:refine=true,strategy=direct",
            "pivot=coplanner-refine",  # pivot is the default strategy (reuses Table I episodes)
            # the strategies without refine as well: the hybrid refine's centreline proposals and
            # observed-world future can mask differences between the generated futures
            "regular-norefine=coplanner:strategy=regular",
            "direct-norefine=coplanner:strategy=direct",
        ],
    },
}
TABLE_METRICS = (
    ("no_ego_at_fault_collisions", "Collisions"),
    ("time_to_collision_within_bound", "TTC"),
    ("drivable_area_compliance", "Drivable"),
    ("ego_is_comfortable", "Comfort"),
    ("ego_progress_along_expert_route", "Progress"),
)


@dataclass(frozen=True)
class Job:
    item: str  # a scenario path, or "family:seed" for a procedural scene
    planner: str
    mode: str
    knobs: tuple  # sorted (key, value) pairs
    label: str  # planner column name (planner + knob variant)
    ticks: int | None = None  # --ticks: cut the episode to this many ticks (None: the whole log)


def add_parser(sub) -> None:
    """The ``benchmark`` command (its own module: ``simulate`` starts without loading it)."""
    b = sub.add_parser(
        "benchmark",
        help="closed-loop benchmark of planners over a split, in parallel",
        formatter_class=HelpFormatter,
        description="Closed-loop benchmark: planners x modes x scenarios in parallel worker processes (one torch "
        "thread each). The knobs go to every planner that reads them.",
    )
    add_benchmark_args(b)
    add_knob_options(b)


def add_benchmark_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--split",
        default="val",
        help="val | test-hard | hard (late pedestrian decisions, 8 s episodes) | train (training seeds, with --limit or --per-family: tune knobs there, not on val) "
        "| curated | real (every real log under ../shared/data, imported and cached) | a folder of scenario .json files",
    )
    p.add_argument("--scenes", help="glob of scenario .json files to run instead of --split (e.g. 'mylogs/*.json')")
    p.add_argument("--limit", type=int, help="use only the first N scenarios of the split")
    p.add_argument("--per-family", type=int, help="procedural splits: use only the first N scenes of each family")
    p.add_argument("--planners", default="expert,idm,pdm-closed", help="comma-separated planner names")
    p.add_argument("--modes", default="nr,r", help="comma-separated modes: nr, r")
    p.add_argument("--ticks", type=int, help="ticks per episode (default: the whole log)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel worker processes")
    p.add_argument("--backend", default="pool", help="pool (multiprocessing, default) or ray (needs `pip install ray`)")
    p.add_argument(
        "--episode-timeout",
        type=float,
        help="wall-clock limit of one episode in seconds; one past it is recorded as failed and the benchmark "
        "goes on (default: 10x the median of the same planner's episodes)",
    )
    p.add_argument("--out", default=None, help="output folder (default runs/benchmark-<split>-<time>)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="reuse the episodes already in --out that were run with the same planner, knobs and generator "
        "weights (an interrupted or extended benchmark); the tables cover old and new episodes",
    )
    p.add_argument(
        "--reuse",
        action="append",
        default=[],
        metavar="DIR",
        help="also reuse matching episodes from another benchmark's output folder (repeatable; implies --resume)",
    )
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="table1 (all planners, as the paper's Table I) or "
        "table2 (the ablation blocks of Table II); overrides --planners and adds variants",
    )
    p.add_argument(
        "--variant",
        action="append",
        default=[],
        help="extra planner variant LABEL=PLANNER:key=value,... (e.g. 'direct=coplanner:strategy=direct'); repeatable",
    )
    p.set_defaults(func=cmd_benchmark)


def split_items(split: str, limit: int | None, per_family: int | None = None) -> list[str]:
    if split in ("train", "val", "test-hard", "hard"):
        from core.families import FAMILIES  # lazy: scipy (core.families)
        from core.families import split_items as family_split  # lazy: scipy (core.families)

        if split == "train":  # unbounded: take what --limit / --per-family ask for
            if not (limit or per_family):
                raise UserError("--split train: give --limit or --per-family (the training split has no end)")
            pairs = family_split("train", limit or per_family * len(FAMILIES))
        else:
            pairs = family_split(split)
        if per_family:
            kept, count = [], {}
            for family, seed in pairs:
                count[family] = count.get(family, 0) + 1
                if count[family] <= per_family:
                    kept.append((family, seed))
            pairs = kept
        items = [f"{family}:{seed}" for family, seed in pairs]
    elif split == "real":
        items = real_items()
    elif split == "curated":
        items = sorted(str(p) for p in Path(__file__).resolve().parents[1].joinpath("scenarios").glob("*.json"))
    else:
        folder = Path(split)
        if not folder.is_dir():
            raise UserError(f"--split: {split!r} is neither train, val, test-hard, hard, curated nor a folder")
        items = sorted(str(p) for p in folder.glob("*.json"))
        if not items:
            raise UserError(f"--split: no .json scenarios in {folder}")
    return items[:limit] if limit else items


def load_item(item: str):
    if item.endswith(".json"):
        return load_scene(item)
    from core.families import generate_scene  # lazy: scipy (core.families)

    family, seed = item.rsplit(":", 1)
    return generate_scene(family, int(seed))


def scene_version(item: str) -> str:
    """What an item's scene is made from: the families' version for a procedural item, the file's digest
    for a scenario file. Part of an episode's resume key, so a changed scene is run again."""
    if item.endswith(".json"):
        try:
            return "sha1:" + hashlib.sha1(Path(item).read_bytes()).hexdigest()[:16]
        except OSError:
            return "missing"
    from core.families.common import GENERATOR_VERSION  # lazy: scipy (core.families)

    return GENERATOR_VERSION


def _parse_variant(text: str, base_knobs: dict) -> tuple[str, str, dict]:
    if "=" not in text.split(":")[0]:
        raise UserError(f"--variant: expected LABEL=PLANNER[:key=value,...], got {text!r}")
    label, rest = text.split("=", 1)
    planner, _, kv = rest.partition(":")
    knobs = dict(base_knobs)
    for pair in filter(None, kv.split(",")):
        k, _, v = pair.partition("=")
        knobs[k] = _coerce(v)
    return label, planner, knobs


def _coerce(v: str):
    for kind in (int, float):
        try:
            return kind(v)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(v.lower(), v)


def run_job(job: Job) -> dict:
    """Worker entry point: one episode, never raises (errors are recorded)."""
    t0 = time.perf_counter()
    try:
        scene = load_item(job.item)
        planner = make_planner(job.planner, **dict(job.knobs))
        log = simulate(scene, planner, SimConfig(mode=job.mode, ticks=job.ticks))
        res = compute_metrics(log)
        extra = {}
        consistency = getattr(planner, "consistency", None)
        if callable(consistency):
            extra = consistency(log)
        weights, score = _weights(job), float(res.score)
        return {
            "scenario": scene.name,
            "item": job.item,
            "planner": job.label,
            "mode": job.mode,
            "base_planner": job.planner,
            "knobs": dict(job.knobs),
            "weights": weights,
            # the whole spec, for `python -m coplanner_viz run EPISODE.json` (coplanner_viz.episode)
            "episode": spec_of(job.item, job.planner, job.mode, planner, weights, score, job.ticks).to_dict(),
            "scene_version": scene_version(job.item),
            "score": float(res.score),
            "metrics": {k: float(v) for k, v in res.metrics.items()},
            "ticks": log.num_ticks,
            "wall_s": time.perf_counter() - t0,
            "planner_ms_median": float(np.median(log.tick_wall_s) * 1e3),
            **extra,
        }
    except Exception as err:  # recorded, so one broken scene does not lose the whole benchmark
        return failed_result(job, f"{type(err).__name__}: {err}", t0)


def failed_result(job: Job, error: str, t0: float) -> dict:
    """The row of an episode that did not finish: its job, the reason, and the wall time it took."""
    return {
        "item": job.item,
        "planner": job.label,
        "mode": job.mode,
        "error": error,
        "wall_s": time.perf_counter() - t0,
    }


# relative wall time of one episode (this machine, 2026-12-15), only used to order the jobs
EPISODE_COST = {"coplanner-refine": 12.0, "coplanner": 9.0, "diffusion": 6.0, "pdm-closed": 2.0, "idm": 0.6}


def run_limited(job: Job) -> dict:
    """``run_job`` under its column's limit (coplanner_viz.watchdog); a timeout that lands outside run_job's own
    handler is recorded the same way."""
    t0 = time.perf_counter()
    try:
        with episode_limit(job.label):
            return run_job(job)
    except EpisodeTimeout as err:
        return failed_result(job, f"EpisodeTimeout: {err}", t0)


def order_jobs(jobs: list[Job]) -> list[Job]:
    """Longest episodes first (greedy LPT), so that the workers finish together instead of one idling while
    the other runs the slowest planner's last episodes; stable within a planner. Reports sort their rows."""
    return sorted(jobs, key=lambda j: -_episode_cost(j))


def _episode_cost(job: Job) -> float:
    """Expected relative wall time of a job (a refine knob adds the refine's share), for the job order."""
    refine = str(dict(job.knobs).get("refine", "")).lower() in ("true", "1")
    return EPISODE_COST.get(job.planner, 0.2) + (3.0 if refine and job.planner != "coplanner-refine" else 0.0)


def _weights(job: Job) -> str | None:
    """Digest of the generator weights a model-based planner uses (None for the others)."""
    if job.planner not in MODEL_PLANNERS:
        return None
    return checkpoint_digest(dict(job.knobs).get("checkpoint"))


def _episode_key(mode: str, item: str, planner: str, knobs: dict, weights, scene: str | None, ticks=None) -> str:
    """What determines an episode's result (the column label is only its name). A model-based planner's
    weights are named by their digest, not by the folder they were read from: the same weights copied
    elsewhere (a candidate shipped to core/checkpoints) give the same episodes."""
    if weights is not None:
        knobs = {k: v for k, v in knobs.items() if k != "checkpoint"}
    return json.dumps([mode, item, scene, planner, sorted(knobs.items()), weights, ticks], default=str)


def load_done(folders: list[Path], jobs: list[Job]) -> tuple[list[dict], list[Job]]:
    """Episodes in <folder>/episodes run with exactly a job's planner, knobs and weights on the same scene
    version (relabelled to the job's column); the jobs still to run."""
    done: dict[str, dict] = {}
    for folder in folders:
        for file in sorted((folder / "episodes").glob("*.json")):
            try:
                r = json.loads(file.read_text())
            except ValueError:
                continue  # a torn file: run the episode again
            if "error" in r or "knobs" not in r:
                continue
            ticks = (r.get("episode") or {}).get("ticks")  # a --ticks episode is not a whole one
            key = _episode_key(
                r["mode"], r["item"], r["base_planner"], r["knobs"], r.get("weights"), r.get("scene_version"), ticks
            )
            done.setdefault(key, r)
    digests: dict = {}
    versions = {item: scene_version(item) for item in {job.item for job in jobs}}
    reused, todo = [], []
    for job in jobs:
        ck = dict(job.knobs).get("checkpoint")
        if job.planner in MODEL_PLANNERS and ck not in digests:
            digests[ck] = _weights(job)
        weights = digests.get(ck) if job.planner in MODEL_PLANNERS else None
        key = _episode_key(job.mode, job.item, job.planner, dict(job.knobs), weights, versions[job.item], job.ticks)
        hit = done.get(key)
        (reused.append({**hit, "planner": job.label}) if hit is not None else todo.append(job))
    return reused, todo


def _run_pool(jobs: list[Job], workers: int, limits=None):
    from tqdm import tqdm  # lazy: tqdm (0.1 s of every start-up otherwise)

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    state = limits.state() if limits is not None else None
    if workers <= 1:
        install(state)
        try:
            for job in tqdm(jobs, desc="episodes", unit="ep"):
                yield run_limited(job)
        finally:
            install(None)
        return
    with get_context("spawn").Pool(workers, initializer=_worker_init, initargs=(state,)) as pool:
        yield from tqdm(pool.imap_unordered(run_limited, jobs), total=len(jobs), desc="episodes", unit="ep")


def _worker_init(limits_state=None) -> None:
    apply_threads(1)  # one process per core (without loading torch: an IDM-only worker never needs it)
    install(limits_state)  # per-episode wall-clock limits (coplanner_viz/watchdog.py)


def _run_ray(jobs: list[Job]):
    try:
        import ray  # lazy: ray (optional, --backend ray only)
    except ImportError:
        raise UserError("--backend ray: ray is not installed (pip install ray)") from None
    from tqdm import tqdm  # lazy: tqdm (0.1 s of every start-up otherwise)

    ray.init(address=os.environ.get("RAY_ADDRESS"), ignore_reinit_error=True, include_dashboard=False)
    remote = ray.remote(num_cpus=1)(run_job)
    pending = [remote.remote(j) for j in jobs]
    with tqdm(total=len(jobs), desc="episodes (ray)", unit="ep") as bar:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            bar.update(1)
            yield ray.get(done[0])


def cmd_benchmark(args: argparse.Namespace) -> int:
    if args.preset:
        args.planners = PRESETS[args.preset]["planners"]
        args.variant = PRESETS[args.preset]["variants"] + list(args.variant)
    planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    for p in planners:
        if p not in PLANNER_NAMES:
            raise UserError(f"--planners: unknown planner {p!r} (allowed: {', '.join(PLANNER_NAMES)})")
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    for m in modes:
        if m not in ("nr", "r"):
            raise UserError(f"--modes: unknown mode {m!r} (allowed: nr, r)")
    if args.ticks is not None and args.ticks < 1:
        raise UserError(f"--ticks: must be >= 1, got {args.ticks}")
    if args.backend not in ("pool", "ray"):
        raise UserError(f"--backend: unknown value {args.backend!r} (allowed: pool, ray)")
    base = knobs_from_args(args, planners)
    columns = [(p, p, base) for p in planners] + [_parse_variant(v, base) for v in args.variant]
    if args.scenes:  # the user's own logs
        args.split = args.scenes
        items = scene_items(args.scenes)[: args.limit] if args.limit else scene_items(args.scenes)
    else:
        items = split_items(args.split, args.limit, args.per_family)
    out = Path(args.out or f"runs/benchmark-{Path(args.split).name.replace('*', 'x')}-{time.strftime('%Y%m%d-%H%M%S')}")

    check_writable(out / "episodes" / "probe")  # --out onto a file, unwritable: one line before any episode runs
    jobs = [
        Job(item, planner, mode, tuple(sorted(knobs.items())), label, args.ticks)
        for label, planner, knobs in columns
        for mode in modes
        for item in items
    ]
    jobs = order_jobs(jobs)
    print(
        f"benchmark: {len(items)} scenarios x {len(columns)} planners x {len(modes)} modes = {len(jobs)} episodes "
        f"-> {out}"
    )
    results: list[dict] = []
    if args.resume or args.reuse:
        folders = [out] + [Path(d) for d in args.reuse]
        for d in folders[1:]:
            if not (d / "episodes").is_dir():
                raise UserError(f"--reuse: {d} has no episodes/ folder")
        check_reuse(folders[1:], set(column_digests(columns).values()))
        results, jobs = load_done(folders, jobs)
        print(f"resume: {len(results)} episodes reused from {', '.join(str(d) for d in folders)}, {len(jobs)} to run")
        for r in results:  # the relabelled copies belong to this output folder too
            name = f"{r['planner']}__{r['mode']}__{Path(r['item']).stem.replace(':', '-')}.json"
            if not (out / "episodes" / name).exists():
                atomic_write(out / "episodes" / name, json.dumps(r, indent=1))
    reused = len(results)

    if args.episode_timeout is not None and not args.episode_timeout > 0:
        raise UserError(f"--episode-timeout: must be > 0 seconds, got {args.episode_timeout}")
    limits = EpisodeLimits([c[0] for c in columns], args.episode_timeout)
    for r in results:
        limits.observe(r)
    t0 = time.perf_counter()
    stream = _run_ray(jobs) if args.backend == "ray" else _run_pool(jobs, args.workers, limits)
    for res in stream:
        limits.observe(res)
        results.append(res)
        name = f"{res['planner']}__{res['mode']}__{Path(res['item']).stem.replace(':', '-')}.json"
        atomic_write(out / "episodes" / name, json.dumps(res, indent=1))
    wall = time.perf_counter() - t0
    meta = {"split": args.split, "wall_s": wall, "episodes_run": len(results) - reused, "episodes_reused": reused}
    meta |= {"command": command_line(), "weights": column_digests(columns)}
    write_reports(results, out, [c[0] for c in columns], modes, meta=meta)
    errors = [r for r in results if "error" in r]
    print((out / "table.md").read_text())
    print(f"wrote {out}/results.csv, table.md, plot.png; {len(errors)} failed episodes; wall {wall / 60:.1f} min")
    for r in errors[:5]:
        print(f"  failed: {r['planner']} {r['mode']} {r['item']}: {r['error']}")
    return 1 if errors else 0


def write_reports(results: list[dict], out: Path, labels: list[str], modes: list[str], meta: dict) -> None:
    ok = sorted((r for r in results if "error" not in r), key=lambda r: (r["planner"], r["mode"], r["item"]))
    metric_names = sorted({k for r in ok for k in r["metrics"]})
    cells, pairs = table_stats(ok, labels, modes)  # CLS intervals over scenes, paired differences
    with io.StringIO(newline="") as f:
        w = csv.writer(f)
        extra = sorted({k for r in ok for k in r if k.startswith("consistency_")})
        w.writerow(
            ["planner", "mode", "scenario", "item", "score", *metric_names, *extra, "planner_ms_median", "wall_s"]
            + ["cls_lo", "cls_hi", "weights"]  # the row's cell interval (x1, blank: n too small), generator
        )
        for r in ok:  # sorted above
            w.writerow(
                [
                    r["planner"],
                    r["mode"],
                    r["scenario"],
                    r["item"],
                    f"{r['score']:.4f}",
                    *[f"{r['metrics'].get(m, float('nan')):.4f}" for m in metric_names],
                    *[f"{r.get(k, float('nan')):.4f}" for k in extra],
                    f"{r['planner_ms_median']:.2f}",
                    f"{r['wall_s']:.2f}",
                    *_cell_bounds(cells[(r["planner"], r["mode"])]),
                    r.get("weights") or "",
                ]
            )
        atomic_write(out / "results.csv", f.getvalue())
    lines = [
        f"Split `{meta['split']}`, {len({r['item'] for r in results})} scenarios, "
        f"{time.strftime('%Y-%m-%d')}; scores x100 (mean over scenarios; CLS with its 95 % bootstrap "
        "interval over scenes).",
        f"Command: `{meta.get('command', '')}`; generator: "
        + (", ".join(f"{k} {v}" for k, v in meta.get("weights", {}).items()) or "none"),
        "",
    ]
    head = "| planner | mode | CLS | " + " | ".join(n for _, n in TABLE_METRICS) + " | ms/tick | n |"
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    summary = {}
    for label in labels:
        for mode in modes:
            rs = [r for r in ok if r["planner"] == label and r["mode"] == mode]
            if not rs:
                continue
            cls = 100 * np.mean([r["score"] for r in rs])
            summary[(label, mode)] = cls
            subs = [100 * np.mean([r["metrics"].get(m, np.nan) for r in rs]) for m, _ in TABLE_METRICS]
            ms = np.median([r["planner_ms_median"] for r in rs])
            lines.append(
                f"| {label} | {mode.upper()} | {cell_text(cells[(label, mode)])} | "
                + " | ".join(f"{s:.2f}" for s in subs)
                + f" | {ms:.1f} | {len(rs)} |"
            )
    if pairs:
        lines += [
            "",
            "Paired CLS differences over the scenes both planners ran (x100); an ordering holds "
            "only where the 95 % interval excludes 0 and the paired sign-flip test gives p < 0.05.",
            "",
            *PAIR_HEAD,
        ]
        lines += [pair_row(mode, a, b, p) for (mode, a, b), p in pairs.items()]
    cons = [r for r in ok if "consistency_shift_m" in r]
    if cons:
        lines += [
            "",
            "Temporal consistency (mean over episodes): executed short-term segment shift between ticks, "
            "and chosen-group switch rate beside its chance level (a random choice among the kept anchors).",
            "",
            "| planner | mode | shift [m] | switch rate | chance |",
            "|---|---|---|---|---|",
        ]
        for label in labels:
            for mode in modes:
                rs = [r for r in cons if r["planner"] == label and r["mode"] == mode]
                if rs:
                    lines.append(
                        f"| {label} | {mode.upper()} | {np.mean([r['consistency_shift_m'] for r in rs]):.3f} | "
                        f"{np.mean([r['consistency_switch_rate'] for r in rs]):.3f} | "
                        f"{np.mean([r.get('consistency_switch_chance', np.nan) for r in rs]):.3f} |"
                    )
    atomic_write(out / "table.md", "\n".join(lines) + "\n")
    atomic_write(out / "summary.json", json.dumps({f"{k[0]}|{k[1]}": v for k, v in summary.items()} | meta, indent=1))
    _plot(summary, labels, modes, out / "plot.png")

    write_html(results, out, labels, modes, meta)  # report.html: histograms, scenes worst first, open commands


def _cell_bounds(c) -> tuple[str, str]:
    return (f"{c.lo:.4f}", f"{c.hi:.4f}") if c.valid else ("", "")


def _plot(summary: dict, labels: list[str], modes: list[str], path: Path) -> None:
    try:
        import matplotlib  # lazy: matplotlib (the plot only)

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # lazy: matplotlib
    except ImportError:
        return

    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(labels)), 4))
    width = 0.8 / max(len(modes), 1)
    x = np.arange(len(labels))
    for i, mode in enumerate(modes):
        vals = [summary.get((label, mode), np.nan) for label in labels]
        bars = ax.bar(x + i * width, vals, width, label=mode.upper())
        ax.bar_label(bars, fmt="%.1f", fontsize=7)
    ax.set_xticks(x + width * (len(modes) - 1) / 2, labels, rotation=20, ha="right")
    ax.set_ylabel("closed-loop score (x100)")
    ax.set_ylim(0, 112)  # headroom for the bar labels
    ax.set_yticks(range(0, 101, 20))
    # the legend sits above the axes, where no bar (CLS <= 100) can be under it
    ax.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=len(modes), frameon=False, fontsize=8)
    ax.set_title("CLS per planner and mode", loc="left")
    fig.tight_layout()

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
