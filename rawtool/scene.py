"""The scene directory: every path, the manifest format, fingerprints, atomic writes, staleness.

Nothing else in rawtool knows a path inside a scene. A scene is one folder:

    raw/*.dng  raw/*.json        inputs as users have them (exiftool -json sidecars optional)
    images/*.jpg                 camera JPEGs (optional)
    sparse/0/  poses_bounds.npy  poses shipped with a dataset (optional)
    <stage>/manifest.json        one folder per stage, with its artifacts beside the manifest

A stage writes everything into hidden temp folders and swaps them in only when it has
finished (`StageWriter`), so an interrupted stage leaves the previous state intact.

Manifest keys (all stages): `stage`, `schema`, `rawtool_version`, `command`, `started`,
`finished` (ISO 8601 UTC), `config` (the stage's options), `inputs` (relative path →
{size, mtime_ns, sha256}), `decisions` (name → {value, why}: what the stage did or left out and
why), `timings` (name → seconds), `figures` (key numbers), `outputs` (relative paths),
`warnings` (one line each), `output` (the stage's typed record for later stages: see
`rawtool.declare.Record`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import hashlib
import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rawtool import __version__
from rawtool.errors import RawtoolError

MANIFEST = "manifest.json"
RESUME_KEY = ".resume_key"
SCHEMA = 2  # 2: the stage's output record under `output`
RAW_SUFFIXES = (".dng",)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")

# Artifact file names inside each stage's folder: the one place they are spelled.
ARTIFACTS = {
    "synth": {
        "cameras": "gt/cameras.json",
        "linear": "gt/linear/{view}.exr",
        "depth": "gt/depth/{view}.exr",
        "preview": "gt/preview/{view}.png",
    },
    "ingest": {
        "bayer": "bayer.npy",
        "saturated": "saturated.npy",
        "frames": "frames.json",
    },
    "tonemap": {
        "png": "{view}.png",
        "exr": "{view}.exr",
    },
    "poses": {
        "cameras": "cameras.json",
        "sparse": "sparse/0",
        "transforms": "transforms.json",
        "previews": "previews/{view}.jpg",
    },
    "bounds": {
        "bounds": "bounds.json",
        "poses_bounds": "poses_bounds.npy",
    },
    "train": {
        "checkpoint": "checkpoint.pt",
        "metrics": "metrics.csv",
        "report": "report.png",
    },
    # The LDR-NeRF baseline (`rawtool train --mode ldr`), beside the RawNeRF run.
    "train_ldr": {
        "checkpoint": "checkpoint.pt",
        "metrics": "metrics.csv",
        "report": "report.png",
    },
    # One folder per frame set (`test`, `train`, `views`, `spiral`, `ellipse`).
    "render": {
        "camera": "{set}/camera/{frame}.exr",
        "linear": "{set}/linear/{frame}.exr",
        "depth": "{set}/depth/{frame}.exr",
        "opacity": "{set}/opacity/{frame}.exr",
        "png": "{set}/png/{frame}.png",
        "video": "{set}.mp4",
    },
    "eval": {
        "json": "eval.json",
        "panel": "panels/{view}.png",
    },
    "defocus": {
        "mpi": "mpi.npz",
        "exr": "defocus.exr",
        "png": "defocus.png",
        "sharp": "all_in_focus.png",
        "pull_exr": "focus_pull/exr/{frame}.exr",
        "pull_png": "focus_pull/png/{frame}.png",
        "video": "focus_pull.mp4",
    },
}


@contextlib.contextmanager
def atomic_path(path: Path):
    """Yield a temp path beside `path`; rename it onto `path` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_json_atomic(path: Path, obj) -> None:
    """Write `obj` as indented JSON to `path` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file's content."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def fingerprint(path: Path) -> dict:
    """Size, modification time and content hash of a file."""
    st = path.stat()
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": sha256_file(path)}


def same_file(path: Path, recorded: dict) -> bool:
    """True when `path` still has the recorded content (hashing only if size or mtime moved)."""
    if not path.is_file():
        return False
    st = path.stat()
    if st.st_size != recorded["size"]:
        return False
    if st.st_mtime_ns == recorded["mtime_ns"]:
        return True
    return sha256_file(path) == recorded["sha256"]


def utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def stage_table() -> dict:
    """The pipeline's stages in order, name → declaration (`rawtool.declare.Stage`), built from
    the stage modules' declarations."""
    from rawtool.stages import stages

    return stages()


class Scene:
    """One scene folder: paths of inputs and artifacts, manifests, stage states."""

    def __init__(self, root):
        self.root = Path(root)

    # -- inputs as users have them --------------------------------------------------------
    @property
    def raw_dir(self) -> Path:
        return self.root / "raw"

    @property
    def images_dir(self) -> Path:
        return self.root / "images"

    @property
    def sparse_dir(self) -> Path:
        return self.root / "sparse" / "0"

    @property
    def poses_bounds(self) -> Path:
        return self.root / "poses_bounds.npy"

    def raw_files(self) -> list[Path]:
        """The scene's DNG files, sorted by name."""
        if not self.raw_dir.is_dir():
            return []
        return sorted(p for p in self.raw_dir.iterdir() if p.suffix.lower() in RAW_SUFFIXES)

    def sidecar(self, raw_file: Path) -> Path | None:
        """The `exiftool -json` sidecar of a raw file (`raw/NAME.json`), when present."""
        p = raw_file.with_suffix(".json")
        return p if p.is_file() else None

    def image_files(self) -> list[Path]:
        if not self.images_dir.is_dir():
            return []
        return sorted(p for p in self.images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)

    # -- stage folders and artifacts -------------------------------------------------------
    def stage_dir(self, stage: str) -> Path:
        return self.root / stage

    def artifact(self, stage: str, name: str, **fmt) -> Path:
        """Path of a named artifact of a stage, e.g. `artifact('ingest', 'bayer')`."""
        return self.stage_dir(stage) / ARTIFACTS[stage][name].format(**fmt)

    def rel(self, path: Path) -> str:
        return Path(path).resolve().relative_to(self.root.resolve()).as_posix()

    def read_manifest(self, stage: str) -> dict | None:
        p = self.stage_dir(stage) / MANIFEST
        if not p.is_file():
            return None
        try:
            return json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise RawtoolError(f"{p}: corrupt manifest ({e}); rerun `rawtool {stage} {self.root}`") from None

    def require(self, stage: str) -> dict:
        """The manifest of an upstream stage, or a one-line error naming the command to run."""
        m = self.read_manifest(stage)
        if m is None:
            table = stage_table()
            command = table[stage].command_for(self.root) if stage in table else f"rawtool {stage} {self.root}"
            raise RawtoolError(f"{self.stage_dir(stage) / MANIFEST}: missing; run `{command}` first")
        return m

    def load_ingest(self):
        """(bayer, saturated, frames, manifest) of the ingest stage; arrays memory-mapped."""
        manifest = self.require("ingest")
        bayer = np.load(self.artifact("ingest", "bayer"), mmap_mode="r")
        sat = np.load(self.artifact("ingest", "saturated"), mmap_mode="r")
        frames = json.loads(self.artifact("ingest", "frames").read_text())["frames"]
        return bayer, sat, frames, manifest

    def synth_truth(self) -> dict | None:
        """`synth/gt/cameras.json` where `synth` made the scene with its true geometry (the
        cameras and depth ranges of a procedural scene), else None: no synth stage, or a scene
        unprocessed from photos (`true_cameras` false: their cameras and depths are unknown)."""
        path = self.artifact("synth", "cameras")
        if self.read_manifest("synth") is None or not path.is_file():
            return None
        truth = json.loads(path.read_text())
        return truth if truth.get("true_cameras", True) else None

    def state(self, stage: str) -> tuple[str, list[str]]:
        """('done' | 'stale' | 'missing', reasons) of a stage, upstream stages included."""
        spec = stage_table()[stage]
        m = self.read_manifest(stage)
        if m is None:
            return "missing", []
        reasons = [] if m.get("schema") == SCHEMA else [f"written by an older rawtool (schema {m.get('schema')})"]
        recorded = m.get("inputs", {})
        current = {self.rel(p) for p in spec.inputs(self)}
        for rel in sorted(current - set(recorded)):
            reasons.append(f"new input {rel}")
        for rel, fp in recorded.items():
            if not (self.root / rel).exists():
                reasons.append(f"input {rel} is gone")
            elif not same_file(self.root / rel, fp):
                reasons.append(f"input {rel} changed")
        for up in spec.upstream:
            if self.read_manifest(up) is not None and self.state(up)[0] == "stale":
                reasons.append(f"upstream stage {up} is stale")
        return ("stale" if reasons else "done"), reasons

    def status(self) -> dict:
        """Each stage's state, reasons and manifest (None when missing), in pipeline order."""
        out = {}
        for name in stage_table():
            state, reasons = self.state(name)
            out[name] = {"state": state, "reasons": reasons, "manifest": self.read_manifest(name)}
        return out


def manifests_input(*stages: str) -> Callable[[Scene], list[Path]]:
    """A stage's inputs: the manifests of these upstream stages (those present)."""

    def inputs(scene: Scene) -> list[Path]:
        paths = (scene.stage_dir(stage) / MANIFEST for stage in stages)
        return [p for p in paths if p.is_file()]

    return inputs


def raw_inputs(scene: Scene) -> list[Path]:
    """The DNG files and their sidecars."""
    files = scene.raw_files()
    return files + [s for s in map(scene.sidecar, files) if s is not None]


def poses_inputs(scene: Scene) -> list[Path]:
    """The camera images (or, without any, the ingest manifest its previews come from) and
    any poses the scene ships."""
    files = scene.image_files() or manifests_input("ingest")(scene)
    if scene.sparse_dir.is_dir():
        files += sorted(p for p in scene.sparse_dir.iterdir() if p.is_file())
    if scene.poses_bounds.is_file():
        files.append(scene.poses_bounds)
    return files


@dataclass
class StageWriter:
    """Collects a stage's outputs in temp folders and swaps them in on `commit`.

    `targets` are folder names relative to the scene root that the stage replaces as a
    whole (its own folder, and for `synth` also `raw` and `images`). With a `resume_key`
    (a string naming the run: its options and inputs), the temp folder of an interrupted run
    with the same key is kept, and kept again if this run is interrupted, so that long work
    continues where it stopped (`resumed` tells); a different key starts afresh.
    """

    scene: Scene
    stage: str
    config: dict
    targets: tuple[str, ...] = ()
    decisions: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    figures: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    inputs: dict = field(default_factory=dict)
    resume_key: str | None = None

    def __post_init__(self):
        self.targets = (self.stage,) + tuple(t for t in self.targets if t != self.stage)
        self.started = utc_now()
        self._t0 = time.perf_counter()
        self.scene.root.mkdir(parents=True, exist_ok=True)
        self._tmp = {}
        for t in self.targets:
            tmp = self.scene.root / f".{t}.partial"
            key = tmp / RESUME_KEY
            self.resumed = self.resume_key is not None and key.is_file() and key.read_text() == self.resume_key
            if tmp.exists() and not self.resumed:
                shutil.rmtree(tmp)
            tmp.mkdir(exist_ok=True)
            if self.resume_key is not None:
                key.write_text(self.resume_key)
            self._tmp[t] = tmp

    def dir(self, target: str | None = None) -> Path:
        """The temp folder standing in for `target` (default: the stage's own folder)."""
        return self._tmp[target or self.stage]

    def path(self, name: str, **fmt) -> Path:
        """Temp path of a named artifact of this stage (see ARTIFACTS)."""
        p = self.dir() / ARTIFACTS[self.stage][name].format(**fmt)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def decide(self, name: str, value, why: str) -> None:
        """Record a decision: what the stage did or left out, and why."""
        self.decisions[name] = {"value": value, "why": why}

    def warn(self, message: str) -> None:
        self.warnings.append(message)
        print(f"rawtool: warning: {message}", file=sys.stderr)

    def record_inputs(self, paths) -> None:
        for p in paths:
            self.inputs[self.scene.rel(p)] = fingerprint(Path(p))

    def commit(self, output=None) -> dict:
        """Write the manifest (with the stage's output record, a dataclass, under `output`) and
        swap every temp folder in place; returns the manifest."""
        self.timings.setdefault("total_s", round(time.perf_counter() - self._t0, 3))
        stage_tmp = self.dir()
        (stage_tmp / RESUME_KEY).unlink(missing_ok=True)
        outputs = sorted(
            p.relative_to(self._tmp[t]).as_posix()
            if t == self.stage
            else f"{t}/{p.relative_to(self._tmp[t]).as_posix()}"
            for t in self.targets
            for p in self._tmp[t].rglob("*")
            if p.is_file()
        )
        manifest = {
            "stage": self.stage,
            "schema": SCHEMA,
            "rawtool_version": __version__,
            "command": " ".join(["rawtool"] + sys.argv[1:]) if Path(sys.argv[0]).name == "rawtool" else None,
            "started": self.started,
            "finished": utc_now(),
            "config": self.config,
            "inputs": self.inputs,
            "decisions": self.decisions,
            "timings": self.timings,
            "figures": self.figures,
            "outputs": outputs,
            "warnings": self.warnings,
            "output": None if output is None else dataclasses.asdict(output),
        }
        write_json_atomic(stage_tmp / MANIFEST, manifest)
        for t in self.targets:
            final = self.scene.root / t
            old = self.scene.root / f".{t}.old"
            if old.exists():
                shutil.rmtree(old)
            if final.exists():
                os.replace(final, old)
            os.replace(self._tmp[t], final)
            if old.exists():
                shutil.rmtree(old)
        return manifest

    def abort(self) -> None:
        for tmp in self._tmp.values():
            shutil.rmtree(tmp, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None and not (self.resume_key is not None and issubclass(exc_type, KeyboardInterrupt)):
            self.abort()
        return False
