"""Declaring a stage: one options dataclass, the records it reads and writes, and `run`.

A stage is declared once, in its module under `rawtool/stages/`:

    @dataclass
    class ReportOptions(Options):
        mode: str = option("raw", "raw: the RawNeRF run; ldr: the LDR baseline.", choices=("raw", "ldr"))

    STAGE = Stage("report", "error against run time", ReportOptions, run, progress=False)

Each field's default, help text, choices and range live in `option(...)`; everything else is
derived from them: the click command (`command`, with `--help` showing every default and
range, and `--json` on every command), the checks of values (`Options.__post_init__`: the
Python API refuses what the command line refuses), and the config recorded in manifests.
This module imports nothing heavy: `rawtool status` and `--help` load every declaration.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import click

from rawtool.errors import RawtoolError

_META = "rawtool"


@dataclass(frozen=True)
class Spec:
    """What an option's field carries besides its default."""

    help: str
    choices: tuple | None = None
    min: float | None = None
    max: float | None = None
    min_open: bool = False  # min excluded (x > min)
    flags: tuple[str, ...] = ()  # click's declarations, e.g. ("-o", "--output"); default --field-name
    metavar: str | None = None
    parse: Callable[[Any], Any] | None = None  # the command line's raw value → the field's value


def option(
    default: Any, help: str, *, choices=None, min=None, max=None, min_open=False, flags=(), metavar=None, parse=None
) -> Any:
    """A dataclass field of an options class: its default and how the command line shows and checks it.

    Lists are given as tuples (immutable defaults). `min`/`max` bound a number (each element
    of a tuple), `min_open` excludes `min`; `parse` turns the command line's value (a tuple
    of strings for repeatable options) into the field's value (e.g. VIEW=FILE pairs → dict).
    """
    spec = Spec(help, tuple(choices) if choices else None, min, max, min_open, tuple(flags), metavar, parse)
    factory = (lambda: dict(default)) if isinstance(default, dict) else None
    if factory:
        return dataclasses.field(default_factory=factory, metadata={_META: spec})
    return dataclasses.field(default=default, metadata={_META: spec})


def specs(cls) -> list[tuple[dataclasses.Field, Spec, Any]]:
    """(field, spec, resolved type) of each declared option of an options class, in order."""
    hints = typing.get_type_hints(cls)
    return [(f, f.metadata[_META], hints[f.name]) for f in dataclasses.fields(cls) if _META in f.metadata]


def flag_name(f: dataclasses.Field, spec: Spec) -> str:
    """The option's name on the command line (`--time-budget`)."""
    long = [d for d in spec.flags if d.startswith("--")]
    return long[0].split("/")[0] if long else "--" + f.name.replace("_", "-")


def range_text(spec: Spec) -> str | None:
    """The allowed range in words, e.g. '≥ 1', '> 0', '0 … 100'; None when unbounded."""
    lo = None if spec.min is None else f"{spec.min:g}"
    hi = None if spec.max is None else f"{spec.max:g}"
    if lo is not None and hi is not None:
        return f"{'> ' if spec.min_open else ''}{lo} … {hi}"
    if lo is not None:
        return f"{'>' if spec.min_open else '≥'} {lo}"
    return f"≤ {hi}" if hi is not None else None


def out_of_range(spec: Spec, value) -> bool:
    """True when a number lies outside the spec's range."""
    if spec.min is not None and (value < spec.min or (spec.min_open and value == spec.min)):
        return True
    return spec.max is not None and value > spec.max


def check(options) -> None:
    """Refuse values outside their declared choices or range: one line naming the option."""
    for f, spec, _ in specs(type(options)):
        value = getattr(options, f.name)
        if value is None or spec.parse is not None:
            continue
        items = value if isinstance(value, (tuple, list)) else (value,)
        for v in items:
            if spec.choices is not None and v not in spec.choices:
                raise RawtoolError(f"{flag_name(f, spec)} {v!r}: choose one of {', '.join(map(str, spec.choices))}")
            if isinstance(v, (int, float)) and not isinstance(v, bool) and out_of_range(spec, v):
                raise RawtoolError(f"{flag_name(f, spec)} {v:g}: must be {range_text(spec)}")


class Options:
    """Base of the stages' options dataclasses: values are checked when made."""

    def __post_init__(self):
        for f, _, kind in specs(type(self)):  # a list where a tuple is declared, as JSON gives back
            if isinstance(getattr(self, f.name), list) and typing.get_origin(_strip_none(kind)) is tuple:
                setattr(self, f.name, tuple(getattr(self, f.name)))
        check(self)

    def config(self) -> dict:
        """The options as plain data, as manifests record them."""
        return json.loads(json.dumps(dataclasses.asdict(self), default=str))


class Record:
    """Base of a stage's output record: plain data kept in its manifest's `output` and read
    back typed by later stages (`IngestOutput.read(scene)`), never through its `decisions`."""

    stage: ClassVar[str]

    @classmethod
    def read(cls, scene, stage: str | None = None):
        """The record of `stage` (default: the class's) in the scene; a one-line error when the
        stage has not run, or ran with a rawtool that wrote no record (or one without a field
        added since)."""
        name = stage or cls.stage
        data = scene.require(name).get("output")
        path = scene.stage_dir(name) / "manifest.json"
        if data is None or any(f.name not in data for f in dataclasses.fields(cls)):
            raise RawtoolError(f"{path}: written by an older rawtool; rerun `{scene.command_for(name)}`")
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if not _fits(data[f.name], hints[f.name]):
                value = f"output.{f.name} {data[f.name]!r}"[:80]
                raise RawtoolError(f"{path}: corrupt manifest ({value}); rerun `{scene.command_for(name)}`")
        return cls(**{f.name: data[f.name] for f in dataclasses.fields(cls)})


def _fits(value, kind) -> bool:
    """A JSON value fits a record field's annotation (int, float, str, bool, list, dict, X | None);
    an int fits a float, a bool fits only a bool."""
    args = typing.get_args(kind)
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        return any(_fits(value, a) for a in args)
    kind = typing.get_origin(kind) or kind
    if kind is type(None):
        return value is None
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, kind)


@dataclass(frozen=True)
class Stage:
    """A stage (or a command that runs one): its options, what it reads, and `run`.

    `run(scene, options, progress=...)` returns the stage's manifest (or, for commands that
    write no stage folder, a JSON-able dict); `describe(result)` prints it for people (default:
    the manifest's decisions and figures). `inputs(scene)` are the files it fingerprints,
    `upstream` the stages whose staleness it inherits; `argument` the positional argument (a
    scene folder by default; with `many`, one or more paths, handed to `run` as a tuple).
    `passes` names commands whose options this one takes too, as `--COMMAND.OPTION` (left out
    of `--help`): `run` finds them in its options' `passed` field, command → options object.
    `exit_code(result)` is the command's exit status (default 0). A stage that writes a folder
    `SCENE/NAME/` is listed in `rawtool.stages.PIPELINE`.

    `call` runs it under the scene's locks (as the command line and `rawtool batch` do): the
    folders it writes (`writes(where, options)`, default its own where it has one)
    exclusively, the folders it reads shared (its `upstream` and `reads`, and theirs in turn)
    for the whole run, or, with `read_lock` False, for what `run` itself wraps in
    `Scene.reading` (train: its data, not its hours of training).
    """

    name: str
    summary: str
    options: type
    run: Callable
    inputs: Callable = lambda scene: []
    upstream: tuple[str, ...] = ()
    command: str | None = None  # the command that writes the folder, when not `rawtool NAME`
    argument: str = "scene"
    progress: bool = True  # `run` takes `progress` (progress bars, which --quiet turns off)
    describe: Callable[[dict], None] | None = None
    many: bool = False
    passes: tuple[str, ...] = ()
    exit_code: Callable[[dict], int] = lambda result: 0
    writes: Callable | None = None  # (where, options) → the stage folders a run writes
    reads: tuple[str, ...] = ()  # stage folders read besides `upstream` (`synth` for raw/ and images/)
    read_lock: bool = True  # `call` holds the read locks for the whole run

    def call(self, target, options, progress: bool = False, wait: bool = True):
        """`run` on `target` (a path; a scene folder becomes a `Scene`) with `options`, under
        the scene's locks (see the class); `wait` False: a one-line error naming the holder
        instead of waiting for a lock."""
        from rawtool import locks
        from rawtool.scene import Scene

        where = Scene(target) if self.argument == "scene" else target
        if self.writes is not None:
            writes = self.writes(where, options)
        else:
            from rawtool.stages import PIPELINE

            writes = (self.name,) if self.name in PIPELINE else ()
        reads = self.read_folders() if writes and self.read_lock else ()  # a single file's tonemap loads no table
        held = Scene(target).locked(writes, reads) if writes else contextlib.nullcontext()  # `target`: a path
        with locks.waiting(wait), held:
            return self.run(where, options, progress=progress) if self.progress else self.run(where, options)

    def read_folders(self) -> tuple[str, ...]:
        """The stage folders a run reads: `upstream` and `reads`, and theirs, in pipeline order."""
        from rawtool.scene import stage_table

        table, found, todo = stage_table(), set(), [*self.upstream, *self.reads]
        while todo:
            name = todo.pop()
            if name in table and name not in found:
                found.add(name)
                todo += [*table[name].upstream, *table[name].reads]
        return tuple(n for n in table if n in found)

    def command_for(self, root) -> str:
        """The command line that makes this stage for the scene at `root`."""
        word, *rest = (self.command or self.name).split()
        return " ".join(["rawtool", word, str(root), *rest])


def _strip_none(kind):
    """`X | None` → X."""
    args = [a for a in typing.get_args(kind) if a is not type(None)]
    return args[0] if typing.get_origin(kind) in (typing.Union, types.UnionType) and len(args) == 1 else kind


def _repeatable(kind) -> bool:
    """A `tuple[X, ...]` or `list[X]` field: a repeatable option."""
    args = typing.get_args(kind)
    return typing.get_origin(kind) is list or (
        typing.get_origin(kind) is tuple and len(args) == 2 and args[1] is Ellipsis
    )


def _click_type(base, spec: Spec):
    if spec.choices is not None:
        return click.Choice([str(c) for c in spec.choices])
    lo, hi = spec.min, spec.max
    if base is int and (lo is not None or hi is not None):
        return click.IntRange(lo, hi, min_open=spec.min_open)
    if base is float and (lo is not None or hi is not None):
        return click.FloatRange(lo, hi, min_open=spec.min_open)
    return {int: click.INT, float: click.FLOAT, str: click.STRING, Path: click.Path(path_type=Path)}.get(
        base, click.STRING
    )


def click_option(f: dataclasses.Field, spec: Spec, kind, prefix: str = "") -> click.Option:
    """The click option of a declared field (type, repetition, default and help from the
    declaration); with a `prefix` (a command's name), the hidden `--PREFIX.OPTION` that another
    command passes on (see `Stage.passes`), its value under `PREFIX__FIELD`."""
    kind = _strip_none(kind)
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    decls = list(spec.flags) or [flag_name(f, spec)]
    default = f.default if f.default is not dataclasses.MISSING else None
    kw: dict = {"help": spec.help, "metavar": spec.metavar, "hidden": bool(prefix)}
    if kind is bool:
        if "/" not in decls[-1] and default is not False:
            decls[-1] = f"{decls[-1]}/--no-{decls[-1][2:]}"
        kw.update(is_flag=True, default=default, show_default=default is not None)
    elif _repeatable(kind) or spec.parse is not None:
        item = args[0] if args else str
        kw.update(multiple=True, type=_click_type(item, spec))
        if default:
            kw.update(default=tuple(str(d) if spec.choices else d for d in default), show_default=True)
    elif origin is tuple:
        kw.update(nargs=len(args), type=_click_type(args[0], spec), default=default, show_default=default is not None)
    else:
        kw.update(type=_click_type(kind, spec), default=default, show_default=default is not None)
        if spec.choices is not None and isinstance(spec.choices[0], int):
            kw["default"] = None if default is None else str(default)
    if prefix:
        decls = ["/".join(f"--{prefix}.{d[2:]}" for d in decl.split("/")) for decl in decls if decl.startswith("--")]
        return click.Option([*decls, f"{prefix}__{f.name}"], **kw)
    return click.Option([*decls, f.name], **kw)


def options_from_cli(cls, values: dict):
    """The options object of parsed command-line values (in the fields' types)."""
    kwargs = {}
    for f, spec, kind in specs(cls):
        v = values[f.name]
        base = _strip_none(kind)
        if spec.parse is not None:
            v = spec.parse(v)
        elif isinstance(v, tuple) and not v and _repeatable(base):
            v = None if f.default is None else ()
        elif spec.choices is not None and v is not None and isinstance(spec.choices[0], int):
            v = int(v)
        kwargs[f.name] = v
    return cls(**kwargs)


def passed_from_cli(stage: Stage, values: dict) -> dict:
    """command → its options object, of the `--COMMAND.OPTION` values a command passes on
    (`Stage.passes`); removes them from `values`."""
    from rawtool.stages import declaration

    passed = {}
    for name in stage.passes:
        mine = {k.split("__", 1)[1]: values.pop(k) for k in list(values) if k.startswith(f"{name}__")}
        passed[name] = options_from_cli(declaration(name).options, mine)
    return passed


def summarise(manifest: dict) -> None:
    """Print a stage's decisions and key figures."""
    click.echo(f"{manifest['stage']}: done in {manifest['timings'].get('total_s', 0):.1f} s")
    for name, d in manifest["decisions"].items():
        click.echo(f"  {name}: {d['why']}")
    figures = ", ".join(f"{k}={fmt(v)}" for k, v in manifest["figures"].items())
    if figures:
        click.echo(f"  {figures}")


def fmt(v) -> str:
    """A figure for people: floats to 4 significant digits."""
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return "[" + ", ".join(map(fmt, v)) + "]"
    return str(v)


def command(stage: Stage) -> click.Command:
    """The click command of a declared stage: its argument, one option per field, `--json`,
    `--quiet` and `--wait/--no-wait` (on every command, so that scripts may pass them to any);
    it makes the options, runs the stage on the scene under its locks (`Stage.call`) and
    prints the result."""

    def callback(**values):
        as_json, quiet, wait = values.pop("as_json"), values.pop("quiet"), values.pop("wait")
        target = values.pop(stage.argument)
        passed = passed_from_cli(stage, values)
        opts = options_from_cli(stage.options, values)
        if passed:
            opts = dataclasses.replace(opts, passed=passed)
        result = stage.call(target, opts, progress=not quiet and not as_json, wait=wait)
        if result is None:  # a process that reports nothing (a training rank other than 0)
            return
        if as_json:
            click.echo(json.dumps(result, indent=2))
        else:
            (stage.describe or summarise)(result)
        code = stage.exit_code(result)
        if code:
            raise click.exceptions.Exit(code)

    path = click.Path(file_okay=stage.argument != "scene", path_type=Path)
    params: list[click.Parameter] = [
        click.Argument([stage.argument], type=path, nargs=-1 if stage.many else 1, required=True)
    ]
    params += [click_option(f, spec, kind) for f, spec, kind in specs(stage.options)]
    for name in stage.passes:
        from rawtool.stages import declaration

        params += [click_option(f, spec, kind, prefix=name) for f, spec, kind in specs(declaration(name).options)]
    params.append(
        click.Option(
            ["--json", "as_json"],
            is_flag=True,
            help="Print the result (the stage's manifest) as JSON instead of a summary.",
        )
    )
    params.append(click.Option(["--quiet", "-q", "quiet"], is_flag=True, help="No progress bars."))
    params.append(
        click.Option(
            ["--wait/--no-wait", "wait"],
            default=True,
            help="When another rawtool process holds this scene's stage: wait for it (one notice), or exit 2 at once.",
        )
    )
    doc = (stage.run.__doc__ or stage.summary).strip().split("\n\n")[0]
    return click.Command(
        stage.name,
        callback=callback,
        params=params,
        help=doc,
        short_help=stage.summary,
        context_settings={"show_default": True},
    )


def one_line_usage_error(e: click.UsageError) -> str:
    """A click usage error as one line: the problem and where the help is."""
    cmd = e.ctx.command_path if e.ctx else "rawtool"
    return f"{e.format_message().splitlines()[0]} (see `{cmd} --help`)"
