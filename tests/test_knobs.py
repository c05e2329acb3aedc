"""One source for every knob: the CLI options of run / simulate / benchmark and the panel's controls are the
knob table's (core.coplanner_config.KNOBS), with its ranges; the planner registry says who reads which."""

from __future__ import annotations

import argparse
from dataclasses import fields

import pytest
import viser

from coplanner_viz.app import add_parser as add_app_parser
from coplanner_viz.app import recording_factory
from coplanner_viz.benchmark import add_parser as add_benchmark_parser
from coplanner_viz.cli_knobs import flag, knobs_from_args
from coplanner_viz.cli_sim import add_parser as add_sim_parser
from coplanner_viz.errors import UserError
from coplanner_viz.panel import Panel, panel_range
from coplanner_viz.session import Knobs, Session
from coplanner_viz.viewer import free_port
from core.coplanner_config import GUIDANCE_MAX, KNOBS, CoPlannerConfig
from core.errors import ConfigError
from core.planners import DEFAULT_PLANNER, PLANNERS
from tests.test_viz_logging import small_scene

COMMANDS = (["run", "s.json"], ["simulate", "s.json"], ["benchmark"])
# knobs without a panel control, and why: a folder path; a weight whose unset value (None) a slider cannot show;
# the device, fixed when the generator loads
CLI_ONLY = {"checkpoint", "refine_observed_weight", "device"}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="cmd")
    add_app_parser(sub)
    add_sim_parser(sub)
    add_benchmark_parser(sub)
    return parser


def _options(parser: argparse.ArgumentParser, command: str) -> dict[str, argparse.Action]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    return {a.dest: a for a in sub._actions}


def _sample(k) -> str:
    """A valid value of a knob as command-line text (not its default)."""
    if k.choices:
        return k.choices[-1]
    if k.kind is str:
        return "some/folder"
    return f"{k.hi:g}" if k.hi is not None else "7"


@pytest.mark.parametrize("argv", COMMANDS, ids=lambda a: a[0])
def test_every_knob_is_an_option_of_every_planner_command(argv):
    parser = _parser()
    options = _options(parser, argv[0])
    assert set(KNOBS) <= set(options)
    args = parser.parse_args(argv)
    assert not any(hasattr(args, name) for name in KNOBS)  # unset: the planner's default applies
    for name, k in KNOBS.items():
        extra = [flag(name)] if k.kind is bool else [flag(name), _sample(k)]
        got = getattr(parser.parse_args([*argv, *extra]), name)
        assert got == (True if k.kind is bool else k.kind(_sample(k)))
        assert f"default: {'unset' if k.default is None else k.default}" in options[name].help


@pytest.mark.parametrize("name", [n for n, k in KNOBS.items() if k.kind in (int, float) and k.lo is not None])
def test_cli_rejects_a_value_outside_the_knob_range_like_the_config(name):
    k = KNOBS[name]
    bad = k.lo - 1 if k.hi is None or not k.lo_open else k.lo
    args = _parser().parse_args(["simulate", "s.json", "--planner", "coplanner-refine", flag(name), str(k.kind(bad))])
    with pytest.raises(ConfigError) as cli:
        knobs_from_args(args)
    with pytest.raises(ConfigError) as cfg:
        CoPlannerConfig(**{name: k.kind(bad)})
    assert str(cli.value) == str(cfg.value) and f"{name}: " in str(cli.value) and k.range in str(cli.value)


def test_a_knob_the_planner_does_not_use_is_an_error():
    parser = _parser()
    with pytest.raises(UserError, match=r"^--K: planner idm does not use it"):
        knobs_from_args(parser.parse_args(["simulate", "s.json", "--planner", "idm", "--K", "0"]))
    with pytest.raises(UserError, match="--strategy: planner diffusion does not use it"):
        knobs_from_args(parser.parse_args(["simulate", "s.json", "--planner", "diffusion", "--strategy", "direct"]))
    with pytest.raises(UserError, match="--refine-observed: planner coplanner does not use it"):
        knobs_from_args(parser.parse_args(["simulate", "s.json", "--no-refine-observed"]))
    args = parser.parse_args(["benchmark", "--K", "2"])
    assert knobs_from_args(args, ["idm", "coplanner"]) == {"K": 2}  # one of the planners reads it
    with pytest.raises(UserError, match="no planner of --planners uses it"):
        knobs_from_args(args, ["idm", "pdm-closed"])
    with pytest.raises(ConfigError, match="planner: unknown name 'nope'"):
        knobs_from_args(parser.parse_args(["simulate", "s.json", "--planner", "nope"]))


def test_registry_default_and_knob_sets():
    parser = _parser()
    assert parser.parse_args(["run", "s.json"]).planner == parser.parse_args(["simulate", "s.json"]).planner
    assert parser.parse_args(["simulate", "s.json"]).planner == DEFAULT_PLANNER == "coplanner"
    for spec in PLANNERS.values():
        assert set(spec.knobs) <= set(KNOBS)
    assert set(PLANNERS["coplanner-refine"].knobs) == set(KNOBS)
    assert not PLANNERS["idm"].knobs and not PLANNERS["pdm-closed"].uses_model


def test_guidance_bound_is_the_samplers():
    from core.plausibility import GUIDANCE_MAX as SAMPLER_MAX

    assert GUIDANCE_MAX == SAMPLER_MAX == KNOBS["guidance"].hi


def test_run_knobs_cover_every_knob_with_the_configs_defaults():
    names = {f.name for f in fields(Knobs)}
    assert set(KNOBS) <= names
    for name, k in KNOBS.items():
        assert getattr(Knobs(), name) in (k.default, None)  # None: the planner's default


@pytest.fixture
def panel(tmp_path):
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    session = Session(
        small_scene("straight"), Knobs(planner="idm", ticks=2), recording_factory(None, tmp_path / "p.rrd")
    )
    p = Panel(server, session)
    yield p
    p.close()
    session.close()
    server.stop()


def test_panel_has_every_knob_with_the_cli_range(panel):
    assert set(panel.gui_knobs) == set(KNOBS) - CLI_ONLY
    for name, handle in panel.gui_knobs.items():
        k = KNOBS[name]
        if k.choices:
            assert len(handle.options) == len(k.choices)
        elif k.kind in (int, float) and k.hi is not None:
            lo, hi = panel_range(k)
            assert (handle.min, handle.max) == (lo, hi) and lo == (k.lo + k.step if k.lo_open else k.lo)
            assert k.valid(k.kind(handle.min)) and k.valid(k.kind(handle.max))
    assert (panel.gui_K.max, panel.gui_N.max, panel.gui_guidance.max, panel.gui_steps.max) == (16, 16, 10.0, 100)


def test_panel_untouched_knobs_keep_the_runs_values(panel):  # runs last: it moves controls
    assert panel.knobs() == panel.session.knobs and not panel.pending
    panel.gui_cvar_alpha.value = 0.25
    assert panel.knobs().cvar_alpha == 0.25 and panel.pending
    panel.gui_strategy.value = "direct assignment"
    assert panel.knobs().strategy == "direct"


def test_apply_threads_puts_numpy_and_scipy_blas_on_one_thread():
    """Every command's thread policy: --threads torch threads, and OpenBLAS on one thread, both numpy's (loaded
    before the policy runs) and scipy's (loaded after it: OPENBLAS_NUM_THREADS). Beside a busy process a second
    OpenBLAS thread stalled the tick's small products (cli_knobs.apply_threads). In a fresh process, so that this
    one's pools stay as they are."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "import os, numpy, json\n"
        "from coplanner_viz.cli_knobs import apply_threads\n"
        "apply_threads(2)\n"
        "import scipy.linalg, threadpoolctl\n"
        "blas = [(i['filepath'], i['num_threads']) for i in threadpoolctl.threadpool_info() if i['user_api'] == 'blas']\n"
        "print(json.dumps({'omp': os.environ['OMP_NUM_THREADS'], 'blas': blas}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["omp"] == "2"
    assert res["blas"] and all(n == 1 for _, n in res["blas"]), res["blas"]
    folders = {Path(path).parent.name for path, _ in res["blas"]}
    assert {"numpy.libs", "scipy.libs"} <= folders or len(folders) == 1, folders  # each wheel's own OpenBLAS, if any
