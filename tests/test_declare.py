"""Every command is generated from its stage's declaration: the command line's defaults are
the Python API's, `--help` shows them, and a value out of its declared range is refused in one
line (exit 2) before any work."""

import dataclasses
import math

import pytest
from conftest import assert_one_line_error, run_cli

from rawtool.declare import Options, Record, check, click_option, command, flag_name, option, options_from_cli, specs
from rawtool.errors import RawtoolError
from rawtool.scene import Scene, stage_table
from rawtool.stages import MODULES, declaration

COMMANDS = [declaration(name) for name in MODULES]

IDS = [s.name for s in COMMANDS]


def cli_defaults(stage) -> object:
    """The options object the command line makes when no option is given."""
    cmd = command(stage)
    ctx = cmd.make_context(stage.name, ["SOMEWHERE"])
    values = {k: v for k, v in ctx.params.items() if k not in ("as_json", "quiet", stage.argument)}
    return options_from_cli(stage.options, values)


@pytest.mark.parametrize("stage", COMMANDS, ids=IDS)
def test_cli_defaults_equal_the_python_api_defaults(stage):
    assert cli_defaults(stage) == stage.options()


@pytest.mark.parametrize("stage", COMMANDS, ids=IDS)
def test_help_shows_every_default_and_has_json(stage):
    r = run_cli(stage.name, "--help")
    assert r.exit_code == 0 and "--json" in r.output
    text = " ".join(r.output.split())  # click wraps lines
    for f, spec, _ in specs(stage.options):
        assert spec.help.split("[default")[0].strip()[:30] in text.replace("- ", "-") or f.name == "trainer"
        default = f.default
        if default not in (None, (), False, dataclasses.MISSING):
            shown = ", ".join(map(str, default)) if isinstance(default, tuple) else str(default)
            assert f"[default: {shown}" in text, (f.name, shown)


def numeric_options():
    """(command, --flag, a value just out of range) for every bounded numeric option."""
    for stage in COMMANDS:
        for f, spec, _ in specs(stage.options):
            if spec.min is None and spec.max is None:
                continue
            bad = spec.min - (0 if spec.min_open else 1) if spec.min is not None else spec.max + 1
            yield stage.name, flag_name(f, spec), bad


NUMERIC = list(numeric_options())


@pytest.mark.parametrize("name,flag,bad", NUMERIC, ids=[f"{n}{f}" for n, f, _ in NUMERIC])
def test_out_of_range_values_are_refused_in_one_line_before_any_work(tmp_path, name, flag, bad):
    nargs = {"--miscalibration": 3, "--size": 2, "--percentiles": 2}.get(flag, 1)
    r = run_cli(name, tmp_path / "s", flag, *([str(bad)] * nargs))
    assert_one_line_error(r, flag)
    assert not (tmp_path / "s").exists()  # refused before any work


def test_the_python_api_refuses_what_the_command_line_refuses():
    from rawtool.stages.train import TrainOptions

    with pytest.raises(RawtoolError, match="--steps -5: must be ≥ 1"):
        TrainOptions(steps=-5)
    with pytest.raises(RawtoolError, match="--mode 'hdr'"):
        TrainOptions(mode="hdr")
    with pytest.raises(RawtoolError, match="--set colour: not a TrainConfig field"):
        TrainOptions(trainer={"colour": 1})
    with pytest.raises(RawtoolError, match="use --steps"):
        TrainOptions(trainer={"steps": 1})
    with pytest.raises(RawtoolError, match="samples_per_ray='many': expected int"):
        TrainOptions(trainer={"samples_per_ray": "many"})
    assert TrainOptions(trainer={"lr_grid": 1, "resolution": (8, 8, 8), "field_options": {}}).trainer["lr_grid"] == 1


def test_train_defaults_are_the_trainers():
    """`rawtool train` with no options trains the TrainConfig the nerf backend documents."""
    from nerf.config import TrainConfig
    from rawtool.stages.train import TrainOptions

    opts, cfg = TrainOptions(), TrainConfig()
    assert opts.time_budget == 150 and cfg.time_budget is None  # the stage trains for a time, the backend for steps
    for f in dataclasses.fields(TrainOptions):
        if hasattr(cfg, f.name) and f.name != "time_budget":
            assert getattr(opts, f.name) == getattr(cfg, f.name), f.name
    assert cli_defaults(next(s for s in COMMANDS if s.name == "train")).regulariser_weight == cfg.regulariser_weight


def test_declared_types_make_the_click_types():
    @dataclasses.dataclass
    class Demo(Options):
        n: int = option(3, "a count", min=1)
        x: float | None = option(None, "a level", min=0, max=1)
        pair: tuple[float, float] = option((0.0, 1.0), "two numbers")
        names: tuple[str, ...] = option((), "repeatable")
        on: bool = option(True, "a switch")

    params = {f.name: click_option(f, spec, kind) for f, spec, kind in specs(Demo)}
    assert params["n"].type.min == 1 and params["x"].type.max == 1
    assert params["pair"].nargs == 2 and params["names"].multiple
    assert params["on"].secondary_opts == ["--no-on"]
    with pytest.raises(RawtoolError, match="--x 1.5: must be 0 … 1"):
        Demo(x=1.5)
    check(Demo(x=math.nextafter(1.0, 0)))


def test_records_are_read_back_typed(trained_scene):
    from rawtool.stages.bounds import BoundsOutput
    from rawtool.stages.ingest import IngestOutput
    from rawtool.stages.train import TrainOutput

    ingest = IngestOutput.read(trained_scene)
    assert ingest.exposure_scaling is False and ingest.frames == 8 and not ingest.linear
    limits = BoundsOutput.read(trained_scene)
    assert limits.layout == "forward" and 0 < limits.near < limits.far
    assert TrainOutput.read(trained_scene).holdout == ["view_000"]
    assert issubclass(TrainOutput, Record)


def test_a_manifest_of_an_older_rawtool_is_stale_and_its_record_asks_for_a_rerun(tmp_path, trained_scene):
    import json
    import shutil

    from rawtool.stages.ingest import IngestOutput

    scene = Scene(tmp_path / "s")
    shutil.copytree(trained_scene.root / "ingest", scene.root / "ingest")
    path = scene.stage_dir("ingest") / "manifest.json"
    m = json.loads(path.read_text())
    m.pop("output")
    m["schema"] = 1
    path.write_text(json.dumps(m))
    with pytest.raises(RawtoolError, match="older rawtool; rerun `rawtool ingest"):
        IngestOutput.read(scene)


def test_the_stage_table_comes_from_the_declarations():
    table = stage_table()
    assert list(table) == [
        "synth",
        "ingest",
        "poses",
        "bounds",
        "train",
        "train_ldr",
        "tonemap",
        "render",
        "eval",
        "defocus",
    ]
    assert table["train_ldr"].command_for("S") == "rawtool train S --mode ldr"
    assert {s.name for s in COMMANDS} >= set(table) - {"train_ldr"}
    assert all(declaration(name).name == name for name in MODULES)  # the table names each module's own stage


def test_a_commands_passed_options_parse_as_the_stages_own():
    """`rawtool batch … --STAGE.OPTION`: the stage's options object, as `rawtool STAGE` makes it."""
    from rawtool.declare import passed_from_cli

    def parsed(name, args):
        stage = declaration(name)
        values = dict(command(stage).make_context(name, ["S", *args]).params)
        values = {k: v for k, v in values.items() if k not in ("as_json", "quiet", stage.argument)}
        return stage, values

    batch, values = parsed(
        "batch",
        ["--train.steps", "5", "--train.set", "samples_per_ray=16", "--bounds.tighten", "--ingest.bin"]
        + ["--render.path", "test", "--render.path", "spiral", "--stages", "bounds,train", "--stages", "render"],
    )
    passed = passed_from_cli(batch, values)
    assert options_from_cli(batch.options, values).stages == ("bounds", "train", "render")
    for name, args in (
        ("train", ["--steps", "5", "--set", "samples_per_ray=16"]),
        ("bounds", ["--tighten"]),
        ("ingest", ["--bin"]),
        ("render", ["--path", "test", "--path", "spiral"]),
        ("eval", []),
    ):
        stage, own = parsed(name, args)
        assert passed[name] == options_from_cli(stage.options, own), name
    assert passed["train"].steps == 5 and passed["bounds"].tighten and passed["ingest"].bin2x2


def test_usage_errors_are_one_line(tmp_path):
    assert_one_line_error(run_cli("train", tmp_path, "--mode", "hdr"), "--mode")
    assert_one_line_error(run_cli("render", tmp_path, "--no-such-option"), "--no-such-option")
